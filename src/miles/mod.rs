//! MILES (seed `miles-supplementary.txt`): one demonstration, self-supervised augmentation
//! trajectories around its waypoints, behavioural cloning, and deployment that hands over to
//! the demonstration's replay once the policy says it is done.
//!
//! - [`collect`]: MILES Algorithms 1–5 — [`sample_trajectory`], [`check_reachability`],
//!   [`return_to_demo_waypoint`], [`check_env_disturbance`], [`collect_augmentations`].
//! - [`fuse`]: MILES Algorithm 6 — [`fuse_augmentations_with_demo`].
//! - [`deploy`](mod@deploy): MILES Algorithm 8 — [`deploy()`] = [`run_policy_until_identity`],
//!   then [`complete_from_waypoint`].
//! - [`coarse_pose`]: B.1 — [`estimate_object_motion`] from the demonstration's first RGB-D view
//!   to a live one (after [`self_mask`] removes the robot itself), [`start_for`], and the
//!   whole B.1 procedure, [`reach_demo_start`].
//! - [`chain`]: B.6 — a policy per stage, [`deploy_stages`] linking them through
//!   [`return_to_default_pose`] and B.1 to each stage's start.
//! - [`nearest`]: B.5 — [`select_nearest_demo`], the training demonstration whose image is
//!   most similar to the live scene (DINO), for an unseen object instance, and
//!   [`deploy_nearest_demo`], Algorithm 8 replaying that demonstration's tail;
//!   [`reach_nearest_demo_start`] is B.1 among several demonstrations' first views.
//! - [`replay`]: Algorithm 8's second half — [`align_at_waypoint`] (beyond the paper) and
//!   [`replay_demo_actions`], which calls [`contact`]'s search when a step is blocked.
//!
//! Algorithm 7 (training the policy) runs in the trainer service; the demonstration type is
//! [`crate::demonstration::Demonstration`].

pub mod chain;
pub mod coarse_pose;
pub mod collect;
pub mod contact;
pub mod deploy;
pub mod fuse;
pub mod nearest;
pub mod replay;

pub use chain::{
    ChainConfig, ChainOutcome, StageOutcome, StagePlan, StageStart, deploy_stage, deploy_stages,
    reach_stage_start, return_to_default_pose,
};
pub use coarse_pose::{
    CoarsePoseConfig, CoarsePoseError, ObjectMotion, ReachConfig, ReachError, Reached, RgbdCamera,
    RgbdLook, RgbdView, estimate_object_motion, reach_demo_start, reach_nearest_demo_start,
    self_mask, start_for,
};
pub use collect::{
    AugmentationTrajectory, CollectError, CollectionConfig, CollectionEvent, CollectionOutcome,
    CollectionSink, TrajectoryEnd, check_env_disturbance, check_reachability,
    collect_augmentations, return_to_demo_waypoint, sample_trajectory,
};
pub use contact::{ContactSearchConfig, SearchOutcome, check_blocked, search_for_opening};
pub use deploy::{
    DeployConfig, DeployError, DeployOutcome, PolicyPhase, deploy, run_policy_until_identity,
};
pub use fuse::fuse_augmentations_with_demo;
pub use nearest::{
    DemoCandidate, NearestDemo, NearestDeployOutcome, deploy_nearest_demo, select_nearest_demo,
};
pub use replay::{
    Completion, ReplayOutcome, align_at_waypoint, complete_from_waypoint, may_align_at,
    replay_demo_actions,
};
