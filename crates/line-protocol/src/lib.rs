//! The rig line protocol, version 1 (`shared/RIG_PROTOCOL.md`): both sides of
//! the wire as plain values, their parsing and their formatting. No IO here;
//! the device side (`twintune-rig-sim`) and the client side (the rig agent's
//! driver) frame bytes into lines with [`LineFramer`] and talk through these types.
//!
//! Grammar decisions the protocol text leaves open, fixed here for both sides:
//! - Commands and error codes are case-sensitive and upper-case (`POS?`, not
//!   `pos?`): one spelling per command keeps the device firmware trivial and a
//!   lower-case line is more likely line noise than intent.
//! - Tokens are separated by exactly one space; no leading or trailing spaces,
//!   no tabs. One optional terminating `\n` (or `\r\n`) is accepted by `parse`.
//! - A line is at most [`MAX_LINE_BYTES`] bytes, its `\n` included.
//! - Numbers are decimals: optional `-`, digits, optionally `.` and digits,
//!   optionally `e`, an optional `-` and digits (`-12.5`, `3`, `1.5e-7`). No
//!   `+`, no `E`, no leading or trailing `.`, no `inf`/`NaN`, nothing that
//!   overflows to infinity. Numbers are formatted with Rust's shortest
//!   round-trip form (`{}`, or `{:e}` when the plain form would be long, as
//!   for 1e-300), so formatting then parsing gives back the same bits.
//! - `ERR <code> <text>`: the text is everything after the code (it may hold
//!   spaces) and may be empty (`ERR BUSY`).

use std::fmt;

/// The protocol version this crate speaks.
pub const PROTOCOL_VERSION: u32 = 1;

/// Longest line either side may send, its terminating `\n` included.
pub const MAX_LINE_BYTES: usize = 256;

/// A line a client sends to a device.
#[derive(Clone, Debug, PartialEq)]
pub enum Request {
    /// `HELLO <version>`: open a session.
    Hello { version: u32 },
    /// `LIMITS?`: the device's own hard limits.
    Limits,
    /// `POS?`: the measured position and the device clock.
    Pos,
    /// `TEMP?`: the crystal temperature.
    Temp,
    /// `FIRE <volts>`: fire one pulse (+ contraction, - expansion).
    Fire { volts: f64 },
    /// `ESTOP`: refuse every pulse until `RESET`.
    Estop,
    /// `RESET`: clear an e-stop.
    Reset,
    /// `BYE`: end the session.
    Bye,
}

/// A line a device sends back, one per request.
#[derive(Clone, Debug, PartialEq)]
pub enum Reply {
    /// `HELLO <version> <device-id> <firmware>`.
    Hello {
        version: u32,
        device_id: String,
        firmware: String,
    },
    /// `LIMITS <vmax_volts> <min_interval_ms>`.
    Limits {
        vmax_volts: f64,
        min_interval_ms: u64,
    },
    /// `POS <position_um> <t_ms>`.
    Pos { position_um: f64, t_ms: u64 },
    /// `TEMP <celsius>`.
    Temp { celsius: f64 },
    /// `FIRED <position_um> <t_ms>`: the position measured after the pulse settled.
    Fired { position_um: f64, t_ms: u64 },
    /// `OK`.
    Ok,
    /// `ERR <code> <text>`.
    Err { code: ErrorCode, text: String },
}

/// The error codes of `ERR <code> <text>`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ErrorCode {
    /// |volts| above the device's vmax; the pulse was not fired.
    Limit,
    /// A pulse sooner than min_interval after the last one; not fired.
    Busy,
    /// The device is e-stopped; not fired.
    Estop,
    /// The request line did not parse.
    Syntax,
    /// Protocol version mismatch, or no session opened with `HELLO` yet.
    Version,
}

impl ErrorCode {
    pub const ALL: [ErrorCode; 5] = [
        ErrorCode::Limit,
        ErrorCode::Busy,
        ErrorCode::Estop,
        ErrorCode::Syntax,
        ErrorCode::Version,
    ];

