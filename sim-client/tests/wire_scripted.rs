//! `--policy server`'s loop against a scripted Planner on loopback: the
//! multi-step paths a random-weight model never reaches (its vectors match no
//! action, so its episodes end after one Plan): history frames, per-step
//! seeds, action voting, consensus samples in flight together, retries of
//! RESOURCE_EXHAUSTED, the same summary at any concurrency, and
//! INVALID_ARGUMENT failing at once after the finished episodes are written. The real server is exercised by
//! `tests/tests/eval_over_wire.rs`.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use image::RgbImage;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::{Code, Request, Response, Status};
use worldfly_proto::action::Primitive;
use worldfly_proto::v1::planner_server::{Planner, PlannerServer};
use worldfly_proto::v1::{Action, InfoRequest, InfoResponse, PlanRequest, PlanResponse};
use worldfly_sim::episodes::{Episode, Split};
use worldfly_sim::eval::{read_records, Camera, EvalConfig};
use worldfly_sim::metrics::{EndedBy, ModelInfo};
use worldfly_sim::pose::Pose;
use worldfly_sim::remote::{RemoteError, RetryPolicy, ServerPool};
use worldfly_sim::uav::{CollisionWorld, Kinematics};
use worldfly_sim::wire_eval::{check_servers, plan_seed, run_split_remote, WireError, WireRun, WireSettings};

/// Answers Forward 3 m (the whole chunk) at steps 0 and 1, then Stop; refuses
/// the first `exhausted` calls with RESOURCE_EXHAUSTED and the step
/// `invalid_at` with INVALID_ARGUMENT; logs (episode, step, seed, frames).
#[derive(Default)]
struct Scripted {
    exhausted: AtomicUsize,
    invalid_at: Option<(String, u32)>,
    /// Answer an off-table vector to every Plan planned with the step's own
    /// seed (sample 0 of `--consensus`; every Plan without it).
    step_seed_invalid: bool,
    /// Keep every Plan this long before answering, so concurrent ones overlap.
    hold: Duration,
    in_flight: AtomicUsize,
    /// The most Plans ever in flight at once.
    most_in_flight: AtomicUsize,
    calls: Mutex<Vec<(String, u32, u64, usize)>>,
}

impl Scripted {
    fn answer(&self, r: PlanRequest) -> Result<Response<PlanResponse>, Status> {
        let seed = r.options.as_ref().and_then(|o| o.seed).unwrap_or(0);
        self.calls.lock().unwrap().push((r.episode_id.clone(), r.step, seed, r.frames.len()));
        if self.exhausted.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1)).is_ok() {
            return Err(Status::resource_exhausted("queue full"));
        }
        if self.invalid_at.as_ref() == Some(&(r.episode_id.clone(), r.step)) {
            return Err(Status::invalid_argument("frames[0].data: scripted refusal"));
        }
        let p = if r.step < 2 { Primitive::Forward3m } else { Primitive::Stop };
        let mut action = Action { vector: p.centred_vector().to_vec(), primitive: p as i32, valid: true };
        if self.step_seed_invalid && seed == plan_seed(11, &r.episode_id, r.step as usize) {
            action = Action { vector: vec![9.5; 8], primitive: 0, valid: false };
        }
        Ok(Response::new(PlanResponse { actions: vec![action; 4], model_id: "scripted".into(), ..PlanResponse::default() }))
    }
}

/// The served handle (the test keeps another to read the log).
struct Shared(Arc<Scripted>);

#[tonic::async_trait]
impl Planner for Shared {
    async fn plan(&self, request: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        let now = self.0.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
        self.0.most_in_flight.fetch_max(now, Ordering::SeqCst);
        tokio::time::sleep(self.0.hold).await;
        let answer = self.0.answer(request.into_inner());
        self.0.in_flight.fetch_sub(1, Ordering::SeqCst);
        answer
    }

    async fn info(&self, _: Request<InfoRequest>) -> Result<Response<InfoResponse>, Status> {
        Ok(Response::new(InfoResponse {
            model_id: "scripted".into(),
            model_sha256: "5".repeat(64),
            preset: "none".into(),
            variant: "scripted".into(),
            history_length: 3,
            chunk_length: 4,
            default_denoising_steps: 4,
            max_denoising_steps: 10,
            device: "cpu".into(),
            ..InfoResponse::default()
        }))
    }
}

async fn serve(planner: Arc<Scripted>) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(PlannerServer::new(Shared(planner)))
            .serve_with_incoming(TcpListenerStream::new(listener)),
    );
    format!("http://{addr}")
}

