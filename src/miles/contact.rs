//! Beyond the seeds: what the arm does when a replayed motion meets resistance the
//! demonstration did not — it feels for the opening. An open-loop replay of an insertion needs
//! the tool within the clearance (usb_insertion: 0.4 mm per side, no chamfer); the wrist image
//! brings it to about a millimetre. When a replayed step stops short of its target where the
//! demonstration moved freely, the hand backs off, and probes a grid of offsets across the
//! blocked motion, nearest first (lift, shift, press), until one goes in further: the classic
//! peg-in-hole search, from proprioception alone (no force model, no ground truth).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::interfaces::{InterfaceError, MotionOutcome, Robot};
use crate::robot::Gripper;
use crate::se3::Pose;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ContactSearchConfig {
    pub enabled: bool,
    /// A replayed move is blocked when it ends this far short of its target along the
    /// motion (the arm settles within 1 mm, so more than that)…
    pub blocked_m: f64,
    /// …where the demonstration felt less than this force (N): it moved freely there.
    pub free_force_n: f64,
    /// Probe grid spacing across the motion, and how far out it goes (m). The spacing must be
    /// under twice the clearance per side for the grid to land inside it.
    pub pitch_m: f64,
    pub radius_m: f64,
    /// Each probe: back off this far, shift, then press this far past the blocked pose.
    pub lift_m: f64,
    pub press_m: f64,
    /// A probe that gets this far past the blocked pose has found the opening.
    pub entered_m: f64,
    pub speed: f64,
    /// At most this many searches per replay.
    pub max_searches: usize,
}

impl Default for ContactSearchConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            blocked_m: 0.0015,
            free_force_n: 3.0,
            pitch_m: 0.0004,
            radius_m: 0.0025,
            lift_m: 0.001,
            press_m: 0.002,
            entered_m: 0.0012,
            speed: 0.02,
            max_searches: 2,
        }
    }
}

impl ContactSearchConfig {
    /// No search: the replay stays open loop (the demo-replay baseline).
    pub fn off() -> Self {
        Self {
            enabled: false,
            ..Self::default()
        }
    }
}

/// What one search did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SearchOutcome {
    /// The demo waypoint whose move was blocked.
    pub waypoint: usize,
    pub probes: usize,
    /// The offset across the motion that went in (base frame, m), if one did.
    pub found: Option<Vector3<f64>>,
    /// Why it stopped before the grid's end (a safety limit, a refused move), if it did.
    pub stopped: Option<String>,
}

/// How far the move from `from` to `target` stopped short of `target` along its direction
/// (m; 0 for a move that does not translate).
pub fn shortfall(from: &Pose, target: &Pose, reached: &Pose) -> f64 {
    let d = target.translation.vector - from.translation.vector;
    if d.norm() < 1e-6 {
        return 0.0;
    }
    (target.translation.vector - reached.translation.vector).dot(&d.normalize())
}

/// Whether a replayed step was blocked by something the demonstration did not meet.
pub fn check_blocked(
    from: &Pose,
    target: &Pose,
    reached: &Pose,
    demo_force_n: f64,
    cfg: &ContactSearchConfig,
) -> bool {
    cfg.enabled
        && demo_force_n < cfg.free_force_n
        && shortfall(from, target, reached) > cfg.blocked_m
}

/// Grid offsets (a, b) within `radius`, spaced `pitch`, nearest first, the centre left out.
pub fn probe_offsets(pitch: f64, radius: f64) -> Vec<(f64, f64)> {
    let n = (radius / pitch).floor() as i64;
    let mut out: Vec<(f64, f64)> = (-n..=n)
        .flat_map(|i| (-n..=n).map(move |j| (i as f64 * pitch, j as f64 * pitch)))
        .filter(|&(a, b)| (a != 0.0 || b != 0.0) && a.hypot(b) <= radius + 1e-12)
        .collect();
    out.sort_by(|p, q| p.0.hypot(p.1).total_cmp(&q.0.hypot(q.1)));
    out
}

/// Two unit vectors across `direction`: the tool's x axis with its part along the motion
/// removed, and the third axis of that frame.
fn across(direction: &Vector3<f64>, tool: &Pose) -> (Vector3<f64>, Vector3<f64>) {
    let d = direction.normalize();
    let mut e1 = tool.rotation * Vector3::x();
    e1 -= d * e1.dot(&d);
    if e1.norm() < 1e-6 {
        e1 = tool.rotation * Vector3::y();
        e1 -= d * e1.dot(&d);
    }
    let e1 = e1.normalize();
    (e1, d.cross(&e1))
}

fn shifted(p: &Pose, by: Vector3<f64>) -> Pose {
    let mut q = *p;
    q.translation.vector += by;
    q
}

