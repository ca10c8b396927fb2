//! Arbitrary bytes into map restoration: must return, never panic.
//! The code is in restore_body.rs, shared with the stable corpus replay.
#![no_main]

mod common;
mod restore_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| restore_body::run(data));
