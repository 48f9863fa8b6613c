//! MILES collection across a pool of simulators. The demonstration's waypoints are cut into
//! segments of `collection_segment_waypoints`; each robot takes the next segment as soon as it
//! is free ([`super::fan_out`]), resets its scene as the human leaves it, returns to the
//! segment's first waypoint by replay and collects the segment (Algorithm 1 over those
//! waypoints). R is the first disturbance in the demonstration's order; a segment past an R
//! found already is not started, one in flight is stopped as soon as an R before it is found
//! (its robot is free for a segment that still counts), and nothing kept past R is fused.
//!
//! What differs from one robot collecting in order: each segment starts in the demonstration's
//! scene, so a small change to the scene that the check let pass at one waypoint does not carry
//! into the next segment. Only a simulator can do this (a real scene cannot be reset), which is
//! why a pool collects this way and one robot never does.
//!
//! Every kept trajectory and every progress record goes through one writer (the store takes one
//! writer), in each robot's order: the store holds a trajectory before the progress says its
//! waypoint is done, so a crash loses at most the waypoint each robot had in flight, and a
//! resumed collection goes on with each unfinished segment where it stopped.

use std::sync::Arc;
use std::time::Instant;

use miles::demonstration::Demonstration;
use miles::interfaces::Robot;
use miles::miles::{
    AugmentationTrajectory, CollectError, CollectionConfig, CollectionEvent, CollectionOutcome,
    CollectionSink, collect_augmentations,
};
use miles_store::DatasetStore;
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, watch};

use super::collect::{
    Collected, CollectionProgress, append_trajectory, clear_collection, describe, unavailable,
    wait_for_services, waypoint_rng,
};
use super::fan_out::across_robots;
use crate::clients::{GroundTruth, Services};
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;
use crate::run_dir::{RunDir, write_json};

/// One segment of the demonstration, `start..end`, and how far its collection got.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub start: usize,
    pub end: usize,
    /// Every waypoint before this one is done.
    pub next_waypoint: usize,
    pub done: bool,
    /// Where a disturbance (or a force over the limit) stopped this segment.
    pub disturbed_at: Option<usize>,
}

/// The demonstration's `n` waypoints in segments of `size` (the last one shorter).
pub fn segments(n: usize, size: usize) -> Vec<Segment> {
    let size = size.max(1);
    (0..n)
        .step_by(size)
        .map(|start| Segment {
            start,
            end: (start + size).min(n),
            next_waypoint: start,
            done: false,
            disturbed_at: None,
        })
        .collect()
}

/// What a worker tells the writer, in the order it happens.
enum Note {
    Event(usize, CollectionEvent),
    Keep(AugmentationTrajectory),
    RobotTime(f64),
    Resumed,
    /// Every worker has ended: the writer hands back what it owns.
    Done,
}

/// What collecting one segment found.
struct SegmentEnd {
    outcome: CollectionOutcome,
    ground_truth: Option<GroundTruth>,
}

/// Collects the demonstration's segments across `pool`; `previous` is an interrupted
/// collection's progress to resume.
pub(super) async fn collect_segments(
    cfg: &JobConfig,
    run: &RunDir,
    demo: &Demonstration,
    ccfg: &CollectionConfig,
    pool: Vec<Services>,
    rep: &Reporter,
    previous: Option<CollectionProgress>,
) -> Result<Collected, JobError> {
    let t0 = Instant::now();
    let n = demo.len();
    let progress = match previous {
        Some(p) => {
            rep.emit(
                "resumed",
                format!(
                    "resuming collection: {} of {} segments left",
                    p.segments.iter().filter(|s| !s.done).count(),
                    p.segments.len()
                ),
                (0, n),
                serde_json::to_value(&p)?,
            );
            p
        }
        None => {
            clear_collection(run);
            CollectionProgress {
                segments: segments(n, cfg.collection_segment_waypoints),
                ..CollectionProgress::default()
            }
        }
    };
    rep.log(format!(
        "collecting {} segments of the demonstration across {} robots",
        progress.segments.len(),
        pool.len()
    ));
    // Where an earlier attempt found R already.
    let (stop, _) = watch::channel(
        progress
            .segments
            .iter()
            .filter_map(|s| s.disturbed_at)
            .min()
            .unwrap_or(usize::MAX),
    );
    let todo: Vec<usize> = (0..progress.segments.len())
        .filter(|&i| !progress.segments[i].done)
        .collect();
    let starts: Vec<(usize, usize)> = progress
        .segments
        .iter()
        .map(|s| (s.next_waypoint, s.end))
        .collect();
    let store = DatasetStore::open(run.augmentations())?;
    let (tx, rx) = mpsc::unbounded_channel();
    let writer = {
        let w = Writer {
            store,
            progress,
            path: run.collection_progress(),
            task: cfg.task.clone(),
            fps: ccfg.record_hz as f32,
            rep: rep.clone(),
        };
        tokio::task::spawn_blocking(move || w.run(rx))
    };
    let worker = SegmentWorker {
        cfg: cfg.clone(),
        demo: demo.clone(),
        ccfg: ccfg.clone(),
        rep: rep.clone(),
        stop,
        tx: tx.clone(),
    };
    let worker = Arc::new(worker);
    let ends = across_robots(pool, todo, move |svc, seg| {
        let (worker, (from, end)) = (worker.clone(), starts[seg]);
        async move { worker.collect(svc, seg, from..end).await }
    })
    .await;
    let _ = tx.send(Note::Done);
    let written = writer
        .await
        .map_err(|e| JobError::failed(format!("the collection's writer failed: {e}")))?;
    let (store, mut progress) = written?;
    let ends = ends?;
    progress.wall_s += t0.elapsed().as_secs_f64();
    write_json(&run.collection_progress(), &progress)?;
    Ok(outcome_of_segments(store, progress, ends, n))
}

