//! `--save-frames`: each episode's first-person frames, and the imagined
//! future frames beside the real ones, as PNG contact sheets under `OUT/frames/`.
//!
//! Per episode (`<id>` made file-safe by [`crate::report::file_stem`]):
//!
//! - `<id>.png`: the FPV frames the policy was given, one per step in step
//!   order, [`STRIP_COLUMNS`] per row, left to right then top to bottom;
//! - `<id>-imagined.png` (only when imagined frames were pushed): one row per
//!   planning step that returned imagined frames: the imagined frames
//!   (prediction for step t+1, t+2, ...) on the left, a wider gap, then the
//!   real frames they are compared with in the same order on the right. Every
//!   cell has the size of the first imagined frame; real frames of another size
//!   are resized with the Triangle filter, as [`crate::imagination::compare`]
//!   does. A missing real frame (the rollout ended early) is left dark;
//! - `<id>.json`: which step each row / cell is (`observation_steps`,
//!   `imagined_steps`) and the cell sizes, since the PNGs carry no text.
//!
//! # Use
//!
//! A loop that drives [`crate::eval::EpisodeRunner`] itself (the server
//! policy) keeps one [`EpisodeFrames`] per episode:
//!
//! ```no_run
//! # use worldfly_sim::frames_out::{EpisodeFrames, FRAMES_DIR};
//! # fn demo(out: &std::path::Path, id: &str, step: usize, frame: &image::RgbImage,
//! #         imagined: &[image::RgbImage], real: &[image::RgbImage]) -> Result<(), Box<dyn std::error::Error>> {
//! let mut frames = EpisodeFrames::new(id);
//! // every step, before calling Plan: the newest history frame
//! frames.push_observation(step, frame);
//! // when Plan returned imagined frames, with the frames rendered for them
//! frames.push_imagined(step, imagined, real);
//! // when the episode is over
//! frames.write(&out.join(FRAMES_DIR))?;
//! # Ok(()) }
//! ```
//!
//! A [`Policy`] run through [`crate::eval::run_split`] is wrapped in a
//! [`FrameRecorder`] instead, which does the same from the observations (call
//! [`FrameRecorder::finish`] after the run for the last episode).

use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::episodes::Episode;
use crate::policy::{ActionChunk, Observation, Policy, PolicyError};
use crate::report::file_stem;

/// Sub-folder of a run's out dir holding the saved frames.
pub const FRAMES_DIR: &str = "frames";
/// FPV frames per row of `<id>.png`.
pub const STRIP_COLUMNS: usize = 10;
/// Pixels between cells.
const GAP: u32 = 2;
/// Pixels between the imagined and the real half of a row.
const HALF_GAP: u32 = 12;
const BACKGROUND: Rgb<u8> = Rgb([40, 40, 40]);

#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("writing {path}: {source}")]
    Encode { path: PathBuf, source: image::ImageError },
    #[error("{path}: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
}

/// The files [`EpisodeFrames::write`] writes for episode `id` into `dir`, in
/// the order FPV sheet, imagined sheet (whether or not they exist).
pub fn files_of(dir: &Path, id: &str) -> [PathBuf; 2] {
    let stem = file_stem(id);
    [dir.join(format!("{stem}.png")), dir.join(format!("{stem}-imagined.png"))]
}

/// `<id>.json`: what the cells of the sheets are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FramesIndex {
    pub id: String,
    /// Step of each FPV cell, in sheet order.
    pub observation_steps: Vec<usize>,
    /// FPV cell size (the largest frame), pixels `[width, height]`.
    pub observation_cell: [u32; 2],
    pub columns: usize,
    /// Planning step of each imagined row, top to bottom.
    pub imagined_steps: Vec<usize>,
    /// Imagined / real frames per row, in the same order.
    pub imagined_frames: Vec<usize>,
    pub real_frames: Vec<usize>,
    /// Cell size of the imagined sheet, `[width, height]` (0 without one).
    pub imagined_cell: [u32; 2],
}

struct Rollout {
    step: usize,
    imagined: Vec<RgbImage>,
    real: Vec<RgbImage>,
}

/// The frames of one episode, collected step by step. See the module docs.
pub struct EpisodeFrames {
    id: String,
    observations: Vec<(usize, RgbImage)>,
    rollouts: Vec<Rollout>,
}

impl EpisodeFrames {
    pub fn new(id: impl Into<String>) -> Self {
        EpisodeFrames { id: id.into(), observations: Vec::new(), rollouts: Vec::new() }
    }

    pub fn id(&self) -> &str {
        &self.id
    }

