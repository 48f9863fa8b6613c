//! The demonstration: recorded once per run (the simulator's scripted demonstrator plays the
//! human teacher) and read back from the store by every later stage.

use miles::codec::{decode_depth_png, decode_png, encode_depth_png, encode_png};
use miles::dataset::{EpisodeKind, episode_from_observations, observations_from_episode};
use miles::demonstration::Demonstration;
use miles::interfaces::Robot;
use miles::miles::{RgbdCamera, RgbdLook};
use miles::robot::{Gripper, Image, ImageEncoding};
use miles::se3::Pose;
use miles_store::{DatasetStore, write_atomic};
use serde::{Deserialize, Serialize};

use crate::clients::Services;
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;
use crate::judge::DemoGroundTruth;
use crate::run_dir::{RunDir, fresh_store, has_episodes, read_json, write_json};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoSummary {
    pub frames: usize,
    pub waypoints: usize,
    pub duration_s: f64,
}

/// Records the demonstration into `<run>/demo` (the simulator's scripted demonstrator plays
/// the human teacher).
pub async fn record_demo(
    cfg: &JobConfig,
    run: &RunDir,
    svc: &mut Services,
    rep: &Reporter,
) -> Result<DemoSummary, JobError> {
    rep.log(format!(
        "recording the demonstration of {} (scene {})",
        cfg.task, cfg.demo_seed
    ));
    svc.sim
        .reset(&cfg.task, cfg.demo_seed, cfg.demo_variation())
        .await?;
    let start = svc.sim.ground_truth().await?.objects;
    // The first look, with depth, before the human moves the arm: B.1 brings later starts here.
    let look = svc.robot.look().await?;
    let pose = svc.robot.observe().await?.state;
    save_demo_start(
        run,
        &DemoStart {
            look,
            start: pose.ee_pose,
            gripper: pose.gripper,
        },
    )?;
    let frames = svc
        .sim
        .demonstrate(cfg.collection.record_hz, cfg.image_size)
        .await?;
    // The judge's record of the scene before and after (never read by the learner):
    // evaluation compares where the policy stopped and where the task object ended with it.
    let end = svc.sim.ground_truth().await?.objects;
    write_json(&run.demo_ground_truth(), &DemoGroundTruth { start, end })?;
    let fps = cfg.collection.record_hz as f32;
    let episode = episode_from_observations(&frames, EpisodeKind::Demo, &cfg.task, None, fps, &[])
        .map_err(JobError::Failed)?;
    fresh_store(&run.demo())?.append(&episode)?;
    let demo = load_demo(cfg, run)?;
    let s = DemoSummary {
        frames: frames.len(),
        waypoints: demo.len(),
        duration_s: frames.len() as f64 / cfg.collection.record_hz,
    };
    rep.emit(
        "recorded",
        format!(
            "demonstration: {} frames, {} waypoints",
            s.frames, s.waypoints
        ),
        (s.waypoints, s.waypoints),
        serde_json::to_value(&s)?,
    );
    Ok(s)
}

/// The demonstration's start as B.1 needs it: the first RGB-D look, the arm's pose and gripper.
#[derive(Debug, Clone)]
pub struct DemoStart {
    pub look: RgbdLook,
    pub start: Pose,
    pub gripper: Gripper,
}

#[derive(Serialize, Deserialize)]
struct DemoStartMeta {
    camera: Pose,
    fov_y: f64,
    start: Pose,
    gripper: Gripper,
}

fn save_demo_start(run: &RunDir, d: &DemoStart) -> Result<(), JobError> {
    let dir = run.demo_start();
    std::fs::create_dir_all(&dir)?;
    let rgb = &d.look.rgb;
    write_atomic(
        &dir.join("rgb.png"),
        &encode_png(&rgb.data, rgb.width, rgb.height),
    )?;
    write_atomic(&dir.join("depth.png"), &encode_depth_png(&d.look.depth))?;
    let meta = DemoStartMeta {
        camera: d.look.camera,
        fov_y: d.look.fov_y,
        start: d.start,
        gripper: d.gripper,
    };
    write_json(&dir.join("look.json"), &meta)
}

/// The demonstration's start, for B.1 (a precondition failure for runs recorded before it).
pub fn load_demo_start(run: &RunDir) -> Result<DemoStart, JobError> {
    let dir = run.demo_start();
    let meta: DemoStartMeta = read_json(&dir.join("look.json"))?.ok_or_else(|| {
        JobError::Precondition(format!(
            "no {}: record the demonstration again (B.1 needs its first RGB-D look)",
            dir.display()
        ))
    })?;
    let read = |name: &str| std::fs::read(dir.join(name)).map_err(JobError::from);
    let (data, width, height) = decode_png(&read("rgb.png")?).map_err(JobError::Failed)?;
    let depth = decode_depth_png(&read("depth.png")?).map_err(JobError::Failed)?;
    Ok(DemoStart {
        look: RgbdLook {
            rgb: Image {
                width,
                height,
                encoding: ImageEncoding::Rgb8,
                data,
            },
            depth,
            camera: meta.camera,
            fov_y: meta.fov_y,
        },
        start: meta.start,
        gripper: meta.gripper,
    })
}

/// The run's demonstration as collection and deployment use it, from the store (so a resumed
/// job sees exactly what the first attempt saw).
pub fn load_demo(cfg: &JobConfig, run: &RunDir) -> Result<Demonstration, JobError> {
    if !has_episodes(&run.demo()) {
        return Err(JobError::Precondition(format!(
            "no demonstration in {}: run a demo job for this run first",
            run.demo().display()
        )));
    }
    let store = DatasetStore::open_read_only(run.demo())?;
    let e = store.read(store.episodes()[0].episode_index)?;
    Ok(Demonstration::from_observations(
        &cfg.task,
        observations_from_episode(&e),
        cfg.collection.max_waypoints,
    ))
}
