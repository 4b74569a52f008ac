//! Every committed fuzz input through its target's check: the seeds in
//! `fuzz/corpus/<target>/` and any crash inputs in `fuzz/artifacts/<target>/`
//! (fuzz/README.md: a crash, once fixed, is added to the corpus).

use std::path::{Path, PathBuf};
use twintune_fuzz_checks::TARGETS;

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz")
}

/// The files directly in `dir` (none when it does not exist), sorted.
fn inputs(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = entries
        .map(|e| e.expect("reading a fuzz input directory").path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

/// Runs every input of `target` through `check`; the count run.
fn replay(target: &str, check: fn(&[u8])) -> usize {
    let mut n = 0;
    for sub in ["corpus", "artifacts"] {
        for file in inputs(&fuzz_dir().join(sub).join(target)) {
            let data = std::fs::read(&file).expect("reading a fuzz input");
            // A panic names the file, so a failure says which input to replay.
            let r = std::panic::catch_unwind(|| check(&data));
            assert!(r.is_ok(), "{target}: {} fails its check", file.display());
            n += 1;
        }
    }
    n
}

#[test]
fn every_target_has_a_fuzz_binary_and_a_seed_corpus() {
    let dir = fuzz_dir().join("fuzz_targets");
    let mut on_disk: Vec<String> = inputs(&dir)
        .iter()
        .filter_map(|p| p.file_stem()?.to_str().map(str::to_string))
        .collect();
    on_disk.sort();
    let mut named: Vec<String> = TARGETS.iter().map(|(t, _)| t.to_string()).collect();
    named.sort();
    assert_eq!(on_disk, named, "fuzz/fuzz_targets/ and TARGETS disagree");
    for (t, _) in TARGETS {
        let main = std::fs::read_to_string(dir.join(format!("{t}.rs"))).unwrap();
        assert!(
            main.contains(&format!("twintune_fuzz_checks::{t}::check")),
            "fuzz/fuzz_targets/{t}.rs does not call its check"
        );
        assert!(
            !inputs(&fuzz_dir().join("corpus").join(t)).is_empty(),
            "fuzz/corpus/{t}/ is empty"
        );
    }
}

#[test]
fn line_request_corpus_passes() {
    assert!(replay("line_request", twintune_fuzz_checks::line_request::check) > 0);
}

#[test]
fn line_reply_corpus_passes() {
    assert!(replay("line_reply", twintune_fuzz_checks::line_reply::check) > 0);
}

#[test]
fn line_framer_corpus_passes() {
    assert!(replay("line_framer", twintune_fuzz_checks::line_framer::check) > 0);
}

#[test]
fn campaign_spec_corpus_passes() {
    assert!(replay("campaign_spec", twintune_fuzz_checks::campaign_spec::check) > 0);
}

#[test]
fn crystal_file_corpus_passes() {
    assert!(replay("crystal_file", twintune_fuzz_checks::crystal_file::check) > 0);
}
