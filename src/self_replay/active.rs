//! Active Self-Replay: the trained networks drive from sampled states, and the data is
//! recorded where they go (and where they fail).

use std::ops::Range;

use rand::Rng;

use super::collect::{arrived, bottleneck_reached, compute_optimal_action, control_step, frame};
use super::{
    Collector, SelfReplayConfig, SelfReplayError, SelfReplayEvent, SelfReplaySink, Stage,
    StageCollection, StageNetworks, says_reached,
};
use crate::dataset::Frame;
use crate::interfaces::{Perception, Robot};
use crate::robot::Observation;
use crate::se3::{Pose, apply_relative, pose_error, relative_pose};

/// The lowest height `sample_state` draws for this stage: below it lie the objects.
pub fn sampling_floor(stage: &Stage, cfg: &SelfReplayConfig) -> f64 {
    let lowest = stage
        .approach
        .iter()
        .chain(std::iter::once(&stage.bottleneck))
        .map(|p| p.translation.vector.z)
        .fold(f64::INFINITY, f64::min);
    lowest
        - cfg
            .sampling
            .region_below_m
            .min(cfg.sampling.region.translation_m)
}

/// The action from `current`, its target raised to `floor` if it would end below it (and
/// kept where it is if it is below already): horizontal motion and rotation unchanged.
pub fn keep_above(current: &Pose, action: &Pose, floor: f64) -> Pose {
    let mut target = apply_relative(current, action);
    let floor = floor.min(current.translation.z);
    if target.translation.z < floor {
        target.translation.z = floor;
    }
    relative_pose(current, &target)
}

impl<R: Robot, P: Perception, G: Rng + Send, S: SelfReplaySink> Collector<'_, R, P, G, S> {
    /// Active Self-Replay for one stage (a re-training iteration): from random states the current
    /// networks drive, and every state they visit is recorded with the optimal action there (the
    /// robot knows its pose and the bottleneck's); where they stop short — "reached" said too far
    /// from the bottleneck, or never said — the optimal flight from there is recorded too. So the
    /// new data lies where the networks go, and most of it where they fail.
    pub async fn active_self_replay<N: StageNetworks>(
        &mut self,
        networks: &mut N,
        stage: &Stage,
        samples: Range<usize>,
    ) -> Result<StageCollection, SelfReplayError> {
        let mut out = StageCollection::default();
        for sample in samples {
            let Some((o, size)) = self.start_flight(stage, sample, &mut out).await? else {
                continue;
            };
            let mut frames = vec![];
            let o = self
                .networks_drive(networks, stage, sample, o, &mut frames, &mut out)
                .await?;
            // The flight records the state the networks stopped in again, as its first frame.
            frames.pop();
            if !self
                .finish_flight(stage, sample, (o, size), frames, &mut out)
                .await?
            {
                break;
            }
        }
        Ok(out)
    }

    /// The networks drive from `o` until they say "reached" (or `max_return_steps`, or the arm
    /// refuses their step), every visited state recorded with the optimal action there and the
    /// true "reached" label. Tallies how their drive ended; returns where it did.
    async fn networks_drive<N: StageNetworks>(
        &mut self,
        networks: &mut N,
        stage: &Stage,
        sample: usize,
        mut o: Observation,
        frames: &mut Vec<Frame>,
        out: &mut StageCollection,
    ) -> Result<Observation, SelfReplayError> {
        let cfg = self.cfg;
        let mut said_reached = false;
        let mut steps = 0;
        for _ in 0..cfg.flight.max_return_steps {
            steps += 1;
            let s_t = o.state.ee_pose;
            let truly = bottleneck_reached(&s_t, &stage.bottleneck, cfg);
            let optimal = if arrived(&s_t, &stage.bottleneck, cfg) {
                Pose::identity()
            } else {
                compute_optimal_action(&s_t, &stage.bottleneck, cfg)
            };
            let inf = networks.infer(&o).await?;
            // Every visited state, labelled with the truth — a false "reached" included.
            frames.push(frame(&o, &optimal, stage.gripper, stage.index, truly));
            if says_reached(&inf, cfg) {
                said_reached = true;
                break;
            }
            let action = if cfg.sampling.active_floor {
                keep_above(&s_t, &inf.action, sampling_floor(stage, cfg))
            } else {
                inf.action
            };
            // The networks may steer out of the workspace: their drive ends there.
            match control_step(self.robot, action, stage.gripper, cfg).await? {
                Some(next) => o = next,
                None => break,
            }
        }
        let there = bottleneck_reached(&o.state.ee_pose, &stage.bottleneck, cfg);
        let e = pose_error(&o.state.ee_pose, &stage.bottleneck);
        self.sink.event(SelfReplayEvent::NetworkStopped {
            stage: stage.index,
            sample,
            steps,
            said_reached,
            error_mm: e.translation_mm(),
            error_deg: e.rotation_deg(),
        });
        match (said_reached, there) {
            (true, true) => out.network_reached += 1,
            (true, false) => out.network_false_reached += 1,
            (false, _) => out.network_lost += 1,
        }
        Ok(o)
    }
}
