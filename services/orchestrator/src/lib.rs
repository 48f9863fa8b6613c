//! miles-orchestrator: the daemon that sequences MILES and Self-Replay for a user. It drives any
//! `RobotControl` server (the simulator or a real arm) and the perception service through the
//! library's algorithms (`miles::miles`, `miles::self_replay`), stores data with `miles-store`,
//! and runs the trainer as a child process or as Kubernetes Jobs.
//!
//! - [`server`]: `miles.v1.Orchestrator` (jobs: start, watch, cancel, list) and [`server::serve`].
//! - [`registry`]: the job registry actor (records, event history, persistence, resume).
//! - [`robot_owner`]: the actor that owns the robot connection and leases it to one job at a time.
//! - [`jobs`]: one task per job, running its stages.
//! - [`stages`]: the work itself, one module per kind: demo, collection, training, evaluation,
//!   Self-Replay, θ calibration.
//! - [`config`]: every job parameter; [`run_dir`]: a run's files; [`report`]: statistics,
//!   tables, the plot; [`judge`]: simulator ground truth, for evaluation only;
//!   [`training`]: the trainer, as a child process or a Kubernetes Job.
//! - [`clients`]: the library's Robot / Perception / Policy traits over gRPC, and the
//!   simulator-only SimControl calls (demonstrator, resets, ground truth for the judge).
//! - [`recording`]: Rerun recordings of jobs, fed by the clients (the `rerun` feature).
//! - [`publish`]: every job's run and new policy versions to an object store (`--store`).

pub mod clients;
pub mod config;
pub mod error;
pub mod events;
pub mod jobs;
pub mod judge;
pub mod publish;
pub mod recording;
pub mod registry;
pub mod report;
pub mod robot_owner;
pub mod run_dir;
pub mod server;
pub mod stages;
pub mod training;

pub use server::{DaemonConfig, serve};
