//! Self-Replay (Johns et al., "Coarse-to-Fine Imitation Learning"; seed
//! `self-replay-supplementary.txt`, Algorithms 1–3), over the same [`Robot`](crate::interfaces::Robot) trait as MILES.
//!
//! A multi-stage demonstration is cut into stages; each stage has a *bottleneck* pose (where
//! its object interaction starts) and the interaction itself (the demo's motion from there).
//! The robot teaches itself to reach every bottleneck: from random poses around it, it flies
//! back to the bottleneck with the optimal action known from proprioception, recording
//! (observation, action, stage, reached) — no human in the loop. At test time networks trained
//! on that data recognise the stage, reach its bottleneck closed loop until they say "reached",
//! and the demo's interaction is replayed from there.
//!
//! - [`segment_demonstration`]: stages from gripper events (default) or explicit marks.
//! - A [`Collector`] (the arm, perception, the settings, where the episodes go) runs the
//!   collection: [`Collector::self_replay`] is Self-Replay Algorithm 1, one stage's reaching
//!   data; [`Collector::collect_stages`] is Algorithm 2, every stage in turn, replaying each
//!   interaction to get the scene into the next stage. Collection happens in one scene with no
//!   reset, so each flight ends with MILES' disturbance check at the bottleneck
//!   ([`check_env_disturbance`]): once the robot has moved an object, the rest of the round
//!   would teach the wrong scene, so the round stops there.
//! - [`solve_task`] (Algorithm 3): the test-time loop over [`StageNetworks`].
//!
//! Files: [`config`](SelfReplayConfig), `stages` (segmentation, interaction replay), `collect`
//! (Algorithm 1), `active` (Active Self-Replay), `round` (Algorithm 2), `relocate`
//! (relocations), `record` (events, the sink, the collector, tallies), `solve` (Algorithm 3).

mod active;
mod collect;
mod config;
mod record;
mod relocate;
mod round;
mod solve;
mod stages;
#[cfg(test)]
mod tests;

use thiserror::Error;

pub use active::{keep_above, sampling_floor};
pub use collect::{
    APPROACH_TOLERANCE_M, AT_BOTTLENECK_M, AT_BOTTLENECK_RAD, arrived, bottleneck_reached,
    check_env_disturbance, compute_optimal_action, go_to_bottleneck, missed_bottleneck,
    reference_id, sample_state, set_bottleneck_reference,
};
pub use config::{
    FlightConfig, RelocationConfig, SamplingConfig, SegmentationConfig, SelfReplayConfig,
    TestTimeConfig,
};
pub use record::{Collector, SelfReplayEvent, SelfReplaySink, StageCollection};
pub use relocate::{picks_up, relocate_object, relocated, sample_relocation};
pub use round::Resume;
pub use solve::{
    SolveOutcome, StageInference, StageNetworks, controller_inference, hold_bottleneck_height,
    says_reached, solve_task,
};
pub use stages::{Stage, replay_interaction, segment_demonstration};

use crate::interfaces::InterfaceError;
use crate::servo::ServoError;

#[derive(Debug, Error)]
pub enum SelfReplayError {
    #[error("robot: {0}")]
    Robot(#[from] InterfaceError),
    #[error("{0}")]
    Invalid(String),
    #[error("the dataset sink refused an episode: {0}")]
    Sink(String),
    #[error("perception: {0}")]
    Perception(InterfaceError),
    #[error("fine alignment: {0}")]
    Servo(#[from] ServoError),
}