    /// The code's spelling on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::Limit => "LIMIT",
            ErrorCode::Busy => "BUSY",
            ErrorCode::Estop => "ESTOP",
            ErrorCode::Syntax => "SYNTAX",
            ErrorCode::Version => "VERSION",
        }
    }

    fn from_wire(s: &str) -> Option<ErrorCode> {
        ErrorCode::ALL.into_iter().find(|c| c.as_str() == s)
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a line is not a valid request or reply.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ParseError {
    #[error("line is {len} bytes, the limit is {MAX_LINE_BYTES} including the newline")]
    TooLong { len: usize },
    #[error("line holds a byte that is not printable ascii at offset {offset}")]
    NotAscii { offset: usize },
    #[error("empty line")]
    Empty,
    #[error("tokens must be separated by exactly one space")]
    Spacing,
    #[error("unknown command {0:?} (commands are upper-case)")]
    UnknownCommand(String),
    #[error("{command} is missing its {field}")]
    Missing {
        command: &'static str,
        field: &'static str,
    },
    #[error("{command} takes no more tokens, got {token:?}")]
    ExtraToken {
        command: &'static str,
        token: String,
    },
    #[error("{command} {field}: {token:?} is not a plain decimal number")]
    BadNumber {
        command: &'static str,
        field: &'static str,
        token: String,
    },
    #[error("{command} {field}: {token:?} is not a non-negative integer")]
    BadInteger {
        command: &'static str,
        field: &'static str,
        token: String,
    },
    #[error("unknown error code {0:?}")]
    UnknownErrorCode(String),
}

/// Checks the framing rules shared by requests and replies and strips one
/// terminating newline.
fn check_line(line: &str) -> Result<&str, ParseError> {
    let content = line
        .strip_suffix('\n')
        .map(|l| l.strip_suffix('\r').unwrap_or(l))
        .unwrap_or(line);
    // The limit counts the newline, whether the caller passed it or not.
    let len = if line.ends_with('\n') {
        line.len()
    } else {
        line.len() + 1
    };
    if len > MAX_LINE_BYTES {
        return Err(ParseError::TooLong { len });
    }
    if let Some(offset) = content.bytes().position(|b| !(0x20..0x7f).contains(&b)) {
        return Err(ParseError::NotAscii { offset });
    }
    if content.is_empty() {
        return Err(ParseError::Empty);
    }
    if content.starts_with(' ') || content.ends_with(' ') || content.contains("  ") {
        return Err(ParseError::Spacing);
    }
    Ok(content)
}

/// Tokens of one line, with the command name for error messages.
struct Tokens<'a> {
    command: &'static str,
    rest: std::str::Split<'a, char>,
}

impl<'a> Tokens<'a> {
    fn next(&mut self, field: &'static str) -> Result<&'a str, ParseError> {
        self.rest.next().ok_or(ParseError::Missing {
            command: self.command,
            field,
        })
    }

    fn finite(&mut self, field: &'static str) -> Result<f64, ParseError> {
        let token = self.next(field)?;
        parse_decimal(token).ok_or_else(|| ParseError::BadNumber {
            command: self.command,
            field,
            token: token.to_string(),
        })
    }

    fn integer<T: std::str::FromStr>(&mut self, field: &'static str) -> Result<T, ParseError> {
        let token = self.next(field)?;
        let bad = || ParseError::BadInteger {
            command: self.command,
            field,
            token: token.to_string(),
        };
        // FromStr for integers accepts a leading '+'; the wire does not.
        if token.is_empty() || !token.bytes().all(|b| b.is_ascii_digit()) {
            return Err(bad());
        }
        token.parse().map_err(|_| bad())
    }

    fn word(&mut self, field: &'static str) -> Result<String, ParseError> {
        Ok(self.next(field)?.to_string())
    }

    fn end(mut self) -> Result<(), ParseError> {
        match self.rest.next() {
            None => Ok(()),
            Some(token) => Err(ParseError::ExtraToken {
                command: self.command,
                token: token.to_string(),
            }),
        }
    }
}

/// Parses `-?DIGITS(.DIGITS)?(e-?DIGITS)?` into a finite f64; anything else is `None`.
fn parse_decimal(token: &str) -> Option<f64> {
    let all_digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    let (mantissa, exponent) = match token.split_once('e') {
        Some((m, e)) => (m, Some(e.strip_prefix('-').unwrap_or(e))),
        None => (token, None),
    };
    let digits = mantissa.strip_prefix('-').unwrap_or(mantissa);
    let (int, frac) = match digits.split_once('.') {
        Some((i, f)) => (i, Some(f)),
        None => (digits, None),
    };
    if !all_digits(int) || !frac.is_none_or(all_digits) || !exponent.is_none_or(all_digits) {
        return None;
    }
    // A long enough digit string overflows to infinity; the wire carries finite values only.
    token.parse::<f64>().ok().filter(|v| v.is_finite())
}

/// Plain form longer than this switches to the exponent form, which keeps
/// every finite f64 well inside the line limit.
const MAX_PLAIN_NUMBER: usize = 24;

/// Shortest round-trip formatting of a finite f64 in the wire grammar.
struct Num(f64);

impl fmt::Display for Num {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let plain = self.0.to_string();
        if plain.len() <= MAX_PLAIN_NUMBER {
            f.write_str(&plain)
        } else {
            write!(f, "{:e}", self.0)
        }
    }
}

