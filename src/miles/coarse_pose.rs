//! MILES B.1, coarse pose estimation: bring the arm from anywhere to the demonstration's start
//! relative to the task object, model-free, with what a real arm has — a wrist RGB-D camera, its
//! pose from proprioception, and the demonstration's first RGB-D view.
//!
//! Each view is lifted to coloured points in the base frame; the robot's own hand and tool
//! (what stays put in the camera while the arm moves: [`self_mask`]) and the table (the dominant
//! height) are removed. Objects rest on the table, so the object's motion between the
//! demonstration's scene and this one is planar — x, y and yaw. It is found by Hough voting
//! over yaw and translation between colour-matched top-down cells ([`search_motion`]), refined
//! by colour-gated ICP ([`refine_motion`]). The demonstration's start moved by it is where the
//! arm goes ([`start_for`]); a second look from there refines the estimate
//! ([`reach_demo_start`], over any robot with an [`RgbdCamera`]).

use std::collections::HashMap;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};

use crate::interfaces::{InterfaceError, Robot};
use crate::robot::{DepthImage, Gripper, Image, ImageEncoding};
use crate::se3::Pose;

/// One look of the wrist RGB-D camera, with where the camera was (base frame).
#[derive(Debug, Clone, Copy)]
pub struct RgbdView<'a> {
    pub rgb: &'a Image,
    pub depth: &'a DepthImage,
    /// Camera pose in the base frame (z forward, x right, y down), from proprioception.
    pub camera: Pose,
    /// Vertical field of view, radians.
    pub fov_y: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct CoarsePoseConfig {
    /// Top-down cell size of the voting, metres.
    pub cell_m: f64,
    /// Yaw searched on either side, radians, and the step.
    pub yaw_range_rad: f64,
    pub yaw_step_rad: f64,
    /// Colours closer than this (RGB, 0–255, Euclidean) may correspond.
    pub colour_tolerance: f64,
    /// Points kept: this far above the table and no further.
    pub min_height_m: f64,
    pub max_height_m: f64,
    /// Points used from each view (evenly subsampled).
    pub max_points: usize,
    pub icp_iterations: usize,
    /// The demonstration's points count by their nearness (in the plane) to the point its start
    /// is over, with this Gaussian width: the task-relevant object is what a MILES
    /// demonstration starts near, and other objects move independently of it. 0 = all alike.
    pub focus_radius_m: f64,
}

