//! `worldfly-server` entry point. Not yet implemented: see issue 6.
fn main() {
    eprintln!("worldfly-server: not yet implemented (issue 6)");
    std::process::exit(2);
}
