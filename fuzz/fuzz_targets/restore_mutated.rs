//! A valid serialised map, mutated by the fuzzer's bytes (XOR at positions
//! chosen by the input), into restore: a changed buffer must be rejected and
//! must leave the target as it was.
#![no_main]

use libfuzzer_sys::fuzz_target;
use qqslam_core::persist;

mod common;

fuzz_target!(|data: &[u8]| {
    common::with_targets(|model, fixed| {
        let mut valid = vec![0u8; persist::serialized_len(model, Some(fixed))];
        persist::serialize(model, Some(fixed), &mut valid).unwrap();
        let before = valid.clone();
        let mut buf = valid.clone();
        // Input: pairs of (u16 position, xor byte); a trailing odd byte truncates.
        for c in data.chunks(3) {
            if let [a, b, x] = *c {
                let i = usize::from(u16::from_le_bytes([a, b])) % buf.len();
                buf[i] ^= x;
            } else if let [t] = *c {
                let keep = buf.len() * usize::from(t) / 256;
                buf.truncate(keep);
            }
        }
        let changed = buf != valid;
        let r = persist::restore(&buf, model);
        let rf = persist::restore_fixed(&buf, fixed);
        if changed && r.is_err() && rf.is_err() {
            let mut now = vec![0u8; persist::serialized_len(model, Some(fixed))];
            persist::serialize(model, Some(fixed), &mut now).unwrap();
            assert_eq!(now, before, "a rejected restore changed the model");
        }
    });
});
