//! The trainer as a child process: `miles-trainer <subcommand> --json`, its progress lines
//! turned into job events, killed when the job is cancelled.

use std::path::{Path, PathBuf};
use std::time::Instant;

use miles::progress::TrainingProgress;
use serde::{Deserialize, Serialize};
use tokio::io::AsyncBufReadExt;

use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisteredPolicy {
    pub name: String,
    pub version: u32,
    pub dataset: PathBuf,
    pub wall_s: f64,
}

/// Runs `miles-trainer <subcommand> --json` as a batch job (progress events parsed from its
/// stdout) and returns the registered version. Dropping the future kills the trainer; a
/// policy's last epoch checkpoint (in `work_dir`) stays and the next run with the same config
/// resumes from it.
pub async fn run_trainer(
    cfg: &JobConfig,
    subcommand: &str,
    args: &[String],
    dataset: &Path,
    work_dir: Option<&Path>,
    name: &str,
    rep: &Reporter,
) -> Result<RegisteredPolicy, JobError> {
    let t0 = Instant::now();
    let mut cmd = tokio::process::Command::new(&cfg.trainer);
    cmd.arg(subcommand)
        .arg("--dataset")
        .arg(dataset)
        .arg("--models")
        .arg(&cfg.models_dir)
        .arg("--name")
        .arg(name);
    if let Some(w) = work_dir {
        cmd.arg("--work-dir").arg(w);
    }
    cmd.arg("--json")
        .args(args)
        .kill_on_drop(true)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    let mut child = cmd.spawn().map_err(|e| {
        JobError::Precondition(format!("cannot start {}: {e}", cfg.trainer.display()))
    })?;
    let stderr = child.stderr.take().expect("piped");
    let errors = tokio::spawn(async move {
        let mut lines = tokio::io::BufReader::new(stderr).lines();
        let mut last = std::collections::VecDeque::new();
        while let Ok(Some(l)) = lines.next_line().await {
            if last.len() == 8 {
                last.pop_front();
            }
            last.push_back(l);
        }
        last.into_iter().collect::<Vec<_>>().join("\n")
    });
    let mut lines = tokio::io::BufReader::new(child.stdout.take().expect("piped")).lines();
    let mut version = None;
    while let Some(line) = lines.next_line().await? {
        // Anything that is not a progress report (a stray print) is passed over.
        let Ok(p) = serde_json::from_str::<TrainingProgress>(&line) else {
            continue;
        };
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
                serde_json::to_value(&p)?,
            );
            }
            TrainingProgress::Finished { version: v, .. } => version = Some(*v),
            _ => {}
        }
    }
    let status = child.wait().await?;
    let stderr = errors.await.unwrap_or_default();
    if !status.success() {
        return Err(JobError::Failed(format!(
            "the trainer failed ({status}): {stderr}"
        )));
    }
    let version =
        version.ok_or_else(|| JobError::Failed("the trainer did not report a version".into()))?;
    rep.emit(
        "registered",
        format!("registered policy {name} v{version}"),
        (1, 1),
        serde_json::json!({"name": name, "version": version}),
    );
    Ok(RegisteredPolicy {
        name: name.into(),
        version,
        dataset: dataset.into(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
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
