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
//! `--resume` skips ids already recorded (after checking that the folder's
//! summary records this run's split, policy and settings). While a run
//! writes `DIR`, `DIR/sim-client.lock` keeps a second sim-client out.

use std::collections::{HashMap, HashSet, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use image::RgbImage;
use worldfly_proto::action::{decode_action, Primitive};
use worldfly_proto::Odometry;

use crate::episodes::Episode;
use crate::metrics::{EndedBy, EpisodeRecord, ModelInfo, RunSettings, SettingDifference, Summary, DEFAULT_SUCCESS_RADIUS};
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
    /// `--expert-start`: the A* expert flies each episode's start turn (its
    /// actions before its first forward move), then the policy takes over.
    /// An intervention for diagnosis (does a right start heading finish the
    /// route?), not the benchmark: recorded in `summary.json`.
    pub expert_start: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { max_steps: DEFAULT_MAX_STEPS, success_radius: DEFAULT_SUCCESS_RADIUS, expert_start: false }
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
    /// repeated to fill the history. With [`EvalConfig::expert_start`] the
    /// expert's start turn is flown now (its steps count, its frames fill
    /// the history), so the policy's first observation follows it.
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
        if config.expert_start {
            for &a in episode.start_turn() {
                r.apply(&ActionChunk::Primitives(vec![a]));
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
    #[error("{path}: episode {id} is not one of the {count} episodes of split {split} run now: the run evaluated another --split or more --episodes; resume with the run's settings or use another --out")]
    NotInSplit { path: PathBuf, id: String, split: String, count: usize },
    #[error("{path} line {line}: episode {id} is recorded again (first at line {first}); a run holds each episode once, and both would count: remove one of the lines")]
    Duplicate { path: PathBuf, id: String, first: usize, line: usize },
    #[error("--resume: {path} was recorded with {}: resume with the run's settings, or pass another --out for these", describe(.differences))]
    OtherSettings { path: PathBuf, differences: Vec<SettingDifference> },
    #[error("--resume: {path}: {problem}; it says how the {records} episodes recorded beside it were made, so without it they cannot be checked against this run: pass a fresh --out")]
    Unverifiable { path: PathBuf, records: usize, problem: String },
    #[error("{path} already holds episodes: pass --resume to continue that run, or remove the folder or pick another --out to start over")]
    WouldOverwrite { path: PathBuf },
    #[error("{path}: held by sim-client pid {pid}: another sim-client may be writing this run; if none is, remove {path}")]
    Locked { path: PathBuf, pid: String },
}

/// `--seed 3 (this run: 0), --max-steps 100 (this run: 50)`.
fn describe(differences: &[SettingDifference]) -> String {
    differences.iter().map(|d| format!("{} {} (this run: {})", d.flag, d.recorded, d.other)).collect::<Vec<_>>().join(", ")
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> EvalError + '_ {
    move |source| EvalError::Io { path: path.to_path_buf(), source }
}

/// Read every record of an `episodes.jsonl` (a missing file is empty). A torn
/// last line (a run killed mid-write) is ignored; any other bad line, and an
/// episode recorded twice, is an error.
pub fn read_records(path: &Path) -> Result<Vec<EpisodeRecord>, EvalError> {
    Ok(read_record_lines(path)?.0.into_iter().map(|(_, r)| r).collect())
}

/// [`read_records`] with each record's line as written, and whether the
/// file is exactly those lines, each ended by a newline (no torn or blank line).
fn read_record_lines(path: &Path) -> Result<(Vec<(String, EpisodeRecord)>, bool), EvalError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((Vec::new(), true)),
        Err(e) => return Err(io(path)(e)),
    };
    let lines: Vec<&str> = text.lines().collect();
    let n = lines.len();
    let mut out = Vec::new();
    let mut first_line: HashMap<String, usize> = HashMap::new();
    let mut clean = text.is_empty() || text.ends_with('\n');
    for (k, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            clean = false;
            continue;
        }
        match serde_json::from_str::<EpisodeRecord>(line) {
            Ok(r) => {
                if let Some(&first) = first_line.get(&r.id) {
                    return Err(EvalError::Duplicate { path: path.to_path_buf(), id: r.id, first, line: k + 1 });
                }
                first_line.insert(r.id.clone(), k + 1);
                out.push((line.to_string(), r));
            }
            Err(_) if k + 1 == n => {
                clean = false;
                break;
            }
            Err(source) => return Err(EvalError::Parse { path: path.to_path_buf(), line: k + 1, source }),
        }
    }
    Ok((out, clean))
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
    /// `--policy-seed` for a policy that reads it (recorded; `None` for the expert).
    pub policy_seed: Option<u64>,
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
    let name = policy.name().to_string();
    let settings = RunSettings {
        max_steps: Some(run.config.max_steps),
        policy_seed: run.policy_seed,
        expert_start: run.config.expert_start,
        ..RunSettings::default()
    };
    let info = RunInfo {
        split: run.split,
        policy: &name,
        episode_seed: run.episode_seed,
        success_radius: run.config.success_radius,
        model: None,
        settings: &settings,
    };
    let (mut file, mut records) = match run.out_dir {
        Some(dir) => {
            let (f, r) = RecordFile::open(dir, run.resume, &info, episodes)?;
            (Some(f), r)
        }
        None => (None, Vec::new()),
    };
    let done: HashSet<String> = records.iter().map(|r| r.id.clone()).collect();
    let total = episodes.len();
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

