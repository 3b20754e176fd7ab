//! The `sim-client` command line: evaluate a policy on the Urban Canyon
//! Traversal benchmark, export datasets, print statistics and benchmarks.
//!
//! It lives in the library (not in `main.rs`) so that the end-to-end tests can
//! run the real CLI as a subprocess they can kill (`tests/src/bin/`), through
//! [`main_with_args`].

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use crate::camera::MapCamera;
use crate::episodes::{sample_candidate, Episode, Split};
use crate::expert::ExpertParams;
use crate::eval::{run_split, Camera, EvalConfig, EvalRun, DEFAULT_MAX_STEPS};
use crate::llm::LlmClient;
use crate::metrics::DEFAULT_SUCCESS_RADIUS;
use crate::policy::{ExpertPolicy, Policy, RandomPolicy};
use crate::render::{render_bench, CameraParams};
use crate::splits::{Benchmark, GenerationProgress, CANONICAL_SEED};

#[derive(Parser, Debug)]
#[command(
    name = "sim-client",
    version,
    about = "Urban Canyon Traversal: evaluate a policy (default), export datasets, statistics, benchmarks",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    eval: EvalArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Export a split in OpenFly's format with one PNG per step.
    Datagen(DatagenArgs),
    /// Trajectory-length and instruction statistics of a split (PNG plots + JSON).
    Stats(StatsArgs),
    /// Render frames per second at 224x224 and expert planning time per episode.
    Bench(BenchArgs),
    /// Regenerate the report folder (maps, chart, report.md, failures.json) of a
    /// finished run from its episodes.jsonl and summary.json, and print where
    /// its episodes fail (the start heading, where the expert's route was left).
    Report(ReportArgs),
    /// Paired comparison of two finished runs on the same episodes: A - B of
    /// NE, SR, OSR, SPL and collisions, each with its 95 % paired-bootstrap
    /// interval and p-value (exact McNemar for the rates, sign-flip
    /// permutation for the means). Tells a real difference from the noise of
    /// 100 episodes.
    Compare(CompareArgs),
    /// Takeover episodes for DAgger-style training: roll the served policy out
    /// on train episodes, fork the A* expert from the poses it visited, and
    /// export the result as a dataset (`trainer --extra-data DIR`).
    Takeover(TakeoverArgs),
    /// Perturbed demonstrations for DART-style training: inject random moves
    /// into the expert's flight on train episodes, let the A* expert recover
    /// from there, and export the result as a dataset (`trainer --extra-data
    /// DIR`). Needs no policy.
    Perturb(PerturbArgs),
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum PolicyKind {
    /// The model behind `worldfly-server` (`--server`), called over gRPC at every step.
    Server,
    /// Replays the A* demonstration (SR = SPL = 1 by construction).
    Expert,
    /// Uniform over the 10 primitives at every step (the paper's Random row).
    Random,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum TestSplit {
    Easy,
    Hard,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// Test split to evaluate.
    #[arg(long, value_enum, default_value = "easy")]
    split: TestSplit,
    /// Policy: the served model (default) or a built-in reference policy.
    #[arg(long, value_enum, default_value = "server")]
    policy: PolicyKind,
    /// Evaluate only the first N episodes of the split.
    #[arg(long)]
    episodes: Option<usize>,
    /// Episode seed (default: the canonical benchmark); the same maps and
    /// intersection partition are used for every seed.
    #[arg(long, default_value_t = CANONICAL_SEED)]
    seed: u64,
    /// Success radius in metres (WorldFly: 12; OpenFly/AerialVLN: 20).
    #[arg(long, default_value_t = DEFAULT_SUCCESS_RADIUS)]
    success_radius: f64,
    /// Step cap per episode.
    #[arg(long, default_value_t = DEFAULT_MAX_STEPS)]
    max_steps: usize,
    /// Let the A* expert fly each episode's start turn (its actions before
    /// its first forward move), then hand over to the policy: an oracle start
    /// heading, to measure what the start turn costs (a diagnosis, not the
    /// benchmark; recorded in summary.json, and `compare` notes it).
    #[arg(long)]
    expert_start: bool,
    /// Write DIR/episodes.jsonl and DIR/summary.json (a DIR that already
    /// holds episodes needs --resume).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Skip episodes already recorded in DIR/episodes.jsonl (refused unless
    /// DIR/summary.json records this run's split, policy and settings).
    #[arg(long, requires = "out")]
    resume: bool,
    /// Also store each episode's first-person frames (and, with
    /// --imagination-metrics, the imagined frames beside the real ones) as PNG
    /// sheets under DIR/frames/.
    #[arg(long, requires = "out")]
    save_frames: bool,
    /// Seed of the random policy; with `--policy server`, mixed into the fixed
    /// sampler seed of every Plan (derived from --seed, this, the episode id and
    /// the step, so runs are reproducible and resumable).
    #[arg(long, default_value_t = 0)]
    policy_seed: u64,
    #[command(flatten)]
    server: ServerPolicyArgs,
    #[command(flatten)]
    llm: LlmArgs,
}

/// `--policy server`: where the model is served and how to call it.
#[derive(Args, Debug, Clone)]
struct ServerPolicyArgs {
    /// Planner server(s), comma-separated plaintext http:// URLs; several share
    /// the episodes (each episode goes to the least busy one) and must serve the
    /// same model.
    #[arg(long = "server", value_name = "URL[,URL...]", value_delimiter = ',', default_value = "http://127.0.0.1:50051", env = "WORLDFLY_SERVER")]
    servers: Vec<String>,
    /// API key, sent as `authorization: Bearer <key>`.
    #[arg(long, env = "WORLDFLY_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Episodes in flight at once, each with its own simulator instance.
    #[arg(long, default_value_t = 8)]
    concurrency: usize,
    /// Euler steps of the sampler per Plan (default: the server's).
    #[arg(long)]
    denoising_steps: Option<u32>,
    /// Deadline of one Plan or Info call, seconds.
    #[arg(long, default_value_t = 60.0)]
    plan_timeout: f64,
    /// Retries of a call failing with UNAVAILABLE, RESOURCE_EXHAUSTED or a
    /// connection error before the run fails (other codes fail at once).
    #[arg(long, default_value_t = 8)]
    retry_limit: u32,
    /// First retry's wait, seconds; doubled at each retry.
    #[arg(long, default_value_t = 0.25)]
    retry_initial_backoff: f64,
    /// Longest wait between two retries, seconds.
    #[arg(long, default_value_t = 8.0)]
    retry_max_backoff: f64,
    /// Ask for the imagined future frames and score each (PSNR, SSIM) against
    /// the frame rendered after executing the predicted actions.
    #[arg(long)]
    imagination_metrics: bool,
    /// Execute chunks with the paper's temporal action voting instead of the
    /// first action of the newest chunk.
    #[arg(long)]
    action_voting: bool,
    /// Action cache m of --action-voting (chunks of the last m steps vote).
    #[arg(long, default_value_t = crate::voting::PAPER_CACHE_SIZE)]
    vote_cache: usize,
    /// Decay alpha of --action-voting (a chunk from k steps ago weighs exp(-alpha k)).
    #[arg(long, default_value_t = crate::voting::PAPER_DECAY)]
    vote_decay: f64,
    /// Sampled chunks per step: ask for N chunks (each with its own sampler
    /// seed) and execute the one whose first action is the most frequent
    /// valid one (sampling consensus; not in the paper). 1 = one Plan per step.
    #[arg(long, default_value_t = 1, value_name = "N")]
    consensus: usize,
}

/// Optional LLM merging of the instruction phrases (the paper uses Qwen3-VL).
#[derive(Args, Debug, Clone)]
struct LlmArgs {
    /// OpenAI-compatible chat endpoint (e.g. http://127.0.0.1:8000/v1) that merges
    /// each route's phrases into the instruction; without it the templates are used.
    #[arg(long, value_name = "URL", env = "WORLDFLY_LLM_ENDPOINT")]
    llm_endpoint: Option<String>,
    /// Model name sent to the endpoint.
    #[arg(long, default_value = "qwen3-vl", env = "WORLDFLY_LLM_MODEL")]
    llm_model: String,
    /// On an endpoint error keep the template instruction (with a warning) instead of failing.
    #[arg(long, requires = "llm_endpoint")]
    llm_fallback: bool,
}

/// Where [`apply_llm`] takes the instructions from, as `summary.json` records it.
fn instruction_source(llm: &LlmArgs) -> String {
    match &llm.llm_endpoint {
        None => "templates".to_string(),
        Some(url) => format!("llm {} at {url}", llm.llm_model),
    }
}

/// Replace template instructions by LLM-merged ones when an endpoint is given.
fn apply_llm(episodes: &mut [Episode], llm: &LlmArgs) -> Result<()> {
    let Some(url) = &llm.llm_endpoint else { return Ok(()) };
    let client = LlmClient::new(url, &llm.llm_model)?;
    let bar = ProgressBar::new(episodes.len() as u64);
    bar.set_message("merging instructions with the LLM");
    let mut fallbacks = 0usize;
    for e in episodes.iter_mut() {
        match client.merge(&e.instruction_phrases) {
            Ok(text) => e.instruction = text,
            Err(err) if llm.llm_fallback => {
                fallbacks += 1;
                bar.println(format!("warning: episode {}: {err}; keeping the template instruction", e.id));
            }
            Err(err) => return Err(err).with_context(|| format!("merging the instruction of episode {}", e.id)),
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if fallbacks > 0 {
        eprintln!("warning: {fallbacks} of {} instructions kept their template text", episodes.len());
    }
    Ok(())
}

#[derive(Args, Debug)]
struct DatagenArgs {
    #[arg(long, value_enum)]
    split: Split,
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    #[arg(long, default_value_t = CANONICAL_SEED)]
    seed: u64,
    /// Only the first N episodes.
    #[arg(long)]
    episodes: Option<usize>,
    /// Frame size in pixels (square).
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Train split only: plan the demonstrations again with this planning
    /// cost per metre flown off the start street's axes (1 = the benchmark's
    /// shortest-route expert, which cuts corners diagonally; 2 turns onto the
    /// street before flying). The episodes and instructions are unchanged;
    /// episodes the expert can no longer plan are left out. See
    /// `ExpertParams::off_axis_cost`.
    #[arg(long, default_value_t = 1.0)]
    off_axis_cost: f64,
    /// Train split only: fly at least this many metres before every turn
    /// and before the Stop in 3 m steps (the same route, in finer steps;
    /// 0 = the expert's own moves). See `sim-client/src/approach.rs`.
    #[arg(long, default_value_t = 0.0, value_name = "METRES")]
    slow_approach: f64,
    #[command(flatten)]
    llm: LlmArgs,
}

#[derive(Args, Debug)]
struct StatsArgs {
    #[arg(long, value_enum)]
    split: Split,
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    #[arg(long, default_value_t = CANONICAL_SEED)]
    seed: u64,
    #[command(flatten)]
    llm: LlmArgs,
}

#[derive(Args, Debug)]
struct ReportArgs {
    /// The run's --out folder (with episodes.jsonl and summary.json); the
    /// report goes to DIR/report/.
    #[arg(long, value_name = "DIR")]
    run: PathBuf,
    /// The run's --seed (default: the one its summary.json records): the
    /// split is regenerated to draw the expert paths (a wrong seed is
    /// detected and refused).
    #[arg(long)]
    seed: Option<u64>,
}

#[derive(Args, Debug)]
struct CompareArgs {
    /// Run A's --out folder (episodes.jsonl and summary.json); several
    /// folders of one policy on different splits or episode sets (`--seed`),
    /// comma-separated (`runs/a-easy,runs/a-hard`), are pooled into one side.
    #[arg(value_name = "RUN_A", value_delimiter = ',', num_args = 1, required = true)]
    a: Vec<PathBuf>,
    /// Run B's folder(s), on the same splits and episodes as A.
    #[arg(value_name = "RUN_B", value_delimiter = ',', num_args = 1, required = true)]
    b: Vec<PathBuf>,
    /// Bootstrap and permutation resamples.
    #[arg(long, default_value_t = crate::uncertainty::DEFAULT_RESAMPLES, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    resamples: usize,
    /// Seed of the resampling (the same seed gives the same intervals and p-values).
    #[arg(long, default_value_t = crate::uncertainty::DEFAULT_SEED)]
    seed: u64,
    /// Print the comparison as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct TakeoverArgs {
    /// Output dataset (DIR/train.json, DIR/images/); the policy's rollouts are
    /// recorded in DIR/rollouts/ and resumed from there.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Roll out the first N train episodes (those `datagen --split train
    /// --episodes N` exports). Default: the whole split.
    #[arg(long)]
    episodes: Option<usize>,
    /// Takeover episodes per rollout: its last pose and FORKS - 1 other
    /// visited steps (seeded).
    #[arg(long, default_value_t = 2)]
    forks: usize,
    #[arg(long, default_value_t = CANONICAL_SEED)]
    seed: u64,
    /// Mixed into the seed of every Plan (as in the evaluation) and of the fork choice.
    #[arg(long, default_value_t = 0)]
    policy_seed: u64,
    /// Step cap per rollout.
    #[arg(long, default_value_t = DEFAULT_MAX_STEPS)]
    max_steps: usize,
    /// Frame size in pixels (square).
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// The taking-over expert's planning cost per metre flown off the
    /// episode's street axes (its start yaw's), as `datagen --off-axis-cost`:
    /// 1 = the benchmark's shortest-route expert; 2 labels the forks with the
    /// street-aligned expert of `datagen --off-axis-cost 2`, so that the
    /// takeover labels agree with street-aligned training data.
    #[arg(long, default_value_t = 1.0)]
    off_axis_cost: f64,
    /// The taking-over expert's planning cost per metre flown more than 12 m
    /// from the episode's demonstrated route (the street-aligned
    /// demonstration with --off-axis-cost above 1, which in a few episodes
    /// strays from the streets the words name): above 1 it returns to the
    /// instructed route and follows it, so that the labels take the streets
    /// the instruction names; 1 plans the shortest flight to the goal from
    /// the fork. See `worldfly_sim::corridor`.
    #[arg(long, default_value_t = 1.0)]
    off_route_cost: f64,
    #[command(flatten)]
    server: ServerPolicyArgs,
}

#[derive(Args, Debug)]
struct PerturbArgs {
    /// Output dataset (DIR/train.json with `expert_from`, DIR/images/).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Perturb the first N train episodes (those `datagen --split train
    /// --episodes N` exports). Default: the whole split.
    #[arg(long)]
    episodes: Option<usize>,
    /// Perturbed episodes per demonstration (distinct, seeded fork steps).
    #[arg(long, default_value_t = 2)]
    forks: usize,
    /// Most random moves in a row at one fork (each fork draws 1..=this).
    #[arg(long, default_value_t = 2)]
    max_perturbation: usize,
    #[arg(long, default_value_t = CANONICAL_SEED)]
    seed: u64,
    /// Mixed into the seed of the forks and the random moves (another draw
    /// of perturbations of the same episodes).
    #[arg(long, default_value_t = 0)]
    perturb_seed: u64,
    /// Frame size in pixels (square).
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Perturb the street-aligned demonstrations of `datagen --off-axis-cost`
    /// instead of the benchmark's: the demonstrations are planned again with
    /// this cost per metre flown off the episode's street axes (episodes the
    /// expert can no longer plan are left out, as in datagen), and the same
    /// expert recovers from each perturbation. 1 = the benchmark's expert.
    #[arg(long, default_value_t = 1.0)]
    off_axis_cost: f64,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// Frames to render in the timed loop.
    #[arg(long, default_value_t = 500)]
    frames: usize,
    /// Episodes to plan for the expert timing.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Override the expert's heuristic weight (weighted A*), to measure its effect.
    #[arg(long)]
    heuristic_weight: Option<f64>,
    /// Also re-plan each episode with plain A* (weight 1) and report the route-length gap.
    #[arg(long)]
    optimality_gap: bool,
}

/// Run the CLI on `args` (the program name first, as `std::env::args_os()`).
pub fn main_with_args<I, T>(args: I) -> Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let cli = Cli::parse_from(args);
    match cli.command {
        None => evaluate(cli.eval),
        Some(Command::Datagen(a)) => datagen(a),
        Some(Command::Stats(a)) => stats(a),
        Some(Command::Bench(a)) => bench(a),
        Some(Command::Report(a)) => report(a),
        Some(Command::Compare(a)) => compare(a),
        Some(Command::Takeover(a)) => takeover(a),
        Some(Command::Perturb(a)) => perturb(a),
    }
}

fn load_benchmark() -> Result<Benchmark> {
    let t = Instant::now();
    let mut b = Benchmark::canonical().context("building the benchmark maps and intersection partition")?;
    b.cache_dir = cache_dir();
    eprintln!(
        "benchmark: {} maps, {} train/easy intersections, {} hard intersections ({:.1} s)",
        b.contexts.len(),
        b.train_intersections.len(),
        b.hard_intersections.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(b)
}

/// Where generated splits are cached: `WORLDFLY_CACHE_DIR`, else
/// `$XDG_CACHE_HOME/worldfly-rs/splits`, else `$HOME/.cache/worldfly-rs/splits`;
/// `WORLDFLY_CACHE_DIR=off` disables the cache.
fn cache_dir() -> Option<PathBuf> {
    match std::env::var_os("WORLDFLY_CACHE_DIR") {
        Some(v) if v == "off" => None,
        Some(v) => Some(PathBuf::from(v)),
        None => std::env::var_os("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
            .map(|c| c.join("worldfly-rs").join("splits")),
    }
}

fn split_episodes(bench: &Benchmark, split: Split, seed: u64, limit: Option<usize>) -> Result<Vec<Episode>> {
    let t = Instant::now();
    let count = Benchmark::default_count(split);
    let bar = ProgressBar::new(count as u64);
    bar.set_style(
        ProgressStyle::with_template("generating {msg}: {bar:40} {pos}/{len} episodes [{elapsed_precise} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(split.name());
    // A split kept disjoint from another generates that one first (minutes
    // for the canonical train split): the bar says so instead of sitting at 0.
    let on_progress = |p: GenerationProgress| {
        if (p.split, p.seed) == (split, seed) {
            bar.set_message(split.name());
        } else {
            bar.set_message(format!("{} (seed {}, which {split} is kept disjoint from)", p.split, p.seed));
        }
        bar.set_length(p.count as u64);
        bar.set_position(p.accepted as u64);
    };
    let mut eps =
        bench.generate_with_progress(split, seed, count, &on_progress).with_context(|| format!("generating split {split}"))?;
    bar.finish_and_clear();
    if let Some(n) = limit {
        eps.truncate(n);
    }
    eprintln!("split {split}: {} episodes (seed {seed}, {:.1} s)", eps.len(), t.elapsed().as_secs_f64());
    Ok(eps)
}

fn evaluate(args: EvalArgs) -> Result<()> {
    // Written as a negation on purpose: NaN must be refused too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(args.success_radius > 0.0) {
        bail!("--success-radius must be positive, got {}", args.success_radius);
    }
    if args.max_steps == 0 {
        bail!("--max-steps must be at least 1");
    }
    let split = match args.split {
        TestSplit::Easy => Split::Easy,
        TestSplit::Hard => Split::Hard,
    };
    let bench = load_benchmark()?;
    let mut episodes = split_episodes(&bench, split, args.seed, args.episodes)?;
    apply_llm(&mut episodes, &args.llm)?;
    let bar = ProgressBar::new(episodes.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes  {msg}  [{elapsed_precise} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    // `done` counts the episodes in episodes.jsonl, resumed ones included;
    // the running SR and the ETA are over the episodes run now (the resumed
    // ones' records are not handed to the callback).
    let successes = std::sync::atomic::AtomicUsize::new(0);
    let new_records = std::sync::atomic::AtomicUsize::new(0);
    let progress = |done: usize, _total: usize, r: &crate::metrics::EpisodeRecord| {
        use std::sync::atomic::Ordering::Relaxed;
        let new = new_records.fetch_add(1, Relaxed) + 1;
        let s = successes.fetch_add(usize::from(r.success), Relaxed) + usize::from(r.success);
        let resumed = done.saturating_sub(new);
        if new == 1 && resumed > 0 {
            // Jump over the resumed episodes without counting them as speed.
            bar.set_position(resumed as u64);
            bar.reset_eta();
        }
        bar.set_position(done as u64);
        let sr = 100.0 * s as f64 / new as f64;
        bar.set_message(if resumed > 0 { format!("SR {sr:.1}% of {new} new") } else { format!("SR {sr:.1}%") });
    };
    let summary = if args.policy == PolicyKind::Server {
        evaluate_remote(&RemoteRun::of_eval(&args), &bench, split, &episodes, &bar, &progress)?
    } else {
        let mut policy: Box<dyn Policy> = if args.policy == PolicyKind::Expert {
            Box::new(ExpertPolicy::default())
        } else {
            Box::new(RandomPolicy::new(args.policy_seed))
        };
        let frames_dir = args.out.as_ref().filter(|_| args.save_frames).map(|d| d.join(crate::frames_out::FRAMES_DIR));
        let mut recorder: Option<crate::frames_out::FrameRecorder> = None;
        // The recorder asks for frames, so cameras get built for it below.
        let policy: &mut dyn Policy = match frames_dir {
            Some(d) => recorder.insert(crate::frames_out::FrameRecorder::new(policy, d)),
            None => policy.as_mut(),
        };
        let cameras: Vec<(String, MapCamera)> = if policy.needs_frames() { map_cameras(&bench) } else { Vec::new() };
        let world = |e: &Episode| {
            let ctx = bench.context(&e.map)?;
            let cam = cameras.iter().find(|(n, _)| *n == e.map).map(|(_, c)| c as &dyn Camera);
            Some((ctx.kinematics(), cam))
        };
        let run = EvalRun {
            split: split.name(),
            episode_seed: args.seed,
            // The expert reads no seed.
            policy_seed: (args.policy == PolicyKind::Random).then_some(args.policy_seed),
            config: EvalConfig { max_steps: args.max_steps, success_radius: args.success_radius, expert_start: args.expert_start },
            out_dir: args.out.as_deref(),
            resume: args.resume,
            progress: Some(&progress),
        };
        let summary = run_split(&run, policy, &episodes, &world)?;
        if let Some(r) = recorder.as_mut() {
            r.finish().context("--save-frames: writing the last episode's frames")?;
        }
        summary
    };
    bar.finish_and_clear();
    println!("{}", summary.table());
    if let Some(dir) = &args.out {
        println!("wrote {} and {}", dir.join("episodes.jsonl").display(), dir.join("summary.json").display());
        let maps: Vec<&crate::city::CityMap> = bench.contexts.iter().map(|c| &c.map).collect();
        let md = crate::report::write_run_report(dir, &episodes, &maps)
            .with_context(|| format!("writing the report of {} (the run's files are complete)", dir.display()))?;
        println!("report: {}", md.display());
    }
    Ok(())
}

/// `sim-client report --run DIR`: the report of a finished run, from its files.
fn report(args: ReportArgs) -> Result<()> {
    let (split_name, recorded_seed) = crate::report::run_episode_set(&args.run)?;
    let split = match split_name.as_str() {
        "easy" => Split::Easy,
        "hard" => Split::Hard,
        "train" => Split::Train,
        other => bail!("{}: summary.json field split: unknown split {other:?} (expected easy, hard or train)", args.run.display()),
    };
    let bench = load_benchmark()?;
    let episodes = split_episodes(&bench, split, args.seed.unwrap_or(recorded_seed), None)?;
    let maps: Vec<&crate::city::CityMap> = bench.contexts.iter().map(|c| &c.map).collect();
    let md = crate::report::write_run_report(&args.run, &episodes, &maps)?;
    let records = crate::eval::read_records(&args.run.join("episodes.jsonl"))?;
    print!("{}", crate::failures::FailureBreakdown::of(&records, &episodes).markdown());
    println!("\nreport: {}", md.display());
    Ok(())
}

/// `sim-client compare RUN_A RUN_B`: the paired comparison of two finished runs.
fn compare(args: CompareArgs) -> Result<()> {
    use crate::compare::{Comparison, Run};
    let (a, b) = (Run::load_all(&args.a)?, Run::load_all(&args.b)?);
    let comparison = Comparison::of(&a, &b, args.resamples, args.seed)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&comparison)?);
    } else {
        print!("{}", comparison.table());
    }
    Ok(())
}

/// One first-person camera per benchmark map (224x224, the default intrinsics).
fn map_cameras(bench: &Benchmark) -> Vec<(String, MapCamera)> {
    bench.contexts.iter().map(|c| (c.map.name.clone(), MapCamera::new(&c.map, CameraParams::default()))).collect()
}

/// `--policy server`: check the servers' Info, then evaluate with
/// `--concurrency` episodes in flight (see [`crate::wire_eval`]).
/// What [`evaluate_remote`] needs from the command line (the evaluation's
/// flags, or `takeover`'s for its rollouts).
struct RemoteRun<'a> {
    server: &'a ServerPolicyArgs,
    config: EvalConfig,
    seed: u64,
    policy_seed: u64,
    /// [`instruction_source`] of the episodes.
    instructions: String,
    out: Option<&'a std::path::Path>,
    resume: bool,
    save_frames: bool,
}

impl<'a> RemoteRun<'a> {
    fn of_eval(args: &'a EvalArgs) -> Self {
        RemoteRun {
            server: &args.server,
            config: EvalConfig { max_steps: args.max_steps, success_radius: args.success_radius, expert_start: args.expert_start },
            seed: args.seed,
            policy_seed: args.policy_seed,
            instructions: instruction_source(&args.llm),
            out: args.out.as_deref(),
            resume: args.resume,
            save_frames: args.save_frames,
        }
    }
}

fn evaluate_remote(
    args: &RemoteRun<'_>,
    bench: &Benchmark,
    split: Split,
    episodes: &[Episode],
    bar: &ProgressBar,
    progress: &crate::eval::ProgressFn<'_>,
) -> Result<crate::metrics::Summary> {
    use crate::remote::{RetryPolicy, ServerPool};
    use crate::wire_eval::{check_servers, run_split_remote, WireRun, WireSettings};
    let a = args.server;
    if a.concurrency == 0 {
        bail!("--concurrency must be at least 1");
    }
    let seconds = |name: &str, v: f64| -> Result<std::time::Duration> {
        std::time::Duration::try_from_secs_f64(v).map_err(|_| anyhow::anyhow!("{name} must be a non-negative number of seconds, got {v}"))
    };
    let timeout = seconds("--plan-timeout", a.plan_timeout)?;
    if timeout.is_zero() {
        bail!("--plan-timeout must be positive");
    }
    let retry = RetryPolicy {
        limit: a.retry_limit,
        initial: seconds("--retry-initial-backoff", a.retry_initial_backoff)?,
        max: seconds("--retry-max-backoff", a.retry_max_backoff)?,
    };
    let voting = if a.action_voting {
        let v = crate::voting::ActionVoter::try_new(a.vote_cache, a.vote_decay).context("--vote-cache / --vote-decay")?;
        Some((v.cache_size(), v.decay()))
    } else {
        None
    };
    let settings = WireSettings {
        config: args.config,
        concurrency: a.concurrency,
        seed: crate::episodes::stream_seed(args.seed, 0x7365_7276, args.policy_seed), // "serv"
        denoising_steps: a.denoising_steps,
        imagination: a.imagination_metrics,
        voting,
        consensus: crate::consensus::check_samples(a.consensus)?,
    };
    // Two runtime threads are plenty: they only move bytes; the episode
    // workers (rendering) are plain threads.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("starting the async runtime")?;
    let _enter = rt.enter();
    let pool = ServerPool::new(&a.servers, a.api_key.as_deref(), retry, timeout)?;
    let (info, model) = rt.block_on(check_servers(&pool, &settings))?;
    eprintln!(
        "server {}: model {} (sha256 {}..., preset {}, variant {}, device {}, server {}), {} denoising steps{}, {} episodes in flight{}{}{}",
        pool.urls().join(","),
        model.model_id,
        model.model_sha256.get(..12).unwrap_or(&model.model_sha256),
        model.preset,
        model.variant,
        model.device,
        info.server_version,
        model.denoising_steps,
        crate::metrics::noise_scale_note(model.action_noise_scale),
        a.concurrency,
        if a.imagination_metrics { ", imagination metrics" } else { "" },
        voting.map(|(m, alpha)| format!(", action voting m={m} alpha={alpha}")).unwrap_or_default(),
        model.consensus.map(|n| format!(", consensus of {n} samples")).unwrap_or_default(),
    );
    let cameras = map_cameras(bench);
    let world = |e: &Episode| {
        let ctx = bench.context(&e.map)?;
        let cam = cameras.iter().find(|(n, _)| *n == e.map).map(|(_, c)| c as &dyn Camera)?;
        Some((ctx.kinematics(), cam))
    };
    let policy = format!("server:{}", model.model_id);
    let frames_dir = args.out.filter(|_| args.save_frames).map(|d| d.join(crate::frames_out::FRAMES_DIR));
    let run = WireRun {
        split: split.name(),
        episode_seed: args.seed,
        policy: &policy,
        policy_seed: args.policy_seed,
        instructions: &args.instructions,
        out_dir: args.out,
        resume: args.resume,
        progress: Some(progress),
        save_frames: frames_dir.as_deref(),
    };
    let result = run_split_remote(rt.handle(), &pool, &model, &run, &settings, episodes, &world);
    if result.is_err() {
        bar.abandon();
    }
    Ok(result?)
}

/// `episodes` with their demonstrations planned again by `expert` when it is
/// not the benchmark's (an off-axis cost above 1: the street-aligned
/// demonstrations of `datagen --off-axis-cost`), printing what was left out;
/// unchanged otherwise.
fn replanned_if_aligned(bench: &Benchmark, episodes: Vec<Episode>, expert: &ExpertParams) -> Vec<Episode> {
    if expert.off_axis_cost == 1.0 {
        return episodes;
    }
    let t = Instant::now();
    let (replanned, unplanned) = crate::replan::replan_demonstrations(bench, &episodes, expert);
    for u in &unplanned {
        eprintln!("left out {}: {}", u.id, u.reason);
    }
    println!(
        "replanned {} of {} demonstrations with off-axis cost {} in {:.1} s ({} left out)",
        replanned.len(),
        episodes.len(),
        expert.off_axis_cost,
        t.elapsed().as_secs_f64(),
        unplanned.len()
    );
    replanned
}

fn datagen(args: DatagenArgs) -> Result<()> {
    crate::replan::check_off_axis_cost(args.off_axis_cost, args.split).map_err(anyhow::Error::msg)?;
    crate::approach::check_slow_approach(args.slow_approach, args.split).map_err(anyhow::Error::msg)?;
    let bench = load_benchmark()?;
    let expert = ExpertParams { off_axis_cost: args.off_axis_cost, ..bench.expert };
    let mut episodes = replanned_if_aligned(&bench, split_episodes(&bench, args.split, args.seed, args.episodes)?, &expert);
    if args.slow_approach > 0.0 {
        let (slowed, summary) = crate::approach::slow_approaches(&bench, episodes, args.slow_approach);
        for (id, why) in &summary.kept {
            eprintln!("kept {id} as it was: {why}");
        }
        println!(
            "slowed the approaches of {} of {} demonstrations over {} m: {} more actions ({} kept as they were)",
            summary.slowed,
            slowed.len(),
            args.slow_approach,
            summary.added_actions,
            summary.kept.len()
        );
        episodes = slowed;
    }
    apply_llm(&mut episodes, &args.llm)?;
    let camera = CameraParams { width: args.size, height: args.size, ..CameraParams::default() };
    let bar = ProgressBar::new(episodes.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes [{elapsed_precise} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t = Instant::now();
    let index = crate::datagen::export(&bench, args.split, &episodes, &args.out, &camera, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let frames: usize = episodes.iter().map(|e| e.expert_actions.len()).sum();
    println!(
        "wrote {} episodes, {} frames to {} in {:.1} s (index {})",
        episodes.len(),
        frames,
        args.out.display(),
        t.elapsed().as_secs_f64(),
        index.display()
    );
    Ok(())
}

/// `sim-client perturb`: the expert's demonstrations with injected random
/// moves and its recovery (see [`crate::perturb`]), exported like `datagen`.
fn perturb(args: PerturbArgs) -> Result<()> {
    use crate::perturb::{perturbed_episodes, PerturbParams, SkippedFork};
    use rayon::prelude::*;
    let params = PerturbParams { forks: args.forks, max_perturbation: args.max_perturbation }.check()?;
    crate::replan::check_off_axis_cost(args.off_axis_cost, Split::Train).map_err(anyhow::Error::msg)?;
    let bench = load_benchmark()?;
    let expert = ExpertParams { off_axis_cost: args.off_axis_cost, ..bench.expert };
    let episodes = replanned_if_aligned(&bench, split_episodes(&bench, Split::Train, args.seed, args.episodes)?, &expert);
    let seed = crate::episodes::stream_seed(args.seed, 0x7065_7274, args.perturb_seed); // "pert"
    let t = Instant::now();
    let bar = ProgressBar::new(episodes.len() as u64);
    let forked: Vec<_> = episodes
        .par_iter()
        .map(|e| -> Result<_> {
            let ctx = bench.context(&e.map).with_context(|| format!("episode {}: no map named {:?}", e.id, e.map))?;
            let r = perturbed_episodes(ctx, &expert, e, params, seed);
            bar.inc(1);
            Ok(r)
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    let (mut made, mut boxed, mut unplanned) = (Vec::new(), 0, 0);
    for (eps, skipped) in forked {
        made.extend(eps);
        for s in skipped {
            match s {
                SkippedFork::Boxed { .. } => boxed += 1,
                SkippedFork::Unplanned { .. } => unplanned += 1,
            }
        }
    }
    let camera = CameraParams { width: args.size, height: args.size, ..CameraParams::default() };
    let r = crate::takeover::write_forked(&bench, made, &args.out, &camera)?;
    println!(
        "wrote {} perturbed episodes ({} frames, {} training samples) from {} demonstrations to {} in {:.1} s (index {}); forks skipped: {} without a collision-free move, {} without an expert route",
        r.episodes,
        r.frames,
        r.samples,
        episodes.len(),
        args.out.display(),
        t.elapsed().as_secs_f64(),
        r.index.display(),
        boxed,
        unplanned
    );
    Ok(())
}

/// `sim-client takeover`: rollouts over the wire, then the expert's forks
/// (see [`crate::takeover`]), exported like `datagen`.
fn takeover(args: TakeoverArgs) -> Result<()> {
    if args.forks == 0 {
        bail!("--forks must be at least 1");
    }
    if args.max_steps == 0 {
        bail!("--max-steps must be at least 1");
    }
    crate::replan::check_off_axis_cost(args.off_axis_cost, Split::Train).map_err(anyhow::Error::msg)?;
    crate::corridor::check_off_route_cost(args.off_route_cost).map_err(anyhow::Error::msg)?;
    let bench = load_benchmark()?;
    let expert = crate::takeover::TakeoverExpert {
        params: ExpertParams { off_axis_cost: args.off_axis_cost, ..bench.expert },
        off_route_cost: args.off_route_cost,
    };
    let episodes = split_episodes(&bench, Split::Train, args.seed, args.episodes)?;
    let rollouts = args.out.join("rollouts");
    let bar = ProgressBar::new(episodes.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} rollouts  [{elapsed_precise} < {eta}]").unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let progress = |done: usize, _total: usize, _r: &crate::metrics::EpisodeRecord| bar.set_position(done as u64);
    let run = RemoteRun {
        server: &args.server,
        config: EvalConfig { max_steps: args.max_steps, success_radius: DEFAULT_SUCCESS_RADIUS, expert_start: false },
        seed: args.seed,
        policy_seed: args.policy_seed,
        instructions: "templates".to_string(),
        out: Some(&rollouts),
        resume: true,
        save_frames: false,
    };
    let summary = evaluate_remote(&run, &bench, Split::Train, &episodes, &bar, &progress)?;
    bar.finish_and_clear();
    println!("rollouts on the train split (recorded in {}):\n{}", rollouts.display(), summary.table());

    let mut records = crate::eval::read_records(&rollouts.join("episodes.jsonl"))?;
    // The forks' expert follows the demonstrations of its own settings (the
    // instructed routes of the corridor); the rollouts flew the same episodes.
    let episodes = replanned_if_aligned(&bench, episodes, &expert.params);
    let known: std::collections::HashSet<&str> = episodes.iter().map(|e| e.id.as_str()).collect();
    let before = records.len();
    records.retain(|r| known.contains(r.id.as_str()));
    if records.len() < before {
        println!("{} rollouts skipped: their episodes have no demonstration with --off-axis-cost {}", before - records.len(), args.off_axis_cost);
    }
    let fork_seed = crate::episodes::stream_seed(args.seed, 0x666f_726b, args.policy_seed); // "fork"
    let camera = CameraParams { width: args.size, height: args.size, ..CameraParams::default() };
    let t = Instant::now();
    let bar = ProgressBar::new(records.len() as u64);
    let r = crate::takeover::export_takeovers(&bench, &expert, &episodes, &records, args.forks, fork_seed, &args.out, &camera, &|| bar.inc(1))?;
    bar.finish_and_clear();
    println!(
        "wrote {} takeover episodes ({} frames, {} training samples) from {} rollouts to {} in {:.1} s (index {}); {} forks without an expert route skipped",
        r.episodes,
        r.frames,
        r.samples,
        records.len(),
        args.out.display(),
        t.elapsed().as_secs_f64(),
        r.index.display(),
        r.unplanned
    );
    if r.forks_with_policy_action > 0 {
        println!(
            "the policy's action at the fork was the expert's at {} of {} forks ({:.1} %)",
            r.policy_agreed,
            r.forks_with_policy_action,
            100.0 * r.policy_agreed as f64 / r.forks_with_policy_action as f64
        );
    }
    Ok(())
}

fn stats(args: StatsArgs) -> Result<()> {
    let bench = load_benchmark()?;
    let mut episodes = split_episodes(&bench, args.split, args.seed, None)?;
    apply_llm(&mut episodes, &args.llm)?;
    let report = crate::stats::write_stats(&episodes, args.split, &args.out)?;
    println!("{}", serde_json::to_string_pretty(&report.headline())?);
    println!("wrote plots and stats.json to {}", args.out.display());
    Ok(())
}

fn bench(args: BenchArgs) -> Result<()> {
    let mut bench = load_benchmark()?;
    if let Some(w) = args.heuristic_weight {
        bench.expert.heuristic_weight = w;
    }
    let cam = CameraParams::default();
    let map = &bench.contexts[0].map;
    let r = render_bench(map, &cam, args.frames);
    println!(
        "render: {} frames at {}x{} in {:.2} s = {:.0} frames/s ({} threads; setup {:.2} s)",
        r.frames, r.width, r.height, r.seconds, r.fps, r.threads, r.setup_seconds
    );
    // Expert: plan candidates of the easy split until `episodes` are accepted.
    let pool = bench.split_intersections(Split::Easy);
    let (mut plan_ms, mut total_ms, mut expansions, mut lengths) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut gaps: Vec<f64> = Vec::new();
    let mut i = 0u64;
    while plan_ms.len() < args.episodes && i < 20 * args.episodes as u64 + 100 {
        let inter = &bench.intersections[pool[i as usize % pool.len()]];
        let ctx = &bench.contexts[inter.map_index];
        let t = Instant::now();
        if let Some((episode, plan)) = sample_candidate(ctx, Split::Easy, 7, i, inter.id, inter.node, &bench.sampling, &bench.expert) {
            total_ms.push(t.elapsed().as_secs_f64() * 1e3);
            if args.optimality_gap {
                let exact = ExpertParams { heuristic_weight: 1.0, ..bench.expert };
                if let Ok(best) = ctx.plan_demonstration(episode.start, episode.goal, &exact) {
                    gaps.push(plan.length / best.length - 1.0);
                }
            }
            plan_ms.push(plan.planning_ms);
            expansions.push(plan.expansions as f64);
            lengths.push(plan.length);
        }
        i += 1;
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let mut sorted = plan_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let p95 = sorted.get(((sorted.len() as f64 * 0.95) as usize).min(sorted.len().saturating_sub(1))).copied().unwrap_or(0.0);
    println!(
        "expert: {} episodes (heuristic weight {}), A* {:.1} ms/episode mean ({:.1} ms p95, {:.0} expansions, route {:.1} m mean); with heuristic field and instruction {:.1} ms/episode",
        plan_ms.len(),
        bench.expert.heuristic_weight,
        mean(&plan_ms),
        p95,
        mean(&expansions),
        mean(&lengths),
        mean(&total_ms)
    );
    if args.optimality_gap {
        let worst = gaps.iter().copied().fold(0.0, f64::max);
        println!(
            "expert route length vs plain A* (weight 1) on the same episodes: +{:.2}% mean, +{:.2}% worst ({} episodes)",
            100.0 * mean(&gaps),
            100.0 * worst,
            gaps.len()
        );
    }
    Ok(())
}
