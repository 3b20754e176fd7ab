//! Command-line flags; every flag is also an environment variable.

use std::{net::SocketAddr, path::PathBuf};

use clap::{Parser, ValueEnum};

/// Where the bundled default model lives, relative to the repository root.
pub const DEFAULT_MODEL_DIR: &str = "models/worldfly-small";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Clone, Parser)]
#[command(name = "worldfly-server", version, about = "WorldFly gRPC planner: Plan(instruction, last frames) -> action chunk (+ imagined frames)")]
pub struct ServerArgs {
    /// Model directory (config.json, model.safetensors, tokenizer.json).
    #[arg(long, env = "WORLDFLY_MODEL", default_value = DEFAULT_MODEL_DIR)]
    pub model: PathBuf,
    /// gRPC listen address. Loopback by default; port 0 picks a free port
    /// (the bound address is printed on stdout).
    #[arg(long, env = "WORLDFLY_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: SocketAddr,
    /// Prometheus `/metrics` listen address.
    #[arg(long, env = "WORLDFLY_METRICS_ADDR", default_value = "127.0.0.1:9464")]
    pub metrics_addr: SocketAddr,
    /// `cpu` or `cuda:N` (CUDA needs a build with `--features cuda`).
    #[arg(long, env = "WORLDFLY_DEVICE", default_value = "cpu")]
    pub device: String,
    /// Weights dtype. Only f32 in this build (bf16 / f16 weights are not
    /// wired yet); any other value is refused at start-up.
    #[arg(long, env = "WORLDFLY_DTYPE", default_value = "f32")]
    pub dtype: String,
    /// Default Euler steps when a request gives none (default: the model
    /// config's, capped at --max-denoising-steps); 1..=--max-denoising-steps.
    #[arg(long, env = "WORLDFLY_DENOISING_STEPS")]
    pub denoising_steps: Option<u32>,
    /// Largest accepted per-request denoising step count, 1..=1000 (the
    /// model's own cap).
    #[arg(long, env = "WORLDFLY_MAX_DENOISING_STEPS", default_value_t = 200)]
    pub max_denoising_steps: u32,
    /// Action temperature of the sampler: the standard deviation of the action
    /// noise it starts from (default: the model config's, 1 for trained
    /// models = the paper's sampler). Below 1 pulls plans towards the model's
    /// mode; Info reports the value in use, and sim-client records it.
    #[arg(long, env = "WORLDFLY_ACTION_NOISE_SCALE")]
    pub action_noise_scale: Option<f64>,
    /// Most Plans computed together in one model batch.
    #[arg(long, env = "WORLDFLY_MAX_BATCH_SIZE", default_value_t = 8)]
    pub max_batch_size: usize,
    /// Most Plans waiting for the model; beyond it RESOURCE_EXHAUSTED at once.
    #[arg(long, env = "WORLDFLY_MAX_QUEUE", default_value_t = 64)]
    pub max_queue: usize,
    /// How long the oldest waiting Plan may wait for company before its batch runs.
    #[arg(long, env = "WORLDFLY_BATCH_WAIT_MS", default_value_t = 5)]
    pub batch_wait_ms: u64,
    /// Require `authorization: Bearer <key>` on Planner calls.
    #[arg(long, env = "WORLDFLY_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// PEM certificate chain for TLS (with --tls-key).
    #[arg(long, env = "WORLDFLY_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key for TLS (with --tls-cert).
    #[arg(long, env = "WORLDFLY_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Seconds to finish in-flight Plans after SIGTERM/SIGINT before exiting.
    #[arg(long, env = "WORLDFLY_DRAIN_TIMEOUT", default_value_t = 30.0)]
    pub drain_timeout: f64,
    /// Seconds between flipping health to NOT_SERVING and refusing new calls at
    /// shutdown, so load balancers and probes can move traffic away first.
    #[arg(long, env = "WORLDFLY_SHUTDOWN_GRACE", default_value_t = 1.0)]
    pub shutdown_grace: f64,
    /// Log format.
    #[arg(long, env = "WORLDFLY_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Instruction-embedding cache entries.
    #[arg(long, env = "WORLDFLY_TEXT_CACHE", default_value_t = 256)]
    pub text_cache_size: usize,
    /// Frame-latent cache entries.
    #[arg(long, env = "WORLDFLY_FRAME_CACHE", default_value_t = 2048)]
    pub frame_cache_size: usize,
    /// Largest accepted / sent gRPC message, MiB. The default admits a Plan
    /// of 3 raw RGB8 frames at --max-frame-side (3 x 2048 x 2048 x 3 bytes =
    /// 36 MiB) with the longest instruction; a larger message fails with
    /// OUT_OF_RANGE before validation. A message is buffered whole before
    /// the queue admits it, so memory under a flood of large Plans is the
    /// cap times the open HTTP/2 streams: lower it where clients send PNG
    /// or small frames (224 x 224 RGB8 is 147 KiB a frame).
    #[arg(long, env = "WORLDFLY_MAX_MESSAGE_MIB", default_value_t = 40)]
    pub max_message_mib: usize,
    /// Largest accepted frame width or height, pixels.
    #[arg(long, env = "WORLDFLY_MAX_FRAME_SIDE", default_value_t = 2048)]
    pub max_frame_side: u32,
    /// Largest accepted instruction, UTF-8 bytes.
    #[arg(long, env = "WORLDFLY_MAX_INSTRUCTION_BYTES", default_value_t = 8192)]
    pub max_instruction_bytes: usize,
    /// Threads per CPU matmul, 0 = one per core (sets RAYON_NUM_THREADS at
    /// start-up). One thread serves the small preset fastest on the 2-core
    /// machine; see `worldfly_model::preprocess::pin_cpu_threads`.
    #[arg(long, env = "RAYON_NUM_THREADS", default_value_t = worldfly_model::preprocess::SERVING_MATMUL_THREADS)]
    pub matmul_threads: usize,
    /// Model worker threads draining the one queue, each computing its own
    /// batch (Triton's instance groups). 0 = auto: on a CPU, cores divided by
    /// --matmul-threads (2 workers of one thread each on the 2-core machine),
    /// on a GPU 1. Workers share the weights and the caches.
    #[arg(long, env = "WORLDFLY_MODEL_WORKERS", default_value_t = 0)]
    pub model_workers: usize,
    /// Skip the warm-up Plan before reporting SERVING (tests only).
    #[arg(long, env = "WORLDFLY_NO_WARMUP", hide = true)]
    pub no_warmup: bool,
}

