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

#[path = "../../fuzz/replay.rs"]
mod replay;

/// The target's corpus through `body` (see [`replay::replay`]).
fn replay(target: &str, body: fn(&[u8])) {
    replay::replay(env!("CARGO_MANIFEST_DIR"), target, body);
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
