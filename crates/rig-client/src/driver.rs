//! The client side of the rig line protocol (RIG_PROTOCOL.md): a blocking
//! request/reply driver over any byte stream, and what the device tells it.
//!
//! The driver checks nothing but what the wire needs (a finite voltage);
//! limits are [`Safety`](crate::Safety)'s job, before the driver is called.

use std::io::{self, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::Path;
use std::time::Duration;

use tracing::debug;
use twintune_line_protocol::{
    ErrorCode, Frame, LineFramer, PROTOCOL_VERSION, ParseError, Reply, Request,
};

/// Who the device says it is (`HELLO 1 <device-id> <firmware>`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceInfo {
    pub device_id: String,
    pub firmware: String,
}

/// The device's own hard limits (`LIMITS <vmax_volts> <min_interval_ms>`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DeviceLimits {
    pub vmax_volts: f64,
    pub min_interval: Duration,
}

/// One measured position with the device clock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reading {
    pub position_um: f64,
    pub t_ms: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    #[error("device answered {request}: ERR {code} {text}")]
    Device {
        request: String,
        code: ErrorCode,
        text: String,
    },
    #[error("device answered {request} with {reply:?}, expected {expected}")]
    Unexpected {
        request: String,
        reply: String,
        expected: &'static str,
    },
    #[error("device sent a malformed reply to {request}: {line:?}: {source}")]
    Malformed {
        request: String,
        line: String,
        #[source]
        source: ParseError,
    },
    #[error("device speaks protocol {got}, this driver speaks {PROTOCOL_VERSION}")]
    Version { got: u32 },
    #[error("no reply to {request} within the read timeout")]
    Timeout { request: String },
    #[error("device closed the connection before answering {request}")]
    Closed { request: String },
    #[error("io error on {request}: {source}")]
    Io {
        request: String,
        #[source]
        source: io::Error,
    },
    #[error("pulse of {volts} V is not a finite number, not sent")]
    NotFinite { volts: f64 },
    #[error("driver is out of step with the device since {0}; reconnect")]
    Desynced(String),
    #[error("connecting to {addr}: {source}")]
    Connect {
        addr: String,
        #[source]
        source: io::Error,
    },
    #[error("opening serial port {path}: {message}")]
    Serial { path: String, message: String },
}

