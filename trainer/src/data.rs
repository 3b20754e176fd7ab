//! Datasets written by `sim-client datagen`, and the paper's training samples.
//!
//! **On disk.** A dataset directory holds an episode index (JSON: an array of
//! episodes, or an object with an `episodes` array; or JSONL, one episode per
//! line) and one PNG per step. Episodes use the OpenFly field names:
//! `image_path` (the episode's frame directory, relative to the dataset
//! directory, or an explicit list of frame files), `gpt_instruction`,
//! `action` (primitive indices, one per step), `index_list` (frame ids in
//! step order), `pos`, `yaw`; plus ours (`map`, `intersection`, `split`,
//! `goal`, `expert_length`), which the trainer carries but does not need.
//!
//! **Samples** (paper, "Problem Formulation"): for step t of an episode,
//! the instruction, the L_h frames up to t (`o_{t-2}, o_{t-1}, o_t`, the first
//! frame repeated before the episode starts), the K future frames
//! `o_{t+1} .. o_{t+K}` (the last frame repeated past the end) and the K
//! expert actions `a_t .. a_{t+K-1}` (Stop past the end). One sample per
//! action step, from the episode's `expert_from` on (takeover episodes of
//! `sim-client takeover`: the steps before it are the policy's own flight,
//! which the first samples see as history but which are not the expert's
//! actions; absent: 0).
//!
//! **Several directories.** [`Dataset::append`] joins datasets (the
//! trainer's `--data` and each `--extra-data`): episodes and frames are
//! numbered on, the fingerprint covers both.
//!
//! **Order.** [`BatchSampler`] walks the samples epoch by epoch, each epoch a
//! permutation drawn from `(seed, epoch)`, so the batch of step k is a pure
//! function of `(seed, k)`: a resumed run sees exactly the batches an
//! uninterrupted run would have.

use std::path::{Path, PathBuf};

use worldfly_model::preprocess::resize_to_model;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use sha2::{Digest, Sha256};
use worldfly_proto::action::{decode_action, Primitive};
use worldfly_proto::Odometry;

use crate::error::{Result, TrainerError};

/// File names tried, in order, for the episode index of a dataset directory.
pub const INDEX_CANDIDATES: &[&str] =
    &["episodes.json", "episodes.jsonl", "index.json", "dataset.json", "train.json", "easy.json", "hard.json"];

/// One episode of a dataset.
#[derive(Debug, Clone)]
pub struct Episode {
    /// Identifier (the record's `episode_id`/`id`, else its position).
    pub id: String,
    /// `gpt_instruction`.
    pub instruction: String,
    /// `action`: the expert's primitive at every step.
    pub actions: Vec<Primitive>,
    /// Frame files in step order (`frames[i]` is the observation before `actions[i]`).
    pub frames: Vec<PathBuf>,
    /// Index of `frames[0]` in the dataset-wide frame numbering.
    pub first_frame: usize,
    /// `expert_from`: the first step that is a training sample (0 except in
    /// takeover episodes).
    pub sample_from: usize,
    /// `pos` (metres) and `yaw` (radians) before every action, when the
    /// record has them: the source of the odometry that
    /// `--odometry-conditioning` feeds the model.
    pub poses: Option<PoseTrack>,
}

/// The UAV's pose before each action of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseTrack {
    pub positions: Vec<[f64; 3]>,
    pub yaws: Vec<f64>,
}

impl Episode {
    /// Dataset-wide index of this episode's frame for step `s`, clamped to
    /// the episode (so steps before the start repeat the first frame and
    /// steps past the end repeat the last one).
    pub fn frame_at(&self, s: i64) -> usize {
        let last = self.frames.len().saturating_sub(1) as i64;
        self.first_frame + s.clamp(0, last) as usize
    }

    /// The expert's action at step `s`, Stop past the end.
    pub fn action_at(&self, s: usize) -> Primitive {
        self.actions.get(s).copied().unwrap_or(Primitive::Stop)
    }

