//! Dataset export in OpenFly's episode format, one PNG per step.
//!
//! Layout of `DIR`:
//! - `DIR/{split}.json`: a JSON list, one object per episode, in split order, with
//!   OpenFly's fields `image_path` (folder of the episode's frames, relative to
//!   `DIR`), `gpt_instruction`, `action` (primitive indices, the final Stop
//!   included), `index_list` (frame ids as strings, `"0"`, `"1"`, ...), `pos`
//!   (`[x, y, z]` per step) and `yaw` (radians per step; the start yaw is
//!   `yaw[0]`), plus ours: `id`, `map`, `intersection`, `split`, `goal`,
//!   `expert_length`, and for takeover episodes (`sim-client takeover`)
//!   `expert_from`: the first step whose action is the expert's (the steps
//!   before it are the policy's flight, history for the trainer but not
//!   samples).
//! - `DIR/images/{id}/{k:03}.png`: the 224x224 first-person frame observed
//!   before action `k` (so frame `k` pairs with `action[k]`, `pos[k]`, `yaw[k]`).
//!
//! Frames are rendered in parallel across episodes; file contents do not depend
//! on the order the threads finish in.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::episodes::{Episode, Split};
use crate::render::{CameraParams, Renderer};
use crate::splits::Benchmark;

/// One entry of `{split}.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OpenFlyEpisode {
    pub id: String,
    pub image_path: String,
    pub gpt_instruction: String,
    pub action: Vec<usize>,
    pub index_list: Vec<String>,
    pub pos: Vec<[f64; 3]>,
    pub yaw: Vec<f64>,
    pub map: String,
    pub intersection: usize,
    pub split: Split,
    pub goal: [f64; 3],
    pub expert_length: f64,
    /// Takeover episodes: index of the first expert action (absent: 0, the
    /// whole episode is the expert's).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub expert_from: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

impl OpenFlyEpisode {
    pub fn from_episode(e: &Episode) -> Self {
        let poses = e.expert_poses();
        OpenFlyEpisode {
            id: e.id.clone(),
            image_path: format!("images/{}", e.id),
            gpt_instruction: e.instruction.clone(),
            action: e.expert_actions.iter().map(|a| a.index()).collect(),
            index_list: (0..poses.len()).map(|k| k.to_string()).collect(),
            pos: poses.iter().map(|p| p.position).collect(),
            yaw: poses.iter().map(|p| p.yaw).collect(),
            map: e.map.clone(),
            intersection: e.intersection,
            split: e.split,
            goal: e.goal,
            expert_length: e.expert_length,
            expert_from: 0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatagenError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Image { path: PathBuf, source: image::ImageError },
    #[error("encoding {path}: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
    #[error("episode {episode}: no map named {map:?}")]
    UnknownMap { episode: String, map: String },
}

/// Write the episodes' index and frames under `dir`. `on_episode` is called once
/// per finished episode (from worker threads), e.g. to advance a progress bar.
pub fn export(
    bench: &Benchmark,
    split: Split,
    episodes: &[Episode],
    dir: &Path,
    camera: &CameraParams,
    on_episode: &(dyn Fn() + Sync),
) -> Result<PathBuf, DatagenError> {
    export_from(bench, split, episodes, &vec![0; episodes.len()], dir, camera, on_episode)
}

/// [`export`] with each episode's `expert_from` (takeover episodes).
pub fn export_from(
    bench: &Benchmark,
    split: Split,
    episodes: &[Episode],
    expert_from: &[usize],
    dir: &Path,
    camera: &CameraParams,
    on_episode: &(dyn Fn() + Sync),
) -> Result<PathBuf, DatagenError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DatagenError::Io { path: path.clone(), source }
    };
    std::fs::create_dir_all(dir.join("images")).map_err(io(dir))?;
    // One renderer per map, shared by all threads.
    let mut renderers: Vec<(String, Renderer)> = Vec::new();
    for ctx in &bench.contexts {
        if episodes.iter().any(|e| e.map == ctx.map.name) {
            renderers.push((ctx.map.name.clone(), Renderer::new(&ctx.map)));
        }
    }
    let entries: Vec<OpenFlyEpisode> = episodes
        .iter()
        .zip(expert_from.iter().chain(std::iter::repeat(&0)))
        .map(|(e, &k)| OpenFlyEpisode { expert_from: k, ..OpenFlyEpisode::from_episode(e) })
        .collect();
    entries.par_iter().zip(episodes.par_iter()).try_for_each(|(entry, e)| -> Result<(), DatagenError> {
        let renderer = renderers
            .iter()
            .find(|(n, _)| *n == e.map)
            .map(|(_, r)| r)
            .ok_or_else(|| DatagenError::UnknownMap { episode: e.id.clone(), map: e.map.clone() })?;
        let folder = dir.join(&entry.image_path);
        std::fs::create_dir_all(&folder).map_err(io(&folder))?;
        let mut img = image::RgbImage::new(camera.width.max(1), camera.height.max(1));
        for (k, pose) in e.expert_poses().iter().enumerate() {
            renderer.render(pose, camera, &mut img);
            let path = folder.join(format!("{k:03}.png"));
            img.save_with_format(&path, image::ImageFormat::Png).map_err(|source| DatagenError::Image { path: path.clone(), source })?;
        }
        on_episode();
        Ok(())
    })?;
    // The index last, through a temporary file: a directory with an index
    // is complete.
    let index = dir.join(format!("{}.json", split.name()));
    let text = serde_json::to_string(&entries).map_err(|source| DatagenError::Json { path: index.clone(), source })?;
    let tmp = dir.join(format!(".{}.json.tmp", split.name()));
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &index).map_err(io(&index))?;
    Ok(index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn export_is_openfly_shaped_and_deterministic() {
        let b = crate::splits::two_map_test_benchmark("d");
        let eps = b.generate(Split::Hard, 0, 2).unwrap();
        let cam = CameraParams { width: 32, height: 24, hfov_deg: 90.0 };
        let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let index = export(&b, Split::Hard, &eps, d1.path(), &cam, &|| {}).unwrap();
        export(&b, Split::Hard, &eps, d2.path(), &cam, &|| {}).unwrap();
        let text = std::fs::read_to_string(&index).unwrap();
        assert_eq!(text, std::fs::read_to_string(d2.path().join("hard.json")).unwrap());
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let first = &v[0];
        for field in ["image_path", "gpt_instruction", "action", "index_list", "pos", "yaw", "map", "intersection", "split", "goal", "expert_length"] {
            assert!(!first[field].is_null(), "missing {field}");
        }
        for e in &eps {
            let n = e.expert_actions.len();
            let folder = d1.path().join("images").join(&e.id);
            assert_eq!(std::fs::read_dir(&folder).unwrap().count(), n, "one frame per action");
            for k in [0, n - 1] {
                let name = format!("{k:03}.png");
                let a = std::fs::read(folder.join(&name)).unwrap();
                assert_eq!(a, std::fs::read(d2.path().join("images").join(&e.id).join(&name)).unwrap());
                let img = image::load_from_memory(&a).unwrap();
                assert_eq!((img.width(), img.height()), (32, 24));
            }
        }
        assert_eq!(first["action"].as_array().unwrap().last().unwrap(), 0, "ends with Stop");
        assert_eq!(first["index_list"][1], "1");
    }
}