impl DriverError {
    /// The device's error code, when the device itself refused the request.
    pub fn device_code(&self) -> Option<ErrorCode> {
        match self {
            DriverError::Device { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// Request/reply over one byte stream, one line each way. Blocking; the read
/// timeout is the stream's own (set by [`LineDriver::connect_tcp`] and
/// [`LineDriver::open_serial`]; a `WouldBlock`/`TimedOut` read is a timeout).
///
/// After a timeout, a closed stream or a reply of the wrong kind, a late reply
/// could be mistaken for the answer to the next request, so the driver refuses
/// every further request with [`DriverError::Desynced`].
pub struct LineDriver<S> {
    stream: S,
    framer: LineFramer,
    desynced: Option<String>,
}

impl LineDriver<TcpStream> {
    /// Connects to `host:port` with `timeout` for the connect, every read and every write.
    pub fn connect_tcp(host: &str, port: u16, timeout: Duration) -> Result<Self, DriverError> {
        let addr = format!("{host}:{port}");
        let connect_err = |source| DriverError::Connect {
            addr: addr.clone(),
            source,
        };
        let mut last = io::Error::new(io::ErrorKind::NotFound, "host resolved to no address");
        for sa in (host, port).to_socket_addrs().map_err(connect_err)? {
            match TcpStream::connect_timeout(&sa, timeout) {
                Ok(stream) => {
                    stream
                        .set_read_timeout(Some(timeout))
                        .map_err(connect_err)?;
                    stream
                        .set_write_timeout(Some(timeout))
                        .map_err(connect_err)?;
                    // one short line per request: don't let Nagle hold it back
                    stream.set_nodelay(true).map_err(connect_err)?;
                    return Ok(LineDriver::new(stream));
                }
                Err(e) => last = e,
            }
        }
        Err(connect_err(last))
    }
}

impl LineDriver<Box<dyn serialport::SerialPort>> {
    /// Opens a serial device at `baud` (8N1, no flow control) with `timeout`
    /// for every read.
    pub fn open_serial(path: &Path, baud: u32, timeout: Duration) -> Result<Self, DriverError> {
        let name = path.to_string_lossy().into_owned();
        let port = serialport::new(&name, baud)
            .timeout(timeout)
            .open()
            .map_err(|e| DriverError::Serial {
                path: name.clone(),
                message: e.to_string(),
            })?;
        Ok(LineDriver::new(port))
    }
}

impl<S: Read + Write> LineDriver<S> {
    pub fn new(stream: S) -> Self {
        LineDriver {
            stream,
            framer: LineFramer::new(),
            desynced: None,
        }
    }

    pub fn get_ref(&self) -> &S {
        &self.stream
    }

    pub fn into_inner(self) -> S {
        self.stream
    }

    /// Sends one request and reads its reply; an `ERR` reply is
    /// [`DriverError::Device`].
    pub fn request(&mut self, request: &Request) -> Result<Reply, DriverError> {
        if let Some(why) = &self.desynced {
            return Err(DriverError::Desynced(why.clone()));
        }
        let text = request.to_string();
        debug!(request = %text, "device request");
        let result = self.exchange(&text);
        match &result {
            Err(
                e @ (DriverError::Timeout { .. }
                | DriverError::Closed { .. }
                | DriverError::Io { .. }),
            ) => {
                self.desynced = Some(e.to_string());
            }
            Ok(reply) => debug!(reply = %reply, "device reply"),
            Err(_) => {}
        }
        match result? {
            Reply::Err { code, text: why } => Err(DriverError::Device {
                request: text,
                code,
                text: why,
            }),
            reply => Ok(reply),
        }
    }

    fn exchange(&mut self, text: &str) -> Result<Reply, DriverError> {
        let io_err = |source: io::Error| match source.kind() {
            io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => DriverError::Timeout {
                request: text.to_string(),
            },
            _ => DriverError::Io {
                request: text.to_string(),
                source,
            },
        };
        self.stream
            .write_all(format!("{text}\n").as_bytes())
            .map_err(io_err)?;
        self.stream.flush().map_err(io_err)?;
        let mut buf = [0u8; 512];
        loop {
            match self.framer.next_frame() {
                Some(Frame::Line(line)) => {
                    return Reply::parse(&line).map_err(|source| DriverError::Malformed {
                        request: text.to_string(),
                        line,
                        source,
                    });
                }
                Some(Frame::Invalid(source)) => {
                    return Err(DriverError::Malformed {
                        request: text.to_string(),
                        line: String::new(),
                        source,
                    });
                }
                None => {}
            }
            let n = match self.stream.read(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(io_err(e)),
            };
            if n == 0 {
                return Err(DriverError::Closed {
                    request: text.to_string(),
                });
            }
            self.framer.push(&buf[..n]);
        }
    }

    /// A reply of the wrong kind means the two sides disagree on which
    /// request is being answered: stop here.
    fn unexpected(
        &mut self,
        request: &Request,
        reply: Reply,
        expected: &'static str,
    ) -> DriverError {
        let e = DriverError::Unexpected {
            request: request.to_string(),
            reply: reply.to_string(),
            expected,
        };
        self.desynced = Some(e.to_string());
        e
    }

    /// `HELLO 1`: opens the session.
    pub fn hello(&mut self) -> Result<DeviceInfo, DriverError> {
        let request = Request::Hello {
            version: PROTOCOL_VERSION,
        };
        match self.request(&request)? {
            Reply::Hello {
                version,
                device_id,
                firmware,
            } if version == PROTOCOL_VERSION => Ok(DeviceInfo {
                device_id,
                firmware,
            }),
            Reply::Hello { version, .. } => Err(DriverError::Version { got: version }),
            other => Err(self.unexpected(&request, other, "HELLO")),
        }
    }

    /// `LIMITS?`
    pub fn limits(&mut self) -> Result<DeviceLimits, DriverError> {
        match self.request(&Request::Limits)? {
            Reply::Limits {
                vmax_volts,
                min_interval_ms,
            } => Ok(DeviceLimits {
                vmax_volts,
                min_interval: Duration::from_millis(min_interval_ms),
            }),
            other => Err(self.unexpected(&Request::Limits, other, "LIMITS")),
        }
    }

    /// `POS?`
    pub fn position(&mut self) -> Result<Reading, DriverError> {
        match self.request(&Request::Pos)? {
            Reply::Pos { position_um, t_ms } => Ok(Reading { position_um, t_ms }),
            other => Err(self.unexpected(&Request::Pos, other, "POS")),
        }
    }

    /// `TEMP?`, in degrees Celsius.
    pub fn temperature(&mut self) -> Result<f64, DriverError> {
        match self.request(&Request::Temp)? {
            Reply::Temp { celsius } => Ok(celsius),
            other => Err(self.unexpected(&Request::Temp, other, "TEMP")),
        }
    }

    /// `FIRE <volts>`: the position measured after the pulse settled. Checks
    /// nothing but finiteness (a NaN has no wire form); limits are [`Safety`]'s job.
    pub fn fire(&mut self, volts: f64) -> Result<Reading, DriverError> {
        if !volts.is_finite() {
            return Err(DriverError::NotFinite { volts });
        }
        let request = Request::Fire { volts };
        match self.request(&request)? {
            Reply::Fired { position_um, t_ms } => Ok(Reading { position_um, t_ms }),
            other => Err(self.unexpected(&request, other, "FIRED")),
        }
    }

    fn expect_ok(&mut self, request: Request) -> Result<(), DriverError> {
        match self.request(&request)? {
            Reply::Ok => Ok(()),
            other => Err(self.unexpected(&request, other, "OK")),
        }
    }

    /// `ESTOP`: the device refuses every pulse until [`LineDriver::reset`].
    pub fn estop(&mut self) -> Result<(), DriverError> {
        self.expect_ok(Request::Estop)
    }

    /// `RESET`: clears an e-stop.
    pub fn reset(&mut self) -> Result<(), DriverError> {
        self.expect_ok(Request::Reset)
    }

    /// `BYE`: ends the session.
    pub fn bye(&mut self) -> Result<(), DriverError> {
        self.expect_ok(Request::Bye)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::FakeStream;

    #[test]
    fn timeout_desyncs_the_driver_and_later_requests_send_nothing() {
        let mut driver = LineDriver::new(FakeStream::new(&[]));
        assert!(
            matches!(driver.position(), Err(DriverError::Timeout { request }) if request == "POS?")
        );
        assert!(matches!(
            driver.temperature(),
            Err(DriverError::Desynced(_))
        ));
        assert_eq!(driver.get_ref().written(), "POS?\n");
    }

    #[test]
    fn reply_of_the_wrong_kind_desyncs_the_driver() {
        let mut driver = LineDriver::new(FakeStream::new(&["TEMP 25", "POS 1 2"]));
        let e = driver.position().unwrap_err();
        assert!(
            matches!(
                e,
                DriverError::Unexpected {
                    expected: "POS",
                    ..
                }
            ),
            "{e}"
        );
        assert!(matches!(driver.position(), Err(DriverError::Desynced(_))));
    }

    #[test]
    fn malformed_reply_is_reported_with_its_line() {
        let mut driver = LineDriver::new(FakeStream::new(&["POS NaN 3", "POS 1.5 3"]));
        match driver.position() {
            Err(DriverError::Malformed { line, .. }) => assert_eq!(line, "POS NaN 3"),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            driver.position().unwrap(),
            Reading {
                position_um: 1.5,
                t_ms: 3
            },
            "still in step"
        );
    }

    #[test]
    fn hello_rejects_another_protocol_version() {
        let mut driver = LineDriver::new(FakeStream::new(&["HELLO 2 dev fw"]));
        assert!(matches!(
            driver.hello(),
            Err(DriverError::Version { got: 2 })
        ));
    }

    #[test]
    fn driver_fire_refuses_nan_before_the_wire() {
        let mut driver = LineDriver::new(FakeStream::new(&[]));
        assert!(matches!(
            driver.fire(f64::NAN),
            Err(DriverError::NotFinite { .. })
        ));
        assert_eq!(driver.get_ref().written(), "");
    }

    #[test]
    fn tcp_connect_failure_names_the_address() {
        // Bind then drop to get a port with nothing listening.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let e = LineDriver::connect_tcp("127.0.0.1", port, Duration::from_secs(1))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.starts_with(&format!("connecting to 127.0.0.1:{port}: ")),
            "{e}"
        );
    }

    #[test]
    fn serial_open_failure_names_the_path() {
        let e = LineDriver::open_serial(
            Path::new("/dev/twintune-no-such-tty"),
            9600,
            Duration::from_millis(10),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.starts_with("opening serial port /dev/twintune-no-such-tty: "),
            "{e}"
        );
    }
}
