//! MILES collection around the run's demonstration (MILES Algorithms 1–5), then fusion
//! (Algorithm 6) into `<run>/dataset`: resumable after a crash, retried after a lost robot.

use std::path::{Path, PathBuf};
use std::time::Instant;

use miles::dataset::{EpisodeKind, episode_from_observations, observations_from_episode};
use miles::demonstration::Demonstration;
use miles::interfaces::{InterfaceError, Robot};
use miles::miles::{
    AugmentationTrajectory, CollectError, CollectionConfig, CollectionEvent, CollectionOutcome,
    CollectionSink, collect_augmentations, fuse_augmentations_with_demo,
};
use miles_store::DatasetStore;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::demo::load_demo;
use crate::clients::{GroundTruth, Services};
use crate::config::{JobConfig, ReconnectConfig};
use crate::error::JobError;
use crate::events::Reporter;
use crate::run_dir::{RunDir, fresh_store, read_json, write_json};

/// Where an interrupted collection picks up: every waypoint before `next_waypoint` is done.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CollectionProgress {
    pub next_waypoint: usize,
    pub unreachable: usize,
    pub resumes: u32,
    pub robot_s: f64,
    pub wall_s: f64,
    /// The robot server's boot id when the scene was last set up: a different one after a
    /// reconnect (or a daemon restart) means the server restarted and lost the scene.
    #[serde(default)]
    pub robot_boot_id: String,
    /// Collection across several simulators: the demonstration's segments and how far each
    /// got (empty when one robot collects in order).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<super::collect_pool::Segment>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectionSummary {
    pub outcome: CollectionOutcome,
    pub waypoints: usize,
    pub theta: f64,
    pub wall_s: f64,
    pub robot_s: f64,
    pub resumes: u32,
    /// Evaluation-side only (SimControl ground truth, never seen by the algorithm): was the
    /// scene really disturbed when collection ended? Tells a true stop from a false alarm.
    /// None against a robot without the simulator's API.
    pub ground_truth_disturbed: Option<bool>,
    pub ground_truth_disturbance: String,
    pub fused_episodes: usize,
    pub fused_frames: u64,
}

/// Appends each kept trajectory to the store as it is made and records progress after every
/// waypoint, so a crash loses at most the waypoint in flight.
struct ProgressSink<'a> {
    store: &'a mut DatasetStore,
    progress: &'a mut CollectionProgress,
    path: PathBuf,
    task: String,
    fps: f32,
    rep: &'a Reporter,
}

impl CollectionSink for ProgressSink<'_> {
    fn event(&mut self, e: CollectionEvent) {
        match &e {
            CollectionEvent::Waypoint { k, .. } => {
                self.progress.next_waypoint = *k;
                if let Err(err) = write_json(&self.path, &*self.progress) {
                    tracing::warn!("cannot record collection progress: {err}");
                }
            }
            CollectionEvent::Unreachable { .. } => self.progress.unreachable += 1,
            _ => {}
        }
        let (kind, msg, k) = describe(&e);
        self.rep.emit(
            kind,
            msg,
            (k, 0),
            serde_json::to_value(&e).unwrap_or_default(),
        );
    }

    fn keep(&mut self, t: AugmentationTrajectory) -> Result<(), CollectError> {
        append_trajectory(self.store, &t, &self.task, self.fps)
    }
}

/// A kept trajectory as one augmentation episode of the store (visible once whole).
pub(super) fn append_trajectory(
    store: &mut DatasetStore,
    t: &AugmentationTrajectory,
    task: &str,
    fps: f32,
) -> Result<(), CollectError> {
    let e = episode_from_observations(
        &t.observations,
        EpisodeKind::Augmentation,
        task,
        Some(t.waypoint as u32),
        fps,
        &[],
    )
    .map_err(CollectError::Invalid)?;
    store
        .append(&e)
        .map(|_| ())
        .map_err(|e| CollectError::Invalid(e.to_string()))
}

