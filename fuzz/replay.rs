//! The stable replay of a kept fuzz corpus, shared by the tests that include
//! this file (`std-runtime/tests/fuzz_corpus_replay.rs`, capi's unit tests).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

/// Runs `body` on every file of `fuzz/corpus/TARGET/` (`fuzz` being the folder
/// beside `manifest_dir`); fails naming every file that panicked, or when the
/// corpus is missing or empty.
pub fn replay(manifest_dir: &str, target: &str, body: fn(&[u8])) {
    let dir = Path::new(manifest_dir).join("../fuzz/corpus").join(target);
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
