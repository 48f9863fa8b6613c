//! # miles-robot-sim
//!
//! A simulated robot arm served over gRPC: `RobotControl` (what a real arm offers a learner) and
//! `SimControl` (ground truth for demonstrators and evaluation only).
//!
//! - [`world`]: rapier3d physics, the impedance-controlled hand, gripper and wrist wrench.
//! - [`motion`]: setpoint paths and their end conditions (settled, stalled, safety stops).
//! - [`camera`]: ray-cast wrist and overview cameras.
//! - [`tasks`]: the task suite with demonstrators and success predicates.
//! - [`episode`] / [`demo`]: one reset task with its ground truth; the scripted demonstrator.
//! - [`actor`]: the single owner of the world, stepping motions and serving requests in order.
//! - [`server`]: the tonic services over the actor.
//! - [`in_process`]: the arm as the library's `Robot` without the network, for benchmarks.

pub mod actor;
pub mod camera;
pub mod demo;
pub mod episode;
pub mod geometry;
pub mod in_process;
pub mod lease;
pub mod motion;
pub mod server;
pub mod tasks;
pub mod world;

pub use server::{ServerConfig, serve};