struct OpenSky;
impl CollisionWorld for OpenSky {
    fn segment_collides(&self, _: [f64; 3], _: [f64; 3], _: f64) -> bool {
        false
    }
}

/// Frames whose first pixel encodes the x position (so the history is visible).
struct XCamera;
impl Camera for XCamera {
    fn render(&self, pose: &Pose) -> RgbImage {
        RgbImage::from_pixel(4, 4, image::Rgb([pose.position[0] as u8, 0, 0]))
    }
}

fn episodes(n: usize) -> Vec<Episode> {
    (0..n)
        .map(|k| Episode {
            id: format!("easy-{k:05}"),
            split: Split::Easy,
            map: "open".into(),
            intersection: 0,
            candidate: k as u64,
            start: Pose::new([0.0, 0.0, 10.0], 0.0),
            goal: [6.0 + k as f64, 0.0, 10.0],
            instruction: "Fly forward and stop.".into(),
            instruction_phrases: vec![],
            expert_actions: vec![Primitive::Forward6m, Primitive::Stop],
            expert_length: 6.0,
        })
        .collect()
}

fn settings(concurrency: usize, voting: Option<(usize, f64)>) -> WireSettings {
    WireSettings { config: EvalConfig::default(), concurrency, seed: 11, denoising_steps: None, imagination: false, voting, consensus: 1 }
}

const FAST: RetryPolicy = RetryPolicy { limit: 5, initial: Duration::from_millis(5), max: Duration::from_millis(20) };

/// Connect, check Info, run the episodes into `out`, all off the async workers.
/// With `frames`, `--save-frames` into `out/frames`.
async fn evaluate(url: &str, s: WireSettings, eps: Vec<Episode>, out: &Path, frames: bool) -> Result<(ModelInfo, String), WireError> {
    evaluate_run(url, s, eps, out, frames, false, 0).await
}

