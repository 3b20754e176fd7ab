//! `--policy server`: evaluate a split against `worldfly-server` over gRPC,
//! several episodes in flight.
//!
//! Each episode runs on a worker thread with its own [`EpisodeRunner`]
//! (rendering is CPU work, so it belongs on a thread, not on the async
//! runtime) and awaits the server between steps through the runtime's
//! [`Handle`]. The main thread is the only writer of `episodes.jsonl`: it
//! appends and syncs each finished episode as it arrives and rewrites
//! `summary.json` ([`Summary::in_progress`], without the intervals); at the
//! end it recomputes the full summary from the file. Both are independent of
//! the (out of) order episodes finish in.
//!
//! Reproducibility: every Plan carries a fixed seed derived from the run's
//! seeds, the episode id and the step ([`plan_seed`]), so an episode gives the
//! same trajectory whichever worker or server runs it, and whether or not
//! the run was interrupted and resumed.
//!
//! On a fatal error (a server that stays away, an INVALID_ARGUMENT) the
//! workers stop at their next step, the episodes in flight are not recorded
//! (`--resume` redoes them), the finished ones are already on disk, and the
//! error is returned.

use std::collections::HashSet;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;

use image::RgbImage;
use tokio::runtime::Handle;
use worldfly_proto::action::{decode_action, Primitive, ACTION_DIM};
use worldfly_proto::frame::{decode_frame, rgb8_frame};
use worldfly_proto::v1::{InfoResponse, PlanOptions, PlanRequest, PlanResponse};

use crate::consensus;
use crate::episodes::{stream_seed, Episode};
use crate::eval::{
    store_summary, write_summary, Camera, EpisodeRunner, EvalConfig, EvalError, ProgressFn, RecordFile,
    RunInfo,
};
use crate::frames_out::EpisodeFrames;
use crate::imagination::{try_compare, QualityMean};
use crate::metrics::{EpisodeRecord, ModelInfo, RunSettings, Summary};
use crate::policy::{id_hash, ActionChunk, CHUNK_LEN, HISTORY_FRAMES};
use crate::pose::Pose;
use crate::remote::{check_info, check_same_model, RemoteError, Requirements, ServerPool};
use crate::uav::{Kinematics, StepOutcome};
use crate::voting::ActionVoter;

/// Largest side accepted for an imagined frame from the server (the paper's
/// frames are 224 pixels; anything far beyond is a broken server).
const MAX_IMAGINED_SIDE: u32 = 4096;

/// How the server policy plays an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WireSettings {
    pub config: EvalConfig,
    /// Episodes in flight (worker threads).
    pub concurrency: usize,
    /// Base of the per-step sampler seeds ([`plan_seed`]).
    pub seed: u64,
    /// `PlanOptions.denoising_steps`; `None`: the server's default.
    pub denoising_steps: Option<u32>,
    /// Ask for the imagined frames and score them (`--imagination-metrics`).
    pub imagination: bool,
    /// `(cache m, decay alpha)` of temporal action voting; `None`: execute the
    /// first action of each chunk.
    pub voting: Option<(usize, f64)>,
    /// Sampled chunks per step ([`crate::consensus`]); 1: one Plan per step.
    pub consensus: usize,
}

/// The kinematics and camera of an episode's map (`None`: unknown map).
/// `Sync` because the worker threads share it.
pub type SyncWorldFn<'w> = dyn Fn(&Episode) -> Option<(Kinematics<'w>, &'w dyn Camera)> + Sync + 'w;

#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error(transparent)]
    Remote(#[from] RemoteError),
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error("server {server}: episode {episode} step {step}: {problem}")]
    Protocol { server: String, episode: String, step: usize, problem: String },
    #[error("episode {episode}: no map named {map:?}")]
    UnknownMap { episode: String, map: String },
    #[error("--save-frames: {0}")]
    Frames(#[from] crate::frames_out::FramesError),
}

