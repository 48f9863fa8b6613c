//! miles-orchestrator: the actor-side of miles. It drives any `RobotControl` server (the
//! simulator or a real arm) and the perception service through the library's algorithms
//! (`miles::collection`, `miles::deployment`), stores data with `miles::store`, and runs the
//! trainer as a batch job.
//!
//! - [`clients`]: the library's Robot / Perception / Policy traits over gRPC, and the
//!   simulator-only SimControl calls (demonstrator, resets, ground truth for evaluation).
//! - [`pipeline`]: demo → collection → fusion → training → deployment → evaluation.

pub mod clients;
pub mod pipeline;
