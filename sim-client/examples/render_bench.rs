//! Measures render throughput at 224x224 on the first benchmark map.
//! `cargo run --release -p worldfly-sim-client --example render_bench [FRAMES]`
use worldfly_sim::citygen::benchmark_maps;
use worldfly_sim::render::{render_bench, CameraParams};

fn main() {
    let frames = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2000);
    for map in benchmark_maps().iter().take(2) {
        let rep = render_bench(map, &CameraParams::default(), frames);
        println!(
            "{}: {} frames {}x{} in {:.3} s = {:.0} fps ({} threads, setup {:.3} s)",
            map.name, rep.frames, rep.width, rep.height, rep.seconds, rep.fps, rep.threads, rep.setup_seconds
        );
    }
}
