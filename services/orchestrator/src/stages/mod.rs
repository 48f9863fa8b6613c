//! The stages jobs are made of, one module per kind of work, each a function over the
//! services and a run directory:
//! - [`demo`]: record the demonstration, read it back;
//! - [`collect`]: MILES collection (Algorithms 1–6), resumable; [`collect_pool`]: the same
//!   across several simulators, the demonstration in segments;
//! - [`train`]: MILES Algorithm 7 by the trainer child process;
//! - [`evaluate`]: MILES Algorithm 8 on held-out seeds against replay and demo-only BC;
//! - [`self_replay`]: Self-Replay's stages (segmentation, collection, keypoint training,
//!   evaluation);
//! - [`multi_demo`]: MILES B.5's steps over object instances (instance runs, the merged
//!   dataset and shared policy, held-out evaluations);
//! - [`calibrate`]: θ calibration of the disturbance check (evaluation tooling);
//! - [`fan_out`]: independent work (evaluation episodes, collection segments) spread over the robots a job holds.

pub mod calibrate;
pub mod collect;
pub mod collect_pool;
pub mod demo;
pub mod evaluate;
pub mod fan_out;
pub mod multi_demo;
pub mod self_replay;
pub mod train;
