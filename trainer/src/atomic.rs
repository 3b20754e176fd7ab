//! Crash-safe writes: a file or a whole directory appears under its final
//! name only once it is complete and on disk.
//!
//! Recipe (POSIX): write into a temporary sibling, `fsync` every file, rename
//! onto the final name (atomic within one file system), `fsync` the parent
//! directory so the rename itself survives a power cut. A reader therefore
//! sees either nothing or the complete artefact, never a half-written one,
//! even after `kill -9`.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Result, TrainerError};

/// Prefix of temporary siblings; anything starting with it is an
/// interrupted write and may be deleted.
pub const TMP_PREFIX: &str = ".tmp-";

/// `fsync`s a file or directory by path.
pub fn sync_path(path: &Path) -> Result<()> {
    let f = File::open(path).map_err(|e| TrainerError::io(path, e))?;
    f.sync_all().map_err(|e| TrainerError::io(path, e))
}

fn parent_of(path: &Path) -> Result<PathBuf> {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => Ok(p.to_path_buf()),
        Some(_) => Ok(PathBuf::from(".")),
        None => Err(TrainerError::config("path", format!("{} has no parent directory", path.display()))),
    }
}

fn tmp_sibling(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| TrainerError::config("path", format!("{} has no file name", path.display())))?
        .to_string_lossy()
        .into_owned();
    Ok(parent_of(path)?.join(format!("{TMP_PREFIX}{name}-{}", std::process::id())))
}

/// Writes `bytes` to `path` atomically (temp file, fsync, rename, fsync dir).
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let parent = parent_of(path)?;
    std::fs::create_dir_all(&parent).map_err(|e| TrainerError::io(&parent, e))?;
    let tmp = tmp_sibling(path)?;
    let result = (|| {
        let mut f = File::create(&tmp).map_err(|e| TrainerError::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| TrainerError::io(&tmp, e))?;
        f.sync_all().map_err(|e| TrainerError::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| TrainerError::io(path, e))?;
        sync_path(&parent)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Serialises `value` as pretty JSON into `path` atomically.
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(value).map_err(|source| TrainerError::Json { path: path.to_path_buf(), source })?;
    write_file(path, &bytes)
}

/// Reads and parses a JSON file.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| TrainerError::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|source| TrainerError::Json { path: path.to_path_buf(), source })
}

/// Builds a directory atomically: `fill` writes into an empty temporary
/// sibling of `final_dir`; then every file in it is fsynced and the directory
/// is renamed to `final_dir`. Fails if `final_dir` already exists (complete
/// artefacts are never overwritten in place). On error the temporary is removed.
pub fn write_dir<F>(final_dir: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&Path) -> Result<()>,
{
    if final_dir.exists() {
        return Err(TrainerError::artefact(final_dir, "already exists; refusing to overwrite it"));
    }
    let parent = parent_of(final_dir)?;
    std::fs::create_dir_all(&parent).map_err(|e| TrainerError::io(&parent, e))?;
    let tmp = tmp_sibling(final_dir)?;
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| TrainerError::io(&tmp, e))?;
    }
    std::fs::create_dir(&tmp).map_err(|e| TrainerError::io(&tmp, e))?;
    let result = (|| {
        fill(&tmp)?;
        for entry in std::fs::read_dir(&tmp).map_err(|e| TrainerError::io(&tmp, e))? {
            let entry = entry.map_err(|e| TrainerError::io(&tmp, e))?;
            if entry.file_type().map_err(|e| TrainerError::io(entry.path(), e))?.is_file() {
                make_world_readable(&entry.path())?;
                sync_path(&entry.path())?;
            }
        }
        sync_path(&tmp)?;
        std::fs::rename(&tmp, final_dir).map_err(|e| TrainerError::io(final_dir, e))?;
        sync_path(&parent)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

/// Artefacts are read by other processes (the server, possibly as another
/// user in a container); some writers create files 0600, so normalise to 0644.
fn make_world_readable(path: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644)).map_err(|e| TrainerError::io(path, e))?;
    }
    #[cfg(not(unix))]
    let _ = path;
    Ok(())
}

/// Removes interrupted temporaries (names starting with [`TMP_PREFIX`]) in `dir`.
pub fn remove_stale_temporaries(dir: &Path) -> Result<()> {
    remove_entries_named(dir, |name| name.starts_with(TMP_PREFIX))
}

/// Removes every file or directory in `dir` whose name passes `doomed`
/// (nothing when `dir` cannot be read).
fn remove_entries_named(dir: &Path, doomed: impl Fn(&str) -> bool) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
    for entry in entries.flatten() {
        if doomed(&entry.file_name().to_string_lossy()) {
            let p = entry.path();
            let r = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
            r.map_err(|e| TrainerError::io(&p, e))?;
        }
    }
    Ok(())
}

/// Removes the interrupted temporaries of `path` alone (`.tmp-<name>-<pid>`
/// beside it, as [`write_file`] and [`write_dir`] name them): its parent may
/// hold other runs' outputs and their temporaries, e.g. `models/`.
pub fn remove_stale_temporaries_of(path: &Path) -> Result<()> {
    let (Ok(parent), Some(name)) = (parent_of(path), path.file_name()) else { return Ok(()) };
    let prefix = format!("{TMP_PREFIX}{}-", name.to_string_lossy());
    // Only a process id after the prefix: `.tmp-model-ft2000-12` is another path's.
    remove_entries_named(&parent, |entry| entry.strip_prefix(&prefix).is_some_and(|pid| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit())))
}

/// SHA-256 of a file's bytes, hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let mut f = File::open(path).map_err(|e| TrainerError::io(path, e))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h).map_err(|e| TrainerError::io(path, e))?;
    Ok(hex::encode(h.finalize()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_fill_leaves_nothing_behind() {
        let dir = tempfile::tempdir().map_err(|e| TrainerError::io("tmp", e));
        let Ok(dir) = dir else { panic!("tempdir") };
        let target = dir.path().join("out");
        let r = write_dir(&target, |tmp| {
            write_file(&tmp.join("a"), b"x")?;
            Err(TrainerError::Run("boom".into()))
        });
        assert!(r.is_err());
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(dir.path()).map(|d| d.count()).unwrap_or(99), 0);
        assert!(write_dir(&target, |tmp| write_file(&tmp.join("a"), b"x")).is_ok());
        assert_eq!(std::fs::read(target.join("a")).unwrap_or_default(), b"x");
        assert!(write_dir(&target, |_| Ok(())).is_err(), "never overwrites");
    }

    #[test]
    fn only_the_paths_own_temporaries_are_removed() {
        let Ok(dir) = tempfile::tempdir() else { panic!("tempdir") };
        let make = |name: &str| std::fs::create_dir(dir.path().join(name)).map_err(|e| TrainerError::io(name, e));
        for name in [".tmp-model-123", ".tmp-model-ft2000-456", ".tmp-model-x", "model-keep"] {
            assert!(make(name).is_ok(), "{name}");
        }
        assert!(remove_stale_temporaries_of(&dir.path().join("model")).is_ok());
        let mut left: Vec<String> = std::fs::read_dir(dir.path()).map(|d| d.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect()).unwrap_or_default();
        left.sort();
        assert_eq!(left, [".tmp-model-ft2000-456", ".tmp-model-x", "model-keep"]);
    }
}
