//! `sim-client` entry point. Not yet implemented: see issues 3 and 7.
fn main() {
    eprintln!("sim-client: not yet implemented (issues 3 and 7)");
    std::process::exit(2);
}
