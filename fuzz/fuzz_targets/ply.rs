//! Arbitrary bytes as a PLY file, and an accepted mesh into the mesh metrics.
//! The code is in ply_body.rs, shared with the stable corpus replay.
#![no_main]

mod ply_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| ply_body::run(data));
