//! One stage of a multi-stage task as a task of its own (MILES B.6: a demonstration, a
//! collection and a policy per stage, linked at test time through a default pose and the
//! coarse pose estimation). `bread_in_toaster_s0` picks the bread up; `bread_in_toaster_s1`
//! starts holding it above the toaster and inserts it. The stage builds its parent's scene from
//! the same seed with the same draws, so a stage's objects are where the parent's are.

use miles::se3::Pose;
use nalgebra::{Isometry3, Translation3, Vector3};

use super::pick::{self, Grasp};
use super::{DemoStep, Evaluation, TaskInfo, TaskKind, TaskScene};
use crate::world::{SceneBuilder, SimWorld};

/// How far above the table the picked object must be for a pick stage to succeed.
pub const LIFTED_M: f64 = 0.03;

/// What a multi-stage task's stages need: which of its parts is picked, how it is grasped,
/// and each stage's listing.
struct Staged {
    /// Index into the parent's `TaskScene::parts` of the object the first stage picks.
    picked: usize,
    grasp: Grasp,
    /// The anchor the second stage carries the object to (index into `parts`).
    anchor: usize,
    infos: [StageInfo; 2],
}

struct StageInfo {
    name: &'static str,
    description: &'static str,
    stages: &'static [&'static str],
    step_budget: u32,
}

fn staged(kind: TaskKind) -> Option<Staged> {
    match kind {
        TaskKind::BreadInToaster => Some(Staged {
            picked: 1,
            grasp: pick::BREAD_GRASP,
            anchor: 0,
            infos: [
                StageInfo {
                    name: "bread_in_toaster_s0",
                    description: "Stage 0 of bread_in_toaster: pick up the slice of bread and lift it.",
                    stages: &["pick"],
                    step_budget: 150,
                },
                StageInfo {
                    name: "bread_in_toaster_s1",
                    description: "Stage 1 of bread_in_toaster: holding the slice above the toaster, put it into the slot.",
                    stages: &["insert"],
                    step_budget: 150,
                },
            ],
        }),
        TaskKind::PickAndPlace => Some(Staged {
            picked: 0,
            grasp: pick::CUBE_GRASP,
            anchor: 1,
            infos: [
                StageInfo {
                    name: "pick_and_place_s0",
                    description: "Stage 0 of pick_and_place: pick up the red cube and lift it.",
                    stages: &["grasp cube"],
                    step_budget: 150,
                },
                StageInfo {
                    name: "pick_and_place_s1",
                    description: "Stage 1 of pick_and_place: holding the red cube above the tray, place it in.",
                    stages: &["place in tray"],
                    step_budget: 150,
                },
            ],
        }),
        _ => None,
    }
}

/// How many stage tasks `kind` has (0: none).
pub fn count(kind: TaskKind) -> u8 {
    staged(kind).map_or(0, |s| s.infos.len() as u8)
}

pub fn info(kind: TaskKind, stage: u8) -> TaskInfo {
    let parent = kind.info();
    let s = staged(kind).expect("a staged task");
    let i = &s.infos[usize::from(stage)];
    TaskInfo {
        name: i.name,
        description: i.description,
        stages: i.stages,
        step_budget: i.step_budget,
        starts_grasped: stage > 0,
        ..parent
    }
}

/// The parent's scene, with the stage's start: the parent's for stage 0; for stage 1 the hand
/// holding the picked object (as the pick left it) above where the parent's demonstration
/// starts carrying it to the anchor, 5 cm higher and offset (−2, +1) cm in the anchor's frame,
/// as the insertion tasks start.
pub fn adapt(kind: TaskKind, stage: u8, scene: TaskScene, b: &SceneBuilder) -> TaskScene {
    let s = staged(kind).expect("a staged task");
    if stage == 0 {
        return scene;
    }
    let object = scene.parts[s.picked];
    let rest = b.objects[object].rest_pose;
    let in_hand = s.grasp.tcp(&rest).inverse() * rest;
    let anchor = b.objects[scene.parts[s.anchor]].rest_pose;
    let carried = first_carry_pose(kind, &scene, &anchor);
    let tcp = carried * in_hand.inverse();
    let offset = anchor.rotation * Vector3::new(-0.02, 0.01, 0.0);
    let start = Isometry3::from_parts(
        Translation3::from(tcp.translation.vector + offset + Vector3::new(0.0, 0.0, 0.05)),
        tcp.rotation,
    );
    TaskScene {
        start,
        held: Some((object, s.grasp.width_m)),
        held_in_hand: in_hand,
        ..scene
    }
}

/// The object's pose at the parent's first `MoveHeld` (the carry's approach above the anchor).
fn first_carry_pose(kind: TaskKind, scene: &TaskScene, anchor: &Pose) -> Pose {
    let steps = match kind {
        TaskKind::BreadInToaster => pick::bread_place_steps(scene, anchor),
        TaskKind::PickAndPlace => pick::tray_place_steps(scene, anchor),
        _ => unreachable!("a staged task"),
    };
    steps
        .iter()
        .find_map(|s| match s {
            DemoStep::MoveHeld { object_pose, .. } => Some(*object_pose),
            _ => None,
        })
        .expect("a carry")
}

/// The stage's slice of the parent's demonstration: up to the parent's `Stage(1)` for stage 0,
/// from it on (renumbered as stage 0) for stage 1.
pub fn demonstration(
    kind: TaskKind,
    stage: u8,
    scene: &TaskScene,
    world: &SimWorld,
) -> Vec<DemoStep> {
    slice(kind.demonstration(scene, world), stage)
}