/// A collection event as the job's event kind, message and waypoint.
pub(super) fn describe(e: &CollectionEvent) -> (&'static str, String, usize) {
    match e {
        CollectionEvent::Waypoint { k, n } => ("waypoint", format!("waypoint {k}/{n}"), *k),
        CollectionEvent::Kept {
            k, j, similarity, ..
        } => (
            "kept",
            format!("waypoint {k}: trajectory {j} kept (similarity {similarity:.3})"),
            *k,
        ),
        CollectionEvent::Unreachable {
            k,
            j,
            error_mm,
            error_deg,
            ..
        } => (
            "unreachable",
            format!(
                "waypoint {k}: trajectory {j} unreachable ({error_mm:.2} mm, {error_deg:.2}°) — returning by replay"
            ),
            *k,
        ),
        CollectionEvent::Returned { k } => {
            ("returned", format!("back on the demo at waypoint {k}"), *k)
        }
        CollectionEvent::Disturbed {
            k,
            similarity,
            peak_force_n,
        } => (
            "disturbed",
            match (similarity, peak_force_n) {
                (Some(s), _) => {
                    format!("waypoint {k}: scene disturbed (similarity {s:.3}): R = {k}")
                }
                (_, Some(f)) => format!("waypoint {k}: force limit ({f:.1} N): R = {k}"),
                _ => format!("waypoint {k}: disturbed: R = {k}"),
            },
            *k,
        ),
        CollectionEvent::Finished { r, .. } => {
            ("finished", format!("collection finished, R = {r}"), *r)
        }
    }
}

/// θ for this job: the calibrated one when asked for and present.
pub fn effective_theta(cfg: &JobConfig, data_root: &Path) -> Result<f64, JobError> {
    if !cfg.use_calibrated_theta {
        return Ok(cfg.collection.theta);
    }
    let c: crate::stages::calibrate::CalibrationReport =
        read_json(&data_root.join("calibration.json"))?.ok_or_else(|| {
            JobError::Precondition(
                "use_calibrated_theta is set but no calibration.json: run a calibrate job first"
                    .into(),
            )
        })?;
    Ok(c.mean_rule.threshold)
}

pub(super) fn unavailable(e: &CollectError) -> bool {
    matches!(
        e,
        CollectError::Robot(InterfaceError::Unavailable(_))
            | CollectError::Perception(InterfaceError::Unavailable(_))
    )
}

/// The waits between reconnection attempts: exponential from `initial_backoff_s` to
/// `max_backoff_s`, jittered (backon) so that clients that lost a server together do not
/// return together, `attempts` of them.
pub fn reconnect_delays(cfg: &ReconnectConfig) -> impl Iterator<Item = std::time::Duration> {
    use backon::BackoffBuilder;
    backon::ExponentialBuilder::default()
        .with_min_delay(std::time::Duration::from_secs_f64(cfg.initial_backoff_s))
        .with_max_delay(std::time::Duration::from_secs_f64(cfg.max_backoff_s))
        .with_max_times(cfg.attempts as usize)
        .with_jitter()
        .build()
}

/// Waits, with jittered exponential backoff, until the robot and the perception service both
/// answer again (collection needs both: a check against only the robot retried a perception
/// outage without end).
pub async fn wait_for_services(
    svc: &mut Services,
    cfg: &ReconnectConfig,
    rep: &Reporter,
) -> Result<(), JobError> {
    let mut down = "the robot or perception";
    for (attempt, wait) in (1..).zip(reconnect_delays(cfg)) {
        rep.emit(
            "reconnecting",
            format!(
                "{down} unavailable: retry {attempt}/{} in {:.1} s",
                cfg.attempts,
                wait.as_secs_f64()
            ),
            (attempt as usize, cfg.attempts as usize),
            serde_json::Value::Null,
        );
        tokio::time::sleep(wait).await;
        let robot = svc.robot.observe().await.is_ok();
        let perception = svc
            .perception
            .client()
            .list_models(miles_proto::v1::ListModelsRequest {})
            .await
            .is_ok();
        if robot && perception {
            return Ok(());
        }
        down = if robot { "perception" } else { "the robot" };
    }
    Err(JobError::Unavailable(format!(
        "{down} did not come back after {} attempts",
        cfg.attempts
    )))
}