    /// Whether step `t` is a decision onset: the expert starts a turn
    /// (either way) or stops there, and did something else at `t - 1` (or
    /// `t` is the first step, the start turn). The onsets are where the
    /// policies fail (`trainer/scripts/junction_probe.py`,
    /// `departures.py`: they fly on where the expert turns), and they are
    /// rare: 4,168 turn onsets and 1,200 stops in the 37,923 steps of the
    /// street-aligned train split (14 %; 21 % of the A* split's 34,243).
    /// Turns that go on (the second and third 30-degree step) and changes
    /// of forward speed are not onsets.
    pub fn is_onset(&self, t: usize) -> bool {
        let a = self.action_at(t);
        let decision = matches!(a, Primitive::TurnLeft30 | Primitive::TurnRight30 | Primitive::Stop);
        decision && (t == 0 || self.action_at(t - 1) != a)
    }
}

/// `samples` with every decision onset ([`Episode::is_onset`]) repeated
/// `factor` times (`trainer --onset-oversample`; 1 returns `samples`
/// unchanged). The [`BatchSampler`] shuffles the longer list, so an epoch
/// sees each onset `factor` times and every other sample once: the
/// training distribution tilts toward the steps where the expert decides,
/// at the cost of seeing the straight flight less often per update.
pub fn oversample_onsets(ds: &Dataset, samples: &[SampleRef], factor: u32) -> Vec<SampleRef> {
    let mut out = Vec::with_capacity(samples.len());
    for s in samples {
        let onset = factor > 1 && ds.is_onset(*s);
        let copies = if onset { factor as usize } else { 1 };
        out.extend(std::iter::repeat(*s).take(copies));
    }
    out
}

/// One training sample: step `t` of episode `episode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleRef {
    pub episode: u32,
    pub t: u32,
}

/// What a sample is made of, as dataset-wide frame indices and primitives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleParts {
    /// L_h frames `t - L_h + 1 ..= t`, oldest first.
    pub history: Vec<usize>,
    /// K frames `t + 1 ..= t + K`.
    pub future: Vec<usize>,
    /// K actions `t .. t + K`.
    pub actions: Vec<Primitive>,
}

/// Builds the parts of the sample at step `t` of `ep` (see the module docs).
pub fn sample_parts(ep: &Episode, t: usize, history_length: usize, chunk_length: usize) -> SampleParts {
    let t = t as i64;
    let history = (0..history_length as i64).map(|i| ep.frame_at(t - (history_length as i64 - 1) + i)).collect();
    let future = (1..=chunk_length as i64).map(|i| ep.frame_at(t + i)).collect();
    let actions = (0..chunk_length).map(|i| ep.action_at(t as usize + i)).collect();
    SampleParts { history, future, actions }
}

/// A loaded dataset directory.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The directory.
    pub root: PathBuf,
    /// The episode index file inside it.
    pub index_file: PathBuf,
    pub episodes: Vec<Episode>,
    /// Frames over all episodes.
    pub total_frames: usize,
    /// SHA-256 of the index file and of every frame's path and size: a cache
    /// built from another dataset (or a regenerated one) is detected.
    pub fingerprint: String,
}

fn find_index(root: &Path) -> Result<PathBuf> {
    if !root.is_dir() {
        return Err(TrainerError::dataset(root, "not a directory"));
    }
    for name in INDEX_CANDIDATES {
        let p = root.join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    let mut jsons: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| TrainerError::io(root, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file() && matches!(p.extension().and_then(|e| e.to_str()), Some("json" | "jsonl")))
        .collect();
    jsons.sort();
    match jsons.len() {
        1 => Ok(jsons.remove(0)),
        0 => Err(TrainerError::dataset(root, format!("no episode index found (tried {} and *.json)", INDEX_CANDIDATES.join(", ")))),
        _ => {
            // Several JSON files: take the one whose content is an episode list.
            for p in &jsons {
                if let Ok(records) = read_records(p) {
                    if records.first().map(|r| r.get("gpt_instruction").is_some()).unwrap_or(false) {
                        return Ok(p.clone());
                    }
                }
            }
            Err(TrainerError::dataset(root, "several JSON files but none holds episodes with `gpt_instruction`"))
        }
    }
}

fn read_records(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainerError::io(path, e))?;
    let json_err = |source| TrainerError::Json { path: path.to_path_buf(), source };
    if path.extension().and_then(|e| e.to_str()) == Some("jsonl") {
        return text.lines().filter(|l| !l.trim().is_empty()).map(|l| serde_json::from_str(l).map_err(json_err)).collect();
    }
    let v: Value = serde_json::from_str(&text).map_err(json_err)?;
    match v {
        Value::Array(a) => Ok(a),
        Value::Object(mut o) => match o.remove("episodes") {
            Some(Value::Array(a)) => Ok(a),
            _ => Err(TrainerError::dataset(path, "expected an array of episodes or an object with an `episodes` array")),
        },
        _ => Err(TrainerError::dataset(path, "expected an array of episodes")),
    }
}

