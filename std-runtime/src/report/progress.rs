//! Progress bars (hidden with `--quiet`).

use indicatif::{ProgressBar, ProgressStyle};

/// A progress bar on stderr (hidden when `quiet` or stderr is not a terminal).
#[must_use]
pub fn progress_bar(len: u64, msg: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(msg.to_string());
    pb
}
