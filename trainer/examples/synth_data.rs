//! Writes a synthetic dataset in the `sim-client datagen` layout, for
//! measuring trainer throughput without the simulator:
//! `cargo run --release -p worldfly-trainer --example synth_data -- DIR EPISODES STEPS [SIZE]`.
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(args.first().ok_or_else(|| anyhow::anyhow!("usage: synth_data DIR EPISODES STEPS [SIZE]"))?);
    let episodes: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let steps: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(12);
    let size: u32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(224);
    worldfly_trainer::synthetic::write_dataset(&dir, "train", episodes, steps, size)?;
    println!("wrote {episodes} episodes x {steps} frames ({size}x{size}) to {}", dir.display());
    Ok(())
}