/// `pos` / `yaw` of a record: both absent (None) or both arrays of one
/// entry per action, `pos` of `[x, y, z]` numbers.
fn parse_poses(rec: &Value, actions: usize) -> std::result::Result<Option<PoseTrack>, String> {
    let (pos, yaw) = match (rec.get("pos"), rec.get("yaw")) {
        (None, None) => return Ok(None),
        (Some(p), Some(y)) => (p, y),
        (Some(_), None) => return Err("`pos` without `yaw`".into()),
        (None, Some(_)) => return Err("`yaw` without `pos`".into()),
    };
    fn list<'v>(v: &'v Value, name: &str, actions: usize) -> std::result::Result<&'v [Value], String> {
        let a = v.as_array().ok_or_else(|| format!("`{name}` is not an array"))?;
        if a.len() != actions {
            return Err(format!("`{name}` has {} entries for {actions} actions", a.len()));
        }
        Ok(a.as_slice())
    }
    let positions = list(pos, "pos", actions)?
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let xyz: Vec<f64> = p.as_array().map(|a| a.iter().filter_map(Value::as_f64).collect()).unwrap_or_default();
            <[f64; 3]>::try_from(xyz).map_err(|_| format!("`pos[{i}]` is not [x, y, z]"))
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let yaws = list(yaw, "yaw", actions)?
        .iter()
        .enumerate()
        .map(|(i, y)| y.as_f64().filter(|v| v.is_finite()).ok_or_else(|| format!("`yaw[{i}]` is not a number")))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Ok(Some(PoseTrack { positions, yaws }))
}

fn parse_action(v: &Value) -> Option<Primitive> {
    if let Some(i) = v.as_u64() {
        return Primitive::from_index(i as usize);
    }
    if let Some(s) = v.as_str() {
        if let Ok(i) = s.parse::<usize>() {
            return Primitive::from_index(i);
        }
        return Primitive::ALL.iter().copied().find(|p| p.name() == s);
    }
    if let Some(arr) = v.as_array() {
        // An 8-dim action vector (OpenFly stores those in some exports).
        let vec: Option<Vec<f32>> = arr.iter().map(|x| x.as_f64().map(|f| f as f32)).collect();
        let d = decode_action(&vec?);
        return d.valid.then_some(d.primitive);
    }
    None
}

fn index_token(v: &Value) -> Option<String> {
    match v {
        Value::Number(n) => Some(n.to_string()),
        Value::String(s) => Some(s.clone()),
        _ => None,
    }
}

