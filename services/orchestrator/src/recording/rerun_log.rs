//! The recorder task: samples in, Rerun archetypes out.
//!
//! Entities (base frame, metres):
//! - `world/hand`: the end effector's pose (`Transform3D` + axes); `world/trajectory`: where
//!   the hand went since the job's last event (a line strip); `world/target`: the pose the last
//!   motion asked for.
//! - `wrist/rgb`: the wrist camera; `wrist/force` (N) and `wrist/torque` (Nm), three series
//!   each; `gripper/width` (m).
//! - `dino/similarity`: mean and 5th-percentile patch similarity to the reference, and the
//!   threshold.
//! - `policy/translation_mm`, `policy/rotation_deg`, `policy/gripper_closed`: the actions.
//! - `events`: the job's events as a text log.
//!
//! Timelines: `step` (observations so far) and `robot_time` (the robot's clock). The default
//! layout ([`layout`]): the 3-D scene beside the wrist camera, the wrench, DINO similarity, the
//! actions and the events.

use miles::robot::{Gripper, Image, ImageEncoding, Observation};
use miles::se3::Pose;
use miles::vision::PatchSimilarity;
use rerun::{RecordingStream, RecordingStreamBuilder};

use super::{Inbox, Msg, RecordingError, RerunTarget, Sample};
use crate::events::Event;

/// A trajectory longer than this is thinned to every 4th point (the strip is logged whole).
const MAX_STRIP: usize = 2048;

pub struct RerunLog {
    rec: RecordingStream,
    step: i64,
    trajectory: Vec<[f32; 3]>,
}

impl RerunLog {
    pub fn open(target: &RerunTarget, job: &str, kind: &str) -> Result<Self, RecordingError> {
        let builder = RecordingStreamBuilder::new("miles")
            .recording_id(job)
            .recording_name(format!("{job} ({kind})"))
            .with_default_blueprint(layout());
        let rec = match target {
            RerunTarget::Dir(dir) => builder.save(free_path(dir, job)),
            RerunTarget::Viewer(url) => builder.connect_grpc_opts(url.clone()),
        }
        .map_err(|e| RecordingError::Rerun(e.to_string()))?;
        let log = Self {
            rec,
            step: 0,
            trajectory: Vec::new(),
        };
        log.static_setup();
        Ok(log)
    }

    /// Runs until the job finishes (or every tap is gone), then flushes.
    pub fn run(mut self, mut inbox: Inbox) {
        while let Some(msg) = inbox.recv() {
            match msg {
                Msg::Sample(s) => self.record(s),
                Msg::Finish(done) => {
                    self.flush();
                    let _ = done.send(());
                    return;
                }
            }
        }
        self.flush();
    }

    fn flush(&self) {
        if let Err(e) = self.rec.flush_blocking() {
            tracing::warn!("flushing the Rerun recording: {e}");
        }
    }

    fn record(&mut self, sample: Sample) {
        let logged = match sample {
            Sample::Observation(o) => self.observation(*o),
            Sample::Target { pose, gripper } => self.target(&pose, gripper),
            Sample::Moved(m) => self.hand(&m.pose),
            Sample::Similarity {
                reference,
                similarity,
            } => self.similarity(&reference, &similarity),
            Sample::Action { delta, gripper } => self.action(&delta, gripper),
            Sample::Event(e) => self.event(&e),
        };
        if let Err(e) = logged {
            tracing::debug!("a Rerun sample was not logged: {e}");
        }
    }

    /// What does not change over the recording: the hand's axes and the series' names.
    fn static_setup(&self) {
        let series = |entity: &str, names: &[&str]| {
            self.rec.log_static(
                entity,
                &rerun::SeriesLines::new().with_names(names.iter().copied()),
            )
        };
        let _ = self
            .rec
            .log_static("world/hand", &rerun::TransformAxes3D::new(0.05));
        let _ = series("wrist/force", &["fx", "fy", "fz"]);
        let _ = series("wrist/torque", &["tx", "ty", "tz"]);
        let _ = series("dino/similarity", &["mean", "p05", "threshold"]);
        let _ = series("policy/translation_mm", &["dx", "dy", "dz"]);
    }

    fn observation(&mut self, o: Observation) -> rerun::RecordingStreamResult<()> {
        self.step += 1;
        self.rec.set_time_sequence("step", self.step);
        self.rec.set_duration_secs("robot_time", o.state.time_s);
        self.hand(&o.state.ee_pose)?;
        self.rec
            .log("wrist/rgb", wrist_image(o.wrist_rgb).as_ref())?;
        let w = &o.state.wrench;
        self.rec.log("wrist/force", &scalars(w.force.iter()))?;
        self.rec.log("wrist/torque", &scalars(w.torque.iter()))?;
        self.rec.log(
            "gripper/width",
            &rerun::Scalars::single(o.state.gripper_width),
        )
    }

