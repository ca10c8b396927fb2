//! Safe output: every file is written to a temporary name in the same folder and
//! renamed into place, so a crash never leaves a half-written output; existing
//! outputs are refused unless `force` is set.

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
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let tmp = temp_path(path);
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
}
