//! The real `sim-client` CLI (`worldfly_sim::cli`), built inside the tests
//! crate so the end-to-end tests can start it as a subprocess through
//! `env!("CARGO_BIN_EXE_sim-client-under-test")` and kill it midway: Cargo
//! only exposes the binaries of the package under test.

fn main() -> anyhow::Result<()> {
    worldfly_sim::cli::main_with_args(std::env::args_os())
}