    /// The FPV frame seen at `step`. Pushing the same step again replaces its
    /// frame (a retried Plan call observes the same frame twice).
    pub fn push_observation(&mut self, step: usize, frame: &RgbImage) {
        match self.observations.iter_mut().find(|(s, _)| *s == step) {
            Some(slot) => slot.1 = frame.clone(),
            None => self.observations.push((step, frame.clone())),
        }
    }

    /// The imagined future frames returned at `step` and the real rendered
    /// frames they are compared with (same order; `real` may be shorter when
    /// the rollout ended early). An empty `imagined` is ignored.
    pub fn push_imagined(&mut self, step: usize, imagined: &[RgbImage], real: &[RgbImage]) {
        if imagined.is_empty() {
            return;
        }
        self.rollouts.push(Rollout { step, imagined: imagined.to_vec(), real: real.to_vec() });
    }

    pub fn observations(&self) -> usize {
        self.observations.len()
    }
    pub fn rollouts(&self) -> usize {
        self.rollouts.len()
    }

    /// Write the sheets and the index into `dir` (created if needed). Returns
    /// the files written; nothing is written for an episode without frames.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, FramesError> {
        if self.observations.is_empty() && self.rollouts.is_empty() {
            return Ok(Vec::new());
        }
        std::fs::create_dir_all(dir).map_err(|source| FramesError::Io { path: dir.to_path_buf(), source })?;
        let [fpv_path, imagined_path] = files_of(dir, &self.id);
        let mut written = Vec::new();
        let mut obs: Vec<&(usize, RgbImage)> = self.observations.iter().collect();
        obs.sort_by_key(|(s, _)| *s);
        let observation_cell = max_size(obs.iter().map(|(_, f)| f));
        if !obs.is_empty() {
            let sheet = grid(&obs.iter().map(|(_, f)| f).collect::<Vec<_>>(), observation_cell, STRIP_COLUMNS);
            save(&sheet, &fpv_path)?;
            written.push(fpv_path);
        }
        let imagined_cell = self.rollouts.first().map_or([0, 0], |r| [r.imagined[0].width(), r.imagined[0].height()]);
        if !self.rollouts.is_empty() {
            save(&self.imagined_sheet(imagined_cell), &imagined_path)?;
            written.push(imagined_path);
        }
        let index = FramesIndex {
            id: self.id.clone(),
            observation_steps: obs.iter().map(|(s, _)| *s).collect(),
            observation_cell,
            columns: STRIP_COLUMNS,
            imagined_steps: self.rollouts.iter().map(|r| r.step).collect(),
            imagined_frames: self.rollouts.iter().map(|r| r.imagined.len()).collect(),
            real_frames: self.rollouts.iter().map(|r| r.real.len()).collect(),
            imagined_cell,
        };
        let json_path = dir.join(format!("{}.json", file_stem(&self.id)));
        let text = serde_json::to_string_pretty(&index).map_err(|source| FramesError::Json { path: json_path.clone(), source })?;
        std::fs::write(&json_path, text).map_err(|source| FramesError::Io { path: json_path.clone(), source })?;
        written.push(json_path);
        Ok(written)
    }

    fn imagined_sheet(&self, cell: [u32; 2]) -> RgbImage {
        let k = self.rollouts.iter().map(|r| r.imagined.len()).max().unwrap_or(0) as u32;
        let half = k * cell[0] + k.saturating_sub(1) * GAP;
        let rows = self.rollouts.len() as u32;
        let mut sheet = RgbImage::from_pixel(2 * half + HALF_GAP, rows * cell[1] + rows.saturating_sub(1) * GAP, BACKGROUND);
        for (row, r) in self.rollouts.iter().enumerate() {
            let y = row as u32 * (cell[1] + GAP);
            for (half_index, frames) in [&r.imagined, &r.real].into_iter().enumerate() {
                let x0 = half_index as u32 * (half + HALF_GAP);
                for (col, f) in frames.iter().take(k as usize).enumerate() {
                    let fitted = fit(f, cell);
                    image::imageops::replace(&mut sheet, fitted.as_ref(), i64::from(x0 + col as u32 * (cell[0] + GAP)), i64::from(y));
                }
            }
        }
        sheet
    }
}

/// `frame` at exactly `cell` size (borrowed when it already is).
fn fit(frame: &RgbImage, cell: [u32; 2]) -> std::borrow::Cow<'_, RgbImage> {
    if frame.dimensions() == (cell[0], cell[1]) || frame.width() == 0 || frame.height() == 0 {
        std::borrow::Cow::Borrowed(frame)
    } else {
        std::borrow::Cow::Owned(image::imageops::resize(frame, cell[0], cell[1], FilterType::Triangle))
    }
}

fn max_size<'a>(frames: impl Iterator<Item = &'a RgbImage>) -> [u32; 2] {
    frames.fold([0, 0], |m, f| [m[0].max(f.width()), m[1].max(f.height())])
}