/// Longest accepted `--drain-timeout` / `--shutdown-grace`, seconds: an hour
/// is far beyond any orchestrator's termination grace period, and it keeps
/// the value a valid `Duration` (`inf` would panic converting).
pub const MAX_SHUTDOWN_SECONDS: f64 = 3600.0;

/// Largest accepted `--max-queue` (a million waiting Plans is far beyond
/// any machine; Info's `max_queue` is a uint32).
pub const MAX_QUEUE: usize = 1 << 20;

/// Largest accepted `--max-message-mib` (4 GiB - 1 MiB: Info's
/// `max_message_bytes` is a uint32).
pub const MAX_MESSAGE_MIB: usize = 4095;

impl ServerArgs {
    /// `--max-message-mib` in bytes.
    pub fn max_message_bytes(&self) -> usize {
        self.max_message_mib.saturating_mul(1 << 20)
    }

    /// The largest Plan the other limits admit: `history_length` raw RGB8
    /// frames at `--max-frame-side` square and the longest instruction,
    /// plus 64 KiB for the other fields and the protobuf framing.
    pub fn largest_admitted_plan_bytes(&self, history_length: usize) -> usize {
        let side = self.max_frame_side as usize;
        history_length.saturating_mul(side).saturating_mul(side).saturating_mul(3).saturating_add(self.max_instruction_bytes).saturating_add(64 << 10)
    }

    /// Refuse flag values the server cannot run with, naming the flag, before
    /// anything is bound or loaded: a value found wrong only by the model
    /// loader would surface after `listening on ...` was printed, so a
    /// script or an orchestrator would first see a live server that then
    /// exits.
    pub fn check(&self) -> anyhow::Result<()> {
        use anyhow::bail;
        if self.dtype != "f32" {
            bail!("--dtype {}: this build runs f32 only (bf16/f16 weights are not wired yet)", self.dtype);
        }
        crate::engine::device_ordinal(&self.device)?;
        let at_least_one: [(&str, usize); 5] = [
            ("--max-batch-size", self.max_batch_size),
            ("--max-queue", self.max_queue),
            ("--max-message-mib", self.max_message_mib),
            ("--max-frame-side", self.max_frame_side as usize),
            ("--max-instruction-bytes", self.max_instruction_bytes),
        ];
        for (flag, value) in at_least_one {
            if value == 0 {
                bail!("{flag} 0: must be at least 1");
            }
        }
        if self.max_queue > MAX_QUEUE {
            bail!("--max-queue {}: must be at most {MAX_QUEUE} (Info reports it in a 32-bit field, and clients bound their Plans in flight by it)", self.max_queue);
        }
        if self.max_message_mib > MAX_MESSAGE_MIB {
            bail!("--max-message-mib {}: must be at most {MAX_MESSAGE_MIB} (Info reports the size in a 32-bit field)", self.max_message_mib);
        }
        let cap = worldfly_model::plan::MAX_DENOISING_STEPS as u32;
        if self.max_denoising_steps == 0 || self.max_denoising_steps > cap {
            bail!("--max-denoising-steps {}: must be in 1..={cap} (the model's own limit)", self.max_denoising_steps);
        }
        if let Some(steps) = self.denoising_steps {
            if steps == 0 || steps > self.max_denoising_steps {
                bail!("--denoising-steps {steps}: must be in 1..={} (--max-denoising-steps)", self.max_denoising_steps);
            }
        }
        for (flag, seconds) in [("--drain-timeout", self.drain_timeout), ("--shutdown-grace", self.shutdown_grace)] {
            if !(0.0..=MAX_SHUTDOWN_SECONDS).contains(&seconds) {
                bail!("{flag} {seconds}: must be a number of seconds in 0..={MAX_SHUTDOWN_SECONDS}");
            }
        }
        Ok(())
    }