/// Resolves the frame files of one record.
fn resolve_frames(root: &Path, rec: &Value, what: &str) -> Result<Vec<PathBuf>> {
    let list_field = rec.get("image_paths").or_else(|| rec.get("frames")).or_else(|| rec.get("image_path").filter(|v| v.is_array()));
    if let Some(Value::Array(items)) = list_field {
        return items
            .iter()
            .map(|v| v.as_str().map(|s| root.join(s)).ok_or_else(|| TrainerError::dataset(root, format!("{what}: frame list entries must be strings"))))
            .collect();
    }
    let dir_rel = rec
        .get("image_path")
        .and_then(|v| v.as_str())
        .ok_or_else(|| TrainerError::dataset(root, format!("{what}: no `image_path`")))?;
    let dir = root.join(dir_rel);
    if dir.is_file() {
        return Ok(vec![dir]);
    }
    if !dir.is_dir() {
        return Err(TrainerError::dataset(root, format!("{what}: image_path {} is not a directory", dir.display())));
    }
    let ids: Vec<String> = rec.get("index_list").and_then(|v| v.as_array()).map(|a| a.iter().filter_map(index_token).collect()).unwrap_or_default();
    if let Some(first) = ids.first() {
        // Find the naming pattern from the first id, then apply it to all.
        let patterns: [fn(&str) -> String; 5] = [
            |i| format!("{i}.png"),
            |i| i.parse::<u64>().map(|n| format!("{n:04}.png")).unwrap_or_default(),
            |i| i.parse::<u64>().map(|n| format!("{n:03}.png")).unwrap_or_default(),
            |i| i.parse::<u64>().map(|n| format!("{n:05}.png")).unwrap_or_default(),
            |i| i.parse::<u64>().map(|n| format!("{n:06}.png")).unwrap_or_default(),
        ];
        if let Some(pat) = patterns.iter().find(|p| { let n = p(first); !n.is_empty() && dir.join(n).is_file() }) {
            return Ok(ids.iter().map(|i| dir.join(pat(i))).collect());
        }
    }
    let mut pngs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| TrainerError::io(&dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().and_then(|e| e.to_str()).map(|e| e.eq_ignore_ascii_case("png")).unwrap_or(false))
        .collect();
    // Numeric order when the stems are numbers (10.png after 9.png).
    pngs.sort_by_key(|p| {
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        (stem.parse::<u64>().unwrap_or(u64::MAX), stem)
    });
    Ok(pngs)
}

impl Dataset {
    /// Loads the episode index of `root` and resolves every frame file.
    pub fn load(root: &Path) -> Result<Self> {
        let index_file = find_index(root)?;
        let records = read_records(&index_file)?;
        if records.is_empty() {
            return Err(TrainerError::dataset(&index_file, "no episodes"));
        }
        let mut hasher = Sha256::new();
        hasher.update(std::fs::read(&index_file).map_err(|e| TrainerError::io(&index_file, e))?);
        let mut episodes = Vec::with_capacity(records.len());
        let mut total_frames = 0usize;
        for (i, rec) in records.iter().enumerate() {
            let id = rec
                .get("episode_id")
                .or_else(|| rec.get("id"))
                .and_then(index_token)
                .unwrap_or_else(|| i.to_string());
            let what = format!("episode {id}");
            let instruction = rec
                .get("gpt_instruction")
                .and_then(|v| v.as_str())
                .ok_or_else(|| TrainerError::dataset(&index_file, format!("{what}: no `gpt_instruction` string")))?
                .to_string();
            let actions = rec
                .get("action")
                .and_then(|v| v.as_array())
                .ok_or_else(|| TrainerError::dataset(&index_file, format!("{what}: no `action` array")))?
                .iter()
                .enumerate()
                .map(|(k, a)| parse_action(a).ok_or_else(|| TrainerError::dataset(&index_file, format!("{what}: action {k} ({a}) is not a primitive"))))
                .collect::<Result<Vec<_>>>()?;
            let sample_from = match rec.get("expert_from") {
                None => 0,
                Some(v) => v
                    .as_u64()
                    .map(|k| k as usize)
                    .filter(|&k| k < actions.len())
                    .ok_or_else(|| TrainerError::dataset(&index_file, format!("{what}: expert_from {v} is not a step of its {} actions", actions.len())))?,
            };
            let frames = resolve_frames(root, rec, &what)?;
            if frames.is_empty() {
                return Err(TrainerError::dataset(&index_file, format!("{what}: no frames")));
            }
            if actions.is_empty() {
                return Err(TrainerError::dataset(&index_file, format!("{what}: no actions")));
            }
            for f in &frames {
                let len = std::fs::metadata(f)
                    .map_err(|_| TrainerError::dataset(&index_file, format!("{what}: frame {} is missing", f.display())))?
                    .len();
                hasher.update(f.strip_prefix(root).unwrap_or(f).to_string_lossy().as_bytes());
                hasher.update(len.to_le_bytes());
            }
            let poses = parse_poses(rec, actions.len()).map_err(|e| TrainerError::dataset(&index_file, format!("{what}: {e}")))?;
            episodes.push(Episode { id, instruction, actions, first_frame: total_frames, frames, sample_from, poses });
            total_frames += episodes.last().map(|e| e.frames.len()).unwrap_or(0);
        }
        Ok(Self { root: root.to_path_buf(), index_file, episodes, total_frames, fingerprint: hex::encode(hasher.finalize()) })
    }

