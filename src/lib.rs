//! # miles
//!
//! The library half of miles: domain types of a robot that learns manipulation from one
//! demonstration, and the algorithms of MILES and Self-Replay written over traits, free of I/O.
//!
//! - [`action`]: MILES' 7-value relative action and its min-max normalisation.
//! - [`se3`]: rigid-transform helpers (relative poses, pose errors, sampling within a range).
//! - [`robot`]: what a robot reports (state, observations, images) and what it accepts.
//! - [`validate`]: checks for numbers that arrive from clients (NaN, non-unit quaternions,
//!   out-of-workspace poses), shared by every service so they all answer alike.
//! - [`vision`]: ViT input preprocessing and the patch-similarity disturbance statistics.
//! - [`collection`], [`deployment`]: MILES (Algorithms 1–8); [`self_replay`]: Self-Replay
//!   (stage segmentation, Algorithms 1–3); [`servo`]: fine alignment to a bottleneck by the
//!   wrist image (beyond the seeds).
//!
//! Services (`services/`) wire these to gRPC; the generated contract lives in `miles-proto`.

pub mod action;
pub mod collection;
pub mod contact;
pub mod dataset;
pub mod deployment;
pub mod interfaces;
pub mod manifest;
pub mod robot;
pub mod se3;
pub mod self_replay;
pub mod servo;
pub mod store;
#[cfg(test)]
pub(crate) mod testing;
pub mod validate;
pub mod vision;

pub use robot::{Gripper, Image, ImageEncoding, Observation, RobotState, Workspace, Wrench};
pub use se3::{Pose, PoseError};
pub use validate::ValidationError;