/// Splits a checked line into its command and the rest.
fn split_command(content: &str) -> (&str, std::str::Split<'_, char>) {
    let mut rest = content.split(' ');
    let command = rest.next().unwrap_or("");
    (command, rest)
}

impl Request {
    /// Parses one request line (an optional trailing newline is accepted).
    pub fn parse(line: &str) -> Result<Request, ParseError> {
        let content = check_line(line)?;
        let (command, rest) = split_command(content);
        let tokens = |command| Tokens {
            command,
            rest: rest.clone(),
        };
        let request = match command {
            "HELLO" => {
                let mut t = tokens("HELLO");
                let version = t.integer("version")?;
                t.end()?;
                Request::Hello { version }
            }
            "FIRE" => {
                let mut t = tokens("FIRE");
                let volts = t.finite("volts")?;
                t.end()?;
                Request::Fire { volts }
            }
            "LIMITS?" => tokens("LIMITS?").end().map(|_| Request::Limits)?,
            "POS?" => tokens("POS?").end().map(|_| Request::Pos)?,
            "TEMP?" => tokens("TEMP?").end().map(|_| Request::Temp)?,
            "ESTOP" => tokens("ESTOP").end().map(|_| Request::Estop)?,
            "RESET" => tokens("RESET").end().map(|_| Request::Reset)?,
            "BYE" => tokens("BYE").end().map(|_| Request::Bye)?,
            other => return Err(ParseError::UnknownCommand(other.to_string())),
        };
        Ok(request)
    }
}

impl fmt::Display for Request {
    /// The request line without its newline.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Request::Hello { version } => write!(f, "HELLO {version}"),
            Request::Limits => f.write_str("LIMITS?"),
            Request::Pos => f.write_str("POS?"),
            Request::Temp => f.write_str("TEMP?"),
            Request::Fire { volts } => write!(f, "FIRE {}", Num(*volts)),
            Request::Estop => f.write_str("ESTOP"),
            Request::Reset => f.write_str("RESET"),
            Request::Bye => f.write_str("BYE"),
        }
    }
}

impl Reply {
    /// An `ERR` reply whose text is made safe for the wire: bytes that are not
    /// printable ASCII become `?`, runs of spaces collapse, and the text is cut
    /// so that the whole line fits [`MAX_LINE_BYTES`].
    pub fn err(code: ErrorCode, text: impl AsRef<str>) -> Reply {
        let budget = MAX_LINE_BYTES - 1 - "ERR ".len() - code.as_str().len() - 1;
        let mut clean = String::with_capacity(budget);
        for c in text.as_ref().chars() {
            let c = if (' '..='~').contains(&c) { c } else { '?' };
            if c == ' ' && (clean.is_empty() || clean.ends_with(' ')) {
                continue;
            }
            if clean.len() == budget {
                break;
            }
            clean.push(c);
        }
        let text = clean.trim_end().to_string();
        Reply::Err { code, text }
    }

    /// Parses one reply line (an optional trailing newline is accepted).
    pub fn parse(line: &str) -> Result<Reply, ParseError> {
        let content = check_line(line)?;
        let (command, rest) = split_command(content);
        let tokens = |command| Tokens {
            command,
            rest: rest.clone(),
        };
        let reply = match command {
            "HELLO" => {
                let mut t = tokens("HELLO");
                let version = t.integer("version")?;
                let device_id = t.word("device id")?;
                let firmware = t.word("firmware")?;
                t.end()?;
                Reply::Hello {
                    version,
                    device_id,
                    firmware,
                }
            }
            "LIMITS" => {
                let mut t = tokens("LIMITS");
                let vmax_volts = t.finite("vmax_volts")?;
                let min_interval_ms = t.integer("min_interval_ms")?;
                t.end()?;
                Reply::Limits {
                    vmax_volts,
                    min_interval_ms,
                }
            }
            "POS" => {
                let mut t = tokens("POS");
                let position_um = t.finite("position_um")?;
                let t_ms = t.integer("t_ms")?;
                t.end()?;
                Reply::Pos { position_um, t_ms }
            }
            "FIRED" => {
                let mut t = tokens("FIRED");
                let position_um = t.finite("position_um")?;
                let t_ms = t.integer("t_ms")?;
                t.end()?;
                Reply::Fired { position_um, t_ms }
            }
            "TEMP" => {
                let mut t = tokens("TEMP");
                let celsius = t.finite("celsius")?;
                t.end()?;
                Reply::Temp { celsius }
            }
            "OK" => tokens("OK").end().map(|_| Reply::Ok)?,
            "ERR" => {
                let after = &content["ERR".len()..];
                let after = after.strip_prefix(' ').ok_or(ParseError::Missing {
                    command: "ERR",
                    field: "code",
                })?;
                let (code, text) = after.split_once(' ').unwrap_or((after, ""));
                let code = ErrorCode::from_wire(code)
                    .ok_or_else(|| ParseError::UnknownErrorCode(code.to_string()))?;
                Reply::Err {
                    code,
                    text: text.to_string(),
                }
            }
            other => return Err(ParseError::UnknownCommand(other.to_string())),
        };
        Ok(reply)
    }
}

