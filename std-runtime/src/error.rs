//! The runtime's error type: every variant names the file (and line or key) at fault.

use std::path::{Path, PathBuf};

/// Result alias of the runtime.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What went wrong, and where.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read or written.
    ///
    /// The message already carries the operating-system error, so it is not
    /// also reported as [`std::error::Error::source`]: chain printers (`{:#}`
    /// of `anyhow`) would print it twice.
    #[error("{path}: {error}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The operating-system error.
        error: std::io::Error,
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
    /// SIGINT or SIGTERM stopped the command before it finished.
    #[error("interrupted {at}: {kept}")]
    Interrupted {
        /// Where the command was (for example "at frame 57 of 300").
        at: String,
        /// What happened to the outputs.
        kept: String,
    },
}

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl AsRef<Path>, error: std::io::Error) -> Self {
        Self::Io {
            path: path.as_ref().to_path_buf(),
            error,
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

/// The message of `e` followed by its causes, `: `-separated (what `{:#}` of
/// `anyhow` prints), leaving out a cause whose text the message so far already
/// ends with: many errors quote their source in their own message, and the
/// user should read each reason once.
#[must_use]
pub fn report(e: &(dyn std::error::Error + 'static)) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let t = c.to_string();
        if !t.is_empty() && !s.ends_with(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        cause = c.source();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A real "not found" error of the operating system, and its message.
    fn missing() -> (Error, String) {
        let e = std::fs::read("/nonexistent-qqslam/frame-000000.pose.txt").unwrap_err();
        let os = e.to_string();
        (Error::io("frame-000000.pose.txt", e), os)
    }

    fn count(haystack: &str, needle: &str) -> usize {
        haystack.matches(needle).count()
    }

    #[test]
    fn io_errors_state_the_os_reason_once() {
        let (e, os) = missing();
        let e = anyhow::Error::from(e).context("opening the dataset");
        let alt = format!("{e:#}");
        assert!(alt.contains("frame-000000.pose.txt"), "{alt}");
        assert_eq!(count(&alt, &os), 1, "{alt}");
        let r = report(e.as_ref());
        assert_eq!(count(&r, &os), 1, "{r}");
        assert!(
            r.starts_with("opening the dataset: frame-000000.pose.txt: "),
            "{r}"
        );
    }

    /// An error that quotes its source in its own message, as many libraries' do.
    #[derive(Debug)]
    struct Quoting(std::io::Error);
    impl std::fmt::Display for Quoting {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "decoding x.png: {}", self.0)
        }
    }
    impl std::error::Error for Quoting {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    #[test]
    fn report_drops_a_cause_the_message_already_ends_with() {
        let e =
            anyhow::Error::new(Quoting(std::io::Error::other("bad signature"))).context("frame 3");
        assert_eq!(count(&format!("{e:#}"), "bad signature"), 2);
        assert_eq!(report(e.as_ref()), "frame 3: decoding x.png: bad signature");
        // A cause the message does not quote is kept.
        let e = anyhow::Error::new(std::io::Error::other("disk full")).context("writing y");
        assert_eq!(report(e.as_ref()), "writing y: disk full");
    }
}
