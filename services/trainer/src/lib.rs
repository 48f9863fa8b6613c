//! miles-trainer: the learners of MILES (Algorithm 7: behavioural cloning of the fused
//! augmentation dataset) and Self-Replay (the keypoint networks), in burn, exported to ONNX for
//! the perception service.
//!
//! - [`nets`]: the networks (ResNet-18 or compact CNN + force MLP + LSTM; the DSAE).
//! - [`adamw`]: AdamW, burn's update in fewer tensor operations.
//! - [`data`]: dataset → normalised tensors, windows, augmentation.
//! - [`train`]: the job: checkpoints, resume, cancellation, progress, registration.
//! - [`export`]: the networks as ONNX graphs.
//! - [`heap`]: glibc's heap kept between training steps (the binary sets it first).
//! - [`report`]: the loss plot.
//! - [`store_job`]: `--store`, a job whose dataset, checkpoints and registry are in object storage.

pub mod adamw;
pub mod bench;
pub mod data;
pub mod export;
pub mod heap;
pub mod keypoints;
#[cfg(feature = "tch")]
pub mod libtorch_lstm;
pub mod nets;
pub mod report;
pub mod store_job;
pub mod train;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum TrainError {
    /// The dataset or the configuration cannot be trained on; says what to fix.
    #[error("{0}")]
    BadInput(String),
    #[error("dataset: {0}")]
    Store(#[from] miles_store::StoreError),
    #[error("{0}")]
    Io(String),
    #[error(
        "training diverged (loss not finite) at epoch {epoch} step {step}; lower the learning rate"
    )]
    Diverged { epoch: usize, step: usize },
    #[error("cancelled")]
    Cancelled,
}
