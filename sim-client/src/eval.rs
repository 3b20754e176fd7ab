//! The evaluation loop (paper protocol) and its result files.
//!
//! Per episode: start at the episode's start pose; render the first-person frame;
//! give the policy the instruction and the last 3 frames (the first repeated at
//! the start); execute the FIRST action of the returned chunk; end on Stop, on an
//! unmatched vector (`invalid_action`, executed as Stop), on a collision, or at
//! the step cap (100); score with [`crate::metrics`].
//!
//! [`EpisodeRunner`] is the loop turned inside out (observe, then apply a chunk),
//! so an async caller (the gRPC client of issue 7) can await the server between
//! steps without a blocking trait; [`run_episode`] drives it with a [`Policy`].
//!
//! Files: every finished episode is appended to `DIR/episodes.jsonl` and flushed
//! at once; `DIR/summary.json` is recomputed from that file after each episode,
//! so a run killed at any moment loses at most the episode in flight, and
//! `--resume` skips ids already recorded.

use std::collections::{HashMap, HashSet, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;
use worldfly_proto::action::{decode_action, Primitive};
use worldfly_proto::Odometry;

use crate::episodes::Episode;
use crate::metrics::{EndedBy, EpisodeRecord, ModelInfo, Summary, DEFAULT_SUCCESS_RADIUS};
use crate::policy::{ActionChunk, Observation, Policy, PolicyError, HISTORY_FRAMES};
use crate::pose::Pose;
use crate::uav::{Kinematics, StepOutcome};

/// Paper: at most 100 steps per episode.
pub const DEFAULT_MAX_STEPS: usize = 100;

/// Renders the first-person frame at a pose (one per map).
pub trait Camera: Sync {
    fn render(&self, pose: &Pose) -> RgbImage;
}

/// Protocol knobs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalConfig {
    pub max_steps: usize,
    pub success_radius: f64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { max_steps: DEFAULT_MAX_STEPS, success_radius: DEFAULT_SUCCESS_RADIUS }
    }
}

/// One episode in progress.
pub struct EpisodeRunner<'a> {
    pub episode: &'a Episode,
    kin: Kinematics<'a>,
    camera: Option<&'a dyn Camera>,
    config: EvalConfig,
    pose: Pose,
    positions: Vec<[f64; 3]>,
    yaws: Vec<f64>,
    frames: VecDeque<Arc<RgbImage>>,
    steps: usize,
    ended_by: Option<EndedBy>,
}

impl<'a> EpisodeRunner<'a> {
    /// Start the episode. With a camera, the first frame is rendered now and
    /// repeated to fill the history.
    pub fn new(episode: &'a Episode, kin: Kinematics<'a>, camera: Option<&'a dyn Camera>, config: EvalConfig) -> Self {
        let pose = episode.start;
        let mut r = EpisodeRunner {
            episode,
            kin,
            camera,
            config,
            pose,
            positions: vec![pose.position],
            yaws: vec![pose.yaw],
            frames: VecDeque::with_capacity(HISTORY_FRAMES),
            steps: 0,
            ended_by: None,
        };
        if let Some(cam) = camera {
            let f = Arc::new(cam.render(&pose));
            for _ in 0..HISTORY_FRAMES {
                r.frames.push_back(f.clone());
            }
        }
        r
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }
    pub fn steps(&self) -> usize {
        self.steps
    }
    /// `Some` once the episode is over.
    pub fn ended_by(&self) -> Option<EndedBy> {
        self.ended_by
    }
    /// The history frames, oldest first (empty without a camera).
    pub fn frames(&self) -> Vec<Arc<RgbImage>> {
        self.frames.iter().cloned().collect()
    }
    /// Visited positions and yaws so far (collision-free ones).
    pub fn positions(&self) -> &[[f64; 3]] {
        &self.positions
    }
    pub fn yaws(&self) -> &[f64] {
        &self.yaws
    }
    /// Distance flown and yaw turned so far, over the same pose track the
    /// trainer reads from an episode's `pos` / `yaw`.
    pub fn odometry(&self) -> Odometry {
        Odometry::from_poses(&self.positions, &self.yaws)
    }

