//! A valid serialised map (with a fused TSDF), mutated by the fuzzer's bytes
//! (XOR at positions chosen by the input), into restore: a rejected buffer must
//! leave its target as it was. The first input byte picks the TSDF storage and
//! whether the checksum is recomputed after the edits, so that the section
//! decoders (the run-length coded TSDF above all), not only the CRC, see
//! corrupted contents.

use qqslam_core::persist;
use qqslam_core::tsdf::TsdfStorage;

use crate::common;

pub fn run(data: &[u8]) {
    let Some((&mode, data)) = data.split_first() else {
        return;
    };
    let storage = if mode & 1 == 0 {
        TsdfStorage::Fixed
    } else {
        TsdfStorage::F32
    };
    let resign = mode & 2 != 0;
    common::with_targets(storage, true, |model, fixed| {
        let mut valid = vec![0u8; persist::serialized_len(model, Some(fixed))];
        persist::serialize(model, Some(fixed), &mut valid).unwrap();
        let model_before = common::model_state(model);
        let fixed_before = common::fixed_state(fixed);
        let mut buf = valid.clone();
        // Input: triples of (u16 position, xor byte); a trailing odd byte truncates.
        for c in data.chunks(3) {
            if let [a, b, x] = *c {
                let i = usize::from(u16::from_le_bytes([a, b])) % buf.len();
                buf[i] ^= x;
            } else if let [t] = *c {
                let keep = buf.len() * usize::from(t) / 256;
                buf.truncate(keep);
            }
        }
        let n = buf.len();
        if resign && n >= 4 {
            let crc = common::crc32(&buf[..n - 4]);
            buf[n - 4..].copy_from_slice(&crc.to_le_bytes());
        }
        if persist::restore(&buf, model).is_err() {
            assert!(
                common::model_state(model) == model_before,
                "a rejected restore changed the model"
            );
        }
        if persist::restore_fixed(&buf, fixed).is_err() {
            assert!(
                common::fixed_state(fixed) == fixed_before,
                "a rejected restore changed the fixed map"
            );
        }
    });
}
