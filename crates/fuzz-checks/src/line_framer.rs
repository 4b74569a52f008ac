//! `LineFramer` on arbitrary bytes pushed in arbitrary chunks (the first
//! input byte seeds the chunk sizes, the rest is the stream). The frames must
//! equal a one-pass model of the stream split at `\n`: a line that fits
//! MAX_LINE_BYTES (its newline counted) comes out whole, `\r` before the
//! newline dropped; a longer one comes out as one TooLong with its exact
//! length; a non-UTF-8 one as NotAscii. Chunking never changes the frames.

use twintune_line_protocol::{Frame, LineFramer, MAX_LINE_BYTES, ParseError, Reply, Request};

/// What the framer must produce for `stream`, and the unterminated tail.
fn model(stream: &[u8]) -> (Vec<Frame>, &[u8]) {
    let mut frames = Vec::new();
    let mut rest = stream;
    while let Some(i) = rest.iter().position(|&b| b == b'\n') {
        let line = &rest[..i];
        frames.push(if i + 1 > MAX_LINE_BYTES {
            Frame::Invalid(ParseError::TooLong { len: i + 1 })
        } else {
            let line = line.strip_suffix(b"\r").unwrap_or(line);
            match std::str::from_utf8(line) {
                Ok(s) => Frame::Line(s.to_string()),
                Err(e) => Frame::Invalid(ParseError::NotAscii {
                    offset: e.valid_up_to(),
                }),
            }
        });
        rest = &rest[i + 1..];
    }
    (frames, rest)
}

/// Chunk sizes from 1 to 600 (small splits and pushes over the limit), from a
/// tiny LCG so one seed byte gives a whole varied sequence.
fn chunk_sizes(seed: u8) -> impl Iterator<Item = usize> {
    let mut x = seed as u32 | 1;
    std::iter::repeat_with(move || {
        x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
        let r = (x >> 16) as usize;
        match seed % 4 {
            0 => 1 + r % 4,
            1 => 1 + r % 64,
            2 => 1 + r % 600,
            _ => [1, 255, 256, 257, 512][r % 5],
        }
    })
}

/// The property check on one input: returns, or panics naming what broke.
pub fn check(data: &[u8]) {
    let Some((&seed, stream)) = data.split_first() else {
        return;
    };
    let mut framer = LineFramer::new();
    let mut frames = Vec::new();
    let mut pos = 0;
    let mut sizes = chunk_sizes(seed);
    while pos < stream.len() {
        let n = sizes.next().unwrap_or(1).min(stream.len() - pos);
        framer.push(&stream[pos..pos + n]);
        pos += n;
        // a reader drains after every read
        while let Some(f) = framer.next_frame() {
            frames.push(f);
        }
    }
    let (expected, tail) = model(stream);
    assert_eq!(frames, expected, "seed {seed}");
    assert_eq!(framer.has_partial(), !tail.is_empty(), "tail {tail:?}");
    assert_eq!(framer.next_frame(), None);
    for f in &frames {
        if let Frame::Line(line) = f {
            assert!(line.len() < MAX_LINE_BYTES, "{} bytes", line.len());
            assert!(!line.contains('\n'));
            // whatever the framer hands on, both parsers take without panicking
            let _ = Request::parse(line);
            let _ = Reply::parse(line);
        }
    }
}