/// Refuse to resume `dir` when its `summary.json` says the run was made
/// otherwise than `info` says this one is (split, episode set, policy,
/// success radius, model and sampling, [`RunSettings`]): the summary would
/// mix two runs. With `records` episodes recorded, a missing or unreadable
/// summary is refused too, since nothing then says how they were made;
/// only a folder with neither is a fresh start.
fn check_resumable(dir: &Path, records: usize, info: &RunInfo<'_>) -> Result<(), EvalError> {
    let path = dir.join("summary.json");
    let unverifiable = |problem: String| EvalError::Unverifiable { path: path.clone(), records, problem };
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && records == 0 => return Ok(()),
        Err(e) => return Err(unverifiable(e.to_string())),
    };
    let old: Summary = serde_json::from_str(&text).map_err(|e| unverifiable(e.to_string()))?;
    let differences = info.differences(&old);
    if differences.is_empty() {
        Ok(())
    } else {
        Err(EvalError::OtherSettings { path, differences })
    }
}

/// Refuse to resume `records` (read from `path`) over `episodes` when an id
/// names another episode there (a run made with another `--seed` has the
/// same ids for other routes) or none of them (another split, or more
/// `--episodes`): the summary covers every record of the file, so either
/// would be mixed in unnoticed.
fn check_resumable_records(path: &Path, records: &[EpisodeRecord], episodes: &[Episode], split: &str) -> Result<(), EvalError> {
    let by_id: HashMap<&str, &Episode> = episodes.iter().map(|e| (e.id.as_str(), e)).collect();
    for r in records {
        let Some(e) = by_id.get(r.id.as_str()) else {
            return Err(EvalError::NotInSplit { path: path.to_path_buf(), id: r.id.clone(), split: split.to_string(), count: episodes.len() });
        };
        if let Some(d) = r.episode_difference(e.goal, e.expert_length) {
            return Err(EvalError::OtherEpisodes { path: path.to_path_buf(), id: r.id.clone(), field: d.field, recorded: d.recorded, split: d.other });
        }
    }
    Ok(())
}

/// The lock file of a run folder ([`RunLock`]).
pub const LOCK_FILE: &str = "sim-client.lock";

/// Run folders locked by this process (see [`RunLock::acquire`]).
static HELD: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

/// A run folder held by this process: `DIR/sim-client.lock`, created only
/// where absent and holding our pid, removed on drop. Two sim-clients
/// appending to one `episodes.jsonl` would record episodes twice and
/// rewrite each other's summary.
pub struct RunLock {
    path: PathBuf,
    key: PathBuf,
}

impl RunLock {
    /// Lock `dir` (which exists). A lock left by a process that is gone (a
    /// killed sim-client: drop never ran) is taken over; one whose holder
    /// may still run is an error naming the file and the pid.
    pub fn acquire(dir: &Path) -> Result<RunLock, EvalError> {
        let path = dir.join(LOCK_FILE);
        let key = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
        for attempt in 0..2 {
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    // Registered first, so that the lock is removed even if writing the pid fails.
                    HELD.lock().unwrap_or_else(|e| e.into_inner()).push(key.clone());
                    let lock = RunLock { path: path.clone(), key };
                    writeln!(f, "{}", std::process::id()).map_err(io(&path))?;
                    return Ok(lock);
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    // Empty while its creator has not written the pid yet: held.
                    let pid = std::fs::read_to_string(&path).unwrap_or_default().trim().to_string();
                    let stale = pid.parse::<u32>().is_ok_and(|p| holder_is_gone(p, &key));
                    if !stale || attempt > 0 {
                        return Err(EvalError::Locked { path, pid: if pid.is_empty() { "unknown".into() } else { pid } });
                    }
                    // Another sim-client taking it over at the same moment
                    // makes one of the create_new above fail: still exclusive.
                    match std::fs::remove_file(&path) {
                        Ok(()) => {}
                        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                        Err(e) => return Err(io(&path)(e)),
                    }
                }
                Err(e) => return Err(io(&path)(e)),
            }
        }
        unreachable!("the second attempt returns")
    }
}

