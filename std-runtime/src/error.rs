//! The runtime's error type: every variant names the file (and line or key) at fault.

use std::path::{Path, PathBuf};

/// Result alias of the runtime.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What went wrong, and where.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// An image is missing, corrupt or has an unexpected pixel format.
    #[error("{path}: image: {msg}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
    /// A text file (trajectory, list, intrinsics, pose) has a malformed line.
    #[error("{path}:{line}: {msg}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with the line.
        msg: String,
    },
    /// Colour and depth images of one frame differ in size.
    #[error(
        "{rgb} is {rgb_size:?} but {depth} is {depth_size:?} (width, height): sizes must match"
    )]
    SizeMismatch {
        /// The colour image.
        rgb: PathBuf,
        /// Its size.
        rgb_size: (u32, u32),
        /// The depth image.
        depth: PathBuf,
        /// Its size.
        depth_size: (u32, u32),
    },
    /// A timestamp has no partner within the allowed time difference.
    #[error("{path}:{line}: timestamp {timestamp:.6} has no match in {other} within {max_dt} s")]
    Association {
        /// The file holding the unmatched timestamp.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The timestamp.
        timestamp: f64,
        /// The file searched for a partner.
        other: PathBuf,
        /// The allowed difference, seconds.
        max_dt: f64,
    },
    /// A configuration file or override is unreadable, has an unknown key or a bad value.
    #[error("{path}: {msg}")]
    Config {
        /// The configuration file (or `<command line>` for overrides).
        path: PathBuf,
        /// The parser's message, naming the key.
        msg: String,
    },
    /// A dataset folder has no recognised layout or misses a required file.
    #[error("{path}: {msg}")]
    Dataset {
        /// The folder or file.
        path: PathBuf,
        /// What is missing or wrong.
        msg: String,
    },
    /// An output file exists and `--force` was not given.
    #[error("{path}: already exists (pass --force to overwrite)")]
    Exists {
        /// The existing output.
        path: PathBuf,
    },
    /// Invalid arguments or data that is not tied to one file.
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// An [`Error::Parse`] for line `line` (1-based) of `path`.
    pub fn parse(path: impl AsRef<Path>, line: usize, msg: impl Into<String>) -> Self {
        Self::Parse {
            path: path.as_ref().to_path_buf(),
            line,
            msg: msg.into(),
        }
    }

    /// An [`Error::Dataset`] for `path`.
    pub fn dataset(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Self::Dataset {
            path: path.as_ref().to_path_buf(),
            msg: msg.into(),
        }
    }

    /// An [`Error::Image`] for `path`.
    pub fn image(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Self::Image {
            path: path.as_ref().to_path_buf(),
            msg: msg.into(),
        }
    }
}
