//! The C ABI, called within its contract with input-chosen values.
//! The code is in capi_body.rs, shared with the stable corpus replay.
#![no_main]

mod capi_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| capi_body::run(data));