/// Whether the process `pid` that wrote the lock of `key` is gone. Our own
/// pid is a lock of one of our runs, or one left by an earlier process that
/// had the same pid (a restarted container's). Elsewhere `/proc/<pid>` says
/// on Linux (pids of this machine and pid namespace); without it a lock is
/// assumed held.
fn holder_is_gone(pid: u32, key: &Path) -> bool {
    if pid == std::process::id() {
        return !HELD.lock().unwrap_or_else(|e| e.into_inner()).iter().any(|k| k == key);
    }
    cfg!(target_os = "linux") && !Path::new("/proc").join(pid.to_string()).exists()
}

impl Drop for RunLock {
    fn drop(&mut self) {
        let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(k) = held.iter().position(|k| *k == self.key) {
            held.swap_remove(k);
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Replace `path` by `bytes` atomically: a temporary file of a unique name
/// (pid and random) in the same folder, synced, then renamed over `path`,
/// so a reader or a kill sees the old file or the new one, never half of one.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}.{}.", std::process::id()))
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(io(dir))?;
    let tmp_path = tmp.path().to_path_buf();
    tmp.write_all(bytes).map_err(io(&tmp_path))?;
    tmp.as_file().sync_all().map_err(io(&tmp_path))?;
    tmp.persist(path).map_err(|e| io(path)(e.error))?;
    // The rename is durable once the folder is synced (best effort: not every platform can).
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// `DIR/episodes.jsonl` open for appending: one line per finished episode,
/// flushed and synced at once so a kill loses at most the episodes in flight.
/// Holds the folder's [`RunLock`] while open.
pub struct RecordFile {
    path: PathBuf,
    file: File,
    _lock: RunLock,
}

impl RecordFile {
    /// Create and lock `dir` and open its `episodes.jsonl`. With `resume` the
    /// records already there are checked against the run `info` describes
    /// over `episodes` (`check_resumable`, `check_resumable_records`:
    /// refused before anything is written), then kept and returned, and a
    /// torn last line is dropped. Without it, a file that holds anything is
    /// refused (it would be lost); the run starts empty.
    pub fn open(
        dir: &Path,
        resume: bool,
        info: &RunInfo<'_>,
        episodes: &[Episode],
    ) -> Result<(RecordFile, Vec<EpisodeRecord>), EvalError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let lock = RunLock::acquire(dir)?;
        let path = dir.join("episodes.jsonl");
        let mut records = Vec::new();
        if resume {
            let (kept, clean) = read_record_lines(&path)?;
            let lines: Vec<String>;
            (lines, records) = kept.into_iter().unzip();
            check_resumable(dir, records.len(), info)?;
            check_resumable_records(&path, &records, episodes, info.split)?;
            if !clean {
                // Without the torn tail, so appends start on a clean line;
                // through a temporary file, so a kill now loses nothing; the
                // lines as written, so fields of another version survive.
                let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
                write_atomically(&path, text.as_bytes())?;
            }
        } else {
            match std::fs::metadata(&path) {
                Ok(m) if m.len() > 0 => return Err(EvalError::WouldOverwrite { path }),
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io(&path)(e)),
            }
        }
        let file = OpenOptions::new().create(true).append(true).open(&path).map_err(io(&path))?;
        Ok((RecordFile { path, file, _lock: lock }, records))
    }

    /// Append one record as a line, flushed and synced before returning.
    pub fn append(&mut self, record: &EpisodeRecord) -> Result<(), EvalError> {
        let path = &self.path;
        let line = serde_json::to_string(record).map_err(|e| EvalError::Parse { path: path.clone(), line: 0, source: e })?;
        // One write for the line and its newline: a kill tears at most one line.
        self.file.write_all(format!("{line}\n").as_bytes()).map_err(io(path))?;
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
    pub settings: &'a RunSettings,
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
        Summary { episode_seed: self.episode_seed, model: self.model.cloned(), settings: self.settings.clone(), ..summary }
    }

    /// What `old` (a run's summary) recorded otherwise than this run: each
    /// flag with the recorded value and this run's.
    pub fn differences(&self, old: &Summary) -> Vec<SettingDifference> {
        let mut out = Vec::new();
        let mut differ = |flag: &'static str, recorded: String, now: String| {
            if recorded != now {
                out.push(SettingDifference { flag, recorded, other: now });
            }
        };
        differ("--split", old.split.clone(), self.split.to_string());
        differ("--seed", old.episode_seed.to_string(), self.episode_seed.to_string());
        differ("--policy", old.policy.clone(), self.policy.to_string());
        differ("--success-radius", old.success_radius.to_string(), self.success_radius.to_string());
        // A model on one side only is another --policy, said above.
        if let (Some(m), Some(model)) = (&old.model, self.model) {
            let voting = |v: Option<(usize, f64)>| v.map(|(c, d)| format!("m={c} alpha={d}")).unwrap_or_else(|| "off".into());
            differ("model sha256", m.model_sha256.clone(), model.model_sha256.clone());
            differ("--denoising-steps", m.denoising_steps.to_string(), model.denoising_steps.to_string());
            differ("--action-voting", voting(m.action_voting), voting(model.action_voting));
            differ("action noise scale (the server's)", m.action_noise_scale.to_string(), model.action_noise_scale.to_string());
            differ("--consensus", m.consensus.unwrap_or(1).to_string(), model.consensus.unwrap_or(1).to_string());
        }
        out.extend(old.settings.differences(self.settings));
        out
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

/// Write `summary` as `DIR/summary.json`, atomically (a temporary file of
/// its own, then a rename), so a reader never sees half a file. The
/// evaluation loops store a [`Summary::in_progress`] after every episode and
/// the full summary of the file at the end.
pub fn store_summary(dir: &Path, summary: &Summary) -> Result<(), EvalError> {
    let path = dir.join("summary.json");
    let text = serde_json::to_string_pretty(summary).map_err(|e| EvalError::Parse { path: path.clone(), line: 0, source: e })?;
    write_atomically(&path, text.as_bytes())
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

    /// `--expert-start`: the expert's turn and side step before its first
    /// forward move are flown (and counted) before the policy's first
    /// action; nothing of the rest of the demonstration is.
    #[test]
    fn the_expert_start_flies_the_start_turn_then_hands_over() {
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        use Primitive::*;
        let ep = episode(vec![TurnLeft30, Left3m, TurnLeft30, Forward9m, TurnLeft30, Forward9m, Stop], [30.0, 20.0, 10.0]);
        assert_eq!(ep.start_turn(), [TurnLeft30, Left3m, TurnLeft30]);
        let mut p = Scripted(vec![ActionChunk::Primitives(vec![Stop])], 0);
        let expert_start = EvalConfig { expert_start: true, ..EvalConfig::default() };
        let r = run_episode(&mut p, &ep, kin, None, expert_start).unwrap();
        assert_eq!((r.ended_by, r.steps), (EndedBy::Stop, 4), "three expert steps, then the policy's Stop");
        assert_eq!(r.positions.len(), 4, "a pose per executed step, the start first");
        let [x, y, _] = *r.positions.last().unwrap();
        assert!((x.hypot(y) - 3.0).abs() < 1e-9, "the turns move nowhere, the side step 3 m: {:?}", r.positions);
        assert!((r.yaws.last().unwrap() - 60f64.to_radians()).abs() < 1e-9, "{:?}", r.yaws);
        let own = run_episode(&mut p, &ep, kin, None, EvalConfig::default()).unwrap();
        assert_eq!((own.steps, own.positions.len()), (1, 1), "without the flag the policy starts at the start");
        // The expert's start turn ends where its demonstration's first forward move begins.
        let poses = ep.expert_poses();
        assert!((r.positions[3][0] - poses[3].position[0]).abs() < 1e-9 && (r.yaws[3] - poses[3].yaw).abs() < 1e-9);
        // A demonstration that never flies forward is flown whole (its Stop included).
        let hover = episode(vec![TurnLeft30, Stop], [0.0, 0.0, 10.0]);
        assert_eq!(hover.start_turn(), [TurnLeft30, Stop]);
        let r = run_episode(&mut p, &hover, kin, None, expert_start).unwrap();
        assert_eq!((r.ended_by, r.steps, r.success), (EndedBy::Stop, 2, true));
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
        let eps = four_episodes();
        let lookup = open_sky;
        let run = easy_run(dir.path(), false);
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
        let eps: Vec<Episode> = (0..4)
            .map(|k| Episode { id: format!("easy-{k:04}"), ..episode(vec![Primitive::Forward9m, Primitive::Stop], [18.0, 0.0, 10.0]) })
            .collect();
        let lookup = open_sky;
        let run = easy_run(dir.path(), false);
        let mut policy = Peeking(dir.path(), ExpertPolicy::default(), Vec::new());
        let last = run_split(&run, &mut policy, &eps, &lookup).unwrap();
        let records = read_records(&dir.path().join("episodes.jsonl")).unwrap();
        let seen = policy.2;
        assert_eq!(seen.len(), 3, "a summary after each of the first three episodes");
        // The expert reads no policy seed: only the step cap is recorded.
        let settings = RunSettings { max_steps: Some(DEFAULT_MAX_STEPS), ..RunSettings::default() };
        for (k, s) in seen.iter().enumerate() {
            let want = Summary { settings: settings.clone(), ..Summary::in_progress("easy", "expert", run.config.success_radius, &records[..=k]) };
            assert_eq!(*s, want, "after {} episodes", k + 1);
            assert_eq!(s.intervals, None);
        }
        let on_disk: Summary = serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
        assert!(on_disk.intervals.is_some());
        assert_eq!(on_disk, Summary { settings, ..Summary::from_records("easy", "expert", run.config.success_radius, &records) });
        assert_eq!(on_disk, last);
    }

    /// No buildings: every episode of these tests flies in open sky.
    static OPEN_SKY: Boxes = Boxes(Vec::new());

    /// The world lookup of the open-sky tests (no camera).
    fn open_sky(_: &Episode) -> Option<(Kinematics<'static>, Option<&'static dyn Camera>)> {
        Some((Kinematics::new(&OPEN_SKY, 1.0), None))
    }

    /// A TEST-EASY run (seed 0, default settings, no progress) writing to `out`.
    fn easy_run(out: &Path, resume: bool) -> EvalRun<'_> {
        EvalRun { split: "easy", episode_seed: 0, policy_seed: None, config: EvalConfig::default(), out_dir: Some(out), resume, progress: None }
    }

    /// Four episodes `easy-0000..3` the expert flies in 3 steps.
    fn four_episodes() -> Vec<Episode> {
        (0..4)
            .map(|k| Episode {
                id: format!("easy-{k:04}"),
                ..episode(vec![Primitive::Forward9m, Primitive::Forward9m, Primitive::Stop], [18.0, 0.0, 10.0])
            })
            .collect()
    }

    /// A local-policy resume checks the folder's summary like a server
    /// run's: another split, policy, policy seed or step cap is refused
    /// naming the flag and both values, and so are records of episodes
    /// outside the split run now; nothing on disk changes.
    #[test]
    fn a_local_resume_refuses_other_settings_and_episodes_outside_the_split() {
        let dir = tempfile::tempdir().unwrap();
        let lookup = open_sky;
        let eps = four_episodes();
        let run = EvalRun { policy_seed: Some(0), ..easy_run(dir.path(), false) };
        run_split(&run, &mut RandomPolicy::new(0), &eps[..2], &lookup).unwrap();
        let path = dir.path().join("episodes.jsonl");
        let before = std::fs::read_to_string(&path).unwrap();
        let resumed = EvalRun { resume: true, ..run };
        let refused = |run: &EvalRun<'_>, policy: &mut dyn Policy, eps: &[Episode]| -> String {
            let err = run_split(run, policy, eps, &lookup).unwrap_err();
            assert_eq!(std::fs::read_to_string(&path).unwrap(), before, "{err}");
            err.to_string()
        };
        let e = refused(&EvalRun { split: "hard", policy_seed: None, ..resumed }, &mut ExpertPolicy::default(), &eps);
        assert!(e.contains("--split easy (this run: hard), --policy random (this run: expert)"), "{e}");
        let e = refused(&EvalRun { policy_seed: Some(1), ..resumed }, &mut RandomPolicy::new(1), &eps);
        assert!(e.contains("--policy-seed 0 (this run: 1)") && e.starts_with("--resume: "), "{e}");
        let e = refused(&EvalRun { config: EvalConfig { max_steps: 50, ..run.config }, ..resumed }, &mut RandomPolicy::new(0), &eps);
        assert!(e.contains("--max-steps 100 (this run: 50)"), "{e}");
        let e = refused(&EvalRun { config: EvalConfig { success_radius: 20.0, ..run.config }, ..resumed }, &mut RandomPolicy::new(0), &eps);
        assert!(e.contains("--success-radius 12 (this run: 20)"), "{e}");
        let e = refused(&EvalRun { config: EvalConfig { expert_start: true, ..run.config }, ..resumed }, &mut RandomPolicy::new(0), &eps);
        assert!(e.contains("--expert-start false (this run: true)"), "{e}");
        // The same settings over fewer episodes: easy-0001 would be summed in.
        let err = run_split(&resumed, &mut RandomPolicy::new(0), &eps[..1], &lookup).unwrap_err();
        assert!(matches!(&err, EvalError::NotInSplit { id, count: 1, .. } if id == "easy-0001"), "{err}");
        assert!(err.to_string().contains("episodes.jsonl: episode easy-0001 is not one of the 1 episodes of split easy"), "{err}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), before);
        // Matching settings resume; more episodes are fine.
        assert_eq!(run_split(&resumed, &mut RandomPolicy::new(0), &eps, &lookup).unwrap().episodes, 4);
        // A summary from before the settings were recorded compares none of them.
        let summary_path = dir.path().join("summary.json");
        let mut old: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
        assert_eq!(old["settings"], serde_json::json!({ "max_steps": 100, "policy_seed": 0 }));
        old.as_object_mut().unwrap().remove("settings");
        std::fs::write(&summary_path, old.to_string()).unwrap();
        run_split(&EvalRun { policy_seed: Some(1), ..resumed }, &mut RandomPolicy::new(1), &eps, &lookup).unwrap();
    }

    /// Episodes without the summary that says how they were made cannot be
    /// checked: refused; a folder with neither is a fresh start.
    #[test]
    fn a_resume_without_a_readable_summary_is_refused_when_episodes_are_recorded() {
        let dir = tempfile::tempdir().unwrap();
        let lookup = open_sky;
        let eps = four_episodes();
        let out = dir.path().join("run");
        let run = easy_run(&out, true);
        assert_eq!(run_split(&run, &mut ExpertPolicy::default(), &eps[..2], &lookup).unwrap().episodes, 2, "nothing there: a fresh start");
        let summary_path = out.join("summary.json");
        std::fs::remove_file(&summary_path).unwrap();
        let err = run_split(&run, &mut ExpertPolicy::default(), &eps, &lookup).unwrap_err();
        assert!(matches!(err, EvalError::Unverifiable { records: 2, .. }), "{err}");
        assert!(err.to_string().contains("summary.json") && err.to_string().contains("fresh --out"), "{err}");
        std::fs::write(&summary_path, "{\"split\": ").unwrap();
        let err = run_split(&run, &mut ExpertPolicy::default(), &eps, &lookup).unwrap_err();
        assert!(matches!(err, EvalError::Unverifiable { records: 2, .. }), "{err}");
        assert_eq!(read_records(&out.join("episodes.jsonl")).unwrap().len(), 2);
    }

    /// Without --resume a folder that holds episodes is refused, not emptied.
    #[test]
    fn a_fresh_run_refuses_a_folder_that_holds_episodes() {
        let dir = tempfile::tempdir().unwrap();
        let lookup = open_sky;
        let eps = four_episodes();
        let run = easy_run(dir.path(), false);
        // An empty file (a run killed before its first episode) is no loss.
        std::fs::write(dir.path().join("episodes.jsonl"), "").unwrap();
        run_split(&run, &mut ExpertPolicy::default(), &eps[..2], &lookup).unwrap();
        let before = std::fs::read_to_string(dir.path().join("episodes.jsonl")).unwrap();
        let err = run_split(&run, &mut ExpertPolicy::default(), &eps, &lookup).unwrap_err();
        assert!(matches!(err, EvalError::WouldOverwrite { .. }), "{err}");
        assert!(err.to_string().contains("already holds episodes: pass --resume"), "{err}");
        assert_eq!(std::fs::read_to_string(dir.path().join("episodes.jsonl")).unwrap(), before);
    }

    /// An episode recorded twice would count twice: refused with both lines.
    #[test]
    fn an_episode_recorded_twice_is_refused_naming_both_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.jsonl");
        let line = |id: &str| {
            let r = EpisodeRecord::score(id, vec![[0.0, 0.0, 10.0]], [9.0, 0.0, 10.0], 9.0, EndedBy::Stop, 1, 12.0);
            serde_json::to_string(&r).unwrap()
        };
        std::fs::write(&path, format!("{}\n{}\n\n{}\n", line("a"), line("b"), line("a"))).unwrap();
        let err = read_records(&path).unwrap_err();
        assert!(matches!(&err, EvalError::Duplicate { id, first: 1, line: 4, .. } if id == "a"), "{err}");
        assert!(err.to_string().contains("line 4: episode a is recorded again (first at line 1)"), "{err}");
    }