/// The seed of the Plan at `step` of `episode_id`: a splitmix stream of the
/// run's seed, so it is the same for every worker, server and resumption.
pub fn plan_seed(seed: u64, episode_id: &str, step: usize) -> u64 {
    const TAG: u64 = 0x706c_616e; // "plan"
    stream_seed(stream_seed(seed, TAG, id_hash(episode_id)), TAG, step as u64)
}

/// What the simulator's protocol needs from the model.
pub fn requirements(settings: &WireSettings) -> Requirements {
    Requirements {
        history_length: HISTORY_FRAMES as u32,
        chunk_length: CHUNK_LEN as u32,
        future_frames: settings.imagination,
        denoising_steps: settings.denoising_steps,
    }
}

/// Ask every server for Info, refuse incompatible ones, and describe the model.
pub async fn check_servers(pool: &ServerPool, settings: &WireSettings) -> Result<(InfoResponse, ModelInfo), RemoteError> {
    let infos = pool.info_all().await?;
    let need = requirements(settings);
    for (url, info) in &infos {
        check_info(url, info, &need)?;
    }
    check_same_model(&infos)?;
    // The servers agree on everything that shapes a plan (check_same_model),
    // so the first one's Info describes the run's model.
    let info = infos.into_iter().next().map(|(_, i)| i).unwrap_or_default();
    let model = ModelInfo {
        model_id: info.model_id.clone(),
        model_sha256: info.model_sha256.clone(),
        preset: info.preset.clone(),
        variant: info.variant.clone(),
        device: info.device.clone(),
        server_version: info.server_version.clone(),
        denoising_steps: settings.denoising_steps.unwrap_or(info.default_denoising_steps),
        action_noise_scale: crate::remote::action_noise_scale(&info),
        action_voting: settings.voting,
        consensus: (settings.consensus > 1).then_some(settings.consensus),
    };
    Ok((info, model))
}

/// Where to write and what to call the run.
pub struct WireRun<'a> {
    pub split: &'a str,
    /// `--seed` of the episodes, recorded in the summary.
    pub episode_seed: u64,
    /// `server:<model_id>` by convention.
    pub policy: &'a str,
    /// `--policy-seed` (recorded: [`WireSettings::seed`] is derived from it).
    pub policy_seed: u64,
    /// Where the instructions came from ([`RunSettings::instructions`]).
    pub instructions: &'a str,
    pub out_dir: Option<&'a Path>,
    pub resume: bool,
    pub progress: Option<&'a ProgressFn<'a>>,
    /// `--save-frames`: write each finished episode's frame sheets here
    /// ([`crate::frames_out`]) before its record.
    pub save_frames: Option<&'a Path>,
}

