//! `plan-bench [PRESET] [STEPS] [REQUESTS_PER_CLIENT]`: Plan latency and
//! throughput of the real server (in-process, loopback gRPC) with a
//! random-weight model of PRESET (default small), for 1 and 8 concurrent
//! clients. Each client plays an episode: one new frame per step, the two
//! older ones repeated, the same instruction throughout, so the caches behave
//! as in an evaluation. Prints p50 / p99 latency, throughput, mean batch size
//! and, per call, the server overhead: total minus queueing minus the wall
//! time of the model computing the call's batch (`Timing.batch_compute_ms`),
//! i.e. what validation, image decoding and resizing, the hand-over to the
//! model thread and the reply cost. The last column is the part of that batch
//! time spent on batch-mates' text/frame encodes (a call waits for them, but
//! its own stage timings do not include them).

use std::time::{Duration, Instant};

use worldfly_proto::v1::{PlanOptions, PlanRequest};
use worldfly_tests::{client, rgb8_frames, start_server, write_random_model_dir};

/// One call as the client saw it.
struct Sample {
    wall_ms: f64,
    batch_size: f64,
    overhead_ms: f64,
    batch_mates_ms: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // As worldfly-server's main does, before any thread exists.
    worldfly_model::preprocess::pin_cpu_threads(worldfly_model::preprocess::matmul_threads_from_env(worldfly_model::preprocess::SERVING_MATMUL_THREADS));
    tokio::runtime::Builder::new_multi_thread().enable_all().build()?.block_on(bench())
}

async fn bench() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset = args.first().cloned().unwrap_or_else(|| "small".into());
    let steps: u32 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(10);
    let per_client: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(12);
    let dir = tempfile::tempdir()?;
    write_random_model_dir(dir.path(), &preset, worldfly_model::Variant::WorldFly, 7)?;
    println!("plan-bench: preset {preset}, {steps} denoising steps, {per_client} Plans per client, 224x224 RGB8 frames");
    println!(
        "{:>8} {:>10} {:>10} {:>12} {:>11} {:>13} {:>16}",
        "clients", "p50 ms", "p99 ms", "plans/s", "mean batch", "overhead ms", "batch-mates ms"
    );
    let mut single_throughput = None;
    for clients in [1usize, 8] {
        let server = start_server(dir.path(), |a| {
            a.max_batch_size = 8;
            a.batch_wait_ms = 5;
        })
        .await;
        let c = client(server.grpc_addr).await;
        let started = Instant::now();
        let mut tasks = Vec::new();
        for k in 0..clients {
            let mut c = c.clone();
            tasks.push(tokio::spawn(async move {
                let pool = rgb8_frames(224, 224, per_client + 2);
                let mut out = Vec::with_capacity(per_client);
                for step in 0..per_client {
                    let mut frames = pool[step..step + 3].to_vec();
                    // Different episodes see different frames.
                    for f in &mut frames {
                        f.data[0] = k as u8;
                    }
                    let request = PlanRequest {
                        instruction: format!("Fly forward and turn left at the red tower, episode {k}."),
                        frames,
                        options: Some(PlanOptions { denoising_steps: Some(steps), return_future_frames: false, seed: None }),
                        episode_id: format!("bench-{k}"),
                        step: step as u32,
                        // 3 m per step, as a straight flight would report it.
                        odometry: Some(worldfly_proto::v1::Odometry { distance_m: 3.0 * step as f32, turned_deg: 0.0, leg_distance_m: Some(3.0 * step as f32) }),
                    };
                    let t = Instant::now();
                    let resp = c.plan(request).await?.into_inner();
                    let wall = t.elapsed().as_secs_f64() * 1e3;
                    let timing = resp.timing.unwrap_or_default();
                    let own_stages = timing.text_ms + timing.encode_ms + timing.denoise_ms + timing.decode_ms;
                    out.push(Sample {
                        wall_ms: wall,
                        batch_size: timing.batch_size as f64,
                        overhead_ms: timing.total_ms - timing.queue_ms - timing.batch_compute_ms,
                        batch_mates_ms: timing.batch_compute_ms - own_stages,
                    });
                }
                Ok::<_, tonic::Status>(out)
            }));
        }
        let mut samples = Vec::new();
        for t in tasks {
            samples.extend(t.await??);
        }
        let elapsed = started.elapsed().as_secs_f64();
        let mut lat: Vec<f64> = samples.iter().map(|s| s.wall_ms).collect();
        lat.sort_by(f64::total_cmp);
        let throughput = samples.len() as f64 / elapsed;
        let mean = |f: fn(&Sample) -> f64| samples.iter().map(f).sum::<f64>() / samples.len() as f64;
        let (batch, overhead, mates) = (mean(|s| s.batch_size), mean(|s| s.overhead_ms), mean(|s| s.batch_mates_ms));
        println!(
            "{clients:>8} {:>10.1} {:>10.1} {throughput:>12.2} {batch:>11.2} {overhead:>13.2} {mates:>16.2}",
            percentile(&lat, 0.5),
            percentile(&lat, 0.99)
        );
        if clients == 1 {
            single_throughput = Some(throughput);
        } else if let Some(s) = single_throughput {
            println!("batching gain at {clients} clients: {:.2}x the single-client throughput", throughput / s);
        }
        server.shutdown();
        tokio::time::timeout(Duration::from_secs(60), server.wait()).await??;
    }
    Ok(())
}
