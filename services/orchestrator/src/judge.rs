//! The judge: simulator ground truth measured for evaluation only — the demonstration scene's
//! object poses, where a policy stopped and where the task object ended against the
//! demonstration, how far a reached bottleneck is from the true one. Nothing that learns or
//! deploys reads these.

use miles::se3::{Pose, pose_error};
use serde::{Deserialize, Serialize};

/// Simulator-only object poses (name, pose) of the demonstration's scene, for the judge.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DemoGroundTruth {
    /// After the reset, before the demonstration.
    pub start: Vec<(String, Pose)>,
    /// When the demonstration ended.
    pub end: Vec<(String, Pose)>,
}

/// Where the policy stopped relative to objects[0] as the episode's reset placed it, against
/// w_R relative to objects[0] as the demonstration's reset placed it, mm and degrees: how
/// precisely the policy reached the demonstration.
pub fn stop_error_vs_demo(
    demo_objects: &[(String, Pose)],
    objects: &[(String, Pose)],
    w_r: &Pose,
    here: &Pose,
) -> Option<(f64, f64)> {
    let now = objects.first()?.1.inverse() * here;
    let then = demo_objects.first()?.1.inverse() * w_r;
    let e = pose_error(&now, &then);
    Some((e.translation_m * 1e3, e.rotation_rad.to_degrees()))
}

/// B.1's reached pose against the demonstration's start carried with each object in turn
/// (name, mm, degrees), for every object both scenes have: on a scene of several objects that
/// move apart, which one B.1 followed.
pub fn start_error_by_object(
    demo_objects: &[(String, Pose)],
    objects: &[(String, Pose)],
    demo_start: &Pose,
    here: &Pose,
) -> Vec<(String, f64, f64)> {
    objects
        .iter()
        .filter_map(|(name, now)| {
            let (_, then) = demo_objects.iter().find(|(n, _)| n == name)?;
            let e = pose_error(&(now.inverse() * here), &(then.inverse() * demo_start));
            Some((
                name.clone(),
                e.translation_m * 1e3,
                e.rotation_rad.to_degrees(),
            ))
        })
        .collect()
}

/// objects[1] relative to objects[0] now vs at the end of the demonstration.
pub fn object_error(demo: &[(String, Pose)], now: &[(String, Pose)]) -> Option<(f64, f64)> {
    let rel = |o: &[(String, Pose)]| Some(o.first()?.1.inverse() * o.get(1)?.1);
    let e = pose_error(&rel(now)?, &rel(demo)?);
    Some((e.translation_m * 1e3, e.rotation_rad.to_degrees()))
}

/// The judge's view of a reached bottleneck: `here` against `bottleneck`, each relative to
/// the same scene object (at this episode's reset and at the demonstration's), for the object
/// that explains it best — the one the stage interacts with. Millimetres.
pub fn bottleneck_error(
    demo_objects: &[(String, Pose)],
    objects: &[(String, Pose)],
    bottleneck: &Pose,
    here: &Pose,
) -> Option<f64> {
    bottleneck_offset(demo_objects, objects, bottleneck, here).map(|(mm, _)| mm)
}

/// Judge-only: how far `here` is from where the bottleneck would be in this scene (the demo's
/// bottleneck carried along with the nearest-matching object), in mm, and how far above it
/// (negative: below) in that object's frame.
pub fn bottleneck_offset(
    demo_objects: &[(String, Pose)],
    objects: &[(String, Pose)],
    bottleneck: &Pose,
    here: &Pose,
) -> Option<(f64, f64)> {
    demo_objects
        .iter()
        .filter_map(|(name, then)| {
            let now = &objects.iter().find(|(n, _)| n == name)?.1;
            let (at, want) = (now.inverse() * here, then.inverse() * bottleneck);
            let e = pose_error(&at, &want);
            let dz = at.translation.z - want.translation.z;
            Some((e.translation_m * 1e3, dz * 1e3))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use miles::se3::pose_from_xyz_rotvec;

    /// Two objects moved apart: B.1 reaching the start carried with the second reads as 0 mm
    /// off it and as far off the first as the two moved apart.
    #[test]
    fn the_start_error_per_object_names_the_one_b1_followed() {
        let at = |x: f64, y: f64| pose_from_xyz_rotvec([x, y, 0.0], [0.0; 3]);
        let demo = vec![
            ("red".to_string(), at(0.5, 0.0)),
            ("green".to_string(), at(0.5, 0.1)),
        ];
        let now = vec![
            ("red".to_string(), at(0.6, 0.0)),
            ("green".to_string(), at(0.5, 0.2)),
        ];
        let demo_start = at(0.5, 0.05);
        // The demonstration's start carried with the green object (0.1 m along y); the red one
        // moved 0.1 m along x instead.
        let here = at(0.5, 0.15);
        let e = start_error_by_object(&demo, &now, &demo_start, &here);
        assert_eq!(e.len(), 2);
        assert_eq!(e[1].0, "green");
        assert!(e[1].1 < 1e-6, "{e:?}");
        assert!(
            (e[0].1 - (2.0f64 * 0.1f64.powi(2)).sqrt() * 1e3).abs() < 1e-6,
            "{e:?}"
        );
    }
}