    /// Execute the first action of `chunk`. Returns the end reason once the
    /// episode is over (and keeps returning it).
    pub fn apply(&mut self, chunk: &ActionChunk) -> Option<EndedBy> {
        if self.ended_by.is_some() {
            return self.ended_by;
        }
        let first = match chunk {
            ActionChunk::Primitives(v) => v.first().copied(),
            ActionChunk::Vectors(v) => v.first().and_then(|x| {
                let d = decode_action(x);
                d.valid.then_some(d.primitive)
            }),
        };
        self.steps += 1;
        let Some(action) = first else {
            self.ended_by = Some(EndedBy::InvalidAction);
            return self.ended_by;
        };
        match self.kin.step(self.pose, action) {
            StepOutcome::Stopped => self.ended_by = Some(EndedBy::Stop),
            StepOutcome::Collided => self.ended_by = Some(EndedBy::Collision),
            StepOutcome::Moved(next) => {
                self.pose = next;
                self.positions.push(next.position);
                self.yaws.push(next.yaw);
                if let Some(cam) = self.camera {
                    if self.frames.len() == HISTORY_FRAMES {
                        self.frames.pop_front();
                    }
                    self.frames.push_back(Arc::new(cam.render(&next)));
                }
                if self.steps >= self.config.max_steps {
                    self.ended_by = Some(EndedBy::MaxSteps);
                }
            }
        }
        debug_assert!(action != Primitive::Stop || self.ended_by == Some(EndedBy::Stop));
        self.ended_by
    }

    /// Score the finished (or abandoned) episode.
    pub fn record(&self) -> EpisodeRecord {
        let reference: Vec<[f64; 3]> = self.episode.expert_poses().iter().map(|p| p.position).collect();
        EpisodeRecord::score(
            self.episode.id.clone(),
            self.positions.clone(),
            self.episode.goal,
            self.episode.expert_length,
            self.ended_by.unwrap_or(EndedBy::MaxSteps),
            self.steps,
            self.config.success_radius,
        )
        .with_ndtw(&reference, self.config.success_radius)
        .with_yaws(self.yaws.clone())
    }
}

/// Run one episode with a policy.
pub fn run_episode(
    policy: &mut dyn Policy,
    episode: &Episode,
    kin: Kinematics<'_>,
    camera: Option<&dyn Camera>,
    config: EvalConfig,
) -> Result<EpisodeRecord, PolicyError> {
    policy.reset(episode)?;
    let camera = if policy.needs_frames() { camera } else { None };
    let mut runner = EpisodeRunner::new(episode, kin, camera, config);
    while runner.ended_by().is_none() {
        let frames = runner.frames();
        let obs = Observation { episode, instruction: &episode.instruction, frames: &frames, step: runner.steps(), pose: runner.pose() };
        let chunk = policy.act(&obs)?;
        runner.apply(&chunk);
    }
    Ok(runner.record())
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path} line {line}: {source}")]
    Parse { path: PathBuf, line: usize, source: serde_json::Error },
    #[error("episode {episode}: no map named {map:?}")]
    UnknownMap { episode: String, map: String },
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{path}: episode {id} was recorded with {field} {recorded}, this split's is {split}: the run used another --seed; resume with the run's --seed or use another --out")]
    OtherEpisodes { path: PathBuf, id: String, field: &'static str, recorded: String, split: String },
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> EvalError + '_ {
    move |source| EvalError::Io { path: path.to_path_buf(), source }
}

/// Read every record of an `episodes.jsonl` (a missing file is empty). A torn
/// last line (a run killed mid-write) is ignored; any other bad line is an error.
pub fn read_records(path: &Path) -> Result<Vec<EpisodeRecord>, EvalError> {
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path)(e)),
    };
    let lines: Vec<String> = BufReader::new(file).lines().collect::<Result<_, _>>().map_err(io(path))?;
    let mut out = Vec::new();
    let n = lines.len();
    for (k, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<EpisodeRecord>(line) {
            Ok(r) => out.push(r),
            Err(_) if k + 1 == n => break,
            Err(source) => return Err(EvalError::Parse { path: path.to_path_buf(), line: k + 1, source }),
        }
    }
    Ok(out)
}

