//! The scripted demonstrator: executes a task's demonstration through the same impedance
//! controller a learner uses, and records what the robot's sensors see at a fixed rate, the way
//! a kinesthetic demonstration is recorded on a real arm.

use miles::robot::{ImageEncoding, Observation};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::episode::Episode;
use crate::motion::{Motion, MoveSpec};
use crate::tasks::DemoStep;
use crate::world::{DT, Outcome};

/// One recorded frame of a demonstration.
#[derive(Debug, Clone)]
pub struct DemoFrame {
    pub observation: Observation,
    pub stage: u32,
    pub stage_start: bool,
}

/// A demonstration in progress, advanced one physics step at a time.
pub struct DemoRun {
    steps: std::vec::IntoIter<DemoStep>,
    current: Option<Active>,
    period: f64,
    next_record: f64,
    image_size: u32,
    encoding: ImageEncoding,
    stage: u32,
    stage_start_pending: bool,
    finished: bool,
}

enum Active {
    Motion(Motion),
    Wait { until: f64 },
}

impl DemoRun {
    pub fn new(ep: &Episode, record_hz: f64, image_size: u32, encoding: ImageEncoding) -> Self {
        let steps = ep.task.demonstration(&ep.scene, &ep.world);
        Self {
            steps: steps.into_iter(),
            current: None,
            period: 1.0 / record_hz,
            next_record: ep.world.time_s,
            image_size,
            encoding,
            stage: 0,
            stage_start_pending: false,
            finished: false,
        }
    }

    /// Advances one physics step. Returns a frame when one was recorded, `Ok(None)` otherwise,
    /// and `Err` if the demonstration failed (a safety stop, a lost object).
    pub fn tick(&mut self, ep: &mut Episode) -> Result<Option<DemoFrame>, String> {
        if self.current.is_none() {
            self.current = self.next_active(ep)?;
            if self.current.is_none() {
                self.finished = true;
                return Ok(Some(self.record(ep)));
            }
        }
        match self.current.as_mut().expect("set above") {
            Active::Motion(m) => {
                if let Some(r) = m.tick(&mut ep.world) {
                    if matches!(r.outcome, Outcome::ForceLimit | Outcome::WorkspaceLimit) {
                        return Err(format!(
                            "the demonstrator hit a safety limit ({:?}, peak {:.1} N)",
                            r.outcome, r.peak_force_n
                        ));
                    }
                    self.current = None;
                }
            }
            Active::Wait { until } => {
                let until = *until;
                ep.world.step();
                if ep.world.time_s >= until {
                    self.current = None;
                }
            }
        }
        if ep.world.time_s + 1e-9 >= self.next_record {
            return Ok(Some(self.record(ep)));
        }
        Ok(None)
    }

    pub fn is_finished(&self) -> bool {
        self.finished
    }

    fn record(&mut self, ep: &Episode) -> DemoFrame {
        self.next_record += self.period;
        let start = std::mem::take(&mut self.stage_start_pending);
        DemoFrame {
            observation: ep.capture(self.image_size, self.encoding),
            stage: self.stage,
            stage_start: start,
        }
    }

    /// Turns the next script steps into an active motion or wait.
    fn next_active(&mut self, ep: &mut Episode) -> Result<Option<Active>, String> {
        let w = &mut ep.world;
        loop {
            let Some(step) = self.steps.next() else {
                return Ok(None);
            };
            let setpoint = w.robot.setpoint;
            let spec = |w: &crate::world::SimWorld, target, speed: f64| {
                MoveSpec::new(w, target).speed(speed)
            };
            let motion = match step {
                DemoStep::Stage(n) => {
                    self.stage = n;
                    self.stage_start_pending = true;
                    continue;
                }
                DemoStep::Move { pose, speed } => Motion::move_to(w, &spec(w, pose, speed)),
                DemoStep::MoveHeld { object_pose, speed } => {
                    if w.robot.gripper.held.is_none() {
                        return Err("the demonstrator lost the object it was carrying".into());
                    }
                    let tcp = object_pose * w.robot.gripper.held_in_tcp.inverse();
                    Motion::move_to(w, &spec(w, tcp, speed))
                }
                DemoStep::Twist { angle, speed } => {
                    let target =
                        setpoint * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle);
                    let mut s = MoveSpec::new(w, target);
                    s.max_angular_speed = speed;
                    Motion::move_to(w, &s)
                }
                DemoStep::Lift(dz) => {
                    let target = Isometry3::from_parts(
                        Translation3::from(
                            setpoint.translation.vector + Vector3::new(0.0, 0.0, dz),
                        ),
                        setpoint.rotation,
                    );
                    Motion::move_to(w, &spec(w, target, 0.06))
                }
                DemoStep::Gripper(g) => {
                    let mut s = MoveSpec::new(w, setpoint).gripper(g);
                    s.position_tolerance_m = 0.003;
                    s.rotation_tolerance_rad = 2f64.to_radians();
                    Motion::move_to(w, &s)
                }
                DemoStep::Wait(t) => {
                    return Ok(Some(Active::Wait {
                        until: w.time_s + t.max(DT),
                    }));
                }
            };
            return Ok(Some(Active::Motion(motion)));
        }
    }
}

/// Runs a whole demonstration, collecting its frames (tests and the render command).
pub fn run_demonstration(
    ep: &mut Episode,
    record_hz: f64,
    size: u32,
) -> Result<Vec<DemoFrame>, String> {
    let mut run = DemoRun::new(ep, record_hz, size, ImageEncoding::Rgb8);
    let mut frames = Vec::new();
    let limit = ep.world.time_s + 120.0;
    while !run.is_finished() {
        if let Some(f) = run.tick(ep)? {
            frames.push(f);
        }
        if ep.world.time_s > limit {
            return Err("the demonstration did not finish within 120 s".into());
        }
    }
    Ok(frames)
}