/// The collection's outcome from its segments': R at the first disturbance in the
/// demonstration's order; the judge's word from that segment's robot (or, without a
/// disturbance, any robot whose scene was disturbed unnoticed).
fn outcome_of_segments(
    store: DatasetStore,
    progress: CollectionProgress,
    ends: Vec<Option<SegmentEnd>>,
    n: usize,
) -> Collected {
    let r = progress
        .segments
        .iter()
        .filter_map(|s| s.disturbed_at)
        .min();
    let ground_truth = {
        let mut seen: Vec<(Option<usize>, GroundTruth)> = ends
            .into_iter()
            .flatten()
            .filter_map(|e| {
                let at = e.outcome.disturbed.then_some(e.outcome.r);
                e.ground_truth.map(|g| (at, g))
            })
            .collect();
        match r {
            Some(r) => seen
                .into_iter()
                .find(|(at, _)| *at == Some(r))
                .map(|(_, g)| g),
            None => {
                seen.sort_by_key(|(_, g)| !g.disturbed);
                seen.into_iter().next().map(|(_, g)| g)
            }
        }
    };
    Collected {
        store,
        outcome: CollectionOutcome {
            r: r.unwrap_or(n - 1),
            disturbed: r.is_some(),
            kept: 0,
            unreachable: progress.unreachable,
        },
        progress,
        ground_truth,
    }
}

/// What every robot's segment collection shares.
struct SegmentWorker {
    cfg: JobConfig,
    demo: Demonstration,
    ccfg: CollectionConfig,
    rep: Reporter,
    /// The earliest R any segment found: segments that start past it are not needed.
    stop: watch::Sender<usize>,
    tx: mpsc::UnboundedSender<Note>,
}

impl SegmentWorker {
    /// One segment on one robot, from `waypoints.start` (its first waypoint, or where an
    /// interrupted attempt stopped): the scene reset as the human leaves it, then Algorithm 1
    /// over the segment; a lost service is waited for and the segment resumed.
    async fn collect(
        &self,
        mut svc: Services,
        seg: usize,
        waypoints: std::ops::Range<usize>,
    ) -> Result<Option<SegmentEnd>, JobError> {
        let end = waypoints.end;
        let mut next = waypoints.start;
        let mut resumes = 0;
        loop {
            if next > *self.stop.borrow() {
                return Ok(None);
            }
            let cfg = &self.cfg;
            svc.sim
                .reset(&cfg.task, cfg.demo_seed, cfg.demo_variation())
                .await?;
            let robot_t0 = svc.robot.observe().await.ok().map(|o| o.state.time_s);
            let mut rng = waypoint_rng(&self.ccfg, next, resumes);
            let from = next;
            let mut sink = SegmentSink {
                seg,
                next: &mut next,
                tx: &self.tx,
            };
            let collecting = collect_augmentations(
                &mut svc.robot,
                &mut svc.perception,
                &self.demo,
                &self.ccfg,
                from..end,
                &mut rng,
                &mut sink,
            );
            let result = tokio::select! {
                r = collecting => r,
                r = r_found_before(self.stop.subscribe(), from) => {
                    // Dropping the collection cancels its motion; the simulator stops the arm.
                    self.rep.emit(
                        "segment_stopped",
                        format!("segment {seg}: stopped, R = {r} was found before its waypoint {from}"),
                        (from, 0),
                        serde_json::json!({"segment": seg, "r": r, "from": from}),
                    );
                    return Ok(None);
                }
            };
            if let (Some(a), Ok(o)) = (robot_t0, svc.robot.observe().await) {
                let _ = self.tx.send(Note::RobotTime(o.state.time_s - a));
            }
            match result {
                Ok(outcome) => {
                    if outcome.disturbed {
                        self.stop.send_if_modified(|r| {
                            let earlier = outcome.r < *r;
                            *r = (*r).min(outcome.r);
                            earlier
                        });
                    }
                    let ground_truth = svc.sim.ground_truth().await.ok();
                    return Ok(Some(SegmentEnd {
                        outcome,
                        ground_truth,
                    }));
                }
                Err(e) if unavailable(&e) => {
                    self.rep.log(format!(
                        "segment {seg}: lost a service at waypoint {next}: {e}"
                    ));
                    wait_for_services(&mut svc, &cfg.reconnect, &self.rep).await?;
                    resumes += 1;
                    let _ = self.tx.send(Note::Resumed);
                }
                Err(e) => return Err(e.into()),
            }
        }
    }
}