/// Progress callback: (episodes recorded, episodes in the split, the new record).
pub type ProgressFn<'a> = dyn Fn(usize, usize, &EpisodeRecord) + Sync + 'a;
/// The kinematics and (optional) camera of an episode's map; `None` for an unknown map.
pub type WorldFn<'w> = dyn Fn(&Episode) -> Option<(Kinematics<'w>, Option<&'w dyn Camera>)> + 'w;

/// Where and how to evaluate a split.
pub struct EvalRun<'a> {
    pub split: &'a str,
    /// `--seed` of `episodes`, recorded in the summary.
    pub episode_seed: u64,
    pub config: EvalConfig,
    pub out_dir: Option<&'a Path>,
    pub resume: bool,
    /// Called after each episode with (done, total, record).
    pub progress: Option<&'a ProgressFn<'a>>,
}

/// Evaluate `episodes` with `policy`. `world(episode)` gives the kinematics and
/// camera of the episode's map. Returns the summary over every recorded episode
/// (with `--resume`, the earlier ones too).
pub fn run_split<'w>(
    run: &EvalRun<'_>,
    policy: &mut dyn Policy,
    episodes: &[Episode],
    world: &WorldFn<'w>,
) -> Result<Summary, EvalError> {
    let (mut file, mut records) = match run.out_dir {
        Some(dir) => {
            let (f, r) = RecordFile::open(dir, run.resume)?;
            check_resumable_records(&f.path, &r, episodes)?;
            (Some(f), r)
        }
        None => (None, Vec::new()),
    };
    let done: HashSet<String> = records.iter().map(|r| r.id.clone()).collect();
    let total = episodes.len();
    let name = policy.name().to_string();
    let info = RunInfo { split: run.split, policy: &name, episode_seed: run.episode_seed, success_radius: run.config.success_radius, model: None };
    for episode in episodes {
        if done.contains(&episode.id) {
            continue;
        }
        let (kin, camera) =
            world(episode).ok_or_else(|| EvalError::UnknownMap { episode: episode.id.clone(), map: episode.map.clone() })?;
        let record = run_episode(policy, episode, kin, camera, run.config)?;
        if let Some(f) = file.as_mut() {
            f.append(&record)?;
        }
        records.push(record);
        if let Some(p) = run.progress {
            if let Some(last) = records.last() {
                p(records.len(), total, last);
            }
        }
        if let Some(dir) = run.out_dir {
            store_summary(dir, &info.summary_in_progress(&records))?;
        }
    }
    match run.out_dir {
        Some(dir) => write_summary(dir, &info),
        None => Ok(info.summary(&records)),
    }
}

/// Refuse to resume `records` (read from `path`) over `episodes` when an id
/// names another episode there: a run made with another `--seed` has the
/// same ids for other routes, and mixing them would go unnoticed.
pub fn check_resumable_records(path: &Path, records: &[EpisodeRecord], episodes: &[Episode]) -> Result<(), EvalError> {
    let by_id: HashMap<&str, &Episode> = episodes.iter().map(|e| (e.id.as_str(), e)).collect();
    for r in records {
        let Some(e) = by_id.get(r.id.as_str()) else { continue };
        if let Some(d) = r.episode_difference(e.goal, e.expert_length) {
            return Err(EvalError::OtherEpisodes { path: path.to_path_buf(), id: r.id.clone(), field: d.field, recorded: d.recorded, split: d.other });
        }
    }
    Ok(())
}

/// `DIR/episodes.jsonl` open for appending: one line per finished episode,
/// flushed and synced at once so a kill loses at most the episodes in flight.
pub struct RecordFile {
    path: PathBuf,
    file: File,
}

