//! Training checkpoints: `<work>/checkpoints/step-<NNNNNNNN>/` directories
//! written atomically ([`crate::atomic::write_dir`]) with a `manifest.json`
//! that lists the SHA-256 and size of every other file.
//!
//! A checkpoint holds `model.safetensors` (trainable parameters),
//! `optimizer.safetensors` (AdamW moments), `state.json` ([`TrainState`]:
//! step, optimizer step count, schedule, RNG derivation, data cursor), and
//! with `--ema-decay` `ema.safetensors` (the weight average, [`crate::ema`]).
//! [`verify`] checks the manifest before anything is loaded: a truncated or
//! altered file, a missing file or a missing manifest is a
//! [`TrainerError::CorruptCheckpoint`] naming the file, never a silent load
//! and never a silent fall-back to an older checkpoint (the user decides).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic;
use crate::error::{Result, TrainerError};

/// Name of the manifest inside a checkpoint directory.
pub const MANIFEST: &str = "manifest.json";
/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;

/// One file of a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    pub sha256: String,
    pub bytes: u64,
}

/// `manifest.json`: what a complete checkpoint contains.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub step: u64,
    pub files: BTreeMap<String, FileEntry>,
}

/// Directory name of the checkpoint after `step` updates.
pub fn dir_name(step: u64) -> String {
    format!("step-{step:08}")
}

fn parse_step(name: &str) -> Option<u64> {
    name.strip_prefix("step-")?.parse().ok()
}

