//! Device side: `Request::parse` on arbitrary lines. Whatever parses formats
//! back to a line that fits the limit and parses to the same request, bit for
//! bit; one trailing newline never changes the outcome (unless the line ends
//! in `\r`, which with it becomes a CRLF ending).

use twintune_line_protocol::{MAX_LINE_BYTES, Request};

/// The property check on one input: returns, or panics naming what broke.
pub fn check(data: &[u8]) {
    let Ok(line) = std::str::from_utf8(data) else {
        return;
    };
    let parsed = Request::parse(line);
    if !line.contains('\n') && !line.ends_with('\r') {
        // the limit counts the newline whether or not the caller passes it
        assert_eq!(parsed, Request::parse(&format!("{line}\n")), "{line:?}");
    }
    let request = match parsed {
        Ok(r) => r,
        Err(e) => {
            assert!(!e.to_string().is_empty());
            return;
        }
    };
    if let Request::Fire { volts } = request {
        assert!(volts.is_finite(), "{line:?} gave {volts}");
    }
    let formatted = request.to_string();
    assert!(
        formatted.len() < MAX_LINE_BYTES,
        "{line:?} formats to {} bytes",
        formatted.len()
    );
    assert!(!formatted.contains('\n'), "{formatted:?}");
    let again = Request::parse(&formatted)
        .unwrap_or_else(|e| panic!("{line:?} formats to {formatted:?}, which fails: {e}"));
    assert_eq!(again, request, "{line:?} -> {formatted:?}");
    // PartialEq on f64 equates 0 and -0; the formatted line does not
    assert_eq!(again.to_string(), formatted, "{line:?}");
    if let (Request::Fire { volts: a }, Request::Fire { volts: b }) = (&request, &again) {
        assert_eq!(a.to_bits(), b.to_bits(), "{line:?}");
    }
}