impl RecordFile {
    /// Create `dir` and its `episodes.jsonl`. With `resume` the records already
    /// there are kept (and returned) and a torn last line is dropped;
    /// otherwise the file starts empty.
    pub fn open(dir: &Path, resume: bool) -> Result<(RecordFile, Vec<EpisodeRecord>), EvalError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join("episodes.jsonl");
        let mut records = Vec::new();
        if resume {
            records = read_records(&path)?;
            // Rewrite without a torn tail, so appends start on a clean line.
            let mut f = File::create(&path).map_err(io(&path))?;
            for r in &records {
                let line = serde_json::to_string(r).map_err(|e| EvalError::Parse { path: path.clone(), line: 0, source: e })?;
                writeln!(f, "{line}").map_err(io(&path))?;
            }
            f.sync_data().map_err(io(&path))?;
        } else {
            File::create(&path).map_err(io(&path))?;
        }
        let file = OpenOptions::new().append(true).open(&path).map_err(io(&path))?;
        Ok((RecordFile { path, file }, records))
    }

    /// Append one record as a line, flushed and synced before returning.
    pub fn append(&mut self, record: &EpisodeRecord) -> Result<(), EvalError> {
        let path = &self.path;
        let line = serde_json::to_string(record).map_err(|e| EvalError::Parse { path: path.clone(), line: 0, source: e })?;
        writeln!(self.file, "{line}").map_err(io(path))?;
        self.file.flush().map_err(io(path))?;
        self.file.sync_data().map_err(io(path))
    }
}

/// What `summary.json` says about a run besides its episodes.
#[derive(Debug, Clone, Copy)]
pub struct RunInfo<'a> {
    pub split: &'a str,
    pub policy: &'a str,
    /// `--seed` of the episode set.
    pub episode_seed: u64,
    pub success_radius: f64,
    /// The served model, for `server:` policies.
    pub model: Option<&'a ModelInfo>,
}

impl RunInfo<'_> {
    /// The finished run's summary of `records`, intervals included.
    pub fn summary(&self, records: &[EpisodeRecord]) -> Summary {
        self.label(Summary::from_records(self.split, self.policy, self.success_radius, records))
    }

    /// The summary rewritten after each episode ([`Summary::in_progress`]).
    pub fn summary_in_progress(&self, records: &[EpisodeRecord]) -> Summary {
        self.label(Summary::in_progress(self.split, self.policy, self.success_radius, records))
    }

    fn label(&self, summary: Summary) -> Summary {
        Summary { episode_seed: self.episode_seed, model: self.model.cloned(), ..summary }
    }
}

/// Recompute `DIR/summary.json` from `DIR/episodes.jsonl`: the finished
/// run's summary, intervals included.
pub fn write_summary(dir: &Path, info: &RunInfo<'_>) -> Result<Summary, EvalError> {
    let records = read_records(&dir.join("episodes.jsonl"))?;
    let summary = info.summary(&records);
    store_summary(dir, &summary)?;
    Ok(summary)
}