/// Resolves (with R) once a segment found R before waypoint `from`: all that a segment from
/// there keeps would be past R. Never resolves otherwise.
async fn r_found_before(mut stop: watch::Receiver<usize>, from: usize) -> usize {
    let found = stop.wait_for(|r| *r < from).await.map(|r| *r);
    match found {
        Ok(r) => r,
        Err(_) => std::future::pending().await,
    }
}

/// A worker's sink: everything goes to the writer; it remembers where its segment stands.
struct SegmentSink<'a> {
    seg: usize,
    next: &'a mut usize,
    tx: &'a mpsc::UnboundedSender<Note>,
}

impl CollectionSink for SegmentSink<'_> {
    fn event(&mut self, e: CollectionEvent) {
        if let CollectionEvent::Waypoint { k, .. } = e {
            *self.next = k;
        }
        let _ = self.tx.send(Note::Event(self.seg, e));
    }

    fn keep(&mut self, t: AugmentationTrajectory) -> Result<(), CollectError> {
        self.tx
            .send(Note::Keep(t))
            .map_err(|_| CollectError::Invalid("the collection's writer has stopped".into()))
    }
}

/// Owns the store and the progress record: appends what the robots keep, records each
/// segment's progress after what it kept, reports the events.
struct Writer {
    store: DatasetStore,
    progress: CollectionProgress,
    path: std::path::PathBuf,
    task: String,
    fps: f32,
    rep: Reporter,
}

impl Writer {
    fn run(
        mut self,
        mut rx: mpsc::UnboundedReceiver<Note>,
    ) -> Result<(DatasetStore, CollectionProgress), JobError> {
        while let Some(note) = rx.blocking_recv() {
            match note {
                Note::Keep(t) => append_trajectory(&mut self.store, &t, &self.task, self.fps)?,
                Note::Event(seg, e) => self.record(seg, e)?,
                Note::RobotTime(s) => self.progress.robot_s += s,
                Note::Resumed => self.progress.resumes += 1,
                Note::Done => break,
            }
        }
        Ok((self.store, self.progress))
    }

    /// One event of segment `seg`: the progress record first, then the job's event.
    fn record(&mut self, seg: usize, e: CollectionEvent) -> Result<(), JobError> {
        self.update_progress(seg, &e)?;
        let (start, end) = {
            let s = &self.progress.segments[seg];
            (s.start, s.end)
        };
        let (kind, msg, k) = match &e {
            CollectionEvent::Finished { .. } => {
                ("segment", format!("waypoints {start}..{end} done"), end)
            }
            _ => describe(&e),
        };
        let mut detail = serde_json::to_value(&e).unwrap_or_default();
        if let Some(o) = detail.as_object_mut() {
            o.insert("segment".into(), seg.into());
        }
        self.rep
            .emit(kind, format!("segment {seg}: {msg}"), (k, 0), detail);
        Ok(())
    }