/// Evaluate `episodes` against the pool. Returns the summary over every
/// recorded episode (with `resume`, the earlier ones too).
#[allow(clippy::too_many_arguments)]
pub fn run_split_remote(
    rt: &Handle,
    pool: &ServerPool,
    model: &ModelInfo,
    run: &WireRun<'_>,
    settings: &WireSettings,
    episodes: &[Episode],
    world: &SyncWorldFn<'_>,
) -> Result<Summary, WireError> {
    let radius = settings.config.success_radius;
    let recorded = RunSettings {
        max_steps: Some(settings.config.max_steps),
        policy_seed: Some(run.policy_seed),
        imagination_metrics: Some(settings.imagination),
        instructions: Some(run.instructions.to_string()),
        expert_start: settings.config.expert_start,
    };
    let info = RunInfo {
        split: run.split,
        policy: run.policy,
        episode_seed: run.episode_seed,
        success_radius: radius,
        model: Some(model),
        settings: &recorded,
    };
    let (mut file, mut records) = match run.out_dir {
        Some(dir) => {
            let (f, r) = RecordFile::open(dir, run.resume, &info, episodes)?;
            (Some(f), r)
        }
        None => (None, Vec::new()),
    };
    let done: HashSet<String> = records.iter().map(|r| r.id.clone()).collect();
    let todo: Vec<&Episode> = episodes.iter().filter(|e| !done.contains(&e.id)).collect();
    // Unknown maps are a setup error: refuse before the first Plan.
    for e in &todo {
        if world(e).is_none() {
            return Err(WireError::UnknownMap { episode: e.id.clone(), map: e.map.clone() });
        }
    }
    // After each episode: the cheap in-progress summary from the records in
    // memory (the same as the file's); at the end: the full one of the file.
    let summarise = |records: &[EpisodeRecord]| -> Result<Summary, WireError> {
        Ok(match run.out_dir {
            Some(dir) => write_summary(dir, &info)?,
            None => info.summary(records),
        })
    };
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let mut failure: Option<WireError> = None;
    let total = episodes.len();
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel::<Result<Option<EpisodeRecord>, WireError>>();
        for _ in 0..settings.concurrency.clamp(1, todo.len().max(1)) {
            let tx = tx.clone();
            let (todo, next, abort) = (&todo, &next, &abort);
            scope.spawn(move || loop {
                if abort.load(Ordering::Relaxed) {
                    break;
                }
                let Some(episode) = todo.get(next.fetch_add(1, Ordering::Relaxed)) else { break };
                let result = match world(episode) {
                    Some((kin, camera)) => play_episode(rt, pool, settings, run.save_frames, episode, kin, camera, abort),
                    None => Err(WireError::UnknownMap { episode: episode.id.clone(), map: episode.map.clone() }),
                };
                let failed = result.is_err();
                if tx.send(result).is_err() || failed {
                    break;
                }
            });
        }
        drop(tx);
        for message in rx {
            let record = match message {
                Ok(Some(r)) => r,
                Ok(None) => continue,
                Err(e) => {
                    abort.store(true, Ordering::Relaxed);
                    failure.get_or_insert(e);
                    continue;
                }
            };
            let written = match file.as_mut() {
                Some(f) => f.append(&record).map_err(WireError::from),
                None => Ok(()),
            };
            if let Err(e) = written {
                abort.store(true, Ordering::Relaxed);
                failure.get_or_insert(e);
                continue;
            }
            records.push(record);
            if let Some(p) = run.progress {
                if let Some(last) = records.last() {
                    p(records.len(), total, last);
                }
            }
            if let Some(dir) = run.out_dir {
                if let Err(e) = store_summary(dir, &info.summary_in_progress(&records)).map_err(WireError::from) {
                    abort.store(true, Ordering::Relaxed);
                    failure.get_or_insert(e);
                }
            }
        }
    });
    // The summary of what was finished is on disk before any error is reported.
    let summary = summarise(&records)?;
    match failure {
        Some(e) => Err(e),
        None => Ok(summary),
    }
}