    /// Whether sample `s` is at a decision onset ([`Episode::is_onset`]);
    /// false for a sample of no episode here.
    pub fn is_onset(&self, s: SampleRef) -> bool {
        self.episodes.get(s.episode as usize).is_some_and(|ep| ep.is_onset(s.t as usize))
    }

    /// Every sample: one per action step of every episode from its
    /// `expert_from` on, in episode order.
    pub fn samples(&self) -> Vec<SampleRef> {
        self.episodes
            .iter()
            .enumerate()
            .flat_map(|(e, ep)| (ep.sample_from..ep.actions.len()).map(move |t| SampleRef { episode: e as u32, t: t as u32 }))
            .collect()
    }

    /// Join `other` after this dataset: its episodes and frames are numbered
    /// on, and the fingerprint becomes that of both (in this order).
    pub fn append(&mut self, other: Dataset) {
        let offset = self.total_frames;
        self.episodes.extend(other.episodes.into_iter().map(|mut e| {
            e.first_frame += offset;
            e
        }));
        self.total_frames += other.total_frames;
        let mut h = Sha256::new();
        h.update(self.fingerprint.as_bytes());
        h.update(other.fingerprint.as_bytes());
        self.fingerprint = hex::encode(h.finalize());
    }

    /// The frame file with dataset-wide index `frame`.
    pub fn frame_path(&self, frame: usize) -> Option<&Path> {
        let e = self.episodes.partition_point(|ep| ep.first_frame + ep.frames.len() <= frame);
        let ep = self.episodes.get(e)?;
        ep.frames.get(frame.checked_sub(ep.first_frame)?).map(|p| p.as_path())
    }

    /// Every instruction (the tokenizer's corpus).
    pub fn instructions(&self) -> Vec<String> {
        self.episodes.iter().map(|e| e.instruction.clone()).collect()
    }

    /// The odometry at a sample's step: distance flown, yaw turned and the
    /// current leg's distance over the episode's poses `0 ..= t` (`worldfly_proto::Odometry::from_poses`,
    /// the function the sim-client applies to its UAV's poses).
    pub fn odometry(&self, s: SampleRef) -> Result<Odometry> {
        let ep = self.episode_of(s)?;
        let track = ep.poses.as_ref().ok_or_else(|| {
            TrainerError::dataset(&self.index_file, format!("episode {}: no `pos` / `yaw` arrays, which --odometry-conditioning needs", ep.id))
        })?;
        let end = (s.t as usize + 1).min(track.positions.len());
        Ok(Odometry::from_poses(&track.positions[..end], &track.yaws[..end]))
    }

    /// The parts of a sample.
    pub fn parts(&self, s: SampleRef, history_length: usize, chunk_length: usize) -> Result<SampleParts> {
        Ok(sample_parts(self.episode_of(s)?, s.t as usize, history_length, chunk_length))
    }

    /// The episode a sample belongs to.
    fn episode_of(&self, s: SampleRef) -> Result<&Episode> {
        self.episodes
            .get(s.episode as usize)
            .ok_or_else(|| TrainerError::dataset(&self.root, format!("no episode {}", s.episode)))
    }
}

/// Decodes a PNG and resizes it to `height x width` with the model crate's
/// [`resize_to_model`], the same function the server applies to request
/// frames: RGB bytes, row-major HWC.
pub fn load_frame(path: &Path, height: usize, width: usize) -> Result<Vec<u8>> {
    let img = image::open(path).map_err(|e| TrainerError::Image { path: path.to_path_buf(), reason: e.to_string() })?;
    Ok(resize_to_model(img.to_rgb8(), width as u32, height as u32).into_raw())
}