/// MILES collection around the run's demonstration (MILES Algorithms 1–5), then fusion
/// (Algorithm 6) into `<run>/dataset`. With `resume`, continues an interrupted collection
/// from the last completed waypoint; a lost robot connection is retried with backoff and
/// resumed the same way (the arm first returns to the demo by replay). With several robots in
/// `pool` (simulators: each resets to the demonstration's scene), the waypoints are split into
/// segments collected at once ([`super::collect_pool`]); one robot collects them in order.
pub async fn collect(
    cfg: &JobConfig,
    run: &RunDir,
    data_root: &Path,
    mut pool: Vec<Services>,
    rep: &Reporter,
    resume: bool,
) -> Result<CollectionSummary, JobError> {
    let demo = load_demo(cfg, run)?;
    let ccfg = collection_config(cfg, data_root, &mut pool[0]).await?;
    let previous: Option<CollectionProgress> = if resume {
        read_json(&run.collection_progress())?.filter(|p| *p != CollectionProgress::default())
    } else {
        None
    };
    // A resumed collection goes on the way it started.
    let across = match &previous {
        Some(p) => !p.segments.is_empty(),
        None => pool.len() > 1 && cfg.collection_segment_waypoints > 0,
    };
    let collected = if across {
        super::collect_pool::collect_segments(cfg, run, &demo, &ccfg, pool, rep, previous).await?
    } else {
        collect_in_order(cfg, run, &demo, &ccfg, &mut pool[0], rep, previous).await?
    };
    finish(run, &demo, &ccfg, collected, rep)
}

/// The collection parameters for this job and arm: θ as configured or calibrated, starts inside
/// the arm's workspace, reachability no finer than it settles (robosuite's OSC settles to
/// ~2 mm, miles-sim to 1 mm).
async fn collection_config(
    cfg: &JobConfig,
    data_root: &Path,
    svc: &mut Services,
) -> Result<CollectionConfig, JobError> {
    let mut ccfg = cfg.collection.clone();
    ccfg.theta = effective_theta(cfg, data_root)?;
    let arm = svc.robot.limits().await?;
    ccfg.workspace = Some(arm.workspace);
    ccfg.reach_position_m = ccfg.reach_position_m.max(arm.position_tolerance_m);
    ccfg.reach_rotation_rad = ccfg.reach_rotation_rad.max(arm.rotation_tolerance_rad);
    Ok(ccfg)
}

/// What a collection leaves behind, however it ran: the store of kept trajectories, the
/// outcome, the progress record and the judge's word on the scene.
pub(super) struct Collected {
    pub store: DatasetStore,
    pub outcome: CollectionOutcome,
    pub progress: CollectionProgress,
    pub ground_truth: Option<GroundTruth>,
}

/// One robot, the waypoints in order (the paper's procedure, and the only one a real arm can
/// run: its scene is never reset).
async fn collect_in_order(
    cfg: &JobConfig,
    run: &RunDir,
    demo: &Demonstration,
    ccfg: &CollectionConfig,
    svc: &mut Services,
    rep: &Reporter,
    previous: Option<CollectionProgress>,
) -> Result<Collected, JobError> {
    let mut progress = start_or_resume(cfg, run, svc, rep, previous, demo.len()).await?;
    let mut store = DatasetStore::open(run.augmentations())?;
    let fps = ccfg.record_hz as f32;
    let outcome = loop {
        let t0 = Instant::now();
        let robot_t0 = svc.robot.observe().await.ok().map(|o| o.state.time_s);
        let mut rng = waypoint_rng(ccfg, progress.next_waypoint, progress.resumes);
        let start = progress.next_waypoint;
        let mut sink = ProgressSink {
            store: &mut store,
            progress: &mut progress,
            path: run.collection_progress(),
            task: cfg.task.clone(),
            fps,
            rep,
        };
        let result = collect_augmentations(
            &mut svc.robot,
            &mut svc.perception,
            demo,
            ccfg,
            start..demo.len(),
            &mut rng,
            &mut sink,
        )
        .await;
        progress.wall_s += t0.elapsed().as_secs_f64();
        if let (Some(a), Ok(o)) = (robot_t0, svc.robot.observe().await) {
            progress.robot_s += o.state.time_s - a;
        }
        match result {
            Ok(o) => break o,
            Err(e) if unavailable(&e) => {
                reconnect(cfg, run, svc, rep, &mut progress, &e, demo.len()).await?;
            }
            Err(e) => return Err(e.into()),
        }
    };
    // The judge's word on whether the scene really was disturbed (never read by the learner).
    let ground_truth = svc.sim.ground_truth().await.ok();
    Ok(Collected {
        store,
        outcome,
        progress,
        ground_truth,
    })
}