/// One episode, step by step against the server. `Ok(None)`: abandoned
/// because another worker failed.
#[allow(clippy::too_many_arguments)]
fn play_episode(
    rt: &Handle,
    pool: &ServerPool,
    settings: &WireSettings,
    save_frames: Option<&Path>,
    episode: &Episode,
    kin: Kinematics<'_>,
    camera: &dyn Camera,
    abort: &AtomicBool,
) -> Result<Option<EpisodeRecord>, WireError> {
    let mut runner = EpisodeRunner::new(episode, kin, Some(camera), settings.config);
    let mut voter = settings.voting.map(|(m, alpha)| ActionVoter::new(m, alpha));
    let mut lease = pool.lease();
    let mut scores: Vec<(f64, f64)> = Vec::new();
    let mut sheets = save_frames.map(|_| EpisodeFrames::new(episode.id.clone()));
    while runner.ended_by().is_none() {
        if abort.load(Ordering::Relaxed) {
            return Ok(None);
        }
        let step = runner.steps();
        let history = runner.frames();
        if let (Some(sheets), Some(newest)) = (sheets.as_mut(), history.last()) {
            sheets.push_observation(step, newest);
        }
        let step_seed = plan_seed(settings.seed, &episode.id, step);
        // One request per consensus sample, differing only in the sampler
        // seed, all in flight at once so that the server batches them.
        let frames: Vec<_> = history.iter().map(|f| rgb8_frame(f)).collect();
        // Always sent: read by models trained with odometry_conditioning, ignored by the others.
        let odometry = Some(runner.odometry().to_wire());
        let requests: Vec<PlanRequest> = (0..settings.consensus.max(1))
            .map(|j| PlanRequest {
                instruction: episode.instruction.clone(),
                frames: frames.clone(),
                options: Some(PlanOptions {
                    denoising_steps: settings.denoising_steps,
                    return_future_frames: settings.imagination,
                    seed: Some(consensus::sample_seed(step_seed, j)),
                }),
                episode_id: episode.id.clone(),
                step: u32::try_from(step).unwrap_or(u32::MAX),
                odometry,
            })
            .collect();
        let responses = rt.block_on(pool.plan_all(&mut lease, &requests))?;
        let protocol = |problem: String| WireError::Protocol { server: lease.url().to_string(), episode: episode.id.clone(), step, problem };
        let mut samples = Vec::with_capacity(responses.len());
        for response in responses {
            let vectors = chunk_vectors(&response, CHUNK_LEN).map_err(protocol)?;
            samples.push((response, vectors));
        }
        let firsts: Vec<&[f32]> = samples.iter().map(|(_, v)| v[0].as_slice()).collect();
        let (response, vectors) = samples.swap_remove(consensus::choose(&firsts));
        if settings.imagination {
            let (imagined, real) = imagination_step(&response, &vectors, runner.pose(), kin, camera, &mut scores).map_err(protocol)?;
            if let Some(sheets) = sheets.as_mut() {
                sheets.push_imagined(step, &imagined, &real);
            }
        }
        let chunk = match voter.as_mut() {
            // No valid vote at all: an empty chunk, which ends as invalid_action.
            Some(v) => ActionChunk::Primitives(v.vote_vectors(&vectors).into_iter().collect()),
            None => ActionChunk::Vectors(vectors),
        };
        runner.apply(&chunk);
    }
    let mut record = runner.record();
    if settings.imagination {
        record.imagination = Some(QualityMean::of(&scores));
    }
    if let (Some(sheets), Some(dir)) = (sheets, save_frames) {
        sheets.write(dir)?;
    }
    Ok(Some(record))
}

/// The response's action vectors, checked against the protocol.
fn chunk_vectors(response: &PlanResponse, chunk: usize) -> Result<Vec<[f32; ACTION_DIM]>, String> {
    if response.actions.len() != chunk {
        return Err(format!("PlanResponse.actions has {} entries, expected the chunk length {chunk}", response.actions.len()));
    }
    response
        .actions
        .iter()
        .enumerate()
        .map(|(k, a)| {
            <[f32; ACTION_DIM]>::try_from(a.vector.as_slice()).map_err(|_| {
                format!("PlanResponse.actions[{k}].vector has {} components, expected {ACTION_DIM}", a.vector.len())
            })
        })
        .collect()
}

/// Score the imagined frames of one step: frame k (1-based) against the frame
/// rendered after executing the predicted actions 1..k from `pose` (a
/// counterfactual rollout with the episode's kinematics and camera that does
/// not touch the episode). The rollout stops at a predicted Stop, an invalid
/// vector or a collision: there is no real frame to compare beyond. Returns
/// every imagined frame and the rendered ones (as many as were compared).
fn imagination_step(
    response: &PlanResponse,
    vectors: &[[f32; ACTION_DIM]],
    mut pose: Pose,
    kin: Kinematics<'_>,
    camera: &dyn Camera,
    scores: &mut Vec<(f64, f64)>,
) -> Result<(Vec<RgbImage>, Vec<RgbImage>), String> {
    if response.future_frames.len() != vectors.len() {
        return Err(format!(
            "PlanResponse.future_frames has {} frames, expected {} (return_future_frames was set)",
            response.future_frames.len(),
            vectors.len()
        ));
    }
    let imagined: Vec<RgbImage> = response
        .future_frames
        .iter()
        .enumerate()
        .map(|(k, f)| decode_frame(f, &format!("PlanResponse.future_frames[{k}]"), MAX_IMAGINED_SIDE).map_err(|e| e.to_string()))
        .collect::<Result<_, _>>()?;
    let mut rendered = Vec::with_capacity(imagined.len());
    for (k, (v, frame)) in vectors.iter().zip(&imagined).enumerate() {
        let d = decode_action(v);
        if !d.valid || d.primitive == Primitive::Stop {
            break;
        }
        let StepOutcome::Moved(next) = kin.step(pose, d.primitive) else { break };
        let real = camera.render(&next);
        let score = try_compare(frame, &real).map_err(|e| format!("PlanResponse.future_frames[{k}]: {e}"))?;
        scores.push(score);
        rendered.push(real);
        pose = next;
    }
    Ok((imagined, rendered))
}

