//! The map file (`map.qqm`): the model's parameters and, when its
//! configuration allows, its fixed-point export.

use crate::io::{write_bytes, Overwrite};
use anyhow::Result;
use qqslam_core::fixed_map::FixedSceneMap;
use qqslam_core::persist;
use qqslam_core::scene::SceneModel;
use qqslam_core::Arena;
use std::path::Path;

/// Exports the fixed-point map of `model` (when its configuration allows) and
/// writes both into `path`.
pub fn save_map(model: &SceneModel<'_>, path: &Path, overwrite: Overwrite) -> Result<()> {
    let cfg = *model.config();
    let mut mem =
        super::memory::arena_buffer(FixedSceneMap::plan(&cfg).map(|p| p.bytes()).unwrap_or(0));
    let fixed = FixedSceneMap::new(cfg, &mut Arena::new(&mut mem)).and_then(|mut f| {
        f.export(model)?;
        Ok(f)
    });
    let fixed = match fixed {
        Ok(f) => Some(f),
        Err(e) => {
            eprintln!("note: map.qqm without a fixed-point section ({e})");
            None
        }
    };
    let mut buf = vec![0u8; persist::serialized_len(model, fixed.as_ref())];
    let n = persist::serialize(model, fixed.as_ref(), &mut buf)
        .map_err(|e| anyhow::anyhow!("serialising the map: {e}"))?;
    write_bytes(path, overwrite, &buf[..n])?;
    Ok(())
}
