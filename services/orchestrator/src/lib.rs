//! miles-orchestrator: the daemon that sequences MILES for a user. It drives any
//! `RobotControl` server (the simulator or a real arm) and the perception service through the
//! library's algorithms (`miles::collection`, `miles::deployment`), stores data with
//! `miles::store`, and runs the trainer as a batch job.
//!
//! - [`server`]: `miles.v1.Orchestrator` (jobs: start, watch, cancel, list) and [`server::serve`].
//! - [`registry`]: the job registry actor (records, event history, persistence, resume).
//! - [`robot_owner`]: the actor that owns the robot connection and leases it to one job at a time.
//! - [`jobs`]: one task per job, running its stages.
//! - [`stages`]: demo, collection (resumable), training, evaluation; [`calibrate`]: θ calibration.
//! - [`self_replay`]: the Self-Replay job's stages (segmentation, collection, keypoint network,
//!   evaluation with and without distractors).
//! - [`clients`]: the library's Robot / Perception / Policy traits over gRPC, and the
//!   simulator-only SimControl calls (demonstrator, resets, ground truth for evaluation).

pub mod calibrate;
pub mod clients;
pub mod error;
pub mod events;
pub mod jobs;
pub mod plot;
pub mod registry;
pub mod robot_owner;
pub mod self_replay;
pub mod server;
pub mod stages;

pub use server::{DaemonConfig, serve};