/// Purposes of the derived random streams (so shuffling, noise and
/// validation draws never share a stream).
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub enum Stream {
    Shuffle = 1,
    Noise = 2,
    Vae = 3,
    Validation = 4,
    Holdout = 5,
    Init = 6,
}

/// The ChaCha8 generator for `(seed, purpose, index)`: the trainer never keeps
/// a running RNG across steps, it re-derives one per step from these three
/// numbers, which is the whole RNG state a checkpoint needs.
pub fn rng_for(seed: u64, purpose: Stream, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (purpose as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    rng.set_stream(index);
    rng
}

/// Deterministic epoch-wise shuffling over `n` samples.
#[derive(Debug, Clone)]
pub struct BatchSampler {
    n: usize,
    batch_size: usize,
    seed: u64,
    cached: Option<(u64, Vec<u32>)>,
}

/// Where the sampler is: the data cursor stored in checkpoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DataCursor {
    pub epoch: u64,
    pub position_in_epoch: u64,
    pub samples_seen: u64,
}

impl BatchSampler {
    pub fn new(n: usize, batch_size: usize, seed: u64) -> Result<Self> {
        if n == 0 {
            return Err(TrainerError::config("data", "the dataset has no samples"));
        }
        if batch_size == 0 {
            return Err(TrainerError::config("batch_size", "must be at least 1"));
        }
        Ok(Self { n, batch_size, seed, cached: None })
    }

    fn permutation(&mut self, epoch: u64) -> &[u32] {
        let fresh = !matches!(&self.cached, Some((e, _)) if *e == epoch);
        if fresh {
            let mut p: Vec<u32> = (0..self.n as u32).collect();
            p.shuffle(&mut rng_for(self.seed, Stream::Shuffle, epoch));
            self.cached = Some((epoch, p));
        }
        match &self.cached {
            Some((_, p)) => p,
            None => &[],
        }
    }

    /// Sample indices of the batch of step `step` (0-based).
    pub fn batch(&mut self, step: u64) -> Vec<usize> {
        let start = step * self.batch_size as u64;
        let n = self.n as u64;
        (start..start + self.batch_size as u64)
            .map(|pos| {
                let (epoch, i) = (pos / n, (pos % n) as usize);
                self.permutation(epoch)[i] as usize
            })
            .collect()
    }

