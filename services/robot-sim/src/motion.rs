//! Motions of the simulated arm, advanced one physics step at a time so that the server can
//! interleave them with captures, streams and Stop requests. A motion moves the impedance
//! controller's setpoint along a minimum-jerk path; the hand follows only as far as the world lets it.

use miles::robot::Gripper;
use miles::se3::{self, Pose};
use nalgebra::{Isometry3, Translation3, Vector3};
use serde::Serialize;

use crate::world::{DT, Outcome, SimWorld};

/// Parameters of an absolute move.
#[derive(Debug, Clone, Copy)]
pub struct MoveSpec {
    pub target: Pose,
    pub gripper: Option<Gripper>,
    pub position_tolerance_m: f64,
    pub rotation_tolerance_rad: f64,
    /// 0 = travel time + 3 s.
    pub timeout_s: f64,
    pub max_linear_speed: f64,
    pub max_angular_speed: f64,
}

impl MoveSpec {
    /// A move with the robot's default tolerances and speeds.
    pub fn new(world: &SimWorld, target: Pose) -> Self {
        let c = &world.config;
        Self {
            target,
            gripper: None,
            position_tolerance_m: c.position_tolerance_m,
            rotation_tolerance_rad: c.rotation_tolerance_rad,
            timeout_s: 0.0,
            max_linear_speed: c.default_linear_speed,
            max_angular_speed: c.default_angular_speed,
        }
    }
    pub fn speed(mut self, linear: f64) -> Self {
        self.max_linear_speed = linear;
        self
    }
    pub fn gripper(mut self, g: Gripper) -> Self {
        self.gripper = Some(g);
        self
    }
}

/// How a motion ended and what it felt.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct MotionResult {
    pub outcome: Outcome,
    pub settled: bool,
    pub peak_force_n: f64,
    pub peak_torque_nm: f64,
    pub position_error_m: f64,
    pub rotation_error_rad: f64,
    pub duration_s: f64,
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    /// Settle at the target within tolerance.
    MoveTo,
    /// Run for the period, then report.
    Action,
}

/// A motion in progress.
#[derive(Debug, Clone)]
pub struct Motion {
    kind: Kind,
    start: Pose,
    target: Pose,
    t0: f64,
    travel: f64,
    deadline: f64,
    tol_pos: f64,
    tol_rot: f64,
    peak_force: f64,
    peak_torque: f64,
    still_since: Option<f64>,
}

/// Time a minimum-jerk path needs to respect both speed limits (peak speed = 1.875 × mean).
fn travel_time(a: &Pose, b: &Pose, v: f64, w: f64) -> f64 {
    let e = se3::pose_error(a, b);
    (1.875 * (e.translation_m / v).max(e.rotation_rad / w)).max(4.0 * DT)
}

/// Minimum-jerk profile s(τ) and ds/dτ.
fn min_jerk(tau: f64) -> (f64, f64) {
    let t = tau.clamp(0.0, 1.0);
    let s = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t);
    let ds = 30.0 * t * t * (1.0 - t) * (1.0 - t);
    (s, ds)
}

impl Motion {
    /// Where new motions start from: the setpoint if the hand is tracking it, else the measured
    /// pose (after contact or a stop, so errors do not wind up).
    fn base_pose(world: &SimWorld) -> Pose {
        let pose = world.tcp_pose();
        let e = se3::pose_error(&pose, &world.robot.setpoint);
        if e.translation_m < 0.005 && e.rotation_rad < 3f64.to_radians() {
            world.robot.setpoint
        } else {
            pose
        }
    }

    pub fn move_to(world: &mut SimWorld, spec: &MoveSpec) -> Self {
        if let Some(g) = spec.gripper {
            world.robot.gripper.command = g;
        }
        world.robot.safety_stop = false;
        let start = Self::base_pose(world);
        let travel = travel_time(
            &start,
            &spec.target,
            spec.max_linear_speed,
            spec.max_angular_speed,
        );
        let timeout = if spec.timeout_s > 0.0 {
            spec.timeout_s
        } else {
            travel + 3.0
        };
        Self {
            kind: Kind::MoveTo,
            start,
            target: spec.target,
            t0: world.time_s,
            travel,
            deadline: world.time_s + timeout,
            tol_pos: spec.position_tolerance_m,
            tol_rot: spec.rotation_tolerance_rad,
            peak_force: 0.0,
            peak_torque: 0.0,
            still_since: None,
        }
    }

    /// One relative action in the end-effector frame, spread over `duration` seconds.
    pub fn action(
        world: &mut SimWorld,
        delta: &Pose,
        gripper: Option<Gripper>,
        duration: f64,
    ) -> Self {
        if let Some(g) = gripper {
            world.robot.gripper.command = g;
        }
        world.robot.safety_stop = false;
        let start = Self::base_pose(world);
        let target = se3::apply_relative(&start, delta);
        Self {
            kind: Kind::Action,
            start,
            target,
            t0: world.time_s,
            travel: duration.max(DT),
            deadline: world.time_s + duration,
            tol_pos: world.config.position_tolerance_m,
            tol_rot: world.config.rotation_tolerance_rad,
            peak_force: 0.0,
            peak_torque: 0.0,
            still_since: None,
        }
    }

