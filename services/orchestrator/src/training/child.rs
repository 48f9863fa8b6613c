//! The local executor: `miles-trainer <subcommand> --json` as a child process of the daemon,
//! on its files, killed when the job is cancelled.

use tokio::io::AsyncBufReadExt;

use super::{Training, progress_line};
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;

/// Runs the trainer as a batch job (progress events parsed from its stdout) and returns the
/// registered version. Dropping the future kills the trainer; a policy's last epoch
/// checkpoint (in `work_dir`) stays and the next run with the same config resumes from it.
pub async fn train(cfg: &JobConfig, t: Training<'_>, rep: &Reporter) -> Result<u32, JobError> {
    let mut cmd = tokio::process::Command::new(&cfg.trainer);
    cmd.arg(t.subcommand)
        .arg("--dataset")
        .arg(t.dataset)
        .arg("--models")
        .arg(&cfg.models_dir)
        .arg("--name")
        .arg(t.name);
    if let Some(w) = t.work_dir {
        cmd.arg("--work-dir").arg(w);
    }
    cmd.arg("--json")
        .args(t.args)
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
        if let Some(v) = progress_line(t.name, &line, rep) {
            version = Some(v);
        }
    }
    let status = child.wait().await?;
    let stderr = errors.await.unwrap_or_default();
    if !status.success() {
        return Err(JobError::Failed(format!(
            "the trainer failed ({status}): {stderr}"
        )));
    }
    version.ok_or_else(|| JobError::Failed("the trainer did not report a version".into()))
}