/// The sampling stream of a collection that starts (or resumes for the `resumes`-th time) at
/// waypoint `k`.
pub(super) fn waypoint_rng(ccfg: &CollectionConfig, k: usize, resumes: u32) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(
        ccfg.seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ u64::from(resumes),
    )
}

/// Algorithm 6 over what was kept up to R, the summary written and announced.
fn finish(
    run: &RunDir,
    demo: &Demonstration,
    ccfg: &CollectionConfig,
    c: Collected,
    rep: &Reporter,
) -> Result<CollectionSummary, JobError> {
    let fps = ccfg.record_hz as f32;
    // The store is the truth about what was kept (across every attempt and robot); what a
    // segment past R kept is not part of the collection.
    let r = c.outcome.r;
    let kept = c
        .store
        .episodes()
        .iter()
        .filter(|e| e.waypoint.is_none_or(|k| k as usize <= r))
        .count();
    let outcome = CollectionOutcome {
        kept,
        unreachable: c.progress.unreachable,
        ..c.outcome
    };
    let (fused_episodes, fused_frames) = fuse_into_dataset(run, &c.store, demo, r, fps)?;
    let gt = c.ground_truth;
    let summary = CollectionSummary {
        outcome,
        waypoints: demo.len(),
        theta: ccfg.theta,
        wall_s: c.progress.wall_s,
        robot_s: c.progress.robot_s,
        resumes: c.progress.resumes,
        ground_truth_disturbed: gt.as_ref().map(|g| g.disturbed),
        ground_truth_disturbance: gt.map(|g| g.disturbance).unwrap_or_default(),
        fused_episodes,
        fused_frames,
    };
    write_json(&run.collection(), &summary)?;
    rep.emit(
        "collected",
        format!(
            "kept {}, unreachable {}, R = {}{}; fused {} episodes / {} frames",
            summary.outcome.kept,
            summary.outcome.unreachable,
            summary.outcome.r,
            if summary.outcome.disturbed {
                " (disturbance)"
            } else {
                ""
            },
            summary.fused_episodes,
            summary.fused_frames
        ),
        (demo.len(), demo.len()),
        serde_json::to_value(&summary)?,
    );
    Ok(summary)
}

/// Where collection starts: with `resume` and recorded progress, after the last completed
/// waypoint; otherwise afresh, in the demo's scene reset as the human leaves it.
async fn start_or_resume(
    cfg: &JobConfig,
    run: &RunDir,
    svc: &mut Services,
    rep: &Reporter,
    previous: Option<CollectionProgress>,
    waypoints: usize,
) -> Result<CollectionProgress, JobError> {
    if let Some(mut progress) = previous {
        restore_scene_after_restart(cfg, svc, rep, &mut progress).await?;
        rep.emit(
            "resumed",
            format!("resuming collection at waypoint {}", progress.next_waypoint),
            (progress.next_waypoint, waypoints),
            serde_json::to_value(&progress)?,
        );
        return Ok(progress);
    }
    clear_collection(run);
    // The human resets the scene after demonstrating.
    svc.sim
        .reset(&cfg.task, cfg.demo_seed, cfg.demo_variation())
        .await?;
    Ok(CollectionProgress {
        robot_boot_id: svc.robot.boot_id().await.unwrap_or_default(),
        ..CollectionProgress::default()
    })
}

/// A fresh collection forgets an earlier one's trajectories, progress and summary.
pub(super) fn clear_collection(run: &RunDir) {
    let _ = std::fs::remove_dir_all(run.augmentations());
    let _ = std::fs::remove_file(run.collection_progress());
    let _ = std::fs::remove_file(run.collection());
}

