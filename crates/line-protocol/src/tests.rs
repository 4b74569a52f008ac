//! Unit tests of `lib.rs`, beside it so the module reads as the code.

use super::*;

fn check_request(line: &str, expected: Request) {
    let parsed = Request::parse(line).unwrap_or_else(|e| panic!("{line:?}: {e}"));
    assert_eq!(parsed, expected, "{line:?}");
    assert_eq!(
        Request::parse(&parsed.to_string()).unwrap(),
        parsed,
        "round trip of {line:?}"
    );
}

fn check_reply(line: &str, expected: Reply) {
    let parsed = Reply::parse(line).unwrap_or_else(|e| panic!("{line:?}: {e}"));
    assert_eq!(parsed, expected, "{line:?}");
    assert_eq!(
        Reply::parse(&parsed.to_string()).unwrap(),
        parsed,
        "round trip of {line:?}"
    );
}

#[test]
fn every_request_parses_and_formats_back_to_its_line() {
    let cases = [
        ("HELLO 1", Request::Hello { version: 1 }),
        ("LIMITS?", Request::Limits),
        ("POS?", Request::Pos),
        ("TEMP?", Request::Temp),
        ("FIRE 250.5", Request::Fire { volts: 250.5 }),
        ("FIRE -400", Request::Fire { volts: -400.0 }),
        ("ESTOP", Request::Estop),
        ("RESET", Request::Reset),
        ("BYE", Request::Bye),
    ];
    for (line, expected) in cases {
        assert_eq!(expected.to_string(), line);
        check_request(line, expected);
    }
}

#[test]
fn every_reply_parses_and_formats_back_to_its_line() {
    let cases = [
        (
            "HELLO 1 crystal-7 sim-0.1.0",
            Reply::Hello {
                version: 1,
                device_id: "crystal-7".into(),
                firmware: "sim-0.1.0".into(),
            },
        ),
        (
            "LIMITS 400 500",
            Reply::Limits {
                vmax_volts: 400.0,
                min_interval_ms: 500,
            },
        ),
        (
            "POS 73.25 3000",
            Reply::Pos {
                position_um: 73.25,
                t_ms: 3000,
            },
        ),
        ("TEMP 24.125", Reply::Temp { celsius: 24.125 }),
        (
            "FIRED -0.5 6000",
            Reply::Fired {
                position_um: -0.5,
                t_ms: 6000,
            },
        ),
        ("OK", Reply::Ok),
        (
            "ERR LIMIT 500 V over vmax 400 V",
            Reply::Err {
                code: ErrorCode::Limit,
                text: "500 V over vmax 400 V".into(),
            },
        ),
        (
            "ERR BUSY",
            Reply::Err {
                code: ErrorCode::Busy,
                text: String::new(),
            },
        ),
    ];
    for (line, expected) in cases {
        assert_eq!(expected.to_string(), line);
        check_reply(line, expected);
    }
}

#[test]
fn trailing_newline_and_crlf_are_accepted() {
    check_request("POS?\n", Request::Pos);
    check_request("FIRE 1.5\r\n", Request::Fire { volts: 1.5 });
    check_reply("OK\n", Reply::Ok);
}

