//! A valid map, edited by the input, into restore: a refusal changes nothing.
//! The code is in restore_mutated_body.rs, shared with the stable corpus replay.
#![no_main]

mod common;
mod restore_mutated_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| restore_mutated_body::run(data));