/// Writes a checkpoint for `step` under `root`: `fill` writes the payload
/// files into a temporary directory, then the manifest is computed and the
/// directory renamed into place. Keeps the newest `keep` checkpoints.
pub fn write<F>(root: &Path, step: u64, keep: usize, fill: F) -> Result<PathBuf>
where
    F: FnOnce(&Path) -> Result<()>,
{
    std::fs::create_dir_all(root).map_err(|e| TrainerError::io(root, e))?;
    atomic::remove_stale_temporaries(root)?;
    let final_dir = root.join(dir_name(step));
    if final_dir.exists() {
        // Re-running the same step (e.g. the final save after a periodic one).
        std::fs::remove_dir_all(&final_dir).map_err(|e| TrainerError::io(&final_dir, e))?;
    }
    atomic::write_dir(&final_dir, |tmp| {
        fill(tmp)?;
        let mut files = BTreeMap::new();
        for entry in std::fs::read_dir(tmp).map_err(|e| TrainerError::io(tmp, e))? {
            let entry = entry.map_err(|e| TrainerError::io(tmp, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            let bytes = entry.metadata().map_err(|e| TrainerError::io(&path, e))?.len();
            files.insert(name, FileEntry { sha256: atomic::sha256_file(&path)?, bytes });
        }
        let manifest = Manifest { format_version: FORMAT_VERSION, step, files };
        atomic::write_json(&tmp.join(MANIFEST), &manifest)
    })?;
    prune(root, keep)?;
    Ok(final_dir)
}

/// Deletes all but the newest `keep` (at least 1) complete checkpoints.
fn prune(root: &Path, keep: usize) -> Result<()> {
    let mut all = list(root)?;
    let keep = keep.max(1);
    if all.len() <= keep {
        return Ok(());
    }
    all.sort_by_key(|(s, _)| *s);
    for (_, dir) in &all[..all.len() - keep] {
        std::fs::remove_dir_all(dir).map_err(|e| TrainerError::io(dir, e))?;
    }
    Ok(())
}

/// Checkpoint directories under `root` as (step, path), unordered;
/// temporaries of interrupted writes are not checkpoints and are skipped.
pub fn list(root: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let Ok(entries) = std::fs::read_dir(root) else { return Ok(Vec::new()) };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| TrainerError::io(root, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(step) = parse_step(&name) {
            if entry.path().is_dir() {
                out.push((step, entry.path()));
            }
        }
    }
    Ok(out)
}

/// The newest checkpoint directory under `root`, if any (not yet verified).
pub fn latest(root: &Path) -> Result<Option<(u64, PathBuf)>> {
    Ok(list(root)?.into_iter().max_by_key(|(s, _)| *s))
}

/// Checks a checkpoint directory against its manifest: every listed file is
/// present with the recorded size and SHA-256 and the manifest's step matches
/// the directory name. Returns the manifest.
pub fn verify(dir: &Path) -> Result<Manifest> {
    let manifest_path = dir.join(MANIFEST);
    let hint = "delete this checkpoint directory to resume from the previous one, or start over without --resume";
    if !manifest_path.is_file() {
        return Err(TrainerError::corrupt(dir, format!("no {MANIFEST} (incomplete write?); {hint}")));
    }
    let manifest: Manifest = atomic::read_json(&manifest_path)
        .map_err(|e| TrainerError::corrupt(dir, format!("unreadable {MANIFEST}: {e}; {hint}")))?;
    if manifest.format_version != FORMAT_VERSION {
        return Err(TrainerError::corrupt(
            dir,
            format!("format version {} (this trainer reads {FORMAT_VERSION})", manifest.format_version),
        ));
    }
    if let Some(name_step) = dir.file_name().and_then(|n| parse_step(&n.to_string_lossy())) {
        if name_step != manifest.step {
            return Err(TrainerError::corrupt(dir, format!("manifest says step {} but the directory is step {name_step}", manifest.step)));
        }
    }
    for (name, entry) in &manifest.files {
        let path = dir.join(name);
        let meta = std::fs::metadata(&path)
            .map_err(|_| TrainerError::corrupt(dir, format!("file {name} listed in the manifest is missing; {hint}")))?;
        if meta.len() != entry.bytes {
            return Err(TrainerError::corrupt(
                dir,
                format!("file {name} is {} bytes, the manifest says {} (truncated?); {hint}", meta.len(), entry.bytes),
            ));
        }
        let sha = atomic::sha256_file(&path)?;
        if sha != entry.sha256 {
            return Err(TrainerError::corrupt(dir, format!("file {name} fails its SHA-256 check (expected {}, got {sha}); {hint}", entry.sha256)));
        }
    }
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp() -> tempfile::TempDir {
        match tempfile::tempdir() {
            Ok(d) => d,
            Err(e) => panic!("tempdir: {e}"),
        }
    }

    #[test]
    fn written_checkpoints_verify_and_damage_is_detected() -> Result<()> {
        let root = tmp();
        let dir = write(root.path(), 5, 2, |d| atomic::write_file(&d.join("a.bin"), &[7u8; 100]))?;
        assert_eq!(verify(&dir)?.step, 5);
        // Truncate.
        std::fs::write(dir.join("a.bin"), [7u8; 50]).map_err(|e| TrainerError::io("a", e))?;
        let err = verify(&dir).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("truncated") && err.contains("a.bin"), "{err}");
        // Same size, different bytes.
        std::fs::write(dir.join("a.bin"), [8u8; 100]).map_err(|e| TrainerError::io("a", e))?;
        let err = verify(&dir).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("SHA-256"), "{err}");
        // No manifest.
        std::fs::remove_file(dir.join(MANIFEST)).map_err(|e| TrainerError::io("m", e))?;
        assert!(matches!(verify(&dir), Err(TrainerError::CorruptCheckpoint { .. })));
        Ok(())
    }

    #[test]
    fn keeps_only_the_newest() -> Result<()> {
        let root = tmp();
        for s in [1, 2, 3] {
            write(root.path(), s, 2, |d| atomic::write_file(&d.join("x"), b"1"))?;
        }
        let mut steps: Vec<u64> = list(root.path())?.into_iter().map(|(s, _)| s).collect();
        steps.sort();
        assert_eq!(steps, vec![2, 3]);
        assert_eq!(latest(root.path())?.map(|(s, _)| s), Some(3));
        Ok(())
    }
}
