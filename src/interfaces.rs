//! What the algorithms need from the world: a robot (proprioception, wrist camera, wrist
//! force-torque, Cartesian motion, gripper — what a real arm offers, nothing more) and a
//! perception service (DINO patch similarity). The orchestrator implements these over gRPC;
//! tests implement them in memory. Futures are `Send` so jobs can run on tokio tasks.

use std::future::Future;

use thiserror::Error;

use crate::robot::{Gripper, Image, Observation};
use crate::se3::Pose;
use crate::vision::PatchSimilarity;

/// Why a robot or perception call failed; `Unavailable` is worth a reconnect and a retry.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum InterfaceError {
    #[error("unavailable: {0}")]
    Unavailable(String),
    #[error("rejected: {0}")]
    Rejected(String),
    #[error("{0}")]
    Other(String),
}

/// How a motion ended (mirrors `miles.v1.MotionOutcome`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum MotionOutcome {
    Settled,
    Stalled,
    Timeout,
    /// The measured wrench exceeded the safety limit and the arm stopped.
    ForceLimit,
    WorkspaceLimit,
    Stopped,
    /// A timed action's period ended (the normal end of `apply_action`).
    PeriodElapsed,
}

/// The end of a motion: where the arm is and how it got there.
#[derive(Debug, Clone)]
pub struct MoveResult {
    pub outcome: MotionOutcome,
    pub pose: Pose,
    pub peak_force_n: f64,
}

pub trait Robot: Send {
    /// Proprioception + wrist RGB (at the configured size) + wrist wrench, now.
    fn observe(&mut self) -> impl Future<Output = Result<Observation, InterfaceError>> + Send;

    /// Moves the end effector to `target` (base frame) at up to `speed` m/s and sets the gripper.
    fn move_to(
        &mut self,
        target: Pose,
        gripper: Gripper,
        speed: f64,
    ) -> impl Future<Output = Result<MoveResult, InterfaceError>> + Send;

    /// Applies a relative end-effector motion over `duration_s` (one control period) and
    /// returns the observation at its end.
    fn apply_action(
        &mut self,
        delta: Pose,
        gripper: Gripper,
        duration_s: f64,
    ) -> impl Future<Output = Result<(MoveResult, Observation), InterfaceError>> + Send;
}

pub trait Perception: Send {
    /// Caches `image` as a named reference (its patch features are computed once).
    fn set_reference(
        &mut self,
        id: &str,
        image: &Image,
    ) -> impl Future<Output = Result<(), InterfaceError>> + Send;

    /// Per-patch similarity of `live` to the cached reference `id`.
    fn similarity(
        &mut self,
        id: &str,
        live: &Image,
    ) -> impl Future<Output = Result<PatchSimilarity, InterfaceError>> + Send;
}

/// A closed-loop policy (the perception service's `Act` sessions, or anything else).
pub trait Policy: Send {
    /// Starts a new episode (clears recurrent state).
    fn reset(&mut self) -> impl Future<Output = Result<(), InterfaceError>> + Send;

    /// The next relative end-effector action and gripper command for an observation.
    fn act(
        &mut self,
        observation: &Observation,
    ) -> impl Future<Output = Result<(Pose, Gripper), InterfaceError>> + Send;
}
