//! What a running job tells the world: progress events, sent to the job registry (which stores
//! and streams them) and logged through `tracing`.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

/// One progress event of a job (the registry adds sequence number, time and job state).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    pub stage: String,
    /// started, waypoint, kept, unreachable, returned, disturbed, epoch, registered, episode,
    /// reconnecting, resumed, stage_done, result, log.
    pub kind: String,
    pub message: String,
    pub current: u32,
    pub total: u32,
    #[serde(default)]
    pub detail: serde_json::Value,
}

/// Cheap to clone; a stage gets one with its name set. Without a sink it only logs.
#[derive(Clone)]
pub struct Reporter {
    tx: Option<Arc<dyn Fn(Event) + Send + Sync>>,
    stage: String,
}

impl Reporter {
    /// Events go to `sink` (a job's: the registry), in the order they are emitted.
    pub fn new(sink: impl Fn(Event) + Send + Sync + 'static) -> Self {
        Self {
            tx: Some(Arc::new(sink)),
            stage: String::new(),
        }
    }

    pub fn log_only() -> Self {
        Self {
            tx: None,
            stage: String::new(),
        }
    }

    pub fn stage(&self, stage: &str) -> Self {
        Self {
            tx: self.tx.clone(),
            stage: stage.into(),
        }
    }

    pub fn emit(
        &self,
        kind: &str,
        message: impl Into<String>,
        (current, total): (usize, usize),
        detail: serde_json::Value,
    ) {
        let message = message.into();
        record_metrics(&self.stage, kind, (current, total));
        match kind {
            "kept" | "episode_step" => tracing::debug!(stage = %self.stage, "{message}"),
            _ => tracing::info!(stage = %self.stage, "{message}"),
        }
        if let Some(tx) = &self.tx {
            tx(Event {
                stage: self.stage.clone(),
                kind: kind.into(),
                message,
                current: current as u32,
                total: total as u32,
                detail,
            });
        }
    }

    pub fn log(&self, message: impl Into<String>) {
        self.emit("log", message, (0, 0), serde_json::Value::Null);
    }
}

/// Prometheus series (when `--metrics-listen` is on): events by stage and kind — collection's
/// kept / unreachable / disturbed trajectories, training's epochs, evaluation's episodes — and
/// each stage's progress (current / total of its last counted event).
fn record_metrics(stage: &str, kind: &str, (current, total): (usize, usize)) {
    if kind == "log" {
        return;
    }
    metrics::counter!("miles_job_events_total", "stage" => stage.to_owned(), "kind" => kind.to_owned())
        .increment(1);
    if total > 0 {
        metrics::gauge!("miles_stage_progress_ratio", "stage" => stage.to_owned())
            .set(current as f64 / total as f64);
    }
}
