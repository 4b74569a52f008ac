//! Host side: `Reply::parse` on arbitrary lines. Whatever parses formats back
//! to a line that fits the limit and parses to the same reply, numbers bit for
//! bit; one trailing newline never changes the outcome (unless the line ends
//! in `\r`, which with it becomes a CRLF ending). `Reply::err` on the
//! same text always makes a line that parses back to itself.

use twintune_line_protocol::{ErrorCode, MAX_LINE_BYTES, Reply};

/// The numbers of a reply as bits, so that 0 and -0 differ.
fn number_bits(r: &Reply) -> Vec<u64> {
    match r {
        Reply::Limits { vmax_volts, .. } => vec![vmax_volts.to_bits()],
        Reply::Pos { position_um, .. } | Reply::Fired { position_um, .. } => {
            vec![position_um.to_bits()]
        }
        Reply::Temp { celsius } => vec![celsius.to_bits()],
        _ => vec![],
    }
}

fn check_formats_back(r: &Reply, origin: &str) {
    let formatted = r.to_string();
    assert!(
        formatted.len() < MAX_LINE_BYTES,
        "{origin:?} formats to {} bytes",
        formatted.len()
    );
    assert!(!formatted.contains('\n'), "{formatted:?}");
    let again = Reply::parse(&formatted)
        .unwrap_or_else(|e| panic!("{origin:?} formats to {formatted:?}, which fails: {e}"));
    assert_eq!(&again, r, "{origin:?} -> {formatted:?}");
    assert_eq!(number_bits(&again), number_bits(r), "{origin:?}");
    assert_eq!(again.to_string(), formatted, "{origin:?}");
}

/// The property check on one input: returns, or panics naming what broke.
pub fn check(data: &[u8]) {
    let Ok(line) = std::str::from_utf8(data) else {
        return;
    };
    let parsed = Reply::parse(line);
    if !line.contains('\n') && !line.ends_with('\r') {
        assert_eq!(parsed, Reply::parse(&format!("{line}\n")), "{line:?}");
    }
    match &parsed {
        Ok(reply) => {
            for v in number_bits(reply) {
                assert!(f64::from_bits(v).is_finite(), "{line:?}");
            }
            check_formats_back(reply, line);
        }
        Err(e) => assert!(!e.to_string().is_empty()),
    }
    // a device puts arbitrary error text through Reply::err; it must stay one valid line
    let code = ErrorCode::ALL[data.first().map_or(0, |b| *b as usize) % ErrorCode::ALL.len()];
    check_formats_back(&Reply::err(code, line), line);
}
