//! The property check of every cargo-fuzz target (`fuzz/fuzz_targets/`), one
//! module per target, each a `check(data: &[u8])` that returns or panics.
//! The libFuzzer binaries in `fuzz/` only call these; `tests/corpus.rs`
//! replays `fuzz/corpus/<target>/` and `fuzz/artifacts/<target>/` through
//! them under `cargo test`, so an input that once crashed stays checked.

pub mod campaign_spec;
pub mod crystal_file;
pub mod line_framer;
pub mod line_reply;
pub mod line_request;

/// Every target by its `fuzz/fuzz_targets/<name>.rs` name, with its check.
pub const TARGETS: [(&str, fn(&[u8])); 5] = [
    ("campaign_spec", campaign_spec::check),
    ("crystal_file", crystal_file::check),
    ("line_framer", line_framer::check),
    ("line_reply", line_reply::check),
    ("line_request", line_request::check),
];
