//! Self-Replay Algorithm 2: a round of collection over every stage in turn, replaying each
//! interaction to bring the scene to the next stage; resumable after a reset.

use std::ops::Range;

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::relocate::collect_relocated_scenes;
use super::{
    SelfReplayConfig, SelfReplayError, SelfReplayEvent, SelfReplaySink, Stage, StageCollection,
    StageInference, StageNetworks, active_self_replay, picks_up, replay_interaction, self_replay,
    set_bottleneck_reference,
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

/// Algorithm 2: for each stage, collect its data through Self-Replay, go to its bottleneck,
/// replicate the interaction, proceed to the next stage. The scene must be as the
/// demonstration found it (one environment reset) and stays untouched by anyone else.
/// With `from` past the start, the stages before it are only passed through (bottleneck,
/// interaction): after a reset, collection picks up where a disturbance stopped it.
#[allow(clippy::too_many_arguments)]
pub async fn collect_stages<R: Robot, P: Perception, G: Rng + Send>(
    robot: &mut R,
    perception: &mut P,
    stages: &[Stage],
    from: Resume,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<Vec<StageCollection>, SelfReplayError> {
    collect_stages_with::<R, NoNetworks, P, G>(
        robot, None, perception, stages, from, task, cfg, rng, sink,
    )
    .await
}

/// Algorithm 2 with Active Self-Replay's collection ([`active_self_replay`]) per stage: one
/// re-training iteration's data, gathered where the current networks go.
#[allow(clippy::too_many_arguments)]
pub async fn collect_stages_active<R: Robot, N: StageNetworks, P: Perception, G: Rng + Send>(
    robot: &mut R,
    networks: &mut N,
    perception: &mut P,
    stages: &[Stage],
    from: Resume,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<Vec<StageCollection>, SelfReplayError> {
    collect_stages_with(
        robot,
        Some(networks),
        perception,
        stages,
        from,
        task,
        cfg,
        rng,
        sink,
    )
    .await
}

/// No networks: plain Self-Replay.
enum NoNetworks {}

impl StageNetworks for NoNetworks {
    async fn infer(&mut self, _: &Observation) -> Result<StageInference, InterfaceError> {
        match *self {}
    }
}

#[allow(clippy::too_many_arguments)]
async fn collect_stages_with<R: Robot, N: StageNetworks, P: Perception, G: Rng + Send>(
    robot: &mut R,
    mut networks: Option<&mut N>,
    perception: &mut P,
    stages: &[Stage],
    from: Resume,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<Vec<StageCollection>, SelfReplayError> {
    let mut out = vec![];
    // Stages before `from.stage` (collected before a reset) only bring the scene to the first
    // stage to collect: their bottleneck, their interaction.
    for stage in &stages[..from.stage.min(stages.len())] {
        robot
            .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
            .await?;
        let (actions, _) =
            replay_interaction(robot, stage, stage.bottleneck, cfg.move_speed).await?;
        sink.event(SelfReplayEvent::InteractionReplayed {
            stage: stage.index,
            actions,
        });
    }
    for (i, stage) in stages.iter().enumerate().skip(from.stage) {
        sink.event(SelfReplayEvent::StageStarted {
            stage: stage.index,
            of: stages.len() as u32,
        });
        let first = if i == from.stage { from.sample } else { 0 };
        let mut c = collect_stage_scene(
            robot,
            networks.as_deref_mut(),
            perception,
            stage,
            first.min(cfg.samples_per_stage)..cfg.samples_per_stage,
            task,
            cfg,
            rng,
            sink,
        )
        .await?;
        // The object may have moved: the interaction and the later stages would start from a
        // scene the demonstration never showed.
        if !c.stopped() {
            replay_stage_interaction(robot, stage, cfg, sink).await?;
        }
        // `relocations`: the object is in the gripper now; put it down elsewhere, collect the
        // stage there, pick it up again.
        if let Some(grasp) = picks_up(stage).filter(|_| !c.stopped()) {
            collect_relocated_scenes(
                robot,
                networks.as_deref_mut(),
                perception,
                stage,
                grasp,
                &mut c,
                task,
                cfg,
                rng,
                sink,
            )
            .await?;
        }
        let stopped = c.stopped();
        out.push(c);
        if stopped {
            break;
        }
    }
    Ok(out)
}

/// One stage's collection in the scene as it is: to the bottleneck, the reference image for
/// the disturbance check, then Self-Replay (or Active Self-Replay with networks).
#[allow(clippy::too_many_arguments)]
pub(super) async fn collect_stage_scene<
    R: Robot,
    N: StageNetworks,
    P: Perception,
    G: Rng + Send,
>(
    robot: &mut R,
    networks: Option<&mut N>,
    perception: &mut P,
    stage: &Stage,
    samples: Range<usize>,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<StageCollection, SelfReplayError> {
    robot
        .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
        .await?;
    if cfg.theta > 0.0 {
        set_bottleneck_reference(robot, perception, stage).await?;
    }
    match networks {
        None => self_replay(robot, perception, stage, samples, task, cfg, rng, sink).await,
        Some(n) => {
            active_self_replay(robot, n, perception, stage, samples, task, cfg, rng, sink).await
        }
    }
}

/// "Go to state s_n; execute actions a_n": to the bottleneck, the demo's interaction from it.
pub(super) async fn replay_stage_interaction<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    cfg: &SelfReplayConfig,
    sink: &mut impl SelfReplaySink,
) -> Result<(), SelfReplayError> {
    robot
        .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
        .await?;
    let (actions, _) = replay_interaction(robot, stage, stage.bottleneck, cfg.move_speed).await?;
    sink.event(SelfReplayEvent::InteractionReplayed {
        stage: stage.index,
        actions,
    });
    Ok(())
}