    /// A resume keeps the recorded lines as written (fields of another
    /// version included) and drops only the torn tail, through a temporary
    /// file that does not stay behind.
    #[test]
    fn a_resume_keeps_the_recorded_lines_verbatim() {
        let dir = tempfile::tempdir().unwrap();
        let lookup = open_sky;
        let eps = four_episodes();
        let run = easy_run(dir.path(), false);
        run_split(&run, &mut ExpertPolicy::default(), &eps[..2], &lookup).unwrap();
        let path = dir.path().join("episodes.jsonl");
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        // A field a later version added, and a run killed mid-line.
        let extended = lines[0].replacen('{', "{\"from_a_later_version\":[1,2],", 1);
        std::fs::write(&path, format!("{extended}\n{}\n{}", lines[1], &lines[1][..15])).unwrap();
        let resumed = EvalRun { resume: true, ..run };
        assert_eq!(run_split(&resumed, &mut ExpertPolicy::default(), &eps, &lookup).unwrap().episodes, 4);
        let after = std::fs::read_to_string(&path).unwrap();
        let kept: Vec<&str> = after.lines().collect();
        assert_eq!((kept.len(), kept[0], kept[1]), (4, extended.as_str(), lines[1]));
        let left: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        let mut left = left;
        left.sort();
        assert_eq!(left, ["episodes.jsonl", "summary.json"], "no temporary file and no lock stay behind");
    }