    fn hand(&mut self, pose: &Pose) -> rerun::RecordingStreamResult<()> {
        let (t, q) = (point(pose), pose.rotation.coords);
        let xyzw = [q.x as f32, q.y as f32, q.z as f32, q.w as f32];
        self.rec.log(
            "world/hand",
            &rerun::Transform3D::from_translation_rotation(t, rerun::Quaternion::from_xyzw(xyzw)),
        )?;
        self.trajectory.push(t);
        if self.trajectory.len() > MAX_STRIP {
            self.trajectory = self.trajectory.iter().step_by(4).copied().collect();
        }
        self.rec.log(
            "world/trajectory",
            &rerun::LineStrips3D::new([self.trajectory.clone()]),
        )
    }

    fn target(&self, pose: &Pose, gripper: Gripper) -> rerun::RecordingStreamResult<()> {
        self.rec.log(
            "world/target",
            &rerun::Points3D::new([point(pose)])
                .with_radii([0.006])
                .with_labels([format!("{gripper:?}")]),
        )
    }

    fn similarity(&self, reference: &str, s: &PatchSimilarity) -> rerun::RecordingStreamResult<()> {
        self.rec.log(
            "dino/similarity",
            &rerun::Scalars::new([s.mean, s.p05, s.threshold]),
        )?;
        self.rec
            .log("dino/reference", &rerun::TextDocument::new(reference))
    }

    fn action(&self, delta: &Pose, gripper: Gripper) -> rerun::RecordingStreamResult<()> {
        let mm = delta.translation.vector * 1e3;
        self.rec.log("policy/translation_mm", &scalars(mm.iter()))?;
        self.rec.log(
            "policy/rotation_deg",
            &rerun::Scalars::single(delta.rotation.angle().to_degrees()),
        )?;
        self.rec.log(
            "policy/gripper_closed",
            &rerun::Scalars::single(f64::from(u8::from(gripper == Gripper::Close))),
        )
    }

    /// A job event; every event but a log line starts a new trajectory segment (a kept
    /// trajectory, an episode, a waypoint).
    fn event(&mut self, e: &Event) -> rerun::RecordingStreamResult<()> {
        if e.kind != "log" {
            self.trajectory.clear();
        }
        let level = match e.kind.as_str() {
            "disturbed" | "unreachable" | "reconnecting" => rerun::TextLogLevel::WARN,
            _ => rerun::TextLogLevel::INFO,
        };
        self.rec.log(
            "events",
            &rerun::TextLog::new(format!("[{}/{}] {}", e.stage, e.kind, e.message))
                .with_level(level),
        )
    }
}

/// `<dir>/<job>.rrd`, or `<job>.2.rrd`, `<job>.3.rrd`, … when a resumed job (a daemon restart)
/// already left one: an earlier attempt's recording is never overwritten.
fn free_path(dir: &std::path::Path, job: &str) -> std::path::PathBuf {
    std::iter::once(dir.join(format!("{job}.rrd")))
        .chain((2..).map(|n| dir.join(format!("{job}.{n}.rrd"))))
        .find(|p| !p.exists())
        .expect("an unused name")
}

/// Where each entity is shown unless the viewer's user rearranges it.
fn layout() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, Horizontal, Spatial2DView, Spatial3DView, TextLogView, TimePanel,
        TimeSeriesView, Vertical,
    };
    let series = |name: &str, origin: &str| TimeSeriesView::new(name).with_origin(origin).into();
    Blueprint::new(Horizontal::new([
        Spatial3DView::new("hand, trajectory, target")
            .with_origin("/world")
            .into(),
        Vertical::new([
            Spatial2DView::new("wrist camera")
                .with_origin("/wrist/rgb")
                .into(),
            TimeSeriesView::new("wrist wrench")
                .with_contents(["/wrist/force", "/wrist/torque"])
                .into(),
        ])
        .into(),
        Vertical::new([
            series("DINO similarity", "/dino/similarity"),
            series("policy actions", "/policy"),
            TextLogView::new("events").with_origin("/events").into(),
        ])
        .into(),
    ]))
    .with_time_panel(TimePanel::new().with_timeline("step"))
}

fn point(pose: &Pose) -> [f32; 3] {
    let t = pose.translation.vector;
    [t.x as f32, t.y as f32, t.z as f32]
}

fn scalars<'a>(v: impl Iterator<Item = &'a f64>) -> rerun::Scalars {
    rerun::Scalars::new(v.copied())
}

/// The wrist image as Rerun takes it, its bytes moved rather than copied a second time.
fn wrist_image(img: Image) -> Box<dyn rerun::AsComponents> {
    match img.encoding {
        ImageEncoding::Rgb8 => {
            Box::new(rerun::Image::from_rgb24(img.data, [img.width, img.height]))
        }
        ImageEncoding::Png => Box::new(rerun::EncodedImage::from_file_contents(img.data)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_job_records_beside_its_earlier_recording() {
        let dir = std::env::temp_dir().join(format!("miles-rrd-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for name in [
            "collect-0001.rrd",
            "collect-0001.2.rrd",
            "collect-0001.3.rrd",
        ] {
            let path = free_path(&dir, "collect-0001");
            assert_eq!(path, dir.join(name));
            std::fs::write(&path, b"earlier").unwrap();
        }
        assert_eq!(free_path(&dir, "demo-0002"), dir.join("demo-0002.rrd"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
