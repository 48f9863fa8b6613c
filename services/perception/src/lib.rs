//! # miles-perception
//!
//! Runs the learned models of miles through ONNX Runtime and serves them over gRPC
//! (`miles.v1.Perception`): MILES' environment-disturbance check with DINO ViT patch features
//! (with a cache of reference features), and closed-loop policies with per-client state.
//!
//! - [`runtime`]: finding and loading the ONNX Runtime library (`load-dynamic`).
//! - [`features`]: a patch-feature model described by a manifest (preprocessing, token output).
//! - [`actor`]: the single owner of the DINO session and the reference cache.
//! - [`policy`] / [`policy_actor`]: policy manifests, the versioned registry, sessions with
//!   recurrent state, hot swap.
//! - [`server`]: the tonic service: validation, image decoding, status codes.

pub mod actor;
pub mod features;
pub mod policy;
pub mod policy_actor;
pub mod runtime;
pub mod server;

pub use server::{PerceptionConfig, serve};

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum PerceptionError {
    #[error("{0}")]
    InvalidArgument(String),
    #[error("{0}")]
    NotFound(String),
    /// A model or the runtime library is missing or unusable; says which command fixes it.
    #[error("{0}")]
    Setup(String),
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    #[error("the perception service has shut down")]
    Unavailable,
    /// The actor's queue is full: the client should back off and retry.
    #[error("the perception service is busy: {0} requests are waiting; retry later")]
    Busy(usize),
}

impl From<miles::vision::VisionError> for PerceptionError {
    fn from(e: miles::vision::VisionError) -> Self {
        PerceptionError::InvalidArgument(e.to_string())
    }
}

impl From<ort::Error> for PerceptionError {
    fn from(e: ort::Error) -> Self {
        PerceptionError::Runtime(e.to_string())
    }
}