    /// Where segment `seg` stands after `e`, written to disk when a waypoint starts (every
    /// waypoint before it is done, its trajectories stored) and when the segment ends.
    fn update_progress(&mut self, seg: usize, e: &CollectionEvent) -> Result<(), JobError> {
        let p = &mut self.progress;
        let s = &mut p.segments[seg];
        match e {
            CollectionEvent::Waypoint { k, .. } => s.next_waypoint = *k,
            CollectionEvent::Unreachable { .. } => p.unreachable += 1,
            CollectionEvent::Disturbed { k, .. } => s.disturbed_at = Some(*k),
            CollectionEvent::Finished { .. } => {
                s.done = true;
                s.next_waypoint = s.end;
            }
            _ => {}
        }
        if matches!(
            e,
            CollectionEvent::Waypoint { .. } | CollectionEvent::Finished { .. }
        ) {
            write_json(&self.path, &self.progress)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_segment_in_flight_is_stopped_once_r_is_found_before_it() {
        use std::time::Duration;
        let (stop, _) = watch::channel(usize::MAX);
        let waiting = tokio::spawn(r_found_before(stop.subscribe(), 6));
        // R after the segment's start: its waypoints before R still count.
        stop.send_replace(9);
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert!(!waiting.is_finished());
        stop.send_replace(4);
        let r = tokio::time::timeout(Duration::from_secs(1), waiting).await;
        assert_eq!(r.unwrap().unwrap(), 4);
        // R already found before the start: at once.
        assert_eq!(r_found_before(stop.subscribe(), 5).await, 4);
    }

    #[test]
    fn segments_cover_the_demonstration_once_in_order() {
        let s = segments(10, 4);
        let ranges: Vec<(usize, usize)> = s.iter().map(|s| (s.start, s.end)).collect();
        assert_eq!(ranges, [(0, 4), (4, 8), (8, 10)]);
        assert!(s.iter().all(|s| s.next_waypoint == s.start && !s.done));
        assert_eq!(segments(3, 0).len(), 3, "a size of 0 is read as 1");
    }

    /// What the robots send arrives in order: a trajectory is in the store before the progress
    /// record says its waypoint is done, a segment's R and its end are recorded, and the
    /// record on disk is the one in memory.
    #[test]
    fn the_writer_records_progress_after_what_was_kept() {
        use miles::robot::Gripper;
        use miles::testing::{observation, one_patch_similarity, pose};

        let dir = std::env::temp_dir().join(format!("miles-collect-pool-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let writer = Writer {
            store: DatasetStore::open(dir.join("augmentations")).unwrap(),
            progress: CollectionProgress {
                segments: segments(6, 3),
                ..CollectionProgress::default()
            },
            path: dir.join("collection-progress.json"),
            task: "usb_insertion".into(),
            fps: 10.0,
            rep: Reporter::log_only(),
        };
        let trajectory = |k| AugmentationTrajectory {
            waypoint: k,
            observations: vec![observation(pose(0.1, 0.0, 0.2), Gripper::Open); 3],
            similarity: one_patch_similarity(0.97),
        };
        let (tx, rx) = mpsc::unbounded_channel();
        let notes = [
            Note::Event(1, CollectionEvent::Waypoint { k: 3, n: 6 }),
            Note::Keep(trajectory(3)),
            Note::Event(0, CollectionEvent::Waypoint { k: 0, n: 6 }),
            Note::Event(1, CollectionEvent::Waypoint { k: 4, n: 6 }),
            Note::Event(
                1,
                CollectionEvent::Disturbed {
                    k: 4,
                    similarity: Some(0.5),
                    peak_force_n: None,
                },
            ),
            Note::Event(
                1,
                CollectionEvent::Finished {
                    r: 4,
                    kept: 1,
                    unreachable: 0,
                },
            ),
            Note::RobotTime(2.5),
            Note::Event(0, CollectionEvent::Waypoint { k: 1, n: 6 }),
            Note::Done,
        ];
        for n in notes {
            tx.send(n).unwrap();
        }
        let (store, progress) = writer.run(rx).unwrap();
        assert_eq!(store.episodes().len(), 1);
        assert_eq!(store.episodes()[0].waypoint, Some(3));
        assert_eq!(
            progress.segments[1],
            Segment {
                start: 3,
                end: 6,
                next_waypoint: 6,
                done: true,
                disturbed_at: Some(4),
            }
        );
        assert_eq!(progress.segments[0].next_waypoint, 1);
        assert!(!progress.segments[0].done);
        assert_eq!(progress.robot_s, 2.5);
        let on_disk: CollectionProgress = serde_json::from_str(
            &std::fs::read_to_string(dir.join("collection-progress.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(on_disk.segments, progress.segments);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
