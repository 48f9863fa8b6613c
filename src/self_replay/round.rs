//! Self-Replay Algorithm 2: a round of collection over every stage in turn, replaying each
//! interaction to bring the scene to the next stage; resumable after a reset.

use std::ops::Range;

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{
    Collector, SelfReplayError, SelfReplayEvent, SelfReplaySink, Stage, StageCollection,
    StageInference, StageNetworks, go_to_bottleneck, missed_bottleneck, picks_up,
    replay_interaction, set_bottleneck_reference,
};
use crate::interfaces::{InterfaceError, Perception, Robot};
use crate::robot::Observation;

/// Where a round of collection starts. After a disturbance the scene is reset to the
/// demonstration's, and the round goes on from `stage`: the stages before it are passed
/// through by replaying their interactions, and `stage` draws its samples from `sample` on
/// (those before it were collected before the reset).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resume {
    pub stage: usize,
    pub sample: usize,
}

impl Resume {
    /// From the first sample of `stage`.
    pub fn at_stage(stage: usize) -> Self {
        Self { stage, sample: 0 }
    }
}

/// No networks: plain Self-Replay.
enum NoNetworks {}

impl StageNetworks for NoNetworks {
    async fn infer(&mut self, _: &Observation) -> Result<StageInference, InterfaceError> {
        match *self {}
    }
}

impl<R: Robot, P: Perception, G: Rng + Send, S: SelfReplaySink> Collector<'_, R, P, G, S> {
    /// Self-Replay Algorithm 2: for each stage, collect its data through Self-Replay, go to its
    /// bottleneck, replicate the interaction, proceed to the next stage. The scene must be as the
    /// demonstration found it (one environment reset) and stays untouched by anyone else.
    /// With `from` past the start, the stages before it are only passed through (bottleneck,
    /// interaction): after a reset, collection picks up where a disturbance stopped it.
    pub async fn collect_stages(
        &mut self,
        stages: &[Stage],
        from: Resume,
    ) -> Result<Vec<StageCollection>, SelfReplayError> {
        self.collect_stages_with::<NoNetworks>(None, stages, from)
            .await
    }

    /// Algorithm 2 with Active Self-Replay's collection ([`Collector::active_self_replay`]) per stage: one
    /// re-training iteration's data, gathered where the current networks go.
    pub async fn collect_stages_active<N: StageNetworks>(
        &mut self,
        networks: &mut N,
        stages: &[Stage],
        from: Resume,
    ) -> Result<Vec<StageCollection>, SelfReplayError> {
        self.collect_stages_with(Some(networks), stages, from).await
    }

    async fn collect_stages_with<N: StageNetworks>(
        &mut self,
        mut networks: Option<&mut N>,
        stages: &[Stage],
        from: Resume,
    ) -> Result<Vec<StageCollection>, SelfReplayError> {
        let mut out = vec![];
        // Stages before `from.stage` (collected before a reset) only bring the scene to the first
        // stage to collect: their bottleneck, their interaction.
        for stage in &stages[..from.stage.min(stages.len())] {
            self.replay_stage_interaction(stage).await?;
        }
        let k = self.cfg.sampling.samples_per_stage;
        for (i, stage) in stages.iter().enumerate().skip(from.stage) {
            self.sink.event(SelfReplayEvent::StageStarted {
                stage: stage.index,
                of: stages.len() as u32,
            });
            let first = if i == from.stage { from.sample } else { 0 };
            let samples = first.min(k)..k;
            let mut col = self
                .collect_stage_scene(networks.as_deref_mut(), stage, samples)
                .await?;
            // The object may have moved: the interaction and the later stages would start from a
            // scene the demonstration never showed.
            if !col.stopped() {
                self.replay_stage_interaction(stage).await?;
            }
            // `relocations`: the object is in the gripper now; put it down elsewhere, collect the
            // stage there, pick it up again.
            if let Some(grasp) = picks_up(stage).filter(|_| !col.stopped()) {
                self.collect_relocated_scenes(networks.as_deref_mut(), stage, grasp, &mut col)
                    .await?;
            }
            let stopped = col.stopped();
            out.push(col);
            if stopped {
                break;
            }
        }
        Ok(out)
    }

    /// One stage's collection in the scene as it is: to the bottleneck, the reference image for
    /// the disturbance check, then Self-Replay (or Active Self-Replay with networks).
    pub(super) async fn collect_stage_scene<N: StageNetworks>(
        &mut self,
        networks: Option<&mut N>,
        stage: &Stage,
        samples: Range<usize>,
    ) -> Result<StageCollection, SelfReplayError> {
        let arrival = go_to_bottleneck(self.robot, stage, self.cfg.flight.move_speed).await?;
        // A reference taken anywhere else would make every flight of the stage a disturbance.
        if let Some(why) = missed_bottleneck(stage, &arrival) {
            return Ok(StageCollection {
                bottleneck_missed: Some(why),
                ..StageCollection::default()
            });
        }
        if self.cfg.theta > 0.0 {
            set_bottleneck_reference(self.robot, self.perception, stage).await?;
        }
        match networks {
            None => self.self_replay(stage, samples).await,
            Some(n) => self.active_self_replay(n, stage, samples).await,
        }
    }

    /// "Go to state s_n; execute actions a_n": to the bottleneck, the demo's interaction from it.
    pub(super) async fn replay_stage_interaction(
        &mut self,
        stage: &Stage,
    ) -> Result<(), SelfReplayError> {
        let speed = self.cfg.flight.move_speed;
        go_to_bottleneck(self.robot, stage, speed).await?;
        let (actions, _) = replay_interaction(self.robot, stage, stage.bottleneck, speed).await?;
        self.sink.event(SelfReplayEvent::InteractionReplayed {
            stage: stage.index,
            actions,
        });
        Ok(())
    }
}
