//! The text files of every dataset layout and the trajectory files.
//! The code is in dataset_text_body.rs, shared with the stable corpus replay.
#![no_main]

mod dataset_text_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| dataset_text_body::run(data));
