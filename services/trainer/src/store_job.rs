//! `--store URL`: a training job whose inputs and outputs live in object storage, as on a
//! cluster where the trainer runs in a pod that shares no disk with the daemon. The job's
//! `--dataset` and `--work-dir` are then keys under the store; they are pulled into a scratch
//! directory, the job trains there as it would locally, every epoch's checkpoint is pushed back
//! (so a pod started after one was lost resumes from it), and the registered version is
//! published to the store's policy registry (`policies/<name>/<version>/`, `policy.json` last).

use std::path::{Path, PathBuf};

use miles_store::StoreError;
use miles_store::remote::Remote;

/// The file of a checkpoint that names its epoch (see `train::save_checkpoint`): pushed after
/// the weights and the optimiser, so a store never holds a state ahead of its weights.
const CHECKPOINT_COMMIT: &str = "state.json";

/// A job's link to the store: where its inputs came from and its outputs go.
pub struct StoreJob {
    remote: Remote,
    rt: tokio::runtime::Runtime,
    scratch: PathBuf,
    work_key: Option<String>,
}

impl StoreJob {
    /// The store at `url`, with `scratch` (emptied first) as the job's local working copy.
    /// The scratch path must be the same on every attempt: a checkpoint is resumed only by
    /// a job of the same configuration, and its paths are part of it.
    pub fn open(url: &str, scratch: &Path) -> Result<Self, StoreError> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| StoreError::Remote(format!("runtime: {e}")))?;
        let remote = Remote::open(url)?;
        if scratch.exists() {
            std::fs::remove_dir_all(scratch).map_err(|source| StoreError::Io {
                path: scratch.into(),
                source,
            })?;
        }
        Ok(Self {
            remote,
            rt,
            scratch: scratch.into(),
            work_key: None,
        })
    }

    /// The dataset at `key`, pulled whole (its catalog first) into the scratch directory.
    pub fn pull_dataset(&self, key: &str) -> Result<PathBuf, StoreError> {
        let dir = self.scratch.join("dataset");
        let n = self.rt.block_on(self.remote.pull_dir(key, &dir))?;
        if n == 0 {
            return Err(StoreError::Invalid(format!(
                "{}/{key}: no dataset there",
                self.remote.url()
            )));
        }
        tracing::info!(files = n, "pulled {}/{key}", self.remote.url());
        Ok(dir)
    }

    /// The checkpoint directory at `key` (empty on a first attempt), pulled into the scratch
    /// directory; later checkpoints go back there.
    pub fn pull_checkpoint(&mut self, key: &str) -> Result<PathBuf, StoreError> {
        let dir = self.scratch.join("work");
        let n = self.rt.block_on(self.remote.pull_dir(key, &dir))?;
        if n > 0 {
            tracing::info!(
                files = n,
                "pulled the checkpoint {}/{key}",
                self.remote.url()
            );
        }
        self.work_key = Some(key.into());
        Ok(dir)
    }

    /// The local registry the job registers into.
    pub fn models(&self) -> PathBuf {
        self.scratch.join("models")
    }

    /// One past the newest version of `name` in the store's registry.
    pub fn next_version(&self, name: &str) -> Result<u32, StoreError> {
        let versions = self.rt.block_on(self.remote.policy_versions(name))?;
        Ok(versions.last().map_or(1, |v| v + 1))
    }

    /// Pushes the checkpoint in `work` to its key: the weights and the optimiser, then the
    /// state that names the epoch.
    pub fn push_checkpoint(&self, work: &Path) -> Result<(), StoreError> {
        let Some(key) = &self.work_key else {
            return Ok(());
        };
        let mut files: Vec<String> = std::fs::read_dir(work)
            .map_err(|source| StoreError::Io {
                path: work.into(),
                source,
            })?
            .flatten()
            .filter(|e| e.path().is_file())
            .filter_map(|e| e.file_name().to_str().map(str::to_string))
            .filter(|n| !n.starts_with('.') && !n.ends_with(".tmp"))
            .collect();
        files.sort_by_key(|n| (n == CHECKPOINT_COMMIT, n.clone()));
        self.rt.block_on(async {
            for f in &files {
                self.remote
                    .put_file(&work.join(f), &format!("{key}/{f}"))
                    .await?;
            }
            Ok(())
        })
    }

    /// Publishes the registered version to the store's registry and retires the job's
    /// checkpoint (a finished job is no longer a resume point, as locally).
    pub fn publish(&self, name: &str, version: u32) -> Result<(), StoreError> {
        let policies = self.models().join("policies");
        self.rt.block_on(async {
            self.remote.push_policy(&policies, name, version).await?;
            if let Some(key) = &self.work_key {
                self.remote
                    .delete(&format!("{key}/{CHECKPOINT_COMMIT}"))
                    .await?;
            }
            Ok(())
        })
    }
}
