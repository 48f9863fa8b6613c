//! A run's directory — what the jobs of one run share (layout in ARCHITECTURE.md) — and the
//! JSON files in it, written atomically.

use std::path::{Path, PathBuf};

use miles_store::{DatasetStore, write_atomic};
use serde::Serialize;

use crate::error::JobError;

/// A run's directory: what its jobs read and write.
#[derive(Debug, Clone)]
pub struct RunDir(pub PathBuf);

impl RunDir {
    pub fn demo(&self) -> PathBuf {
        self.0.join("demo")
    }
    pub fn augmentations(&self) -> PathBuf {
        self.0.join("augmentations")
    }
    pub fn dataset(&self) -> PathBuf {
        self.0.join("dataset")
    }
    pub fn checkpoints(&self) -> PathBuf {
        self.0.join("checkpoints")
    }
    /// The demonstration's first RGB-D look (`rgb.png`, `depth.png` — 16-bit millimetres —,
    /// `look.json`): what B.1 registers a live view against.
    pub fn demo_start(&self) -> PathBuf {
        self.0.join("demo-start")
    }
    /// Simulator-only: object poses at the end of the demonstration, for the judge.
    pub fn demo_ground_truth(&self) -> PathBuf {
        self.0.join("demo-ground-truth.json")
    }
    pub fn collection_progress(&self) -> PathBuf {
        self.0.join("collection-progress.json")
    }
    pub fn collection(&self) -> PathBuf {
        self.0.join("collection.json")
    }
    pub fn training(&self) -> PathBuf {
        self.0.join("training.json")
    }
    pub fn evaluation(&self, ext: &str) -> PathBuf {
        self.0.join(format!("evaluation.{ext}"))
    }
    pub fn self_replay(&self) -> PathBuf {
        self.0.join("self-replay")
    }
    pub fn self_replay_dataset(&self) -> PathBuf {
        self.self_replay().join("dataset")
    }
    /// A multi-demonstration job's own files (MILES B.5): the merged dataset, the shared
    /// policy's checkpoints, the summary; its instances are runs of their own beside this one.
    pub fn multi_demo(&self) -> PathBuf {
        self.0.join("multi-demo")
    }
    pub fn multi_demo_dataset(&self) -> PathBuf {
        self.multi_demo().join("dataset")
    }
    /// The run named `name` in the same runs directory (a B.5 instance's, a B.6 stage's).
    pub fn sibling(&self, name: &str) -> RunDir {
        RunDir(self.0.parent().unwrap_or(&self.0).join(name))
    }
}

pub fn has_episodes(dir: &Path) -> bool {
    dir.join("meta/info.json").is_file()
        && DatasetStore::open_read_only(dir).is_ok_and(|s| !s.episodes().is_empty())
}

pub(crate) fn fresh_store(dir: &Path) -> Result<DatasetStore, JobError> {
    let _ = std::fs::remove_dir_all(dir);
    Ok(DatasetStore::open(dir)?)
}

pub(crate) fn write_json(path: &Path, v: &impl Serialize) -> Result<(), JobError> {
    write_atomic(path, &serde_json::to_vec_pretty(v)?)?;
    Ok(())
}

pub(crate) fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
) -> Result<Option<T>, JobError> {
    match std::fs::read(path) {
        Ok(b) => Ok(Some(serde_json::from_slice(&b)?)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e.into()),
    }
}

/// The daemon's hold on its data directory: `<data>/daemon.lock`, locked for as long as this
/// lives. A second daemon on the same directory would resume the same jobs and write the same
/// runs; it is refused instead.
pub struct DataDirLock {
    _file: std::fs::File,
}

/// Writes a file only its owner may read (a lease id is a capability).
pub fn write_secret(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let mut o = std::fs::OpenOptions::new();
    o.create(true).truncate(true).write(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    o.open(path)?.write_all(bytes)
}

/// Takes the data directory for this daemon, or says that another process has it.
pub fn lock_data_dir(root: &Path) -> Result<DataDirLock, JobError> {
    std::fs::create_dir_all(root)?;
    let path = root.join("daemon.lock");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)?;
    match file.try_lock() {
        Ok(()) => Ok(DataDirLock { _file: file }),
        Err(std::fs::TryLockError::WouldBlock) => Err(JobError::Precondition(format!(
            "{} is in use by another miles-orchestrator (lock {})",
            root.display(),
            path.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(e.into()),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_second_daemon_on_the_same_data_directory_is_refused() {
        let root = std::env::temp_dir().join(format!("miles-lock-{}", std::process::id()));
        let held = super::lock_data_dir(&root).unwrap();
        let e = super::lock_data_dir(&root)
            .err()
            .expect("a second lock is refused");
        assert!(e.to_string().contains("in use by another"), "{e}");
        drop(held);
        super::lock_data_dir(&root).unwrap();
        let _ = std::fs::remove_dir_all(&root);
    }
}