/// A robot server whose boot id changed has restarted: a simulator is back at its start-up
/// scene, so the human's reset is done again (the demo's scene) before the arm returns to the
/// demo by replay.
async fn restore_scene_after_restart(
    cfg: &JobConfig,
    svc: &mut Services,
    rep: &Reporter,
    progress: &mut CollectionProgress,
) -> Result<(), JobError> {
    // Unreachable now: the first call fails as unavailable and the reconnect checks again.
    let Ok(now) = svc.robot.boot_id().await else {
        return Ok(());
    };
    if progress.robot_boot_id == now {
        return Ok(());
    }
    if !progress.robot_boot_id.is_empty() {
        rep.log(format!(
            "the robot server restarted (boot id {} -> {now}): resetting the scene",
            progress.robot_boot_id
        ));
        svc.sim
            .reset(&cfg.task, cfg.demo_seed, cfg.demo_variation())
            .await?;
    }
    progress.robot_boot_id = now;
    Ok(())
}

/// After a lost service: wait for the robot with backoff, count the resume and record it.
async fn reconnect(
    cfg: &JobConfig,
    run: &RunDir,
    svc: &mut Services,
    rep: &Reporter,
    progress: &mut CollectionProgress,
    lost: &CollectError,
    waypoints: usize,
) -> Result<(), JobError> {
    rep.log(format!(
        "lost a service at waypoint {}: {lost}",
        progress.next_waypoint
    ));
    wait_for_services(svc, &cfg.reconnect, rep).await?;
    restore_scene_after_restart(cfg, svc, rep, progress).await?;
    progress.resumes += 1;
    write_json(&run.collection_progress(), &*progress)?;
    rep.emit(
        "resumed",
        format!(
            "reconnected: returning to the demo and resuming at waypoint {}",
            progress.next_waypoint
        ),
        (progress.next_waypoint, waypoints),
        serde_json::Value::Null,
    );
    Ok(())
}

/// MILES Algorithm 6 over everything the store kept, written afresh to `<run>/dataset`:
/// the fused episodes and frames.
fn fuse_into_dataset(
    run: &RunDir,
    store: &DatasetStore,
    demo: &Demonstration,
    r: usize,
    fps: f32,
) -> Result<(usize, u64), JobError> {
    let trajectories: Vec<(usize, Vec<miles::robot::Observation>)> = store
        .read_all()?
        .iter()
        .map(|e| {
            (
                e.waypoint.unwrap_or(0) as usize,
                observations_from_episode(e),
            )
        })
        .collect();
    let fused = fuse_augmentations_with_demo(
        trajectories.iter().map(|(k, o)| (*k, o.as_slice())),
        r,
        demo,
        fps,
    )?;
    let mut dataset = fresh_store(&run.dataset())?;
    for e in &fused {
        dataset.append(e)?;
    }
    Ok((fused.len(), dataset.total_frames()))
}

/// One line about collection, for the pipeline's summary.
pub fn collection_markdown(c: &CollectionSummary) -> String {
    format!(
        "collection: kept {} / unreachable {}, R = {}{}{} ({:.0} s wall, {:.0} s robot time, θ = {:.3}), fused {} episodes / {} frames",
        c.outcome.kept,
        c.outcome.unreachable,
        c.outcome.r,
        if c.outcome.disturbed {
            " (disturbance)"
        } else {
            ""
        },
        match (c.outcome.disturbed, c.ground_truth_disturbed) {
            (true, Some(false)) => {
                " — the robot server's ground truth says intact (its disturbance flag covers only the objects the task must not move)"
            }
            (false, Some(true)) => " — missed: the robot server's ground truth says disturbed",
            _ => "",
        },
        c.wall_s,
        c.robot_s,
        c.theta,
        c.fused_episodes,
        c.fused_frames
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reconnect_delays_grow_are_bounded_and_jittered() {
        let cfg = ReconnectConfig {
            attempts: 8,
            initial_backoff_s: 0.2,
            max_backoff_s: 1.0,
        };
        let a: Vec<f64> = reconnect_delays(&cfg).map(|d| d.as_secs_f64()).collect();
        let b: Vec<f64> = reconnect_delays(&cfg).map(|d| d.as_secs_f64()).collect();
        assert_eq!(a.len(), 8, "{a:?}");
        assert!(a[0] >= 0.2 && a.iter().all(|&d| d <= 2.0), "{a:?}");
        assert!(a[7] >= 1.0, "grows to the cap: {a:?}");
        assert_ne!(a, b, "two clients do not retry in step");
    }
}
