//! `sim-client`: evaluate a policy on the Urban Canyon Traversal benchmark,
//! export datasets, print statistics and benchmarks.
//!
//! NOTE: the whole CLI (flags, subcommands, `evaluate`, `datagen`, ...) moved
//! to the library, `sim-client/src/cli.rs` (`worldfly_sim::cli`), so the
//! end-to-end tests can run the very same CLI as a killable subprocess
//! (`tests/src/bin/sim-client-under-test.rs`). Edit flags there.

fn main() -> anyhow::Result<()> {
    worldfly_sim::cli::main_with_args(std::env::args_os())
}