/// Frames in a grid of `columns`, each at the top left of its `cell`.
fn grid(frames: &[&RgbImage], cell: [u32; 2], columns: usize) -> RgbImage {
    let cols = frames.len().clamp(1, columns.max(1)) as u32;
    let rows = frames.len().div_ceil(columns.max(1)).max(1) as u32;
    let mut sheet = RgbImage::from_pixel(cols * cell[0] + (cols - 1) * GAP, rows * cell[1] + (rows - 1) * GAP, BACKGROUND);
    for (k, f) in frames.iter().enumerate() {
        let (c, r) = ((k as u32) % cols, (k as u32) / cols);
        image::imageops::replace(&mut sheet, *f, i64::from(c * (cell[0] + GAP)), i64::from(r * (cell[1] + GAP)));
    }
    sheet
}

fn save(img: &RgbImage, path: &Path) -> Result<(), FramesError> {
    img.save(path).map_err(|source| FramesError::Encode { path: path.to_path_buf(), source })
}

/// Wraps a policy so that every observation it is given is collected and each
/// episode's frames are written to `dir` (for `--save-frames` with the
/// built-in policies). It asks the evaluator for frames
/// ([`Policy::needs_frames`] is true), so the run renders even for policies
/// that would not need them. An episode's frames are written when the next
/// episode starts; call [`finish`](Self::finish) after the run for the last.
/// The frame after the final action is not part of the sheet: the policy never
/// sees it.
pub struct FrameRecorder {
    inner: Box<dyn Policy>,
    dir: PathBuf,
    current: Option<EpisodeFrames>,
}

impl FrameRecorder {
    pub fn new(inner: Box<dyn Policy>, dir: impl Into<PathBuf>) -> Self {
        FrameRecorder { inner, dir: dir.into(), current: None }
    }

    /// Write the frames of the episode in progress (if any).
    pub fn finish(&mut self) -> Result<Vec<PathBuf>, FramesError> {
        match self.current.take() {
            Some(frames) => frames.write(&self.dir),
            None => Ok(Vec::new()),
        }
    }
}

