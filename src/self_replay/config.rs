//! Every setting of Self-Replay, grouped by the step that reads it: segmentation, sampling,
//! the return flight, test time (with the fine alignment), relocations, and the disturbance
//! check. The groups are flattened in JSON: a job's config keeps one flat
//! `self_replay.algorithm` object (`samples_per_stage`, `theta`, …).

use serde::{Deserialize, Serialize};

use crate::se3::SamplingRange;
use crate::servo::ServoConfig;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct SelfReplayConfig {
    #[serde(flatten)]
    pub segmentation: SegmentationConfig,
    #[serde(flatten)]
    pub sampling: SamplingConfig,
    #[serde(flatten)]
    pub flight: FlightConfig,
    #[serde(flatten)]
    pub test_time: TestTimeConfig,
    #[serde(flatten)]
    pub relocating: RelocationConfig,
    /// Collection: the scene counts as disturbed when the DINO mean patch similarity of the
    /// wrist image at the bottleneck, after a flight, to the one taken there when the stage
    /// started is below this (MILES' θ); 0 turns the check off. Active Self-Replay's
    /// network-driven flights can push the object, and collection has no reset.
    pub theta: f64,
    pub seed: u64,
}

impl Default for SelfReplayConfig {
    fn default() -> Self {
        Self {
            segmentation: SegmentationConfig::default(),
            sampling: SamplingConfig::default(),
            flight: FlightConfig::default(),
            test_time: TestTimeConfig::default(),
            relocating: RelocationConfig::default(),
            theta: 0.94,
            seed: 0,
        }
    }
}

/// Segmentation: where each stage's bottleneck is and where its interaction ends.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct SegmentationConfig {
    /// Segmentation: a stage's bottleneck is the last demo pose at least this far (m) before
    /// the pose of its gripper event; its interaction ends once the arm has moved this far
    /// (`retreat_m`) after the event.
    pub approach_m: f64,
    pub retreat_m: f64,
}

impl Default for SegmentationConfig {
    fn default() -> Self {
        Self {
            approach_m: 0.05,
            retreat_m: 0.05,
        }
    }
}

/// Collection: where the start states of the return flights are drawn, and how many.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct SamplingConfig {
    /// Where Self-Replay samples its start states (the stage's workspace region): around a
    /// random pose of the demo's approach to the bottleneck (from where the previous stage's
    /// interaction ended, or the demo's start), within this range.
    pub region: SamplingRange,
    /// Plus a rotation about the world's vertical, uniform in ±`yaw_rad`: objects on a table
    /// turn about it (±15° in the task suite), while large tilts are neither needed nor seen
    /// well from a wrist camera.
    pub yaw_rad: f64,
    /// A sampled state is at most this far below the approach pose it is drawn around (its
    /// height uniform in [−`region_below_m`, +`region.translation_m`]): the objects lie below
    /// the demonstration's path, and a state beneath it puts the open fingers among them —
    /// stack_blocks' second pick, sampled around the path that starts 5 cm above the stack it
    /// has just built, knocked the top block off in its first flights.
    pub region_below_m: f64,
    /// Active Self-Replay: the networks' drive never goes below the lowest state sampling
    /// draws (the stage's approach less `region_below_m`); a step that would is kept at that
    /// height. Their drive is where the disturbances come from — on stack_blocks it pushes
    /// into the stack it has built. Off by default: it cut the disturbances but did not make
    /// better networks (docs/experiments).
    pub active_floor: bool,
    /// K, random start states per stage and re-training iteration.
    pub samples_per_stage: usize,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self {
            // The best of the settings tried on pick_and_place (docs/experiments): 15° about
            // a random axis, no separate yaw; arrival = "reached" = 3 mm / 1.5°.
            region: SamplingRange {
                translation_m: 0.05,
                rotation_rad: 15f64.to_radians(),
            },
            yaw_rad: 0.0,
            region_below_m: 0.01,
            active_floor: false,
            samples_per_stage: 150,
        }
    }
}

