//! The `qqslam` command-line tool (see `qqslam --help`).
use clap::Parser;

fn main() -> std::process::ExitCode {
    match qqslam::cli::run(qqslam::cli::Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", qqslam::error::report(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}
