//! # miles
//!
//! The library half of miles: domain types of a robot that learns manipulation from one
//! demonstration, and the algorithms of MILES and Self-Replay written over traits, free of I/O
//! (no files, no network, no async runtime: the services bring those).
//!
//! - Domain: [`robot`] (what a robot reports and accepts), [`se3`] (rigid-transform helpers),
//!   [`action`] (MILES' 7-value relative action), [`demonstration`] (the one demo as waypoints),
//!   [`dataset`] (episodes and frames, the checks a trainer runs), [`manifest`] (what the
//!   trainer writes and perception reads), [`progress`] (what the trainer reports while it
//!   runs), [`validate`] (checks for numbers from clients,
//!   shared by every service), [`codec`] (PNG in memory), [`seeds`] (the evaluation
//!   protocol's seed split), [`stats`] (the median reports and benchmarks print).
//! - The traits the algorithms run over: [`interfaces`] (`Robot`, `Perception`, `Policy`).
//! - [`miles`]: MILES (Algorithms 1–6 and 8); [`self_replay`]: Self-Replay (segmentation,
//!   Algorithms 1–3); [`servo`]: fine alignment by the wrist image, used by both (beyond the
//!   seeds); [`vision`]: ViT preprocessing, patch similarity, image registration.
//! - `testing` (feature `testing`): the in-memory arm and helpers the tests share.
//!
//! Services (`services/`) wire these to gRPC; the generated contract lives in `miles-proto`,
//! the dataset on disk in `miles-store`.

pub mod action;
pub mod codec;
pub mod dataset;
pub mod demonstration;
pub mod interfaces;
pub mod lease;
pub mod manifest;
pub mod miles;
pub mod progress;
pub mod robot;
pub mod se3;
pub mod seeds;
pub mod self_replay;
pub mod servo;
pub mod stats;
#[cfg(any(test, feature = "testing"))]
pub mod testing;
pub mod validate;
pub mod vision;

pub use robot::{Gripper, Image, ImageEncoding, Observation, RobotState, Workspace, Wrench};
pub use se3::{Pose, PoseError};
pub use validate::ValidationError;