#[test]
fn positions_round_trip_bit_exactly() {
    // Shortest round-trip formatting: the value a device prints is the value the client reads.
    let values = [
        0.1 + 0.2,
        std::f64::consts::PI * 31.0,
        1e-7,
        -0.0,
        123456.78901234568,
        f64::MIN_POSITIVE,
        5e-324,
        1.7976931348623157e15,
    ];
    for v in values {
        let line = Reply::Pos {
            position_um: v,
            t_ms: 1,
        }
        .to_string();
        match Reply::parse(&line).unwrap() {
            Reply::Pos { position_um, .. } => {
                assert_eq!(position_um.to_bits(), v.to_bits(), "{line}")
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn commands_are_case_sensitive() {
    for line in ["pos?", "Pos?", "fire 10", "hello 1", "bye"] {
        assert!(
            matches!(Request::parse(line), Err(ParseError::UnknownCommand(_))),
            "{line}"
        );
    }
    assert!(matches!(
        Reply::parse("ERR limit x"),
        Err(ParseError::UnknownErrorCode(_))
    ));
    assert!(matches!(
        Reply::parse("ok"),
        Err(ParseError::UnknownCommand(_))
    ));
}

#[test]
fn non_finite_and_non_decimal_numbers_are_rejected() {
    for token in [
        "NaN", "nan", "inf", "-inf", "infinity", "1E3", "1e+3", "1e", "e3", "1e3.5", "+5", ".5",
        "5.", "1,5", "0x10", "", "--1", "1.2.3", "1e999", "-1e400",
    ] {
        let line = format!("FIRE {token}");
        let err = Request::parse(&line).unwrap_err();
        assert!(
            matches!(
                err,
                ParseError::BadNumber { .. } | ParseError::Spacing | ParseError::Missing { .. }
            ),
            "{line:?}: {err:?}"
        );
    }
    assert_eq!(
        parse_decimal(&"9".repeat(400)),
        None,
        "overflows to infinity"
    );
}

#[test]
fn exponent_numbers_are_accepted() {
    check_request("FIRE 1.5e2", Request::Fire { volts: 150.0 });
    check_request("FIRE -2e-3", Request::Fire { volts: -0.002 });
}

#[test]
fn extreme_values_format_short_and_exact() {
    for v in [
        5e-324,
        f64::MIN_POSITIVE,
        -f64::MAX,
        1e-300,
        123456789012345678901234567890.0,
    ] {
        let line = Request::Fire { volts: v }.to_string();
        assert!(line.len() < 40, "{line}");
        assert_eq!(
            Request::parse(&line).unwrap(),
            Request::Fire { volts: v },
            "{line}"
        );
    }
}

#[test]
fn integers_reject_signs_and_fractions() {
    for line in [
        "HELLO +1",
        "HELLO -1",
        "HELLO 1.0",
        "HELLO x",
        "HELLO 99999999999",
    ] {
        assert!(
            matches!(Request::parse(line), Err(ParseError::BadInteger { .. })),
            "{line}"
        );
    }
    assert!(matches!(
        Reply::parse("POS 1.5 -3"),
        Err(ParseError::BadInteger { .. })
    ));
    assert!(matches!(
        Reply::parse("LIMITS 400 0.5"),
        Err(ParseError::BadInteger { .. })
    ));
}

#[test]
fn extra_and_missing_tokens_are_rejected() {
    assert!(matches!(
        Request::parse("POS? now"),
        Err(ParseError::ExtraToken {
            command: "POS?",
            ..
        })
    ));
    assert!(matches!(
        Request::parse("FIRE 1 2"),
        Err(ParseError::ExtraToken {
            command: "FIRE",
            ..
        })
    ));
    assert!(matches!(
        Request::parse("FIRE"),
        Err(ParseError::Missing {
            command: "FIRE",
            field: "volts"
        })
    ));
    assert!(matches!(
        Request::parse("HELLO"),
        Err(ParseError::Missing { .. })
    ));
    assert!(matches!(
        Reply::parse("POS 1.5"),
        Err(ParseError::Missing { field: "t_ms", .. })
    ));
    assert!(matches!(
        Reply::parse("HELLO 1 id"),
        Err(ParseError::Missing {
            field: "firmware",
            ..
        })
    ));
    assert!(matches!(
        Reply::parse("HELLO 1 id fw extra"),
        Err(ParseError::ExtraToken { .. })
    ));
    assert!(matches!(
        Reply::parse("OK fine"),
        Err(ParseError::ExtraToken { .. })
    ));
    assert!(matches!(
        Reply::parse("ERR"),
        Err(ParseError::Missing { field: "code", .. })
    ));
}

#[test]
fn spacing_must_be_single_spaces() {
    for line in [" POS?", "POS? ", "FIRE  1", "FIRE\t1"] {
        let err = Request::parse(line).unwrap_err();
        assert!(
            matches!(err, ParseError::Spacing | ParseError::NotAscii { .. }),
            "{line:?}: {err:?}"
        );
    }
}

#[test]
fn empty_non_ascii_and_control_lines_are_rejected() {
    assert_eq!(Request::parse(""), Err(ParseError::Empty));
    assert_eq!(Request::parse("\n"), Err(ParseError::Empty));
    assert_eq!(
        Request::parse("FIRE 1\u{e9}"),
        Err(ParseError::NotAscii { offset: 6 })
    );
    assert_eq!(
        Request::parse("PO\x07S?"),
        Err(ParseError::NotAscii { offset: 2 })
    );
    assert_eq!(
        Request::parse("POS?\n\n"),
        Err(ParseError::NotAscii { offset: 4 })
    );
}

#[test]
fn line_limit_counts_the_newline() {
    let at_limit = format!(
        "ERR SYNTAX {}",
        "x".repeat(MAX_LINE_BYTES - 1 - "ERR SYNTAX ".len())
    );
    assert_eq!(at_limit.len(), MAX_LINE_BYTES - 1);
    assert!(Reply::parse(&at_limit).is_ok());
    assert!(Reply::parse(&format!("{at_limit}\n")).is_ok());
    let over = format!("{at_limit}x");
    assert_eq!(
        Reply::parse(&over),
        Err(ParseError::TooLong {
            len: MAX_LINE_BYTES + 1
        })
    );
}

#[test]
fn err_constructor_keeps_the_line_parseable() {
    let long = "bad \u{1F600}\n\tline   ".repeat(60);
    let reply = Reply::err(ErrorCode::Syntax, &long);
    let line = reply.to_string();
    assert!(line.len() < MAX_LINE_BYTES, "{}", line.len());
    assert_eq!(Reply::parse(&line).unwrap(), reply);
    assert!(line.starts_with("ERR SYNTAX bad ???line bad"), "{line}");
}

#[test]
fn tokens_for_ids_exclude_spaces_and_empties() {
    assert!(is_token("crystal-7"));
    assert!(!is_token(""));
    assert!(!is_token("a b"));
    assert!(!is_token("caf\u{e9}"));
}

#[test]
fn framer_splits_lines_across_pushes() {
    let mut f = LineFramer::new();
    f.push(b"PO");
    assert_eq!(f.next_frame(), None);
    assert!(f.has_partial());
    f.push(b"S?\r\nFIRE 1\nBY");
    assert_eq!(f.next_frame(), Some(Frame::Line("POS?".into())));
    assert_eq!(f.next_frame(), Some(Frame::Line("FIRE 1".into())));
    assert_eq!(f.next_frame(), None);
    f.push(b"E\n");
    assert_eq!(f.next_frame(), Some(Frame::Line("BYE".into())));
    assert!(!f.has_partial());
}

#[test]
fn framer_drops_an_overlong_line_and_resyncs_at_its_newline() {
    let mut f = LineFramer::new();
    f.push(&[b'x'; 200]);
    assert_eq!(f.next_frame(), None);
    f.push(&[b'x'; 200]);
    assert_eq!(f.next_frame(), None);
    f.push(b"xx\nPOS?\n");
    assert_eq!(
        f.next_frame(),
        Some(Frame::Invalid(ParseError::TooLong { len: 403 }))
    );
    assert_eq!(f.next_frame(), Some(Frame::Line("POS?".into())));
}

#[test]
fn framer_accepts_a_line_exactly_at_the_limit() {
    let mut f = LineFramer::new();
    let mut line = vec![b'x'; MAX_LINE_BYTES - 1];
    line.push(b'\n');
    f.push(&line);
    f.push(&[b'x'; MAX_LINE_BYTES]); // one byte over the limit with its newline
    f.push(b"\n");
    assert_eq!(
        f.next_frame(),
        Some(Frame::Line("x".repeat(MAX_LINE_BYTES - 1)))
    );
    assert_eq!(
        f.next_frame(),
        Some(Frame::Invalid(ParseError::TooLong {
            len: MAX_LINE_BYTES + 1
        }))
    );
}

#[test]
fn framer_reports_invalid_utf8() {
    let mut f = LineFramer::new();
    f.push(b"FI\xffRE 1\nOK\n");
    assert_eq!(
        f.next_frame(),
        Some(Frame::Invalid(ParseError::NotAscii { offset: 2 }))
    );
    assert_eq!(f.next_frame(), Some(Frame::Line("OK".into())));
}