/// The steps of stage `stage` of a two-stage script.
pub fn slice(steps: Vec<DemoStep>, stage: u8) -> Vec<DemoStep> {
    let second = steps
        .iter()
        .position(|s| matches!(s, DemoStep::Stage(1)))
        .expect("a two-stage script");
    match stage {
        0 => steps[..second].to_vec(),
        _ => std::iter::once(DemoStep::Stage(0))
            .chain(steps[second + 1..].iter().cloned())
            .collect(),
    }
}

/// Stage 0: the picked object held and at least [`LIFTED_M`] above the table. Stage 1: the
/// parent's success (the object in the slot or the tray, released).
pub fn evaluate(kind: TaskKind, stage: u8, scene: &TaskScene, world: &SimWorld) -> Evaluation {
    let s = staged(kind).expect("a staged task");
    if stage == 0 {
        let object = scene.parts[s.picked];
        let held = world.robot.gripper.held == Some(object);
        let z = world.object_pose(object).translation.z;
        let progress = if held {
            (z / LIFTED_M).clamp(0.0, 1.0)
        } else {
            0.0
        };
        return Evaluation {
            success: held && z >= LIFTED_M,
            progress,
            stage: 0,
        };
    }
    Evaluation {
        stage: 0,
        ..kind.evaluate(scene, world)
    }
}

#[cfg(test)]
mod tests {
    use super::super::{ALL_TASKS, Task, TaskKind};
    use crate::episode::{Episode, Variation};
    use crate::world::RobotConfig;

    #[test]
    fn task_names_round_trip() {
        for t in Task::all() {
            assert_eq!(Task::from_name(t.info().name), Some(t), "{}", t.info().name);
        }
        let staged = Task::all().iter().filter(|t| t.stage.is_some()).count();
        assert_eq!(staged, 4);
        let instances: Vec<&str> = Task::all()
            .iter()
            .filter(|t| t.instance > 0)
            .map(|t| t.info().name)
            .collect();
        assert_eq!(instances.len(), 12);
        assert!(instances.contains(&"marker_in_bin_i1"), "{instances:?}");
        assert!(instances.contains(&"usb_insertion_i6"), "{instances:?}");
        for bad in [
            "usb_insertion_s0",
            "bread_in_toaster_s2",
            "bread_in_toaster_s01",
            "bread_in_toaster_s+1",
            "bread_in_toaster_s",
            "_s0",
            "pick_and_place_s-1",
            "marker_in_bin_i0",
            "marker_in_bin_i7",
            "marker_in_bin_i01",
            "marker_in_bin_s0",
            "usb_insertion_i7",
            "usb_insertion_i0",
        ] {
            assert_eq!(Task::from_name(bad), None, "{bad}");
        }
        // A base name is the whole task, as before stages existed.
        for kind in ALL_TASKS {
            assert_eq!(Task::from_name(kind.info().name), Some(kind.into()));
        }
    }

    #[test]
    fn stage_scripts_are_the_parents_slices() {
        for kind in [TaskKind::BreadInToaster, TaskKind::PickAndPlace] {
            let parent = Episode::reset(kind, 5, Variation::default(), RobotConfig::default());
            let whole = kind.demonstration(&parent.scene, &parent.world);
            let pick = Task {
                kind,
                stage: Some(0),
                instance: 0,
            };
            let place = Task {
                kind,
                stage: Some(1),
                instance: 0,
            };
            let s0 = pick.demonstration(&parent.scene, &parent.world);
            let s1 = place.demonstration(&parent.scene, &parent.world);
            assert_eq!(s0.len() + s1.len(), whole.len());
            let joined: Vec<String> = s0
                .iter()
                .chain(&s1[1..])
                .map(|s| format!("{s:?}"))
                .collect();
            let mut expected: Vec<String> = whole.iter().map(|s| format!("{s:?}")).collect();
            expected.remove(s0.len()); // the parent's Stage(1)
            assert_eq!(joined, expected, "{kind:?}");
        }
    }

    #[test]
    fn a_second_stage_starts_holding_the_picked_object_above_the_anchor() {
        for kind in [TaskKind::BreadInToaster, TaskKind::PickAndPlace] {
            let task = Task {
                kind,
                stage: Some(1),
                instance: 0,
            };
            let ep = Episode::reset(task, 5, Variation::default(), RobotConfig::default());
            let parent = Episode::reset(kind, 5, Variation::default(), RobotConfig::default());
            let (object, _) = ep.scene.held.expect("starts holding");
            assert_eq!(ep.world.robot.gripper.held, Some(object), "{kind:?}");
            // The same seed places the fixtures where the parent's are.
            let anchor = ep.scene.parts[if kind == TaskKind::BreadInToaster {
                0
            } else {
                1
            }];
            let (a, b) = (
                ep.world.object_pose(anchor),
                parent.world.object_pose(anchor),
            );
            assert!((a.translation.vector - b.translation.vector).norm() < 1e-9);
            // Held above the anchor, clear of it.
            let held = ep.world.object_pose(object).translation.vector;
            assert!(
                (held.xy() - a.translation.vector.xy()).norm() < 0.05,
                "{kind:?}"
            );
            assert!(held.z > a.translation.z + 0.05, "{kind:?}: {held:?}");
            assert!(task.info().starts_grasped && !kind.info().starts_grasped);
        }
    }
}
