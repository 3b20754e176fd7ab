//! `trainer` entry point. Not yet implemented: see issue 5.
fn main() {
    eprintln!("trainer: not yet implemented (issue 5)");
    std::process::exit(2);
}
