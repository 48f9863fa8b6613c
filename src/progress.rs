//! The trainer's progress reports, as they travel between the trainer and the orchestrator.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// What a running training job reports, one JSON object per line on the trainer's stdout
/// with `--json` (`{"event": "epoch", ...}`): the trainer writes it, the orchestrator reads it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum TrainingProgress {
    Started {
        episodes: usize,
        frames: usize,
        validation_episodes: usize,
        steps_per_epoch: usize,
        epochs: usize,
        resumed_from_epoch: usize,
        parameters: usize,
    },
    Step {
        epoch: usize,
        step: usize,
        loss: f64,
    },
    Epoch {
        epoch: usize,
        epochs: usize,
        train_loss: f64,
        validation_loss: Option<f64>,
        frames_per_s: f64,
        eta_s: f64,
    },
    Checkpoint {
        epoch: usize,
        path: PathBuf,
    },
    Finished {
        version: u32,
        dir: PathBuf,
    },
}
