//! Where the trainer runs, chosen by `train_executor`: a child process of the daemon
//! ([`child`]) or a `batch/v1` Job on a Kubernetes cluster ([`kubernetes`]). Both run
//! `miles-trainer <subcommand> --json`, turn its progress lines into the same job events, stop
//! it when the job is cancelled and leave the new version in the daemon's models directory.

pub mod child;
pub mod kubernetes;

use std::path::{Path, PathBuf};
use std::time::Instant;

use miles::progress::TrainingProgress;
use serde::{Deserialize, Serialize};

use crate::config::{JobConfig, TrainExecutor};
use crate::error::JobError;
use crate::events::Reporter;
use crate::run_dir::RunDir;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisteredPolicy {
    pub name: String,
    pub version: u32,
    pub dataset: PathBuf,
    pub wall_s: f64,
}

/// One training run: `miles-trainer <subcommand>` on a dataset of a run, registering `name`.
#[derive(Debug, Clone, Copy)]
pub struct Training<'a> {
    pub subcommand: &'a str,
    /// Flags beyond dataset / models / name (the job's `train_args`).
    pub args: &'a [String],
    /// A dataset directory inside the run.
    pub dataset: &'a Path,
    /// Where the trainer keeps its checkpoints (inside the run); the next run of the same
    /// config resumes from them.
    pub work_dir: Option<&'a Path>,
    pub name: &'a str,
}

/// Trains on the configured executor and returns the registered version, announced as a
/// `registered` event. Dropping the future stops the trainer; its last epoch's checkpoint
/// stays for the next attempt.
pub async fn run_trainer(
    cfg: &JobConfig,
    run: &RunDir,
    t: Training<'_>,
    rep: &Reporter,
) -> Result<RegisteredPolicy, JobError> {
    let t0 = Instant::now();
    let version = match &cfg.train_executor {
        TrainExecutor::Local => child::train(cfg, t, rep).await?,
        TrainExecutor::Kubernetes(k) => {
            kubernetes::KubeTrainer::connect(k, &cfg.models_dir)
                .await?
                .train(run, t, rep)
                .await?
        }
    };
    rep.emit(
        "registered",
        format!("registered policy {} v{version}", t.name),
        (1, 1),
        serde_json::json!({"name": t.name, "version": version}),
    );
    Ok(RegisteredPolicy {
        name: t.name.into(),
        version,
        dataset: t.dataset.into(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// One line of the trainer's stdout: an epoch becomes an `epoch` event and metrics, the end
/// names the registered version; anything that is not a progress report (a stray print) is
/// passed over.
pub(crate) fn progress_line(name: &str, line: &str, rep: &Reporter) -> Option<u32> {
    let p = serde_json::from_str::<TrainingProgress>(line).ok()?;
    match &p {
        TrainingProgress::Epoch {
            epoch,
            epochs,
            train_loss,
            validation_loss,
            frames_per_s,
            ..
        } => {
            record_epoch(name, *epoch, *train_loss, *validation_loss, *frames_per_s);
            rep.emit(
                "epoch",
                format!(
                    "{name}: epoch {epoch}/{epochs} loss {train_loss:.4} validation {} ({frames_per_s:.0} frames/s)",
                    validation_loss.map_or("-".into(), |l| format!("{l:.4}")),
                ),
                (*epoch, *epochs),
                serde_json::to_value(&p).unwrap_or_default(),
            );
            None
        }
        TrainingProgress::Finished { version, .. } => Some(*version),
        _ => None,
    }
}

/// The trainer's progress in the metrics: `miles_train_epoch`, `miles_train_loss` (split
/// `train` / `validation`) and `miles_train_frames_per_second`, labelled by policy.
fn record_epoch(
    policy: &str,
    epoch: usize,
    train_loss: f64,
    validation_loss: Option<f64>,
    frames_per_s: f64,
) {
    let policy = policy.to_string();
    metrics::gauge!("miles_train_epoch", "policy" => policy.clone()).set(epoch as f64);
    metrics::gauge!("miles_train_loss", "policy" => policy.clone(), "split" => "train")
        .set(train_loss);
    if let Some(v) = validation_loss {
        metrics::gauge!("miles_train_loss", "policy" => policy.clone(), "split" => "validation")
            .set(v);
    }
    metrics::gauge!("miles_train_frames_per_second", "policy" => policy).set(frames_per_s);
}