impl Default for CoarsePoseConfig {
    fn default() -> Self {
        Self {
            cell_m: 0.004,
            yaw_range_rad: 50f64.to_radians(),
            yaw_step_rad: 2.5f64.to_radians(),
            colour_tolerance: 45.0,
            min_height_m: 0.004,
            max_height_m: 0.25,
            max_points: 800,
            icp_iterations: 20,
            focus_radius_m: 0.06,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CoarsePoseError {
    #[error("the {0} view has no depth")]
    NoDepth(&'static str),
    #[error("the {0} view shows nothing above the table")]
    NothingAboveTable(&'static str),
    #[error("an RGB8 image and a depth image of the same size are needed")]
    BadImages,
    #[error("{0}")]
    NoMatch(&'static str),
}

/// The object's estimated motion from the demonstration's scene to this one (base frame:
/// `live = motion * demo`), and how well the views agree under it.
#[derive(Debug, Clone, Copy)]
pub struct ObjectMotion {
    pub motion: Pose,
    pub yaw_rad: f64,
    pub translation_m: Vector2<f64>,
    /// Weighted fraction of the demonstration's object points with a same-coloured live point
    /// near them after the fit.
    pub matched: f64,
    /// RMS distance of the matched points, metres.
    pub residual_m: f64,
}

#[derive(Debug, Clone, Copy)]
struct ColouredPoint {
    p: Vector3<f64>,
    c: [f64; 3],
    /// How much the point counts (the demonstration's: nearness to the focus).
    w: f64,
}

/// Pixels that belong to the robot itself (fingers, held tool): nearly the same depth in two
/// looks from poses `moved` apart — the world shifts in the camera, the hand does not. Both
/// depth images must be the same size.
pub fn self_mask(a: &DepthImage, b: &DepthImage, tolerance_m: f32, max_range_m: f32) -> Vec<bool> {
    let (w, h) = (a.width as usize, a.height as usize);
    let raw: Vec<bool> = a
        .metres
        .iter()
        .zip(&b.metres)
        .map(|(&da, &db)| da > 0.0 && da < max_range_m && (da - db).abs() < tolerance_m)
        .collect();
    // Dilate by one pixel: edges of the hand mix with the background.
    let mut mask = raw.clone();
    for y in 0..h {
        for x in 0..w {
            if raw[y * w + x] {
                for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h {
                        mask[ny as usize * w + nx as usize] = true;
                    }
                }
            }
        }
    }
    mask
}

/// Back-projects the view's valid, unmasked pixels to coloured base-frame points.
fn lift(view: &RgbdView, mask: Option<&[bool]>) -> Result<Vec<ColouredPoint>, CoarsePoseError> {
    let (w, h) = (view.depth.width as usize, view.depth.height as usize);
    if view.rgb.encoding != ImageEncoding::Rgb8
        || (view.rgb.width, view.rgb.height) != (view.depth.width, view.depth.height)
        || view.rgb.data.len() != w * h * 3
        || view.depth.metres.len() != w * h
        || mask.is_some_and(|m| m.len() != w * h)
    {
        return Err(CoarsePoseError::BadImages);
    }
    let f = (h as f64 / 2.0) / (view.fov_y / 2.0).tan();
    let mut points = Vec::with_capacity(w * h / 2);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let d = f64::from(view.depth.metres[i]);
            if d <= 0.0 || mask.is_some_and(|m| m[i]) {
                continue;
            }
            let ray = Vector3::new(
                (x as f64 + 0.5 - w as f64 / 2.0) / f,
                (y as f64 + 0.5 - h as f64 / 2.0) / f,
                1.0,
            );
            let p = view.camera * Point3::from(ray * d);
            let c = &view.rgb.data[i * 3..i * 3 + 3];
            points.push(ColouredPoint {
                p: p.coords,
                c: [f64::from(c[0]), f64::from(c[1]), f64::from(c[2])],
                w: 1.0,
            });
        }
    }
    Ok(points)
}

/// The table's height: the most populated 2 mm height bin (a table fills most views).
fn table_height(points: &[ColouredPoint]) -> f64 {
    let mut bins: HashMap<i64, usize> = HashMap::new();
    for q in points {
        *bins.entry((q.p.z / 0.002).floor() as i64).or_default() += 1;
    }
    let (&bin, _) = bins
        .iter()
        .max_by_key(|(b, n)| (**n, -**b))
        .expect("some points");
    (bin as f64 + 0.5) * 0.002
}

/// The points on the table's objects, evenly subsampled to at most `cfg.max_points`.
fn objects(
    points: Vec<ColouredPoint>,
    cfg: &CoarsePoseConfig,
    which: &'static str,
) -> Result<Vec<ColouredPoint>, CoarsePoseError> {
    if points.is_empty() {
        return Err(CoarsePoseError::NoDepth(which));
    }
    let table = table_height(&points);
    let above: Vec<ColouredPoint> = points
        .into_iter()
        .filter(|q| q.p.z > table + cfg.min_height_m && q.p.z < table + cfg.max_height_m)
        .collect();
    if above.len() < 20 {
        return Err(CoarsePoseError::NothingAboveTable(which));
    }
    let step = above.len().div_ceil(cfg.max_points).max(1);
    Ok(above.into_iter().step_by(step).collect())
}

fn colour_close(a: &[f64; 3], b: &[f64; 3], tolerance: f64) -> bool {
    let d2: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    d2 < tolerance * tolerance
}

fn rotate(yaw: f64, v: Vector2<f64>) -> Vector2<f64> {
    let (s, c) = yaw.sin_cos();
    Vector2::new(c * v.x - s * v.y, s * v.x + c * v.y)
}

fn centroid(points: &[ColouredPoint]) -> Vector2<f64> {
    let sum = points.iter().fold(Vector2::zeros(), |a, q| a + q.p.xy());
    sum / points.len() as f64
}

/// Hough voting: every yaw on the grid, every same-coloured (demo, live) point pair votes for
/// the translation that would bring one onto the other. Yaw is about the demo points' centroid.
/// Returns (yaw, translation, weighted votes).
fn search_motion(
    demo: &[ColouredPoint],
    live: &[ColouredPoint],
    centre: Vector2<f64>,
    cfg: &CoarsePoseConfig,
) -> (f64, Vector2<f64>, f64) {
    let steps = (cfg.yaw_range_rad / cfg.yaw_step_rad).round() as i64;
    let mut best = (0.0, Vector2::zeros(), 0.0f64);
    let cell = cfg.cell_m;
    for k in -steps..=steps {
        let yaw = k as f64 * cfg.yaw_step_rad;
        let mut votes: HashMap<(i64, i64), f64> = HashMap::new();
        for d in demo {
            let q = centre + rotate(yaw, d.p.xy() - centre);
            for l in live {
                if (l.p.z - d.p.z).abs() > 0.02 || !colour_close(&d.c, &l.c, cfg.colour_tolerance) {
                    continue;
                }
                let t = l.p.xy() - q;
                *votes
                    .entry(((t.x / cell).round() as i64, (t.y / cell).round() as i64))
                    .or_default() += d.w;
            }
        }
        // A vote's neighbourhood counts too: the true shift rarely falls on a cell's centre.
        for (&(i, j), _) in votes.iter() {
            let n: f64 = (-1..=1)
                .flat_map(|a| (-1..=1).map(move |b| (i + a, j + b)))
                .filter_map(|key| votes.get(&key))
                .sum();
            if n > best.2 {
                best = (yaw, Vector2::new(i as f64 * cell, j as f64 * cell), n);
            }
        }
    }
    best
}

/// Colour-gated ICP in the plane from (yaw, translation): each demo point's nearest live point
/// of a similar colour within `gate`, then the best planar rigid fit (2-D Procrustes).
fn refine_motion(
    demo: &[ColouredPoint],
    live: &[ColouredPoint],
    centre: Vector2<f64>,
    init: (f64, Vector2<f64>),
    cfg: &CoarsePoseConfig,
) -> (f64, Vector2<f64>, f64, f64) {
    let (mut yaw, mut t) = init;
    let mut gate = 4.0 * cfg.cell_m;
    let (mut matched, mut residual) = (0.0, f64::INFINITY);
    for iteration in 0..cfg.icp_iterations {
        let pairs: Vec<(Vector2<f64>, Vector2<f64>, f64)> = demo
            .iter()
            .filter_map(|d| {
                let q = centre + rotate(yaw, d.p.xy() - centre) + t;
                live.iter()
                    .filter(|l| colour_close(&d.c, &l.c, cfg.colour_tolerance))
                    .map(|l| ((l.p.xy() - q).norm_squared(), l))
                    .filter(|(d2, _)| *d2 < gate * gate)
                    .min_by(|a, b| a.0.total_cmp(&b.0))
                    .map(|(_, l)| (d.p.xy(), l.p.xy(), d.w))
            })
            .collect();
        if pairs.len() < 10 {
            break;
        }
        // 2-D Procrustes: rotation about `centre`, then translation.
        let n: f64 = pairs.iter().map(|(_, _, w)| w).sum();
        let (ma, mb) = pairs
            .iter()
            .fold((Vector2::zeros(), Vector2::zeros()), |(a, b), (p, q, w)| {
                (a + p * *w, b + q * *w)
            });
        let (ma, mb) = (ma / n, mb / n);
        let (mut sxx, mut sxy) = (0.0f64, 0.0f64);
        for (p, q, w) in &pairs {
            let (a, b) = (p - ma, q - mb);
            sxx += w * (a.x * b.x + a.y * b.y);
            sxy += w * (a.x * b.y - a.y * b.x);
        }
        yaw = sxy.atan2(sxx);
        // live = R (demo - centre) + centre + t, so t = mb - centre - R (ma - centre).
        t = mb - centre - rotate(yaw, ma - centre);
        residual = (pairs
            .iter()
            .map(|(p, q, w)| w * (centre + rotate(yaw, p - centre) + t - q).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        matched = n / demo.iter().map(|d| d.w).sum::<f64>();
        if iteration >= 2 {
            gate = (2.0 * cfg.cell_m).max(3.0 * residual);
        }
    }
    (yaw, t, matched, residual)
}

/// B.1's estimate: how the task object moved between the demonstration's first view and this
/// one. `demo_mask` / `live_mask` remove the robot's own pixels ([`self_mask`]); `focus` is the
/// point (base frame, x-y) the demonstration's start is over — its object is the one tracked.
pub fn estimate_object_motion(
    demo: &RgbdView,
    demo_mask: Option<&[bool]>,
    live: &RgbdView,
    live_mask: Option<&[bool]>,
    focus: Option<Vector2<f64>>,
    cfg: &CoarsePoseConfig,
) -> Result<ObjectMotion, CoarsePoseError> {
    let mut d = objects(lift(demo, demo_mask)?, cfg, "demonstration")?;
    if let Some(f) = focus.filter(|_| cfg.focus_radius_m > 0.0) {
        let s2 = 2.0 * cfg.focus_radius_m * cfg.focus_radius_m;
        for q in &mut d {
            q.w = (-(q.p.xy() - f).norm_squared() / s2).exp();
        }
    }
    let l = objects(lift(live, live_mask)?, cfg, "live")?;
    let centre = centroid(&d);
    // The vote needs far fewer points than the fit.
    let sparse = |v: &[ColouredPoint]| -> Vec<ColouredPoint> {
        v.iter()
            .step_by(v.len().div_ceil(300).max(1))
            .copied()
            .collect()
    };
    let (yaw0, t0, _) = search_motion(&sparse(&d), &sparse(&l), centre, cfg);
    let (yaw, t, matched, residual_m) = refine_motion(&d, &l, centre, (yaw0, t0), cfg);
    let c = Vector3::new(centre.x, centre.y, 0.0);
    let motion = Translation3::from(c + Vector3::new(t.x, t.y, 0.0))
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * Translation3::from(-c);
    Ok(ObjectMotion {
        motion: Isometry3::from(motion),
        yaw_rad: yaw,
        translation_m: t,
        matched,
        residual_m,
    })
}

/// Where the arm should be: the demonstration's start carried along with the object.
pub fn start_for(demo_start: &Pose, motion: &ObjectMotion) -> Pose {
    motion.motion * demo_start
}

/// One RGB-D look, owned: the images and where the camera was.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RgbdLook {
    pub rgb: Image,
    pub depth: DepthImage,
    pub camera: Pose,
    pub fov_y: f64,
}

impl RgbdLook {
    pub fn view(&self) -> RgbdView<'_> {
        RgbdView {
            rgb: &self.rgb,
            depth: &self.depth,
            camera: self.camera,
            fov_y: self.fov_y,
        }
    }
}

/// What B.1 needs of a robot beyond moving: its wrist RGB-D camera, and where that is.
pub trait RgbdCamera: Robot {
    fn look(&mut self) -> impl Future<Output = Result<RgbdLook, InterfaceError>> + Send;
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ReachConfig {
    pub estimate: CoarsePoseConfig,
    /// The second look of the self mask is this much higher, metres.
    pub lift_m: f64,
    /// Look-estimate-move rounds (the second refines from near the start).
    pub rounds: usize,
    /// Speed of B.1's motions, m/s.
    pub speed: f64,
}

impl Default for ReachConfig {
    fn default() -> Self {
        Self {
            estimate: CoarsePoseConfig::default(),
            lift_m: 0.03,
            rounds: 2,
            speed: 0.1,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReachError {
    #[error("robot: {0}")]
    Robot(#[from] InterfaceError),
    #[error("coarse pose estimation: {0}")]
    Estimate(#[from] CoarsePoseError),
}

impl ReachError {
    /// Whether an episode goes on from where the arm is: `Ok(why)` when the estimate failed or
    /// the robot refused the move it led to (a target outside its workspace, as a real arm
    /// refuses one); `Err` with the robot's error when the robot itself is gone.
    pub fn episode_goes_on(self) -> Result<String, InterfaceError> {
        match self {
            Self::Estimate(e) => Ok(e.to_string()),
            Self::Robot(InterfaceError::Rejected(m)) => {
                Ok(format!("the robot refused B.1's move: {m}"))
            }
            Self::Robot(e) => Err(e),
        }
    }
}

/// What B.1 did: where the arm ended and each round's estimate.
#[derive(Debug, Clone)]
pub struct Reached {
    pub pose: Pose,
    pub estimates: Vec<ObjectMotion>,
}

/// MILES B.1: from wherever the arm is, to the demonstration's start relative to the task
/// object. A look, a second look a little higher (what stays put in the camera is the robot
/// itself: the self mask, applied to both scenes), then `rounds` of estimate → move → look.
pub async fn reach_demo_start<R: RgbdCamera>(
    robot: &mut R,
    demo: &RgbdLook,
    demo_start: &Pose,
    gripper: Gripper,
    cfg: &ReachConfig,
) -> Result<Reached, ReachError> {
    let looks = first_looks(robot, gripper, cfg).await?;
    reach_from(robot, looks, demo, demo_start, None, gripper, cfg).await
}

/// B.1 among several demonstrations (MILES B.5, one per training instance): after the first
/// looks, each candidate's demonstration look is matched against the live one, and the arm is
/// brought to the start of the best match — the highest [`ObjectMotion::matched`], the lower
/// residual on a tie. Returns the chosen index, what B.1 did, and every candidate's `matched`
/// (0 where its estimate failed) for the episode's report.
pub async fn reach_nearest_demo_start<R: RgbdCamera>(
    robot: &mut R,
    candidates: &[(&RgbdLook, Pose)],
    gripper: Gripper,
    cfg: &ReachConfig,
) -> Result<(usize, Reached, Vec<f64>), ReachError> {
    let looks = first_looks(robot, gripper, cfg).await?;
    let estimates: Vec<Option<ObjectMotion>> = candidates
        .iter()
        .map(|(look, start)| estimate_against(look, start, &looks, cfg).ok())
        .collect();
    let best = (0..candidates.len())
        .filter_map(|i| estimates[i].map(|m| (i, m)))
        .max_by(|(_, a), (_, b)| {
            a.matched
                .total_cmp(&b.matched)
                .then(b.residual_m.total_cmp(&a.residual_m))
        });
    let matched = estimates
        .iter()
        .map(|m| m.map_or(0.0, |m| m.matched))
        .collect();
    let Some((i, first)) = best else {
        return Err(ReachError::Estimate(CoarsePoseError::NoMatch(
            "no candidate demonstration matched the live view",
        )));
    };
    let (look, start) = candidates[i];
    let reached = reach_from(robot, looks, look, &start, Some(first), gripper, cfg).await?;
    Ok((i, reached, matched))
}

/// B.1's first two looks (the second `lift_m` higher) and the self mask they give.
struct FirstLooks {
    latest: RgbdLook,
    mask: Vec<bool>,
    pose: Pose,
}

async fn first_looks<R: RgbdCamera>(
    robot: &mut R,
    gripper: Gripper,
    cfg: &ReachConfig,
) -> Result<FirstLooks, ReachError> {
    let first = robot.look().await?;
    let here = robot.observe().await?.state.ee_pose;
    let higher = Translation3::new(0.0, 0.0, cfg.lift_m) * here;
    robot.move_to(higher, gripper, cfg.speed).await?;
    let latest = robot.look().await?;
    let mask = self_mask(&first.depth, &latest.depth, 0.004, 0.30);
    Ok(FirstLooks {
        latest,
        mask,
        pose: higher,
    })
}

/// The object's motion from `demo`'s scene to the latest look, focused on the demo's start.
fn estimate_against(
    demo: &RgbdLook,
    demo_start: &Pose,
    looks: &FirstLooks,
    cfg: &ReachConfig,
) -> Result<ObjectMotion, CoarsePoseError> {
    estimate_object_motion(
        &demo.view(),
        Some(&looks.mask),
        &looks.latest.view(),
        Some(&looks.mask),
        Some(demo_start.translation.vector.xy()),
        &cfg.estimate,
    )
}

/// B.1's rounds of estimate → move → look, from the first looks (`first`: round 0's estimate
/// when it was already made).
async fn reach_from<R: RgbdCamera>(
    robot: &mut R,
    mut looks: FirstLooks,
    demo: &RgbdLook,
    demo_start: &Pose,
    mut first: Option<ObjectMotion>,
    gripper: Gripper,
    cfg: &ReachConfig,
) -> Result<Reached, ReachError> {
    let mut estimates = Vec::with_capacity(cfg.rounds);
    for round in 0..cfg.rounds {
        let m = match first.take() {
            Some(m) => m,
            None => estimate_against(demo, demo_start, &looks, cfg)?,
        };
        estimates.push(m);
        looks.pose = robot
            .move_to(start_for(demo_start, &m), gripper, cfg.speed)
            .await?
            .pose;
        if round + 1 < cfg.rounds {
            looks.latest = robot.look().await?;
        }
    }
    Ok(Reached {
        pose: looks.pose,
        estimates,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::se3::pose_from_xyz_rotvec;
    use crate::testing::table_view as view;

    fn looking_down(x: f64, y: f64, z: f64) -> Pose {
        pose_from_xyz_rotvec([x, y, z], [std::f64::consts::PI, 0.0, 0.0])
    }

    #[test]
    fn recovers_a_planar_object_motion_seen_from_another_pose() {
        let cfg = CoarsePoseConfig::default();
        let cam_demo = looking_down(0.0, 0.0, 0.3);
        let (rgb_d, depth_d) = view(cam_demo, 128, 0.0, 0.0, 0.0);
        // The objects moved 4 cm, -3 cm and turned 20°; the camera looks from elsewhere.
        let (dx, dy, yaw) = (0.04, -0.03, 20f64.to_radians());
        let cam_live = looking_down(0.05, -0.02, 0.34);
        let (rgb_l, depth_l) = view(cam_live, 128, dx, dy, yaw);
        let demo = RgbdView {
            rgb: &rgb_d,
            depth: &depth_d,
            camera: cam_demo,
            fov_y: 60f64.to_radians(),
        };
        let live = RgbdView {
            rgb: &rgb_l,
            depth: &depth_l,
            camera: cam_live,
            fov_y: 60f64.to_radians(),
        };
        let m = estimate_object_motion(&demo, None, &live, None, None, &cfg).unwrap();
        // A point of the red block lands where the truth puts it.
        let p = Point3::new(0.01, 0.01, 0.03);
        let truth = Vector2::new(dx, dy) + rotate(yaw, p.coords.xy());
        let got = (m.motion * p).coords.xy();
        assert!((got - truth).norm() < 0.003, "{got:?} vs {truth:?}");
        assert!((m.yaw_rad - yaw).abs() < 2f64.to_radians(), "{}", m.yaw_rad);
        assert!(m.matched > 0.8, "{}", m.matched);
    }

    #[test]
    fn the_hand_is_what_stays_put_in_the_camera() {
        let a = DepthImage {
            width: 2,
            height: 1,
            metres: vec![0.15, 0.30],
        };
        let b = DepthImage {
            width: 2,
            height: 1,
            metres: vec![0.151, 0.34],
        };
        let m = self_mask(&a, &b, 0.005, 0.3);
        // The near pixel is the hand; its neighbour is dilated into the mask.
        assert_eq!(m, vec![true, true]);
        let far = self_mask(
            &a,
            &DepthImage {
                metres: vec![0.2, 0.34],
                ..b
            },
            0.005,
            0.3,
        );
        assert_eq!(far, vec![false, false]);
    }

    #[test]
    fn empty_views_are_errors() {
        let img = Image {
            width: 2,
            height: 2,
            encoding: ImageEncoding::Rgb8,
            data: vec![0; 12],
        };
        let depth = DepthImage {
            width: 2,
            height: 2,
            metres: vec![0.0; 4],
        };
        let v = RgbdView {
            rgb: &img,
            depth: &depth,
            camera: Pose::identity(),
            fov_y: 1.0,
        };
        let e = estimate_object_motion(&v, None, &v, None, None, &CoarsePoseConfig::default());
        assert_eq!(e.unwrap_err(), CoarsePoseError::NoDepth("demonstration"));
    }

    #[test]
    fn among_several_demonstrations_b1_goes_to_the_start_of_the_one_that_matches() {
        use crate::testing::{KinematicArm, RgbdKinematicArm, block_on};
        let start = looking_down(0.0, 0.0, 0.3);
        let mut at_demo = RgbdKinematicArm {
            arm: KinematicArm::at(start),
            scene: (0.0, 0.0, 0.0),
            size: 128,
        };
        let seen = block_on(at_demo.look()).unwrap();
        // Another instance's demonstration: the same shapes in other colours.
        let mut other = seen.clone();
        for px in other.rgb.data.chunks_mut(3) {
            match *px {
                [220, 30, 30] => px.copy_from_slice(&[30, 200, 40]),
                [30, 30, 220] => px.copy_from_slice(&[230, 220, 40]),
                _ => {}
            }
        }
        let (dx, dy, yaw) = (0.03, -0.02, 12f64.to_radians());
        let mut robot = RgbdKinematicArm {
            arm: KinematicArm::at(looking_down(0.05, 0.04, 0.33)),
            scene: (dx, dy, yaw),
            size: 128,
        };
        let candidates = [(&other, start), (&seen, start)];
        let (chosen, reached, matched) = block_on(reach_nearest_demo_start(
            &mut robot,
            &candidates,
            Gripper::Open,
            &ReachConfig::default(),
        ))
        .unwrap();
        assert_eq!(chosen, 1, "{matched:?}");
        assert!(matched[1] > 0.8 && matched[0] < matched[1], "{matched:?}");
        // The start carried with the scene's motion.
        let truth = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(dx, dy, 0.0),
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), yaw),
        ) * start;
        let e = crate::se3::pose_error(&reached.pose, &truth);
        assert!(e.translation_m < 0.004, "{e:?}");
    }
}
