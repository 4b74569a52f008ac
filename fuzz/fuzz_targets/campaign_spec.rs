//! libFuzzer entry for `twintune_fuzz_checks::campaign_spec::check` (the property
//! itself lives there so `cargo test` replays the corpus through it too).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| twintune_fuzz_checks::campaign_spec::check(data));
