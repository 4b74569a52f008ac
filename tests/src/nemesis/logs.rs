//! Reading what the processes wrote: tracing's text lines (RFC 3339 UTC
//! timestamp, level, target, message, `key=value` fields) and the devices'
//! pulse logs (`unix_ms volts`).

use std::path::Path;

/// One log line: when (unix ms), and its text after the timestamp.
#[derive(Clone, Debug)]
pub struct Line {
    pub ms: u64,
    pub text: String,
}

impl Line {
    /// Whether the message part says `msg` (a substring of the line).
    pub fn says(&self, msg: &str) -> bool {
        self.text.contains(msg)
    }

    /// The value of field `key` (`key=value`, up to the next space; a
    /// string field's quotes dropped).
    pub fn field(&self, key: &str) -> Option<&str> {
        let pat = format!(" {key}=");
        let at = self.text.find(&pat)? + pat.len();
        let rest = &self.text[at..];
        let v = rest.split_whitespace().next().unwrap_or("");
        Some(v.trim_matches('"'))
    }
}

/// Every timestamped line of a log file (missing file: none). ANSI colour
/// codes are dropped, so a terminal's log reads the same.
pub fn read(path: &Path) -> Vec<Line> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .filter_map(|l| {
            let l = strip_ansi(l);
            let (ts, rest) = l.split_once(' ')?;
            Some(Line {
                ms: rfc3339_ms(ts)?,
                text: format!(" {}", rest.trim_start()),
            })
        })
        .collect()
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            // CSI: ESC [ ... final byte in @..~
            for d in chars.by_ref() {
                if ('@'..='~').contains(&d) && d != '[' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// `2026-12-24T04:30:00.123456Z` as unix milliseconds.
pub fn rfc3339_ms(ts: &str) -> Option<u64> {
    let ts = ts.strip_suffix('Z')?;
    let (date, time) = ts.split_once('T')?;
    let mut d = date.split('-').map(|x| x.parse::<i64>());
    let (y, m, day) = (d.next()?.ok()?, d.next()?.ok()?, d.next()?.ok()?);
    let (hms, frac) = time.split_once('.').unwrap_or((time, "0"));
    let mut t = hms.split(':').map(|x| x.parse::<i64>());
    let (h, mi, s) = (t.next()?.ok()?, t.next()?.ok()?, t.next()?.ok()?);
    let frac_ms = format!("{frac:0<3}")[..3].parse::<i64>().ok()?;
    // Days from the civil date (Howard Hinnant's algorithm).
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    let ms = ((days * 86_400 + h * 3600 + mi * 60 + s) * 1000) + frac_ms;
    u64::try_from(ms).ok()
}

/// (unix ms, volts) of every pulse a device fired, from its pulse log.
pub fn pulses(path: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_read_as_unix_ms() {
        assert_eq!(rfc3339_ms("1970-01-01T00:00:00.000000Z"), Some(0));
        assert_eq!(rfc3339_ms("1970-01-02T00:00:01.5Z"), Some(86_401_500));
        // date -d 2026-12-24T04:30:00Z +%s = 1798086600
        assert_eq!(
            rfc3339_ms("2026-12-24T04:30:00.123456Z"),
            Some(1_798_086_600_123)
        );
        assert_eq!(rfc3339_ms("not a time"), None);
    }

    #[test]
    fn a_line_gives_its_fields() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.log");
        std::fs::write(
            &p,
            "2026-12-24T04:30:00.123456Z  \u{1b}[32mINFO\u{1b}[0m twintune_rig_agent::session: job accepted job=ab-r3 campaign=c1 kind=\"trial\" trial=4 lease_epoch=2 total=100\nnot a log line\n",
        )
        .unwrap();
        let lines = read(&p);
        assert_eq!(lines.len(), 1);
        let l = &lines[0];
        assert!(l.says("job accepted"));
        assert_eq!(l.field("job"), Some("ab-r3"));
        assert_eq!(l.field("trial"), Some("4"));
        assert_eq!(l.field("kind"), Some("trial"), "quotes dropped");
        assert_eq!(l.field("lease_epoch"), Some("2"));
        assert_eq!(l.field("absent"), None);
    }
}