/// Write `summary` as `DIR/summary.json`, atomically (temp file, then
/// rename), so a reader never sees half a file. The evaluation loops store
/// a [`Summary::in_progress`] after every episode and the full summary of
/// the file at the end.
pub fn store_summary(dir: &Path, summary: &Summary) -> Result<(), EvalError> {
    let path = dir.join("summary.json");
    let text = serde_json::to_string_pretty(summary).map_err(|e| EvalError::Parse { path: path.clone(), line: 0, source: e })?;
    let tmp = dir.join("summary.json.tmp");
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &path).map_err(io(&path))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::Split;
    use crate::policy::{ExpertPolicy, RandomPolicy};
    use crate::uav::testworld::Boxes;

    fn episode(actions: Vec<Primitive>, goal: [f64; 3]) -> Episode {
        Episode {
            id: "easy-0000".into(),
            split: Split::Easy,
            map: "test".into(),
            intersection: 0,
            candidate: 0,
            start: Pose::new([0.0, 0.0, 10.0], 0.0),
            goal,
            instruction: "Fly east and stop.".into(),
            instruction_phrases: vec![],
            expert_length: 18.0,
            expert_actions: actions,
        }
    }

    struct Scripted(Vec<ActionChunk>, usize);
    impl Policy for Scripted {
        fn name(&self) -> &str {
            "scripted"
        }
        fn reset(&mut self, _: &Episode) -> Result<(), PolicyError> {
            self.1 = 0;
            Ok(())
        }
        fn act(&mut self, _: &Observation<'_>) -> Result<ActionChunk, PolicyError> {
            self.1 += 1;
            Ok(self.0[(self.1 - 1).min(self.0.len() - 1)].clone())
        }
    }

    #[test]
    fn expert_replay_succeeds_with_spl_one() {
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let ep = episode(vec![Primitive::Forward9m, Primitive::Forward9m, Primitive::Stop], [18.0, 0.0, 10.0]);
        let r = run_episode(&mut ExpertPolicy::default(), &ep, kin, None, EvalConfig::default()).unwrap();
        assert!(r.success);
        assert_eq!(r.spl, 1.0);
        assert_eq!(r.steps, 3);
        assert_eq!(r.ended_by, EndedBy::Stop);
        assert_eq!(r.positions.len(), 3);
    }

    /// The odometry sent to the server while replaying the expert equals
    /// what the trainer computes from the exported record's `pos` / `yaw`
    /// at every step: training and closed loop read progress alike.
    #[test]
    fn closed_loop_odometry_matches_the_exported_expert_poses() {
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        use Primitive::*;
        let ep = episode(vec![Forward9m, TurnLeft30, TurnLeft30, Up3m, Forward6m, TurnRight30, Left3m, Stop], [30.0, 20.0, 13.0]);
        let record = crate::datagen::OpenFlyEpisode::from_episode(&ep);
        let mut runner = EpisodeRunner::new(&ep, kin, None, EvalConfig::default());
        for (t, &action) in ep.expert_actions.iter().enumerate() {
            let want = Odometry::from_poses(&record.pos[..=t], &record.yaw[..=t]);
            assert_eq!(runner.odometry(), want, "step {t}");
            runner.apply(&ActionChunk::Primitives(vec![action]));
        }
        let last = runner.odometry();
        assert!((last.distance_m - (9.0 + 3.0 + 6.0 + 3.0)).abs() < 1e-4, "{last:?}");
        assert!((last.turned_deg - 90.0).abs() < 1e-3, "{last:?}");
    }

    #[test]
    fn a_collision_ends_the_episode_at_the_last_safe_position() {
        let world = Boxes(vec![[14.0, -20.0, 16.0, 20.0, 50.0]]);
        let kin = Kinematics::new(&world, 1.0);
        let ep = episode(vec![Primitive::Stop], [30.0, 0.0, 10.0]);
        let mut p = Scripted(vec![ActionChunk::Primitives(vec![Primitive::Forward9m])], 0);
        let r = run_episode(&mut p, &ep, kin, None, EvalConfig::default()).unwrap();
        assert_eq!(r.ended_by, EndedBy::Collision);
        assert_eq!(r.steps, 2);
        assert_eq!(r.positions.last(), Some(&[9.0, 0.0, 10.0]));
        assert!(!r.success);
    }

    #[test]
    fn only_the_first_action_is_executed_and_invalid_vectors_end() {
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let ep = episode(vec![Primitive::Stop], [3.0, 0.0, 10.0]);
        let fwd = Primitive::Forward3m.centred_vector();
        let left = Primitive::TurnLeft30.vector();
        let mut p = Scripted(vec![ActionChunk::Vectors(vec![fwd, left, left, left]), ActionChunk::Vectors(vec![[0.0; 8]])], 0);
        let r = run_episode(&mut p, &ep, kin, None, EvalConfig::default()).unwrap();
        assert_eq!(r.positions, vec![[0.0, 0.0, 10.0], [3.0, 0.0, 10.0]]);
        assert_eq!(r.ended_by, EndedBy::InvalidAction);
        assert!(r.success, "an invalid vector executes Stop, here inside the radius");
        let mut empty = Scripted(vec![ActionChunk::Primitives(vec![])], 0);
        let r = run_episode(&mut empty, &ep, kin, None, EvalConfig::default()).unwrap();
        assert_eq!((r.ended_by, r.steps), (EndedBy::InvalidAction, 1));
    }

    #[test]
    fn the_step_cap_ends_the_episode() {
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let ep = episode(vec![Primitive::Stop], [300.0, 0.0, 10.0]);
        let mut p = Scripted(vec![ActionChunk::Primitives(vec![Primitive::TurnLeft30])], 0);
        let r = run_episode(&mut p, &ep, kin, None, EvalConfig { max_steps: 7, ..EvalConfig::default() }).unwrap();
        assert_eq!((r.ended_by, r.steps), (EndedBy::MaxSteps, 7));
    }

    const XCAMERA: crate::uav::testworld::XCamera = crate::uav::testworld::XCamera { width: 2, height: 2 };

    #[test]
    fn the_history_repeats_the_first_frame_then_slides() {
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let ep = episode(vec![Primitive::Stop], [300.0, 0.0, 10.0]);
        let mut r = EpisodeRunner::new(&ep, kin, Some(&XCAMERA), EvalConfig::default());
        let xs = |r: &EpisodeRunner<'_>| r.frames().iter().map(|f| f.get_pixel(0, 0)[0]).collect::<Vec<u8>>();
        assert_eq!(xs(&r), vec![0, 0, 0]);
        r.apply(&ActionChunk::Primitives(vec![Primitive::Forward3m]));
        assert_eq!(xs(&r), vec![0, 0, 3]);
        r.apply(&ActionChunk::Primitives(vec![Primitive::Forward6m]));
        r.apply(&ActionChunk::Primitives(vec![Primitive::Forward9m]));
        assert_eq!(xs(&r), vec![3, 9, 18], "oldest first, last three");
        assert_eq!(r.steps(), 3);
    }

    #[test]
    fn random_is_reproducible_per_episode() {
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let ep = episode(vec![Primitive::Stop], [300.0, 0.0, 10.0]);
        let a = run_episode(&mut RandomPolicy::new(5), &ep, kin, None, EvalConfig::default()).unwrap();
        let b = run_episode(&mut RandomPolicy::new(5), &ep, kin, None, EvalConfig::default()).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn files_are_written_and_resume_skips_recorded_episodes() {
        let dir = tempfile::tempdir().unwrap();
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let mut eps = Vec::new();
        for k in 0..4 {
            let mut e = episode(vec![Primitive::Forward9m, Primitive::Forward9m, Primitive::Stop], [18.0, 0.0, 10.0]);
            e.id = format!("easy-{k:04}");
            eps.push(e);
        }
        let lookup = |_: &Episode| Some((kin, None));
        let run = EvalRun { split: "easy", episode_seed: 0, config: EvalConfig::default(), out_dir: Some(dir.path()), resume: false, progress: None };
        let full = run_split(&run, &mut ExpertPolicy::default(), &eps, &lookup).unwrap();
        assert_eq!(full.episodes, 4);
        assert_eq!(full.sr, 1.0);
        // Simulate a run killed after two episodes and a torn third line.
        let path = dir.path().join("episodes.jsonl");
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        std::fs::write(&path, format!("{}\n{}\n{}", lines[0], lines[1], &lines[2][..10])).unwrap();
        let resumed = EvalRun { resume: true, ..run };
        let again = run_split(&resumed, &mut ExpertPolicy::default(), &eps, &lookup).unwrap();
        assert_eq!(again, full);
        assert_eq!(read_records(&path).unwrap().len(), 4);
        let on_disk: Summary = serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
        assert_eq!(on_disk, full);
        // Resuming with other episodes under the same ids (another --seed) is
        // refused, naming the episode and the field, and nothing is lost.
        let before = std::fs::read_to_string(&path).unwrap();
        let mut other = eps.clone();
        other[2].goal = [18.0, 9.0, 10.0];
        let err = run_split(&resumed, &mut ExpertPolicy::default(), &other, &lookup).unwrap_err();
        assert!(matches!(err, EvalError::OtherEpisodes { ref id, field: "goal", .. } if id == "easy-0002"), "{err}");
        assert!(err.to_string().contains("another --seed"), "{err}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), before);
    }

    /// The summary rewritten after each episode leaves the intervals out
    /// (a bootstrap over every episode so far: recomputed each time, a run
    /// would be quadratic in its episodes); the one written at the end has
    /// them and is the full aggregate of the file.
    #[test]
    fn only_the_summary_written_at_the_end_carries_the_intervals() {
        /// The expert, peeking at `summary.json` before each episode.
        struct Peeking<'a>(&'a Path, ExpertPolicy, Vec<Summary>);
        impl Policy for Peeking<'_> {
            fn name(&self) -> &str {
                "expert"
            }
            fn needs_frames(&self) -> bool {
                false
            }
            fn reset(&mut self, episode: &Episode) -> Result<(), PolicyError> {
                if let Ok(text) = std::fs::read_to_string(self.0.join("summary.json")) {
                    self.2.push(serde_json::from_str(&text).unwrap());
                }
                self.1.reset(episode)
            }
            fn act(&mut self, observation: &Observation<'_>) -> Result<ActionChunk, PolicyError> {
                self.1.act(observation)
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let eps: Vec<Episode> = (0..4)
            .map(|k| Episode { id: format!("easy-{k:04}"), ..episode(vec![Primitive::Forward9m, Primitive::Stop], [18.0, 0.0, 10.0]) })
            .collect();
        let lookup = |_: &Episode| Some((kin, None));
        let run = EvalRun { split: "easy", episode_seed: 0, config: EvalConfig::default(), out_dir: Some(dir.path()), resume: false, progress: None };
        let mut policy = Peeking(dir.path(), ExpertPolicy::default(), Vec::new());
        let last = run_split(&run, &mut policy, &eps, &lookup).unwrap();
        let records = read_records(&dir.path().join("episodes.jsonl")).unwrap();
        let seen = policy.2;
        assert_eq!(seen.len(), 3, "a summary after each of the first three episodes");
        for (k, s) in seen.iter().enumerate() {
            assert_eq!(*s, Summary::in_progress("easy", "expert", run.config.success_radius, &records[..=k]), "after {} episodes", k + 1);
            assert_eq!(s.intervals, None);
        }
        let on_disk: Summary = serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
        assert!(on_disk.intervals.is_some());
        assert_eq!(on_disk, Summary::from_records("easy", "expert", run.config.success_radius, &records));
        assert_eq!(on_disk, last);
    }
}

#[cfg(test)]
mod city_tests {
    use super::*;
    use crate::citygen::{generate, CityParams};
    use crate::spatial::CityIndex;
    use crate::uav::DEFAULT_SAFETY_MARGIN;

    /// Always flies forward 9 m.
    struct Straight;
    impl Policy for Straight {
        fn name(&self) -> &str {
            "straight"
        }
        fn needs_frames(&self) -> bool {
            false
        }
        fn reset(&mut self, _: &Episode) -> Result<(), PolicyError> {
            Ok(())
        }
        fn act(&mut self, _: &Observation<'_>) -> Result<ActionChunk, PolicyError> {
            Ok(ActionChunk::Primitives(vec![Primitive::Forward9m]))
        }
    }

    #[test]
    fn flying_into_a_generated_city_ends_in_a_collision_with_a_building() {
        let map = generate("c", 3, &CityParams { size: [300.0, 300.0], ..CityParams::default() });
        let index = CityIndex::new(&map);
        let kin = Kinematics::new(&index, DEFAULT_SAFETY_MARGIN);
        // From the middle of a street, fly across it (perpendicular): a facade is
        // at most half a block away.
        let s = &map.streets[map.streets.len() / 2];
        let mid = [(s.from[0] + s.to[0]) / 2.0, (s.from[1] + s.to[1]) / 2.0];
        let along = (s.to[1] - s.from[1]).atan2(s.to[0] - s.from[0]);
        let ep = Episode {
            id: "easy-0000".into(),
            split: crate::episodes::Split::Easy,
            map: "c".into(),
            intersection: 0,
            candidate: 0,
            start: Pose::new([mid[0], mid[1], 9.0], along + std::f64::consts::FRAC_PI_2),
            goal: [0.0, 0.0, 9.0],
            instruction: String::new(),
            instruction_phrases: vec![],
            expert_actions: vec![Primitive::Stop],
            expert_length: 100.0,
        };
        let r = run_episode(&mut Straight, &ep, kin, None, EvalConfig::default()).unwrap();
        assert_eq!(r.ended_by, EndedBy::Collision);
        assert!(r.steps < 20, "{}", r.steps);
        // Every recorded position is clear of buildings; one more step is not.
        for p in &r.positions {
            assert!(!index.segment_collides(*p, *p, DEFAULT_SAFETY_MARGIN));
        }
        let last = *r.positions.last().unwrap();
        let next = crate::uav::apply(Pose::new(last, ep.start.yaw), Primitive::Forward9m);
        assert!(index.segment_collides(last, next.position, DEFAULT_SAFETY_MARGIN));
    }
}
