//! The `qqslam` command-line tool (see `qqslam --help`).
use clap::Parser;

fn main() -> std::process::ExitCode {
    restore_default_sigpipe();
    qqslam::io::interrupt::install();
    match qqslam::app::cli::run(qqslam::app::cli::Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", qqslam::error::report(e.as_ref()));
            let interrupted = e
                .chain()
                .any(|c| matches!(c.downcast_ref(), Some(qqslam::Error::Interrupted { .. })));
            if interrupted {
                std::process::ExitCode::from(qqslam::io::interrupt::EXIT_CODE)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}

/// Output piped into a program that stops reading (`qqslam budget | head`)
/// ends the process quietly, as it does for other command-line tools, instead
/// of a panic in `println!` (Rust ignores SIGPIPE by default).
fn restore_default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called first in `main`, before any other thread exists; SIG_DFL
    // is a valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