impl Policy for FrameRecorder {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn needs_frames(&self) -> bool {
        true
    }
    fn reset(&mut self, episode: &Episode) -> Result<(), PolicyError> {
        self.finish().map_err(|e| PolicyError::Failed { policy: self.inner.name().to_string(), message: format!("--save-frames: {e}") })?;
        self.current = Some(EpisodeFrames::new(episode.id.clone()));
        self.inner.reset(episode)
    }
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionChunk, PolicyError> {
        if let (Some(frames), Some(newest)) = (self.current.as_mut(), obs.frames.last()) {
            frames.push_observation(obs.step, newest);
        }
        self.inner.act(obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(w: u32, h: u32, v: u8) -> RgbImage {
        RgbImage::from_pixel(w, h, Rgb([v, v, v]))
    }

    #[test]
    fn the_fpv_sheet_is_a_grid_in_step_order() {
        let dir = tempfile::tempdir().unwrap();
        let mut f = EpisodeFrames::new("easy-00001");
        // Pushed out of order, and step 3 twice (the later frame wins).
        for (step, v) in [(1usize, 10u8), (0, 0), (3, 99), (2, 20), (3, 30)] {
            f.push_observation(step, &flat(4, 3, v));
        }
        for step in 4..12 {
            f.push_observation(step, &flat(4, 3, 10 * step as u8));
        }
        let written = f.write(dir.path()).unwrap();
        assert_eq!(written, vec![dir.path().join("easy-00001.png"), dir.path().join("easy-00001.json")]);
        let sheet = image::open(&written[0]).unwrap().to_rgb8();
        // 12 frames, 10 per row: 2 rows.
        assert_eq!(sheet.dimensions(), (10 * 4 + 9 * GAP, 2 * 3 + GAP));
        for step in 0..12u32 {
            let (c, r) = (step % 10, step / 10);
            assert_eq!(sheet.get_pixel(c * (4 + GAP), r * (3 + GAP))[0], 10 * step as u8, "step {step}");
        }
        let index: FramesIndex = serde_json::from_str(&std::fs::read_to_string(&written[1]).unwrap()).unwrap();
        assert_eq!(index.observation_steps, (0..12).collect::<Vec<_>>());
        assert!(index.imagined_steps.is_empty());
    }

    #[test]
    fn imagined_frames_sit_beside_the_resized_real_ones() {
        let dir = tempfile::tempdir().unwrap();
        let mut f = EpisodeFrames::new("hard-00000");
        f.push_observation(0, &flat(16, 12, 1));
        f.push_imagined(0, &[flat(4, 3, 50), flat(4, 3, 60)], &[flat(16, 12, 150), flat(16, 12, 160)]);
        // A rollout cut short: one real frame for two imagined.
        f.push_imagined(1, &[flat(4, 3, 70), flat(4, 3, 80)], &[flat(4, 3, 170)]);
        f.push_imagined(2, &[], &[]);
        assert_eq!(f.rollouts(), 2);
        let written = f.write(dir.path()).unwrap();
        assert_eq!(written.len(), 3);
        let sheet = image::open(dir.path().join("hard-00000-imagined.png")).unwrap().to_rgb8();
        let half = 2 * 4 + GAP;
        assert_eq!(sheet.dimensions(), (2 * half + HALF_GAP, 2 * 3 + GAP));
        let px = |x: u32, y: u32| sheet.get_pixel(x, y)[0];
        let real_x = half + HALF_GAP;
        assert_eq!((px(0, 0), px(4 + GAP, 0)), (50, 60));
        assert_eq!((px(real_x, 0), px(real_x + 4 + GAP, 0)), (150, 160), "16x12 real frames resized to 4x3");
        assert_eq!((px(0, 3 + GAP), px(real_x, 3 + GAP)), (70, 170));
        assert_eq!(px(real_x + 4 + GAP, 3 + GAP), BACKGROUND[0], "the missing real frame stays dark");
        let index: FramesIndex = serde_json::from_str(&std::fs::read_to_string(dir.path().join("hard-00000.json")).unwrap()).unwrap();
        assert_eq!((index.imagined_steps, index.real_frames, index.imagined_cell), (vec![0, 1], vec![2, 1], [4, 3]));
    }

    #[test]
    fn nothing_is_written_without_frames_and_ids_stay_in_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        assert!(EpisodeFrames::new("x").write(dir.path()).unwrap().is_empty());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let mut f = EpisodeFrames::new("../escape");
        f.push_observation(0, &flat(2, 2, 1));
        let written = f.write(dir.path()).unwrap();
        assert!(written.iter().all(|p| p.parent() == Some(dir.path())), "{written:?}");
    }

    const XCAMERA: crate::uav::testworld::XCamera = crate::uav::testworld::XCamera { width: 3, height: 2 };

    #[test]
    fn the_recorder_saves_every_episode_of_a_run() {
        use crate::eval::{run_split, EvalConfig, EvalRun};
        use crate::policy::ExpertPolicy;
        use crate::uav::{testworld::Boxes, Kinematics};
        use worldfly_proto::action::Primitive;
        let world = Boxes(vec![]);
        let kin = Kinematics::new(&world, 1.0);
        let eps: Vec<Episode> = (0..2)
            .map(|k| Episode {
                id: format!("easy-{k:05}"),
                split: crate::episodes::Split::Easy,
                map: "test".into(),
                intersection: 0,
                candidate: 0,
                start: crate::pose::Pose::new([0.0, 0.0, 10.0], 0.0),
                goal: [18.0, 0.0, 10.0],
                instruction: "Fly east and stop.".into(),
                instruction_phrases: vec![],
                expert_length: 18.0,
                expert_actions: vec![Primitive::Forward9m, Primitive::Forward9m, Primitive::Stop],
            })
            .collect();
        let out = tempfile::tempdir().unwrap();
        let frames_dir = out.path().join(FRAMES_DIR);
        let lookup = |_: &Episode| Some((kin, Some(&XCAMERA as &dyn crate::eval::Camera)));
        let mut recorder = FrameRecorder::new(Box::new(ExpertPolicy::default()), &frames_dir);
        let run = EvalRun { split: "easy", episode_seed: 0, policy_seed: None, config: EvalConfig::default(), out_dir: None, resume: false, progress: None };
        let summary = run_split(&run, &mut recorder, &eps, &lookup).unwrap();
        assert_eq!((summary.policy.as_str(), summary.sr), ("expert", 1.0));
        // The first episode was written when the second started, the second by finish().
        assert!(frames_dir.join("easy-00000.png").is_file());
        assert!(!frames_dir.join("easy-00001.png").exists());
        assert_eq!(recorder.finish().unwrap().len(), 2);
        let sheet = image::open(frames_dir.join("easy-00001.png")).unwrap().to_rgb8();
        // Three observations (x = 0, 9, 18) before the three actions.
        assert_eq!(sheet.dimensions(), (3 * 3 + 2 * GAP, 2));
        let xs: Vec<u8> = (0..3).map(|k| sheet.get_pixel(k * (3 + GAP), 0)[0]).collect();
        assert_eq!(xs, vec![0, 9, 18]);
        assert!(recorder.finish().unwrap().is_empty(), "nothing left to write");
    }
}
