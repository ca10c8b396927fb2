//! Replays every file of the kept fuzz corpora (fuzz/corpus/TARGET/) through
//! the fuzz targets' own code (fuzz/fuzz_targets/TARGET_body.rs), on stable,
//! so that every input the fuzzer kept, crashes it found included, stays
//! handled. The C ABI's corpus is replayed by capi's own tests.

#[path = "../../fuzz/fuzz_targets/common.rs"]
mod common;
#[path = "../../fuzz/fuzz_targets/config_body.rs"]
mod config_body;
#[path = "../../fuzz/fuzz_targets/dataset_text_body.rs"]
mod dataset_text_body;
#[path = "../../fuzz/fuzz_targets/ply_body.rs"]
mod ply_body;
#[path = "../../fuzz/fuzz_targets/restore_body.rs"]
mod restore_body;
#[path = "../../fuzz/fuzz_targets/restore_mutated_body.rs"]
mod restore_mutated_body;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

/// Runs `body` on every file of the target's corpus; fails naming every file
/// that panicked, or when the corpus is missing or empty.
fn replay(target: &str, body: fn(&[u8])) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/corpus")
        .join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{}: no corpus files", dir.display());
    let failed: Vec<String> = files
        .iter()
        .filter(|f| {
            let data = std::fs::read(f).unwrap();
            catch_unwind(AssertUnwindSafe(|| body(&data))).is_err()
        })
        .map(|f| f.display().to_string())
        .collect();
    assert!(
        failed.is_empty(),
        "{} of {} corpus files of `{target}` panic: {failed:#?}",
        failed.len(),
        files.len()
    );
}

#[test]
fn restore_corpus_replays() {
    replay("restore", restore_body::run);
}

#[test]
fn restore_mutated_corpus_replays() {
    replay("restore_mutated", restore_mutated_body::run);
}

#[test]
fn dataset_text_corpus_replays() {
    replay("dataset_text", dataset_text_body::run);
}

#[test]
fn ply_corpus_replays() {
    replay("ply", ply_body::run);
}

#[test]
fn config_corpus_replays() {
    replay("config", config_body::run);
}