    /// Arguments with every default, for a model directory (tests, benches).
    pub fn for_model(model: impl Into<PathBuf>) -> Self {
        let mut args = ServerArgs::parse_from(["worldfly-server"]);
        args.model = model.into();
        args
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each bad value is refused by `check`, naming its flag.
    #[test]
    fn bad_flag_values_are_refused_naming_the_flag() {
        assert!(ServerArgs::for_model("m").check().is_ok(), "the defaults pass");
        let cases: Vec<(&str, Box<dyn Fn(&mut ServerArgs)>)> = vec![
            ("--dtype bf16", Box::new(|a| a.dtype = "bf16".into())),
            ("--device gpu", Box::new(|a| a.device = "gpu".into())),
            ("--device cuda:x", Box::new(|a| a.device = "cuda:x".into())),
            ("--max-batch-size 0", Box::new(|a| a.max_batch_size = 0)),
            ("--max-queue 0", Box::new(|a| a.max_queue = 0)),
            ("--max-message-mib 0", Box::new(|a| a.max_message_mib = 0)),
            ("--max-frame-side 0", Box::new(|a| a.max_frame_side = 0)),
            ("--max-instruction-bytes 0", Box::new(|a| a.max_instruction_bytes = 0)),
            ("--max-denoising-steps 0", Box::new(|a| a.max_denoising_steps = 0)),
            ("--max-denoising-steps 5000", Box::new(|a| a.max_denoising_steps = 5000)),
            ("--denoising-steps 0", Box::new(|a| a.denoising_steps = Some(0))),
            ("--denoising-steps 500", Box::new(|a| a.denoising_steps = Some(500))),
            ("--drain-timeout inf", Box::new(|a| a.drain_timeout = f64::INFINITY)),
            ("--drain-timeout NaN", Box::new(|a| a.drain_timeout = f64::NAN)),
            ("--shutdown-grace -1", Box::new(|a| a.shutdown_grace = -1.0)),
            ("--max-message-mib 4096", Box::new(|a| a.max_message_mib = 4096)),
            ("--max-queue 1048577", Box::new(|a| a.max_queue = MAX_QUEUE + 1)),
        ];
        for (flag, set) in cases {
            let mut args = ServerArgs::for_model("m");
            set(&mut args);
            let e = args.check().expect_err(flag).to_string();
            assert!(e.starts_with(flag), "{flag}: {e}");
        }
        let mut args = ServerArgs::for_model("m");
        args.denoising_steps = Some(200);
        args.drain_timeout = MAX_SHUTDOWN_SECONDS;
        args.max_message_mib = MAX_MESSAGE_MIB;
        args.max_queue = MAX_QUEUE;
        assert!(args.check().is_ok(), "the limits themselves are accepted");
    }

    /// The default message cap admits what the default frame and instruction
    /// limits admit (3 raw RGB8 frames at --max-frame-side): otherwise a
    /// request inside every documented limit fails in the transport with
    /// OUT_OF_RANGE.
    #[test]
    fn the_default_message_cap_admits_the_largest_admitted_plan() {
        let args = ServerArgs::for_model("m");
        assert!(args.largest_admitted_plan_bytes(3) <= args.max_message_bytes(), "{} > {}", args.largest_admitted_plan_bytes(3), args.max_message_bytes());
        let mut small = args.clone();
        small.max_message_mib = 16;
        assert!(small.largest_admitted_plan_bytes(3) > small.max_message_bytes(), "16 MiB was too small for 3 raw 2048^2 frames");
    }
}
