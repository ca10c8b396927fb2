//! Arbitrary bytes into `persist::restore` / `restore_fixed` / `read_config`:
//! must return, never panic.

use qqslam_core::persist;
use qqslam_core::tsdf::TsdfStorage;

use crate::common;

pub fn run(data: &[u8]) {
    let _ = persist::inspect(data);
    let _ = persist::read_config(data);
    for storage in [TsdfStorage::Fixed, TsdfStorage::F32] {
        common::with_targets(storage, false, |model, fixed| {
            let _ = persist::restore(data, model);
            let _ = persist::restore_fixed(data, fixed);
        });
    }
}
