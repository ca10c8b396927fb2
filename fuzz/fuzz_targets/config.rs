//! The TOML configuration with `--set` overrides.
//! The code is in config_body.rs, shared with the stable corpus replay.
#![no_main]

mod config_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| config_body::run(data));