/// The return flight to a bottleneck (and the control period and speed the test-time loop shares).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct FlightConfig {
    /// The return flight: the optimal action toward the bottleneck, clipped to these per step.
    pub max_step_m: f64,
    pub max_step_rad: f64,
    /// The flight ends at the bottleneck within this distance and angle.
    pub arrive_m: f64,
    pub arrive_rad: f64,
    /// "Bottleneck reached": within this distance and angle (the classifier's label) — looser
    /// than the arrival, as loose as the interaction tolerates (a grasp does not need 1°).
    pub reached_m: f64,
    pub reached_rad: f64,
    /// Control period (s) of the return flight and of the test-time loop.
    pub control_period_s: f64,
    /// A return flight that has not arrived after this many steps is cut.
    pub max_return_steps: usize,
    /// Speed (m/s) of the free moves: to the sampled state, and replayed interactions.
    pub move_speed: f64,
}

impl Default for FlightConfig {
    fn default() -> Self {
        Self {
            max_step_m: 0.01,
            max_step_rad: 3f64.to_radians(),
            arrive_m: 0.003,
            arrive_rad: 1.5f64.to_radians(),
            reached_m: 0.003,
            reached_rad: 1.5f64.to_radians(),
            control_period_s: 0.1,
            max_return_steps: 60,
            move_speed: 0.06,
        }
    }
}

/// Test time (Self-Replay Algorithm 3): when the reach is over, how the height is held, which stage may be recognised, retries and the fine alignment.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct TestTimeConfig {
    /// Test time: this many consecutive "reached" predictions start the interaction.
    pub reached_steps: usize,
    /// Test time: "reached" when the classifier's probability is at least this and the
    /// reaching action is at most `reached_max_action_m` long and turns at most
    /// `reached_max_action_rad`. Below 0.5: the loss up-weights the rare "reached" frames, yet
    /// in scenes the network has not seen P(reached) runs lower.
    pub reached_probability: f64,
    pub reached_max_action_m: f64,
    pub reached_max_action_rad: f64,
    /// Test time: give up after this many control steps in all.
    pub max_steps: usize,
    /// Test time: the reaching policy has come to rest — its action under
    /// `converged_action_m` per axis and `converged_action_rad` for this many steps in a row —
    /// counts as "reached" too (MILES' stop rule; 0 = off, the classifier alone). In scenes it
    /// has not seen, the classifier's P(reached) can stay near 0 where the policy has settled
    /// 5–25 mm from the bottleneck; the interaction from there often still works.
    pub converged_steps: usize,
    pub converged_action_m: f64,
    pub converged_action_rad: f64,
    /// Test time: take the reaching action's height from the demonstration instead of the
    /// network — step toward the bottleneck's height in the robot's base frame (clipped to
    /// `max_step_m`), keep the network's horizontal motion and rotation. Objects rest on a
    /// fixed table, so a bottleneck's height carries over from the demo, while a monocular
    /// wrist camera judges height worst: without this the network drove the arm 40–75 mm
    /// below the bottleneck in scenes it had not seen.
    pub height_from_demo: bool,
    /// With `height_from_demo`: the arm goes down toward the bottleneck's height only while
    /// the network's horizontal motion is under this (m; 0 = always) — it comes in from above,
    /// as the demonstration did. Stepping down at once took the open fingers across the stack
    /// stack_blocks had just built on the way to its second pick (the demo's straight line
    /// from above the stack stays over it), knocking the green block off.
    pub descend_within_m: f64,
    /// Test time: the recognised stage is at most one past the furthest stage whose
    /// interaction the robot has replayed — a stage's bottleneck comes after the previous
    /// stage's interaction, and the robot knows which it has done — while going back stays
    /// possible (a missed grasp). stack_blocks' two picks look alike from above, and the stage
    /// head sent the arm to the second pick before the first. Off = the seed's plain argmax.
    pub stages_in_order: bool,
    /// Test time: when the stage just replayed is recognised again (a missed grasp), the arm
    /// first moves to a fresh random state of that stage's region (`sample_state`) and
    /// reaches from there: from where the miss left it, the networks see nearly the same
    /// view and lead it back to nearly the same wrong spot, pushing the object a little each
    /// try (pick_and_place's main failure).
    pub retry_from_sample: bool,
    /// Test time, beyond the seed: once "reached", servo the wrist image onto the
    /// demonstration's image at the bottleneck ([`crate::servo::align_to_reference`], DOME's
    /// fine alignment) before the interaction is replayed — the reach ends 5–15 mm off in
    /// scenes the networks have not seen, and a stack tolerates about 12 mm in all. Needs the
    /// bottleneck images (`solve_task`'s `references`); without them it does nothing.
    pub fine_align: bool,
    pub servo: ServoConfig,
}