#[cfg(test)]
mod tests {
    use super::*;
    use worldfly_proto::v1::{Action, Frame};

    #[test]
    fn plan_seeds_are_fixed_and_distinct() {
        assert_eq!(plan_seed(0, "easy-0001", 3), plan_seed(0, "easy-0001", 3));
        let all: HashSet<u64> = ["easy-0000", "easy-0001"]
            .iter()
            .flat_map(|id| (0..50).flat_map(move |s| [plan_seed(0, id, s), plan_seed(1, id, s)]))
            .collect();
        assert_eq!(all.len(), 200);
    }

    fn response(vectors: &[Vec<f32>]) -> PlanResponse {
        PlanResponse {
            actions: vectors.iter().map(|v| Action { vector: v.clone(), primitive: 0, valid: true }).collect(),
            ..PlanResponse::default()
        }
    }

    #[test]
    fn chunks_of_the_wrong_shape_name_the_field() {
        let v = Primitive::Forward3m.centred_vector().to_vec();
        assert_eq!(chunk_vectors(&response(&vec![v.clone(); 4]), 4).unwrap().len(), 4);
        let e = chunk_vectors(&response(&vec![v.clone(); 3]), 4).unwrap_err();
        assert!(e.contains("PlanResponse.actions has 3"), "{e}");
        let e = chunk_vectors(&response(&[v.clone(), v.clone(), vec![1.0; 7], v]), 4).unwrap_err();
        assert!(e.contains("actions[2].vector has 7"), "{e}");
    }

    const XCAMERA: crate::uav::testworld::XCamera = crate::uav::testworld::XCamera { width: 16, height: 16 };

    #[test]
    fn imagination_compares_along_the_predicted_rollout_and_stops_at_stop() {
        let world = crate::uav::testworld::Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let start = Pose::new([0.0, 0.0, 10.0], 0.0);
        let fwd = Primitive::Forward3m.centred_vector();
        let stop = Primitive::Stop.centred_vector();
        // Imagined frames: exactly what the camera renders at x = 3, then a
        // wrong one at x = 6 (rendered 6, imagined 200), then beyond a Stop.
        let frames: Vec<Frame> =
            [3u8, 200, 9, 12].iter().map(|&x| rgb8_frame(&RgbImage::from_pixel(16, 16, image::Rgb([x, 0, 0])))).collect();
        let vectors = vec![fwd, fwd, stop, fwd];
        let resp = PlanResponse { future_frames: frames, ..response(&vectors.iter().map(|v| v.to_vec()).collect::<Vec<_>>()) };
        let mut scores = Vec::new();
        let (imagined, real) = imagination_step(&resp, &vectors, start, kin, &XCAMERA, &mut scores).unwrap();
        assert_eq!(scores.len(), 2, "the rollout stops at the predicted Stop");
        assert_eq!((imagined.len(), real.len()), (4, 2));
        assert_eq!(real[1].get_pixel(0, 0)[0], 6);
        assert_eq!(scores[0].0, crate::imagination::PSNR_CAP_DB);
        assert!(scores[1].0 < 20.0, "{:?}", scores[1]);
        let short = PlanResponse { future_frames: vec![], ..resp };
        assert!(imagination_step(&short, &vectors, start, kin, &XCAMERA, &mut scores).unwrap_err().contains("future_frames has 0"));
    }
}
