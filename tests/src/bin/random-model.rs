//! `random-model DIR [PRESET] [VARIANT] [SEED]`: write a loadable model
//! directory with seeded random weights (default: tiny worldfly, seed 7).
//! Used by the deploy checks and handy for trying the server without training.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(dir) = args.first() else {
        eprintln!("usage: random-model DIR [tiny|small|paper] [worldfly|no-coupling|action-only] [SEED]");
        std::process::exit(2);
    };
    let preset = args.get(1).map(String::as_str).unwrap_or("tiny");
    let variant: worldfly_model::Variant = args.get(2).map(String::as_str).unwrap_or("worldfly").parse()?;
    let seed: u64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(7);
    worldfly_tests::write_random_model_dir(std::path::Path::new(dir), preset, variant, seed)?;
    println!("wrote a random-weight {preset} {variant} model to {dir}");
    Ok(())
}
