//! A run's output folder: the files a run writes, and finding or removing
//! those of an earlier run.

use std::path::{Path, PathBuf};

/// The files every run writes (or, with `--no-mesh`, refuses to leave from an
/// earlier run); `map.qqm`, `mesh_raw.ply` and the previews depend on options.
pub(crate) const RUN_FILES: [&str; 9] = [
    "trajectory.txt",
    "metrics.json",
    "frames.json",
    "mesh.ply",
    "trajectory.png",
    "losses.png",
    "convergence.png",
    "mesh_view.png",
    "mesh_normals.png",
];

/// Whether `name` is a file some run writes into its output folder.
pub(crate) fn is_run_output(name: &str) -> bool {
    let preview = name
        .strip_prefix("preview_")
        .and_then(|r| r.strip_suffix(".png"))
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
    RUN_FILES.contains(&name) || matches!(name, "mesh_raw.ply" | "map.qqm") || preview
}

/// The entries of `out` named as files some run writes (name and path, in
/// name order);
/// none when `out` does not exist.
pub(crate) fn run_outputs_in(out: &Path) -> crate::Result<Vec<(String, PathBuf)>> {
    let entries = match std::fs::read_dir(out) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(crate::Error::io(out, e)),
    };
    let mut found = Vec::new();
    for e in entries {
        let e = e.map_err(|e| crate::Error::io(out, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if is_run_output(&name) {
            found.push((name, e.path()));
        }
    }
    found.sort();
    Ok(found)
}

/// The first file in `out` (in name order) that a run writes, if any.
pub fn existing_run_output(out: &Path) -> crate::Result<Option<PathBuf>> {
    Ok(run_outputs_in(out)?.into_iter().next().map(|(_, p)| p))
}

/// Removes the outputs of an earlier run in `out` that this run (writing
/// `keep`) will not replace, so that a forced run never leaves a stale map,
/// mesh or preview beside its own results; other files stay.
pub(crate) fn remove_stale_outputs(out: &Path, keep: &[String]) -> crate::Result<()> {
    for (name, path) in run_outputs_in(out)? {
        if !keep.contains(&name) && path.is_file() {
            std::fs::remove_file(&path).map_err(|e| crate::Error::io(&path, e))?;
        }
    }
    Ok(())
}