    /// The cursor after `steps` steps.
    pub fn cursor(&self, steps: u64) -> DataCursor {
        let seen = steps * self.batch_size as u64;
        DataCursor { epoch: seen / self.n as u64, position_in_epoch: seen % self.n as u64, samples_seen: seen }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(frames: usize, actions: &[Primitive]) -> Episode {
        Episode {
            id: "e".into(),
            instruction: "fly".into(),
            actions: actions.to_vec(),
            frames: (0..frames).map(|i| PathBuf::from(format!("{i}.png"))).collect(),
            first_frame: 100,
            sample_from: 0,
            poses: None,
        }
    }

    #[test]
    fn poses_are_read_per_action_and_bad_ones_are_named() {
        let rec = |pos: Value, yaw: Value| serde_json::json!({ "pos": pos, "yaw": yaw });
        let good = parse_poses(&rec(serde_json::json!([[0, 0, 5], [0, 3, 5.5]]), serde_json::json!([0, 0.5])), 2).unwrap().unwrap();
        assert_eq!(good.positions, vec![[0.0, 0.0, 5.0], [0.0, 3.0, 5.5]]);
        assert_eq!(good.yaws, vec![0.0, 0.5]);
        assert_eq!(parse_poses(&serde_json::json!({}), 2).unwrap(), None);
        let err = |pos: Value, yaw: Value| parse_poses(&rec(pos, yaw), 2).unwrap_err();
        assert!(err(serde_json::json!([[0, 0, 5]]), serde_json::json!([0, 0])).contains("`pos` has 1 entries for 2 actions"));
        assert!(err(serde_json::json!([[0, 0, 5], [0, 3]]), serde_json::json!([0, 0])).contains("`pos[1]`"));
        assert!(err(serde_json::json!([[0, 0, 5], [0, 3, 5]]), serde_json::json!([0, "x"])).contains("`yaw[1]`"));
        assert!(parse_poses(&serde_json::json!({ "pos": [[0, 0, 5], [0, 3, 5]] }), 2).unwrap_err().contains("without `yaw`"));
    }

    #[test]
    fn samples_repeat_first_and_last_frames_and_pad_with_stop() {
        use Primitive::*;
        let e = ep(6, &[Forward3m, TurnLeft30, Forward6m, Up3m, Stop]);
        let s0 = sample_parts(&e, 0, 3, 4);
        assert_eq!(s0.history, vec![100, 100, 100]);
        assert_eq!(s0.future, vec![101, 102, 103, 104]);
        assert_eq!(s0.actions, vec![Forward3m, TurnLeft30, Forward6m, Up3m]);
        let s1 = sample_parts(&e, 1, 3, 4);
        assert_eq!(s1.history, vec![100, 100, 101]);
        let s3 = sample_parts(&e, 3, 3, 4);
        assert_eq!(s3.history, vec![101, 102, 103]);
        assert_eq!(s3.future, vec![104, 105, 105, 105]);
        assert_eq!(s3.actions, vec![Up3m, Stop, Stop, Stop]);
    }

    #[test]
    fn onsets_are_the_first_step_of_a_turn_or_a_stop() {
        use Primitive::*;
        let e = ep(9, &[TurnLeft30, TurnLeft30, Forward9m, Forward6m, TurnRight30, TurnRight30, TurnLeft30, Forward3m, Stop]);
        let onsets: Vec<usize> = (0..9).filter(|&t| e.is_onset(t)).collect();
        // The start turn, the right turn's first step, the reversal to the left, the stop;
        // not the turns' later steps nor the change of forward speed.
        assert_eq!(onsets, vec![0, 4, 6, 8]);
        assert!(!ep(2, &[Forward9m, Forward9m]).is_onset(0), "a forward start is no onset");
    }

    #[test]
    fn oversampling_repeats_onsets_only() {
        use Primitive::*;
        let ds = Dataset {
            root: PathBuf::from("d"),
            index_file: PathBuf::from("d/train.json"),
            episodes: vec![ep(4, &[TurnRight30, TurnRight30, Forward9m, Stop])],
            total_frames: 4,
            fingerprint: String::new(),
        };
        let samples = ds.samples();
        assert_eq!(oversample_onsets(&ds, &samples, 1), samples);
        let t_of = |v: Vec<SampleRef>| v.into_iter().map(|s| s.t).collect::<Vec<_>>();
        assert_eq!(t_of(oversample_onsets(&ds, &samples, 3)), vec![0, 0, 0, 1, 2, 3, 3, 3]);
    }

    #[test]
    fn batches_depend_only_on_seed_and_step_and_cover_each_epoch() {
        let mut a = BatchSampler::new(10, 4, 7).ok().into_iter().next().map(Ok).unwrap_or_else(|| Err(()));
        let Ok(ref mut a) = a else { panic!("sampler") };
        let first: Vec<Vec<usize>> = (0..5).map(|k| a.batch(k)).collect();
        let Ok(mut b) = BatchSampler::new(10, 4, 7) else { panic!("sampler") };
        // Out of order: same answers.
        assert_eq!(b.batch(3), first[3]);
        assert_eq!(b.batch(0), first[0]);
        let mut epoch0: Vec<usize> = first.iter().flatten().take(10).copied().collect();
        epoch0.sort();
        assert_eq!(epoch0, (0..10).collect::<Vec<_>>());
        let Ok(mut c) = BatchSampler::new(10, 4, 8) else { panic!("sampler") };
        assert_ne!(c.batch(0), first[0]);
        assert_eq!(a.cursor(3), DataCursor { epoch: 1, position_in_epoch: 2, samples_seen: 12 });
    }
}
