//! Safe output: every file is written to a temporary name in the same folder and
//! renamed into place, so a crash never leaves a half-written output; existing
//! outputs are refused unless `force` is set. A command with several outputs
//! writes them into a [`Staging`] folder and moves them into place together
//! once all are written.

pub mod image;
pub mod interrupt;

use crate::error::{Error, Result};
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Whether existing outputs may be replaced (`--force`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Overwrite(pub bool);

/// Fails with [`Error::Exists`] when `path` exists and overwriting is not allowed.
pub fn check_writable(path: &Path, overwrite: Overwrite) -> Result<()> {
    if !overwrite.0 && path.exists() {
        return Err(Error::Exists {
            path: path.to_path_buf(),
        });
    }
    Ok(())
}

/// The temporary name used while `path` is written (same folder, hidden, `.tmp`).
#[must_use]
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Writes `path` through `write` into a temporary file, then renames it into place.
/// On any error the temporary file is removed and `path` is left untouched.
pub fn write_atomic<F>(path: &Path, overwrite: Overwrite, write: F) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> std::io::Result<()>,
{
    check_writable(path, overwrite)?;
    let _permit = crate::io::interrupt::write_permit();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let tmp = temp_path(path);
    let _cleanup = crate::io::interrupt::Cleanup::register(&tmp);
    let result = (|| {
        let file = fs::File::create(&tmp)?;
        let mut w = BufWriter::new(file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    fs::rename(&tmp, path).map_err(|e| {
        let _ = fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes(path: &Path, overwrite: Overwrite, bytes: &[u8]) -> Result<()> {
    write_atomic(path, overwrite, |w| w.write_all(bytes))
}

/// Name prefix of staging folders (`OUT/.qqslam-partial.PID`).
const STAGING_PREFIX: &str = ".qqslam-partial.";

/// A hidden folder inside an output folder that a command writes all its
/// outputs into; [`Staging::commit`] renames them into the output folder.
/// Dropped without a commit (an error or an interrupt), it is removed with
/// everything in it, and so is the output folder if the command created it
/// and it is empty: the output folder stays exactly as it was.
#[derive(Debug)]
pub struct Staging {
    out: PathBuf,
    dir: PathBuf,
    created_out: bool,
    committed: bool,
    // Field order: the staging folder is unregistered before the output folder.
    _cleanup: crate::io::interrupt::Cleanup,
    _out_cleanup: Option<crate::io::interrupt::Cleanup>,
}

impl Staging {
    /// Creates `out` if needed and the staging folder in it, which proves
    /// before any work that `out` is writable. Staging folders left by
    /// processes that no longer run (killed with SIGKILL) are removed.
    pub fn new(out: &Path) -> Result<Self> {
        if out.exists() && !out.is_dir() {
            return Err(Error::Invalid(format!(
                "{}: the output path exists and is not a folder",
                out.display()
            )));
        }
        let _permit = crate::io::interrupt::write_permit();
        let created_out = !out.exists();
        fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let out_cleanup =
            created_out.then(|| crate::io::interrupt::Cleanup::register_if_empty(out));
        remove_abandoned_staging(out);
        let dir = out.join(format!("{STAGING_PREFIX}{}", std::process::id()));
        if dir.exists() {
            crate::io::interrupt::remove_path(&dir);
        }
        let cleanup = crate::io::interrupt::Cleanup::register(&dir);
        if let Err(e) = fs::create_dir(&dir) {
            if created_out {
                let _ = fs::remove_dir(out);
            }
            return Err(Error::Invalid(format!(
                "{}: the output folder is not writable ({e})",
                out.display()
            )));
        }
        Ok(Self {
            out: out.to_path_buf(),
            dir,
            created_out,
            committed: false,
            _cleanup: cleanup,
            _out_cleanup: out_cleanup,
        })
    }

    /// The folder to write the outputs into.
    #[must_use]
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Runs `before` (removing what a forced run replaces), then renames every
    /// staged file into the output folder, `last` (the completion summary)
    /// after all others, and removes the staging folder. Signals during the
    /// commit wait for it to finish. Returns the names moved.
    pub fn commit(
        mut self,
        last: &str,
        before: impl FnOnce() -> crate::Result<()>,
    ) -> crate::Result<Vec<String>> {
        let _committing = crate::io::interrupt::committing();
        before()?;
        let mut names: Vec<String> = fs::read_dir(&self.dir)
            .map_err(|e| Error::io(&self.dir, e))?
            .map(|e| {
                e.map(|e| e.file_name().to_string_lossy().into_owned())
                    .map_err(|e| Error::io(&self.dir, e))
            })
            .collect::<Result<_>>()?;
        names.sort_by_key(|n| (n == last, n.clone()));
        for n in &names {
            move_into(&self.dir.join(n), &self.out.join(n))?;
        }
        fs::remove_dir(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        self.committed = true;
        Ok(names)
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if self.committed {
            return;
        }
        crate::io::interrupt::remove_path(&self.dir);
        if self.created_out {
            // Only if empty: `remove_dir` refuses a folder with contents.
            let _ = fs::remove_dir(&self.out);
        }
    }
}

/// Renames `from` to `to`; a folder onto an existing folder is merged entry by
/// entry (files replace files of the same name).
fn move_into(from: &Path, to: &Path) -> Result<()> {
    if from.is_dir() && to.is_dir() {
        for e in fs::read_dir(from).map_err(|e| Error::io(from, e))? {
            let e = e.map_err(|e| Error::io(from, e))?;
            move_into(&e.path(), &to.join(e.file_name()))?;
        }
        return fs::remove_dir(from).map_err(|e| Error::io(from, e));
    }
    fs::rename(from, to).map_err(|e| Error::io(to, e))
}

/// Removes `OUT/.qqslam-partial.PID` folders whose process no longer runs.
/// Only where that can be told (`/proc`); elsewhere they stay, hidden.
fn remove_abandoned_staging(out: &Path) {
    let proc = Path::new("/proc/self");
    if !proc.exists() {
        return;
    }
    let Ok(entries) = fs::read_dir(out) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix(STAGING_PREFIX)
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new("/proc").join(pid.to_string()).exists() {
            eprintln!(
                "note: removing {}, the unfinished output of a run that was killed",
                e.path().display()
            );
            crate::io::interrupt::remove_path(&e.path());
        }
    }
}

/// Reads a whole text file, naming it in the error.
pub fn read_text(path: &Path) -> Result<String> {
    fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_to_overwrite_without_force_and_cleans_up_on_error() {
        let dir = std::env::temp_dir().join(format!("qqslam-io-{}", std::process::id()));
        let p = dir.join("a.txt");
        let _ = fs::remove_dir_all(&dir);
        write_bytes(&p, Overwrite(false), b"one").unwrap();
        let e = write_bytes(&p, Overwrite(false), b"two").unwrap_err();
        assert!(e.to_string().contains("a.txt"), "{e}");
        assert_eq!(fs::read(&p).unwrap(), b"one");
        let e = write_atomic(&p, Overwrite(true), |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("boom"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("boom"));
        assert_eq!(fs::read(&p).unwrap(), b"one");
        assert!(!temp_path(&p).exists());
        write_bytes(&p, Overwrite(true), b"two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        fs::remove_dir_all(&dir).unwrap();
    }

    fn listing(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn staging_dropped_without_commit_leaves_the_output_folder_as_it_was() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path().join("out");
        {
            let s = Staging::new(&out).unwrap();
            fs::write(s.dir().join("a.txt"), "new").unwrap();
        }
        assert!(
            !out.exists(),
            "a folder the command created stays only on success"
        );
        fs::create_dir(&out).unwrap();
        fs::write(out.join("a.txt"), "old").unwrap();
        {
            let s = Staging::new(&out).unwrap();
            fs::write(s.dir().join("a.txt"), "new").unwrap();
            fs::write(s.dir().join("b.txt"), "new").unwrap();
        }
        assert_eq!(listing(&out), ["a.txt"]);
        assert_eq!(fs::read_to_string(out.join("a.txt")).unwrap(), "old");
    }

    #[test]
    fn staging_commit_moves_every_file_and_runs_the_removal_first() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path().join("out");
        fs::create_dir(&out).unwrap();
        fs::write(out.join("stale.txt"), "old").unwrap();
        fs::write(out.join("a.txt"), "old").unwrap();
        let s = Staging::new(&out).unwrap();
        for n in ["a.txt", "metrics.json", "z.txt"] {
            fs::write(s.dir().join(n), "new").unwrap();
        }
        fs::create_dir(out.join("sub")).unwrap();
        fs::write(out.join("sub/old.txt"), "old").unwrap();
        fs::create_dir(s.dir().join("sub")).unwrap();
        fs::write(s.dir().join("sub/new.txt"), "new").unwrap();
        let moved = s
            .commit("metrics.json", || {
                fs::remove_file(out.join("stale.txt")).map_err(|e| Error::io("stale.txt", e))
            })
            .unwrap();
        assert_eq!(moved, ["a.txt", "sub", "z.txt", "metrics.json"]);
        assert_eq!(listing(&out), ["a.txt", "metrics.json", "sub", "z.txt"]);
        assert_eq!(listing(&out.join("sub")), ["new.txt", "old.txt"]);
        assert_eq!(fs::read_to_string(out.join("a.txt")).unwrap(), "new");
    }

    #[test]
    fn staging_removes_folders_of_processes_that_no_longer_run() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path();
        // PIDs are below 2^22 on Linux: this one cannot be running.
        let dead = out.join(format!("{STAGING_PREFIX}4294967295"));
        fs::create_dir(&dead).unwrap();
        fs::write(dead.join("trajectory.txt"), "half").unwrap();
        let s = Staging::new(out).unwrap();
        if Path::new("/proc/self").exists() {
            assert!(!dead.exists());
        }
        drop(s);
        assert!(out.exists(), "a folder the command did not create stays");
    }

    #[test]
    fn staging_in_a_path_that_is_a_file_is_an_error_naming_it() {
        let root = tempfile::tempdir().unwrap();
        let f = root.path().join("results");
        fs::write(&f, "x").unwrap();
        let e = Staging::new(&f).unwrap_err().to_string();
        assert!(e.contains("results") && e.contains("not a folder"), "{e}");
    }
}
