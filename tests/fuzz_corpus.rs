//! Replays the committed fuzz corpus (`tests/fixtures/fuzz/<target>/`, minimized by
//! `scripts/fuzz.sh` from the fuzzers' runs: seeds, the inputs that reached new code, and every
//! input that once crashed a reader) through the fuzzed entry points, so that a regression is
//! caught by the normal test run without a fuzzer.

#[path = "../fuzz/entries.rs"]
mod entries;

use std::path::PathBuf;

fn corpus(target: &str) -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/fuzz")
        .join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files
}

fn replay(target: &str, entry: fn(&[u8])) {
    let files = corpus(target);
    assert!(
        files.len() >= 3,
        "{target}: the corpus has {} inputs",
        files.len()
    );
    for f in files {
        let data = std::fs::read(&f).unwrap();
        let r = std::panic::catch_unwind(|| entry(&data));
        assert!(r.is_ok(), "{target}: {} panics", f.display());
    }
}

#[test]
fn weights_corpus() {
    replay("weights", entries::weights);
}

#[test]
fn features_corpus() {
    replay("features", entries::features);
}

#[test]
fn pth_corpus() {
    replay("pth", entries::pth);
}

#[test]
fn pairs_corpus() {
    replay("pairs", entries::pairs);
}

#[test]
fn results_corpus() {
    replay("results", entries::results);
}

#[test]
fn image_corpus() {
    replay("image", entries::image);
}