    pub fn target(&self) -> &Pose {
        &self.target
    }

    /// Advances one physics step; returns the result once the motion has ended.
    pub fn tick(&mut self, world: &mut SimWorld) -> Option<MotionResult> {
        let tau = (world.time_s + DT - self.t0) / self.travel;
        let (s, ds) = min_jerk(tau);
        let sp = se3::interpolate(&self.start, &self.target, s);
        let rate = ds / self.travel;
        let dp = self.target.translation.vector - self.start.translation.vector;
        let dr = (self.target.rotation * self.start.rotation.inverse()).scaled_axis();
        world.robot.setpoint = sp;
        world.robot.setpoint_linvel = dp * rate;
        world.robot.setpoint_angvel = dr * rate;

        let report = world.step();
        self.peak_force = self.peak_force.max(report.force_n);
        self.peak_torque = self.peak_torque.max(report.torque_nm);
        let cfg = &world.config;
        if report.force_n > cfg.max_force_n || report.torque_nm > cfg.max_torque_nm {
            return Some(self.halt(world, Outcome::ForceLimit, true));
        }
        let p = world.tcp_pose().translation.vector;
        let margin = Vector3::repeat(0.02);
        let ws = &cfg.workspace;
        if (0..3).any(|i| p[i] < ws.min[i] - margin[i] || p[i] > ws.max[i] + margin[i]) {
            return Some(self.halt(world, Outcome::WorkspaceLimit, true));
        }
        let now = world.time_s;
        match self.kind {
            Kind::Action => {
                (now >= self.deadline - 1e-9).then(|| self.finish(world, Outcome::PeriodElapsed))
            }
            Kind::MoveTo => {
                if now < self.t0 + self.travel {
                    return None;
                }
                let e = se3::pose_error(&world.tcp_pose(), &self.target);
                let (v, w) = world.tcp_velocity();
                let within = e.within(self.tol_pos, self.tol_rot);
                if within && v.norm() < 0.01 && w.norm() < 0.05 && gripper_idle(world) {
                    return Some(self.finish(world, Outcome::Settled));
                }
                if v.norm() < 0.002 && w.norm() < 0.02 && gripper_idle(world) {
                    let since = *self.still_since.get_or_insert(now);
                    if !within && now - since > 0.25 {
                        return Some(self.finish(world, Outcome::Stalled));
                    }
                } else {
                    self.still_since = None;
                }
                (now >= self.deadline).then(|| self.finish(world, Outcome::Timeout))
            }
        }
    }

    /// Ends the motion early (Stop, cancelled call) and holds the current pose.
    pub fn interrupt(&mut self, world: &mut SimWorld) -> MotionResult {
        self.halt(world, Outcome::Stopped, false)
    }

    fn halt(&mut self, world: &mut SimWorld, outcome: Outcome, safety: bool) -> MotionResult {
        hold_current_pose(world);
        world.robot.safety_stop = safety;
        self.finish(world, outcome)
    }

    fn finish(&self, world: &SimWorld, outcome: Outcome) -> MotionResult {
        let e = se3::pose_error(&world.tcp_pose(), &self.target);
        MotionResult {
            outcome,
            settled: e.within(self.tol_pos, self.tol_rot),
            peak_force_n: self.peak_force,
            peak_torque_nm: self.peak_torque,
            position_error_m: e.translation_m,
            rotation_error_rad: e.rotation_rad,
            duration_s: world.time_s - self.t0,
        }
    }
}

/// Sets the controller's setpoint to where the hand is now.
pub fn hold_current_pose(world: &mut SimWorld) {
    let p = world.tcp_pose();
    world.robot.setpoint =
        Isometry3::from_parts(Translation3::from(p.translation.vector), p.rotation);
    world.robot.setpoint_linvel = Vector3::zeros();
    world.robot.setpoint_angvel = Vector3::zeros();
}

/// The gripper has finished moving: fully open, holding something, or fully closed.
pub fn gripper_idle(world: &SimWorld) -> bool {
    let g = &world.robot.gripper;
    match g.command {
        Gripper::Open => g.width >= world.config.gripper_max_width - 1e-9,
        Gripper::Close => g.held.is_some() || g.width <= 1e-9,
    }
}

/// Runs a motion to completion (tests, the demonstrator, benchmarks).
pub fn run_to_end(world: &mut SimWorld, mut motion: Motion) -> MotionResult {
    loop {
        if let Some(r) = motion.tick(world) {
            return r;
        }
    }
}

/// Moves to `target` with the default tolerances at `speed` (m/s) and waits for the outcome.
pub fn move_to(world: &mut SimWorld, target: Pose, speed: f64) -> MotionResult {
    let spec = MoveSpec::new(world, target).speed(speed);
    let m = Motion::move_to(world, &spec);
    run_to_end(world, m)
}