    /// One sim-client per run folder: a second one is refused naming the
    /// lock and its pid; a lock whose process is gone is taken over.
    #[test]
    fn the_run_folder_is_locked_and_a_lock_left_by_a_dead_process_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let held = RunLock::acquire(dir.path()).unwrap();
        let lock_path = dir.path().join(LOCK_FILE);
        assert_eq!(std::fs::read_to_string(&lock_path).unwrap().trim(), std::process::id().to_string());
        let lookup = open_sky;
        let run = easy_run(dir.path(), true);
        let err = run_split(&run, &mut ExpertPolicy::default(), &four_episodes(), &lookup).unwrap_err();
        assert!(matches!(err, EvalError::Locked { .. }), "{err}");
        let e = err.to_string();
        assert!(e.contains(LOCK_FILE) && e.contains(&format!("pid {}", std::process::id())) && e.contains("another sim-client"), "{e}");
        drop(held);
        assert!(!lock_path.exists(), "removed on drop");
        // A child that has exited and been reaped: its pid is gone.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        std::fs::write(&lock_path, format!("{dead}\n")).unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(run_split(&run, &mut ExpertPolicy::default(), &four_episodes(), &lookup).unwrap().episodes, 4);
            assert!(!lock_path.exists());
        }
        // An unreadable holder is assumed alive.
        std::fs::write(&lock_path, "").unwrap();
        let err = RunLock::acquire(dir.path()).map(|_| ()).unwrap_err();
        assert!(err.to_string().contains("pid unknown"), "{err}");
    }

    /// The summary's temporary file has a name of its own: another writer's
    /// (here a folder in the way under the old fixed name) does not collide.
    #[test]
    fn the_summary_is_stored_through_a_temporary_file_of_its_own() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("summary.json.tmp")).unwrap();
        let summary = Summary::from_records("easy", "expert", 12.0, &[]);
        store_summary(dir.path(), &summary).unwrap();
        let text = std::fs::read_to_string(dir.path().join("summary.json")).unwrap();
        assert_eq!(serde_json::from_str::<Summary>(&text).unwrap(), summary);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2, "summary.json and the folder in the way");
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