/// Feels for the opening around `blocked` (where the hand stopped) across `direction` (the
/// blocked motion, base frame): for each probe offset, back off `lift_m`, shift, and press to
/// `press_m` past the blocked pose; the first probe that gets `entered_m` past it wins and the
/// hand stays there (in the opening). Otherwise the hand is left backed off over `blocked`.
pub async fn search_for_opening<R: Robot>(
    robot: &mut R,
    blocked: &Pose,
    direction: &Vector3<f64>,
    gripper: Gripper,
    waypoint: usize,
    cfg: &ContactSearchConfig,
) -> Result<SearchOutcome, InterfaceError> {
    let d = direction.normalize();
    let (e1, e2) = across(&d, blocked);
    let mut out = SearchOutcome {
        waypoint,
        probes: 0,
        found: None,
        stopped: None,
    };
    for (a, b) in probe_offsets(cfg.pitch_m, cfg.radius_m) {
        let offset = e1 * a + e2 * b;
        let lifted = shifted(blocked, offset - d * cfg.lift_m);
        let pressed = shifted(blocked, offset + d * cfg.press_m);
        out.probes += 1;
        for target in [lifted, pressed] {
            match robot.move_to(target, gripper, cfg.speed).await {
                Ok(r)
                    if matches!(
                        r.outcome,
                        MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit
                    ) =>
                {
                    out.stopped = Some(format!("{:?}", r.outcome));
                    return Ok(out);
                }
                Ok(r) if target == pressed => {
                    let advance = (r.pose.translation.vector - blocked.translation.vector).dot(&d);
                    if advance > cfg.entered_m {
                        tracing::debug!(probes = out.probes, a, b, advance, "opening found");
                        out.found = Some(offset);
                        return Ok(out);
                    }
                }
                Ok(_) => {}
                Err(InterfaceError::Rejected(m)) => {
                    out.stopped = Some(format!("probe refused: {m}"));
                    return Ok(out);
                }
                Err(e) => return Err(e),
            }
        }
    }
    let back = shifted(blocked, -d * cfg.lift_m);
    match robot.move_to(back, gripper, cfg.speed).await {
        Ok(_) | Err(InterfaceError::Rejected(_)) => Ok(out),
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{Plate, block_on, pose};

    #[test]
    fn probes_are_nearest_first_within_the_radius() {
        let p = probe_offsets(0.001, 0.002);
        assert_eq!(p.len(), 12);
        assert!(
            p[..4]
                .iter()
                .all(|o| (o.0.hypot(o.1) - 0.001).abs() < 1e-12)
        );
        assert!(
            p.windows(2)
                .all(|w| w[0].0.hypot(w[0].1) <= w[1].0.hypot(w[1].1))
        );
        assert!(!p.contains(&(0.0, 0.0)));
    }

    #[test]
    fn a_step_is_blocked_only_short_of_its_target_where_the_demo_moved_freely() {
        let cfg = ContactSearchConfig::default();
        let (from, target) = (pose(0.0, 0.0, 0.1), pose(0.0, 0.0, 0.095));
        let stuck = pose(0.0, 0.0, 0.099);
        assert!(check_blocked(&from, &target, &stuck, 0.5, &cfg));
        // The demonstration pushed here too: resistance is expected.
        assert!(!check_blocked(&from, &target, &stuck, 8.0, &cfg));
        // Within the arm's settling tolerance.
        assert!(!check_blocked(
            &from,
            &target,
            &pose(0.0, 0.0, 0.0955),
            0.5,
            &cfg
        ));
        assert!(!check_blocked(
            &from,
            &target,
            &stuck,
            0.5,
            &ContactSearchConfig::off()
        ));
    }

    #[test]
    fn the_search_finds_a_hole_within_its_radius_and_stays_in_it() {
        let cfg = ContactSearchConfig::default();
        let mut arm = Plate {
            pose: pose(0.0, 0.0, 0.0),
            hole: (0.0011, -0.0007),
            moves: 0,
        };
        let blocked = arm.pose;
        let down = Vector3::new(0.0, 0.0, -1.0);
        let out = block_on(search_for_opening(
            &mut arm,
            &blocked,
            &down,
            Gripper::Close,
            7,
            &cfg,
        ))
        .unwrap();
        let found = out.found.expect("found");
        assert!((found.x - 0.0011).abs() < 0.0004 && (found.y + 0.0007).abs() < 0.0004);
        assert!(arm.pose.translation.z < -cfg.entered_m);
        assert_eq!(out.waypoint, 7);
        assert!(out.probes < probe_offsets(cfg.pitch_m, cfg.radius_m).len());
    }

    #[test]
    fn a_hole_out_of_reach_is_not_found_and_the_hand_backs_off() {
        let cfg = ContactSearchConfig::default();
        let mut arm = Plate {
            pose: pose(0.0, 0.0, 0.0),
            hole: (0.01, 0.0),
            moves: 0,
        };
        let blocked = arm.pose;
        let out = block_on(search_for_opening(
            &mut arm,
            &blocked,
            &Vector3::new(0.0, 0.0, -1.0),
            Gripper::Close,
            0,
            &cfg,
        ))
        .unwrap();
        assert!(out.found.is_none() && out.stopped.is_none());
        assert_eq!(out.probes, probe_offsets(cfg.pitch_m, cfg.radius_m).len());
        assert!((arm.pose.translation.z - cfg.lift_m).abs() < 1e-12);
    }
}
