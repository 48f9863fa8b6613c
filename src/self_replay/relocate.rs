//! Relocations (beyond the seed): after a stage that picks its object up, put it down elsewhere
//! and collect the stage again in the scene the robot made itself.

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::Rng;

use super::stages::stops_interaction;
use super::{
    Collector, SelfReplayConfig, SelfReplayError, SelfReplayEvent, SelfReplaySink, Stage,
    StageCollection, StageNetworks,
};
use crate::interfaces::{InterfaceError, Perception, Robot};
use crate::robot::Gripper;
use crate::se3::Pose;

impl<R: Robot, P: Perception, G: Rng + Send, S: SelfReplaySink> Collector<'_, R, P, G, S> {
    /// `relocations` scenes of one stage whose object the robot holds after the interaction: each
    /// time put it down elsewhere ([`sample_relocation`], [`relocate_object`]), collect the stage
    /// there into `col`, pick it up again. Stops at a disturbance or a failed relocation.
    pub(super) async fn collect_relocated_scenes<N: StageNetworks>(
        &mut self,
        mut networks: Option<&mut N>,
        stage: &Stage,
        grasp: usize,
        col: &mut StageCollection,
    ) -> Result<(), SelfReplayError> {
        for scene in 1..=self.cfg.relocating.relocations {
            let (moved, offset_mm, yaw_deg) = sample_relocation(stage, grasp, self.cfg, self.rng);
            if let Some(why) = relocate_object(self.robot, &moved, grasp, self.cfg).await? {
                self.sink.event(SelfReplayEvent::RelocationFailed {
                    stage: stage.index,
                    scene,
                    why: why.clone(),
                });
                col.relocation_failed = Some(why);
                break;
            }
            self.sink.event(SelfReplayEvent::Relocated {
                stage: stage.index,
                scene,
                offset_mm,
                yaw_deg,
            });
            let samples = 0..self.cfg.sampling.samples_per_stage;
            let more = self
                .collect_stage_scene(networks.as_deref_mut(), &moved, samples)
                .await?;
            col.absorb(more);
            if col.stopped() {
                break;
            }
            self.replay_stage_interaction(&moved).await?;
        }
        Ok(())
    }
}

/// The interaction picks something up: the stage is reached with the gripper open and its
/// interaction ends with it closed. The index of the pose where it closes (the grasp).
pub fn picks_up(stage: &Stage) -> Option<usize> {
    let (_, last) = stage.interaction.last()?;
    if stage.gripper != Gripper::Open || *last != Gripper::Close {
        return None;
    }
    stage
        .interaction
        .iter()
        .position(|(_, g)| *g == Gripper::Close)
}

/// The stage as it is once its object has been moved by `t` (a world-frame rigid motion):
/// bottleneck, approach and interaction move with the object.
pub fn relocated(stage: &Stage, t: &Pose) -> Stage {
    Stage {
        bottleneck: t * stage.bottleneck,
        approach: stage.approach.iter().map(|p| t * p).collect(),
        interaction: stage.interaction.iter().map(|(p, g)| (t * p, *g)).collect(),
        ..stage.clone()
    }
}

/// A place to put the object down: moved within `relocation` from where the demonstration had
/// it — x, y on the table and a turn about the vertical through the grasp point. Returns the
/// stage as that scene has it, with the offset (mm) and the turn (degrees).
pub fn sample_relocation<G: Rng + ?Sized>(
    stage: &Stage,
    grasp: usize,
    cfg: &SelfReplayConfig,
    rng: &mut G,
) -> (Stage, f64, f64) {
    let (m, r) = (
        cfg.relocating.relocation.translation_m,
        cfg.relocating.relocation.rotation_rad,
    );
    let g = stage.interaction[grasp].0.translation.vector;
    let d = Vector3::new(rng.random_range(-m..=m), rng.random_range(-m..=m), 0.0);
    let yaw = rng.random_range(-r..=r);
    let t = Translation3::from(g + d)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * Translation3::from(-g);
    (relocated(stage, &t), d.norm() * 1e3, yaw.to_degrees())
}

/// Puts the held object down where `moved` has it: carried at the interaction's end height
/// to above the new place, down the pick's retreat reversed, released at the grasp pose, and
/// back up to the new bottleneck along the pick's approach reversed. `Some(why)` when a move
/// was refused or stopped (the scene is then unknown).
pub async fn relocate_object<R: Robot>(
    robot: &mut R,
    moved: &Stage,
    grasp: usize,
    cfg: &SelfReplayConfig,
) -> Result<Option<String>, SelfReplayError> {
    let path = &moved.interaction;
    let down = path[grasp..]
        .iter()
        .rev()
        .map(|(p, _)| (*p, Gripper::Close));
    let release = std::iter::once((path[grasp].0, Gripper::Open));
    let up = path[..grasp].iter().rev().map(|(p, _)| (*p, Gripper::Open));
    for (pose, gripper) in down.chain(release).chain(up) {
        let r = match robot.move_to(pose, gripper, cfg.flight.move_speed).await {
            Ok(r) => r,
            Err(InterfaceError::Rejected(m)) => return Ok(Some(format!("refused: {m}"))),
            Err(e) => return Err(e.into()),
        };
        if stops_interaction(r.outcome) {
            return Ok(Some(format!("{:?}", r.outcome)));
        }
    }
    Ok(None)
}