impl Default for TestTimeConfig {
    fn default() -> Self {
        Self {
            reached_steps: 2,
            reached_probability: 0.4,
            reached_max_action_m: 0.004,
            reached_max_action_rad: std::f64::consts::PI,
            max_steps: 400,
            converged_steps: 15,
            converged_action_m: 0.001,
            converged_action_rad: 0.5f64.to_radians(),
            height_from_demo: true,
            descend_within_m: 0.006,
            stages_in_order: true,
            retry_from_sample: true,
            fine_align: true,
            servo: ServoConfig::default(),
        }
    }
}

/// Collection, beyond the seed: relocations of a picked object.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct RelocationConfig {
    /// Collection, beyond the seed: after a stage whose interaction picks an object up, the
    /// robot puts it down again this many times, each time moved within `relocation` (planar:
    /// x, y and a turn about the vertical through the grasp point), and collects the stage once
    /// more in each of those scenes before picking it up again (`relocation.rotation_rad` is
    /// the turn about the vertical). In one demo scene the object, the table, the tray and the
    /// room keep one layout, so a network may servo on any of them; scenes the robot makes
    /// itself (it knows where it put the object) break that tie. 0 = the seed's Self-Replay
    /// Algorithm 2; off by default (it has not measured better, docs/experiments).
    pub relocations: usize,
    pub relocation: SamplingRange,
}

impl Default for RelocationConfig {
    fn default() -> Self {
        Self {
            relocations: 0,
            relocation: SamplingRange {
                translation_m: 0.03,
                rotation_rad: 15f64.to_radians(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_groups_are_flat_in_json_and_any_subset_overrides_the_defaults() {
        let v = serde_json::to_value(SelfReplayConfig::default()).unwrap();
        let keys = v.as_object().unwrap();
        for k in [
            "approach_m",
            "samples_per_stage",
            "max_return_steps",
            "max_steps",
        ] {
            assert!(keys.contains_key(k), "{k} in {v}");
        }
        for k in ["servo", "relocation", "theta", "seed"] {
            assert!(keys.contains_key(k), "{k} in {v}");
        }
        assert!(!keys.contains_key("sampling") && !keys.contains_key("test_time"));
        let c: SelfReplayConfig = serde_json::from_value(serde_json::json!({
            "samples_per_stage": 3,
            "max_steps": 800,
            "relocation": {"translation_m": 0.02, "rotation_rad": 0.1},
            "theta": 0.5
        }))
        .unwrap();
        assert_eq!(c.sampling.samples_per_stage, 3);
        assert_eq!(c.test_time.max_steps, 800);
        assert_eq!(c.relocating.relocation.translation_m, 0.02);
        assert_eq!(c.theta, 0.5);
        let d = SelfReplayConfig::default();
        assert_eq!(c.flight, d.flight);
        assert_eq!(c.segmentation, d.segmentation);
        let back: SelfReplayConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back, d);
    }
}
