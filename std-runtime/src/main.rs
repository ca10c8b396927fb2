//! The `qqslam` command-line tool.
fn main() {
    println!("qqslam {}", env!("CARGO_PKG_VERSION"));
}
