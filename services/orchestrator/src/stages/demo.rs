//! The demonstration: recorded once per run (the simulator's scripted demonstrator plays the
//! human teacher) and read back from the store by every later stage.

use miles::dataset::{EpisodeKind, episode_from_observations, observations_from_episode};
use miles::demonstration::Demonstration;
use miles_store::DatasetStore;
use serde::{Deserialize, Serialize};

use crate::clients::Services;
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;
use crate::judge::DemoGroundTruth;
use crate::run_dir::{RunDir, fresh_store, has_episodes, write_json};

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
    svc.sim.reset(&cfg.task, cfg.demo_seed, None).await?;
    let start = svc.sim.ground_truth().await?.objects;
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