impl fmt::Display for Reply {
    /// The reply line without its newline.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reply::Hello {
                version,
                device_id,
                firmware,
            } => write!(f, "HELLO {version} {device_id} {firmware}"),
            Reply::Limits {
                vmax_volts,
                min_interval_ms,
            } => write!(f, "LIMITS {} {min_interval_ms}", Num(*vmax_volts)),
            Reply::Pos { position_um, t_ms } => write!(f, "POS {} {t_ms}", Num(*position_um)),
            Reply::Temp { celsius } => write!(f, "TEMP {}", Num(*celsius)),
            Reply::Fired { position_um, t_ms } => write!(f, "FIRED {} {t_ms}", Num(*position_um)),
            Reply::Ok => f.write_str("OK"),
            Reply::Err { code, text } if text.is_empty() => write!(f, "ERR {code}"),
            Reply::Err { code, text } => write!(f, "ERR {code} {text}"),
        }
    }
}

/// Whether `s` can stand as one token of a line (a device id, a firmware name).
pub fn is_token(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| (0x21..0x7f).contains(&b))
}

/// One framed line out of a byte stream.
#[derive(Clone, Debug, PartialEq)]
pub enum Frame {
    /// A complete line, its newline (and any `\r` before it) removed. May still
    /// be malformed: hand it to `Request::parse` / `Reply::parse`.
    Line(String),
    /// A line longer than [`MAX_LINE_BYTES`] (or not UTF-8), dropped whole up
    /// to and including its newline, so the peer stays in step.
    Invalid(ParseError),
}

/// Splits a byte stream into lines under the line limit, without IO: feed it
/// what the socket gave, then take frames until it has none.
#[derive(Debug, Default)]
pub struct LineFramer {
    buf: Vec<u8>,
    /// Bytes of an overlong line seen so far, while skipping to its newline.
    discarding: Option<usize>,
}

impl LineFramer {
    pub fn new() -> LineFramer {
        LineFramer::default()
    }

    /// Appends bytes read from the stream.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// Whether part of a line is buffered (a stream that ends now ends mid-line).
    pub fn has_partial(&self) -> bool {
        !self.buf.is_empty() || self.discarding.is_some()
    }

    /// The next complete frame, or `None` until more bytes arrive.
    pub fn next_frame(&mut self) -> Option<Frame> {
        loop {
            let newline = self.buf.iter().position(|&b| b == b'\n');
            if let Some(seen) = self.discarding {
                match newline {
                    Some(i) => {
                        self.buf.drain(..=i);
                        self.discarding = None;
                        return Some(Frame::Invalid(ParseError::TooLong { len: seen + i + 1 }));
                    }
                    None => {
                        self.discarding = Some(seen + self.buf.len());
                        self.buf.clear();
                        return None;
                    }
                }
            }
            match newline {
                Some(i) if i < MAX_LINE_BYTES => {
                    let line: Vec<u8> = self.buf.drain(..=i).collect();
                    let mut line = &line[..i];
                    if let Some(stripped) = line.strip_suffix(b"\r") {
                        line = stripped;
                    }
                    return Some(match std::str::from_utf8(line) {
                        Ok(s) => Frame::Line(s.to_string()),
                        Err(e) => Frame::Invalid(ParseError::NotAscii {
                            offset: e.valid_up_to(),
                        }),
                    });
                }
                // The line (with its newline) is over the limit: drop it and
                // keep looking, reporting it once its end is seen.
                Some(_) => self.discarding = Some(0),
                None if self.buf.len() >= MAX_LINE_BYTES => self.discarding = Some(0),
                None => return None,
            }
        }
    }
}

#[cfg(test)]
mod tests;