/// [`evaluate`] with `--resume` and `--policy-seed` (recorded only: `s.seed` is the Plans').
async fn evaluate_run(
    url: &str,
    s: WireSettings,
    eps: Vec<Episode>,
    out: &Path,
    frames: bool,
    resume: bool,
    policy_seed: u64,
) -> Result<(ModelInfo, String), WireError> {
    let (url, out) = (url.to_string(), out.to_path_buf());
    let handle = tokio::runtime::Handle::current();
    tokio::task::spawn_blocking(move || {
        let _enter = handle.enter();
        let pool = ServerPool::new(&[url], None, FAST, Duration::from_secs(5))?;
        let (_, model) = handle.block_on(check_servers(&pool, &s))?;
        let world = OpenSky;
        let world_fn = |_: &Episode| Some((Kinematics::new(&world, 1.0), &XCamera as &dyn Camera));
        let frames_dir = out.join(worldfly_sim::frames_out::FRAMES_DIR);
        let save_frames = frames.then_some(frames_dir.as_path());
        let run = WireRun {
            split: "easy",
            episode_seed: 0,
            policy: "server:scripted",
            policy_seed,
            instructions: "templates",
            out_dir: Some(&out),
            resume,
            progress: None,
            save_frames,
        };
        run_split_remote(&handle, &pool, &model, &run, &s, &eps, &world_fn)?;
        Ok((model, std::fs::read_to_string(out.join("summary.json")).unwrap()))
    })
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn multi_step_episodes_are_reproducible_at_any_concurrency_and_retry_a_full_queue() {
    let planner = Arc::new(Scripted { exhausted: AtomicUsize::new(3), ..Scripted::default() });
    let url = serve(planner.clone()).await;
    let dir = tempfile::tempdir().unwrap();
    let (one, many) = (dir.path().join("one"), dir.path().join("many"));
    let (model, serial) = evaluate(&url, settings(1, None), episodes(6), &one, false).await.unwrap();
    assert_eq!((model.model_id.as_str(), model.denoising_steps), ("scripted", 4), "the server's default steps");
    assert_eq!(planner.exhausted.load(Ordering::SeqCst), 0, "the RESOURCE_EXHAUSTED answers were retried");
    let (_, concurrent) = evaluate(&url, settings(4, None), episodes(6), &many, false).await.unwrap();
    assert_eq!(serial, concurrent, "summary.json must not depend on the order episodes finish in");

    // Forward 3 m, Forward 3 m, Stop: 3 Plans per episode, steps 0..3, each
    // with its fixed seed and always 3 history frames.
    for r in read_records(&many.join("episodes.jsonl")).unwrap() {
        assert_eq!((r.steps, r.ended_by), (3, EndedBy::Stop), "{}", r.id);
        assert_eq!(r.positions, vec![[0.0, 0.0, 10.0], [3.0, 0.0, 10.0], [6.0, 0.0, 10.0]]);
    }
    let calls = planner.calls.lock().unwrap().clone();
    let mut ok_steps: HashMap<String, Vec<u32>> = HashMap::new();
    for (id, step, seed, frames) in &calls[3..] {
        assert_eq!(*seed, plan_seed(11, id, *step as usize), "{id} step {step}");
        assert_eq!(*frames, 3);
        ok_steps.entry(id.clone()).or_default().push(*step);
    }
    assert_eq!(ok_steps.len(), 6);
    assert!(ok_steps.values().all(|s| s.len() == 6), "two runs of steps 0, 1, 2: {ok_steps:?}");

    // With temporal voting the older Forward chunks outvote the first Stop:
    // step 2 executes Forward (weights e^-0.2 + e^-0.4 > 1), step 3 Stop.
    let voted = dir.path().join("voted");
    evaluate(&url, settings(2, Some((4, 0.2))), episodes(2), &voted, true).await.unwrap();
    for r in read_records(&voted.join("episodes.jsonl")).unwrap() {
        assert_eq!((r.steps, r.ended_by), (4, EndedBy::Stop), "{}", r.id);
        assert_eq!(r.positions.last(), Some(&[9.0, 0.0, 10.0]));
        // --save-frames: one FPV cell per Plan (the frames the server was sent).
        let index: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(voted.join("frames").join(format!("{}.json", r.id))).expect("frames index"),
        )
        .unwrap();
        assert_eq!(index["observation_steps"], serde_json::json!([0, 1, 2, 3]), "{}", r.id);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn consensus_samples_every_step_with_its_own_seeds_and_outvotes_an_off_table_draw() {
    let hold = Duration::from_millis(100);
    let planner = Arc::new(Scripted { step_seed_invalid: true, hold, ..Scripted::default() });
    let url = serve(planner.clone()).await;
    let dir = tempfile::tempdir().unwrap();
    // One draw per step: the off-table vector ends every episode at its first step.
    let single = dir.path().join("single");
    let (model, _) = evaluate(&url, settings(2, None), episodes(2), &single, false).await.unwrap();
    assert_eq!(model.consensus, None);
    for r in read_records(&single.join("episodes.jsonl")).unwrap() {
        assert_eq!((r.steps, r.ended_by), (1, EndedBy::InvalidAction), "{}", r.id);
    }
    planner.calls.lock().unwrap().clear();
    planner.most_in_flight.store(0, Ordering::SeqCst);
    // Three draws per step: two valid ones outvote it.
    let three = dir.path().join("three");
    let s = WireSettings { consensus: 3, ..settings(2, None) };
    let (model, summary) = evaluate(&url, s, episodes(2), &three, false).await.unwrap();
    assert_eq!(model.consensus, Some(3));
    assert!(summary.contains("\"consensus\": 3"), "{summary}");
    for r in read_records(&three.join("episodes.jsonl")).unwrap() {
        assert_eq!((r.steps, r.ended_by), (3, EndedBy::Stop), "{}", r.id);
    }
    let calls = planner.calls.lock().unwrap().clone();
    assert_eq!(calls.len(), 2 * 3 * 3, "3 Plans at each of 3 steps of 2 episodes");
    // The samples of a step are in flight together (so a server can batch
    // them): one after another, 2 episode workers would keep at most 2 Plans
    // in flight at a time.
    let most = planner.most_in_flight.load(Ordering::SeqCst);
    assert!(most > 2, "at most {most} Plans were in flight at once");
    for (id, step, _, _) in &calls {
        let mut seeds: Vec<u64> = calls.iter().filter(|c| &c.0 == id && c.1 == *step).map(|c| c.2).collect();
        let base = plan_seed(11, id, *step as usize);
        let mut want: Vec<u64> = (0..3).map(|j| worldfly_sim::consensus::sample_seed(base, j)).collect();
        seeds.sort_unstable();
        want.sort_unstable();
        assert_eq!(seeds, want, "{id} step {step}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_argument_fails_at_once_after_the_finished_episodes_are_written() {
    let planner = Arc::new(Scripted { invalid_at: Some(("easy-00003".into(), 1)), ..Scripted::default() });
    let url = serve(planner.clone()).await;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let err = evaluate(&url, settings(1, None), episodes(6), &out, false).await.unwrap_err();
    match &err {
        WireError::Remote(RemoteError::Failed { code: Code::InvalidArgument, message, .. }) => {
            assert!(message.contains("frames[0].data"), "{message}")
        }
        other => panic!("expected INVALID_ARGUMENT, got {other}"),
    }
    let refused = planner.calls.lock().unwrap().iter().filter(|c| c.0 == "easy-00003" && c.1 == 1).count();
    assert_eq!(refused, 1, "INVALID_ARGUMENT is not retried");
    let ids: Vec<String> = read_records(&out.join("episodes.jsonl")).unwrap().into_iter().map(|r| r.id).collect();
    assert_eq!(ids, ["easy-00000", "easy-00001", "easy-00002"]);
    let s: worldfly_sim::metrics::Summary =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s.episodes, 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_that_stays_away_fails_after_the_retry_limit() {
    // A port nobody listens on (bound, then released).
    let addr = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let pool = ServerPool::new(&[format!("http://{addr}")], None, FAST, Duration::from_secs(5)).unwrap();
    let err = pool.info_all().await.unwrap_err();
    match &err {
        RemoteError::GaveUp { attempts, code, .. } => assert_eq!((*attempts, *code), (6, Code::Unavailable)),
        other => panic!("expected GaveUp, got {other}"),
    }
    assert!(err.to_string().contains("--resume"), "{err}");
}

/// A resumed server run must have been recorded with the same settings,
/// all of them (policy seed and step cap as well as the sampling), or be
/// refused naming each flag with both values; a folder whose episodes have
/// lost their summary is refused too, and a fresh run does not empty one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_resume_refuses_other_settings_and_episodes_without_a_summary() {
    let planner = Arc::new(Scripted::default());
    let url = serve(planner.clone()).await;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    evaluate_run(&url, settings(1, None), episodes(2), &out, false, false, 0).await.unwrap();
    let (before, summary) = (std::fs::read_to_string(out.join("episodes.jsonl")).unwrap(), std::fs::read_to_string(out.join("summary.json")).unwrap());
    assert!(summary.contains("\"policy_seed\": 0") && summary.contains("\"max_steps\": 100"), "{summary}");
    assert!(summary.contains("\"imagination_metrics\": false") && summary.contains("\"instructions\": \"templates\""), "{summary}");
    assert!(!summary.contains("expert_start"), "the benchmark's own start is not written: {summary}");
    let refused = |result: Result<(ModelInfo, String), WireError>| -> String {
        let e = result.unwrap_err().to_string();
        assert_eq!(std::fs::read_to_string(out.join("episodes.jsonl")).unwrap(), before, "{e}");
        e
    };
    let e = refused(evaluate_run(&url, settings(1, None), episodes(4), &out, false, true, 1).await);
    assert!(e.starts_with("--resume: ") && e.contains("--policy-seed 0 (this run: 1)"), "{e}");
    let capped = WireSettings { config: EvalConfig { max_steps: 50, ..EvalConfig::default() }, consensus: 3, ..settings(1, None) };
    let e = refused(evaluate_run(&url, capped, episodes(4), &out, false, true, 0).await);
    assert!(e.contains("--consensus 1 (this run: 3), --max-steps 100 (this run: 50)"), "{e}");
    let oracle = WireSettings { config: EvalConfig { expert_start: true, ..EvalConfig::default() }, ..settings(1, None) };
    let e = refused(evaluate_run(&url, oracle, episodes(4), &out, false, true, 0).await);
    assert!(e.contains("--expert-start false (this run: true)"), "{e}");
    let e = refused(evaluate(&url, settings(1, None), episodes(4), &out, false).await);
    assert!(e.contains("already holds episodes: pass --resume"), "{e}");
    let (_, resumed) = evaluate_run(&url, settings(2, None), episodes(4), &out, false, true, 0).await.unwrap();
    assert!(resumed.contains("\"episodes\": 4"), "{resumed}");
    std::fs::remove_file(out.join("summary.json")).unwrap();
    let before = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let err = evaluate_run(&url, settings(1, None), episodes(4), &out, false, true, 0).await.unwrap_err();
    assert!(err.to_string().contains("summary.json") && err.to_string().contains("the 4 episodes recorded beside it"), "{err}");
    assert_eq!(std::fs::read_to_string(out.join("episodes.jsonl")).unwrap(), before);
}
