//! A synthetic dataset in exactly the layout `sim-client datagen` writes
//! (`DIR/{split}.json` with OpenFly field names, `DIR/images/{id}/{k:03}.png`,
//! one frame per action, the final Stop included). For tests and throughput
//! measurements without the simulator: each instruction names one motion
//! the episode repeats, and frames are coloured by episode and step, so
//! the policy has something learnable.

use std::path::Path;

use crate::atomic;
use crate::error::{Result, TrainerError};

/// Writes `episodes` episodes of `steps` actions (`steps` frames of
/// `size x size`) into `dir` as split `split`.
pub fn write_dataset(dir: &Path, split: &str, episodes: usize, steps: usize, size: u32) -> Result<()> {
    let instructions = [
        ("fly forward along the street until the red tower", 1usize),
        ("turn left at the crossing and hold", 2),
        ("climb up above the roofs", 4),
        ("move to the right of the tall tower", 7),
    ];
    let steps = steps.max(1);
    let mut records = Vec::with_capacity(episodes);
    for e in 0..episodes {
        let (text, action) = instructions[e % instructions.len()];
        let id = format!("{split}-{e:05}");
        let rel = format!("images/{id}");
        let folder = dir.join(&rel);
        std::fs::create_dir_all(&folder).map_err(|err| TrainerError::io(&folder, err))?;
        for k in 0..steps {
            let img = image::RgbImage::from_fn(size, size, |x, y| {
                let s = 224.0 / size as f32;
                let (x, y) = ((x as f32 * s) as u32, (y as f32 * s) as u32);
                let r = ((x + k as u32 * 20) % 256) as u8;
                let g = ((y + e as u32 * 60) % 256) as u8;
                let b = (((x + y) / 2 + action as u32 * 40) % 256) as u8;
                image::Rgb([r, g, b])
            });
            let path = folder.join(format!("{k:03}.png"));
            img.save(&path).map_err(|err| TrainerError::Image { path: path.clone(), reason: err.to_string() })?;
        }
        let mut actions = vec![action; steps - 1];
        actions.push(0);
        records.push(serde_json::json!({
            "id": id,
            "image_path": rel,
            "gpt_instruction": text,
            "action": actions,
            "index_list": (0..steps).map(|k| k.to_string()).collect::<Vec<_>>(),
            "pos": (0..steps).map(|k| [k as f64 * 3.0, 0.0, 10.0]).collect::<Vec<_>>(),
            "yaw": vec![0.0; steps],
            "map": "synthetic", "intersection": 0, "split": split,
            "goal": [steps as f64 * 3.0, 0.0, 10.0], "expert_length": steps as f64 * 3.0,
        }));
    }
    atomic::write_json(&dir.join(format!("{split}.json")), &records)
}
