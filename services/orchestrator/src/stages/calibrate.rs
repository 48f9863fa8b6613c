//! θ calibration of MILES' disturbance check (seed B.2.3, automated): collection-style motions
//! in simulated scenes whose ground truth is known, every check scored by the perception
//! service, and the rule that separates disturbed from undisturbed best.
//!
//! Two passes per task and seed, each against references recorded along the demonstration:
//! - the demo's scene, running MILES collection itself (Algorithms 1–5 with Z = 1 per waypoint
//!   and a disturbance rule that never fires) through a perception wrapper that scores every
//!   check and asks the simulator, right then, whether the scene is disturbed — so the checks
//!   are exactly collection's, contact and grasps included;
//! - a re-placed scene (another seed: objects shifted up to ±3 cm / ±15°), out-and-back motions
//!   at waypoints before the demonstration's first contact (grasp or wrist force) — disturbed
//!   when the simulator's object poses moved by more than 5 mm or 3° against the reference.
//!
//! Labels come from `SimControl` only; this is evaluation tooling, never part of collection.

use std::collections::HashMap;

use miles::demonstration::Demonstration;
use miles::interfaces::{InterfaceError, Perception, Robot};
use miles::miles::{
    AugmentationTrajectory, CollectError, CollectionConfig, CollectionEvent, CollectionSink,
    collect_augmentations,
};
use miles::se3::{Pose, pose_error, sample_pose_within};
use miles::vision::PatchSimilarity;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::clients::Services;
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub task: String,
    pub seed: u64,
    pub waypoint: usize,
    /// The re-placed-scene pass.
    pub replaced: bool,
    /// At or after the demonstration's first contact: objects are meant to move by then, and
    /// the simulator's flag only covers the fragile bottle, so the label is not trusted and
    /// the check is reported apart from the confusion matrices.
    #[serde(default)]
    pub post_contact: bool,
    /// The label: the scene differs from the reference (ground truth).
    pub disturbed: bool,
    pub why: String,
    pub mean_similarity: f64,
    /// (cut, fraction of patches below it).
    pub fractions: Vec<(f64, f64)>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Confusion {
    /// Disturbed and flagged.
    pub tp: usize,
    /// Undisturbed but flagged: a false alarm (stops collection early).
    pub fp: usize,
    pub tn: usize,
    /// Disturbed but missed: training data from a changed scene.
    pub fn_: usize,
}

impl Confusion {
    fn of(samples: &[Sample], flag: impl Fn(&Sample) -> bool) -> Self {
        let mut c = Self::default();
        for s in samples {
            match (s.disturbed, flag(s)) {
                (true, true) => c.tp += 1,
                (false, true) => c.fp += 1,
                (false, false) => c.tn += 1,
                (true, false) => c.fn_ += 1,
            }
        }
        c
    }
    /// Mean of the true-positive and true-negative rates (the classes are unbalanced).
    pub fn balanced_accuracy(&self) -> f64 {
        let tpr = self.tp as f64 / (self.tp + self.fn_).max(1) as f64;
        let tnr = self.tn as f64 / (self.tn + self.fp).max(1) as f64;
        (tpr + tnr) / 2.0
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rule {
    /// `mean < threshold`, or `fraction(patches < cut) > threshold`.
    pub rule: String,
    pub cut: Option<f64>,
    pub threshold: f64,
    pub confusion: Confusion,
    pub balanced_accuracy: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    pub samples: Vec<Sample>,
    pub positives: usize,
    pub negatives: usize,
    /// The paper's rule at its θ = 0.94.
    pub paper_rule: Rule,
    /// The mean rule at the best θ (what `use_calibrated_theta` applies).
    pub mean_rule: Rule,
    /// The best fraction rule over the configured cuts.
    pub fraction_rule: Option<Rule>,
    pub best: String,
    /// Checks after the first contact (not in the matrices): how many, and how many each rule
    /// would flag — alarms the simulator's labels cannot confirm or refute.
    pub post_contact_checks: usize,
    pub post_contact_flagged: PostContactFlags,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PostContactFlags {
    pub paper_rule: usize,
    pub mean_rule: usize,
    pub fraction_rule: usize,
}

/// The best threshold for "score below t is disturbed" (or above, with `above`): midpoints
/// between consecutive distinct scores, highest balanced accuracy, ties to the widest margin.
fn best_threshold(
    samples: &[Sample],
    score: impl Fn(&Sample) -> f64,
    above: bool,
) -> (f64, Confusion) {
    let mut v: Vec<f64> = samples.iter().map(&score).collect();
    v.sort_by(f64::total_cmp);
    v.dedup();
    let mut candidates: Vec<f64> = v.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
    if let (Some(lo), Some(hi)) = (v.first(), v.last()) {
        candidates.push(lo - 1e-6);
        candidates.push(hi + 1e-6);
    }
    let flag = |t: f64, s: &Sample| if above { score(s) > t } else { score(s) < t };
    let mut best = (f64::NAN, Confusion::default(), -1.0);
    for t in candidates {
        let c = Confusion::of(samples, |s| flag(t, s));
        let b = c.balanced_accuracy();
        if b > best.2 + 1e-12 {
            best = (t, c, b);
        }
    }
    (best.0, best.1)
}

/// Scores the samples: the paper's rule, the best mean θ, the best fraction rule.
pub fn analyse(all: Vec<Sample>, cuts: &[f64]) -> CalibrationReport {
    let (later, samples): (Vec<Sample>, Vec<Sample>) =
        all.iter().cloned().partition(|s| s.post_contact);
    let positives = samples.iter().filter(|s| s.disturbed).count();
    let rule = |rule: &str, cut, threshold, confusion: Confusion| Rule {
        rule: rule.into(),
        cut,
        threshold,
        balanced_accuracy: confusion.balanced_accuracy(),
        confusion,
    };
    let paper = Confusion::of(&samples, |s| s.mean_similarity < 0.94);
    let (t, c) = best_threshold(&samples, |s| s.mean_similarity, false);
    let mean_rule = rule("mean < threshold", None, t, c);
    let fraction_rule = cuts
        .iter()
        .enumerate()
        .map(|(i, &cut)| {
            let (t, c) =
                best_threshold(&samples, |s| s.fractions.get(i).map_or(0.0, |f| f.1), true);
            rule("fraction of patches below cut > threshold", Some(cut), t, c)
        })
        .max_by(|a, b| a.balanced_accuracy.total_cmp(&b.balanced_accuracy));
    let best = match &fraction_rule {
        Some(f) if f.balanced_accuracy > mean_rule.balanced_accuracy + 1e-9 => format!(
            "fraction of patches below {} > {:.3}",
            f.cut.unwrap_or(0.0),
            f.threshold
        ),
        _ => format!("mean similarity < {:.3}", mean_rule.threshold),
    };
    let flagged = |f: &dyn Fn(&Sample) -> bool| later.iter().filter(|s| f(s)).count();
    let post_contact_flagged = PostContactFlags {
        paper_rule: flagged(&|s| s.mean_similarity < 0.94),
        mean_rule: flagged(&|s| s.mean_similarity < mean_rule.threshold),
        fraction_rule: fraction_rule.as_ref().map_or(0, |f| {
            let i = cuts.iter().position(|c| Some(*c) == f.cut).unwrap_or(0);
            flagged(&|s| s.fractions.get(i).is_some_and(|x| x.1 > f.threshold))
        }),
    };
    CalibrationReport {
        positives,
        negatives: samples.len() - positives,
        paper_rule: rule("mean < threshold", None, 0.94, paper),
        mean_rule,
        fraction_rule,
        best,
        post_contact_checks: later.len(),
        post_contact_flagged,
        samples: all,
    }
}

/// The perception service for collection, recording every check with the simulator's verdict.
struct Recorder<'a> {
    svc: Services,
    /// Object poses after the reset, and the demonstration's first contact waypoint.
    reference_objects: Vec<(String, miles::se3::Pose)>,
    /// The hand's pose when `reference_objects` were taken.
    reference_ee: miles::se3::Pose,
    contact: usize,
    cuts: &'a [f64],
    task: String,
    seed: u64,
    samples: Vec<Sample>,
    rep: &'a Reporter,
    total: usize,
}

impl Perception for Recorder<'_> {
    async fn set_reference(
        &mut self,
        id: &str,
        image: &miles::robot::Image,
    ) -> Result<(), InterfaceError> {
        self.svc.perception.set_reference(id, image).await
    }

    async fn similarity(
        &mut self,
        id: &str,
        live: &miles::robot::Image,
    ) -> Result<PatchSimilarity, InterfaceError> {
        let (mean, fractions) = score(&self.svc, id, live, self.cuts)
            .await
            .map_err(|e| InterfaceError::Other(e.to_string()))?;
        let gt = self.svc.sim.ground_truth().await?;
        let waypoint = id
            .rsplit('-')
            .next()
            .and_then(|k| k.parse().ok())
            .unwrap_or(0);
        let post_contact = waypoint >= self.contact;
        // An object that kept its pose relative to the hand is held (an insertion tool): it
        // moves with the arm, which is no disturbance.
        let ee = self.svc.robot.observe().await?.state.ee_pose;
        let held: Vec<String> = self
            .reference_objects
            .iter()
            .filter(|(name, p0)| {
                gt.objects.iter().any(|(n, p)| {
                    n == name && {
                        let e =
                            pose_error(&(self.reference_ee.inverse() * p0), &(ee.inverse() * p));
                        e.translation_m < 0.002 && e.rotation_rad < 2f64.to_radians()
                    }
                })
            })
            .map(|(n, _)| n.clone())
            .collect();
        let (dt, dr, which) = object_shift(&self.reference_objects, &gt.objects, &held);
        let (disturbed, why) = if gt.disturbed {
            (true, gt.disturbance)
        } else if !post_contact && (dt > 0.005 || dr > 3f64.to_radians()) {
            // Before contact nothing may move; something did (pushed by a motion).
            (
                true,
                format!("{which} moved {:.1} mm / {:.1}°", dt * 1e3, dr.to_degrees()),
            )
        } else {
            (false, String::new())
        };
        let s = Sample {
            task: self.task.clone(),
            seed: self.seed,
            waypoint,
            replaced: false,
            post_contact,
            disturbed,
            why,
            mean_similarity: mean,
            fractions,
        };
        self.rep.emit(
            "check",
            format!(
                "{} scene {} waypoint {waypoint} (collection): similarity {mean:.3}, {}",
                s.task,
                s.seed,
                match (s.disturbed, s.post_contact) {
                    (true, _) => "disturbed",
                    (false, false) => "intact",
                    (false, true) =>
                        "intact by the ground truth's disturbance flag (after contact)",
                }
            ),
            (self.samples.len() + 1, self.total),
            serde_json::to_value(&s).unwrap_or_default(),
        );
        self.samples.push(s);
        Ok(PatchSimilarity {
            mean,
            min: mean,
            p05: mean,
            fraction_below: 0.0,
            threshold: -1.0,
            patches: 0,
        })
    }
}

/// Collection's events are not what calibration reports; kept trajectories are dropped.
struct Discard;

impl CollectionSink for Discard {
    fn event(&mut self, _: CollectionEvent) {}
    fn keep(&mut self, _: AugmentationTrajectory) -> Result<(), CollectError> {
        Ok(())
    }
}

async fn score(
    svc: &Services,
    reference: &str,
    image: &miles::robot::Image,
    cuts: &[f64],
) -> Result<(f64, Vec<(f64, f64)>), JobError> {
    let mut mean = f64::NAN;
    let mut fractions = vec![];
    for &cut in cuts {
        let c = svc.perception.check(reference, image, cut).await?;
        mean = c.mean_similarity;
        fractions.push((cut, c.fraction_below_threshold));
    }
    if cuts.is_empty() {
        mean = svc
            .perception
            .check(reference, image, 0.94)
            .await?
            .mean_similarity;
    }
    Ok((mean, fractions))
}

/// The largest move of any object from `a` to `b` (metres, radians, which), leaving out the
/// objects named in `skip`.
fn object_shift(
    a: &[(String, miles::se3::Pose)],
    b: &[(String, miles::se3::Pose)],
    skip: &[String],
) -> (f64, f64, String) {
    let b: HashMap<&str, &miles::se3::Pose> = b.iter().map(|(n, p)| (n.as_str(), p)).collect();
    let mut worst = (0.0, 0.0, String::new());
    for (name, pa) in a {
        if skip.contains(name) {
            continue;
        }
        if let Some(pb) = b.get(name.as_str()) {
            let e = pose_error(pa, pb);
            if e.translation_m > worst.0 || e.rotation_rad > worst.1 {
                worst = (
                    worst.0.max(e.translation_m),
                    worst.1.max(e.rotation_rad),
                    name.clone(),
                );
            }
        }
    }
    worst
}

/// Runs the calibration (both passes over every configured task and seed) and analyses it.
pub async fn calibrate(
    cfg: &JobConfig,
    svc: &mut Services,
    rep: &Reporter,
) -> Result<CalibrationReport, JobError> {
    let cc = &cfg.calibration;
    let total = cc.tasks.len() * cc.seeds_per_task as usize * (cc.max_waypoints + cc.checks);
    let pass = Passes { cfg, rep, total };
    let mut samples = vec![];
    for task in &cc.tasks {
        for i in 0..cc.seeds_per_task {
            let scene = pass.demo_scene(svc, task, 20000 + i).await?;
            let mut rng = ChaCha8Rng::seed_from_u64(scene.seed);
            samples = pass
                .collection_checks(svc, &scene, samples, &mut rng)
                .await?;
            pass.replaced_checks(svc, &scene, &mut samples, &mut rng)
                .await?;
        }
    }
    let report = analyse(samples, &cc.patch_cuts);
    rep.emit(
        "calibrated",
        format!(
            "{} checks ({} disturbed): best rule {}; paper's θ = 0.94 balanced accuracy {:.2}, calibrated θ = {:.3} {:.2}",
            report.samples.len(),
            report.positives,
            report.best,
            report.paper_rule.balanced_accuracy,
            report.mean_rule.threshold,
            report.mean_rule.balanced_accuracy
        ),
        (total, total),
        serde_json::Value::Null,
    );
    Ok(report)
}

/// A demonstration scene of the calibration, as the judge recorded it.
struct DemoScene {
    task: String,
    seed: u64,
    demo: Demonstration,
    /// The first waypoint with a grasp or a wrist force over 1 N.
    contact: usize,
    reference_objects: Vec<(String, Pose)>,
}

/// The calibration's two passes, with where their events go.
struct Passes<'a> {
    cfg: &'a JobConfig,
    rep: &'a Reporter,
    total: usize,
}

impl Passes<'_> {
    /// The scene of `seed`, its objects as placed, and its demonstration.
    async fn demo_scene(
        &self,
        svc: &mut Services,
        task: &str,
        seed: u64,
    ) -> Result<DemoScene, JobError> {
        let cfg = self.cfg;
        svc.sim.reset(task, seed, None).await?;
        let reference_objects = svc.sim.ground_truth().await?.objects;
        let frames = svc
            .sim
            .demonstrate(cfg.collection.record_hz, cfg.image_size)
            .await?;
        let demo = Demonstration::from_observations(task, frames, cfg.calibration.max_waypoints);
        let contact = (1..demo.len())
            .find(|&k| {
                demo.grippers[k] != demo.grippers[0]
                    || demo.observations[k].state.wrench.force_norm() > 1.0
            })
            .unwrap_or(demo.len());
        Ok(DemoScene {
            task: task.into(),
            seed,
            demo,
            contact,
            reference_objects,
        })
    }

    /// 1. Collection itself in the demo's scene, every check recorded with its label.
    async fn collection_checks(
        &self,
        svc: &mut Services,
        scene: &DemoScene,
        samples: Vec<Sample>,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Sample>, JobError> {
        let (cfg, task, seed) = (self.cfg, &scene.task, scene.seed);
        svc.sim.reset(task, seed, None).await?;
        let reference_ee = svc.robot.observe().await?.state.ee_pose;
        let mut recorder = Recorder {
            svc: svc.clone(),
            reference_objects: scene.reference_objects.clone(),
            reference_ee,
            contact: scene.contact,
            cuts: &cfg.calibration.patch_cuts,
            task: task.clone(),
            seed,
            samples,
            rep: self.rep,
            total: self.total,
        };
        let ccfg = CollectionConfig {
            trajectories_per_waypoint: 1,
            theta: -1.0,
            ..cfg.collection.clone()
        };
        let collected = collect_augmentations(
            &mut svc.robot,
            &mut recorder,
            &scene.demo,
            &ccfg,
            0..scene.demo.len(),
            rng,
            &mut Discard,
        )
        .await;
        match collected {
            Ok(_) => {}
            Err(CollectError::Robot(InterfaceError::Unavailable(m))) => {
                return Err(JobError::Unavailable(m));
            }
            // The arm could not get back onto the demo: the checks so far still count.
            Err(e) => self
                .rep
                .log(format!("{task} scene {seed}: collection ended early: {e}")),
        }
        Ok(recorder.samples)
    }

    /// 2. A re-placed scene, at waypoints before the demonstration's first contact.
    async fn replaced_checks(
        &self,
        svc: &mut Services,
        scene: &DemoScene,
        samples: &mut Vec<Sample>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), JobError> {
        let (cfg, demo) = (self.cfg, &scene.demo);
        let cc = &cfg.calibration;
        let span = scene.contact.saturating_sub(1).max(1);
        let checked: Vec<usize> = (0..cc.checks.min(span))
            .map(|j| 1 + j * (span - 1) / cc.checks.max(1))
            .collect();
        for &k in &checked {
            svc.perception
                .set_reference(&format!("calib-{k}"), &demo.observations[k].wrist_rgb)
                .await?;
        }
        let seed = scene.seed + 500_000;
        svc.sim.reset(&scene.task, seed, None).await?;
        let moved = object_shift(
            &scene.reference_objects,
            &svc.sim.ground_truth().await?.objects,
            &[],
        );
        let last = *checked.iter().max().unwrap_or(&0);
        for k in 0..=last {
            let w = demo.waypoints[k];
            if checked.contains(&k) {
                let out = sample_pose_within(&w, &cfg.collection.range, rng);
                svc.robot
                    .move_to(out, demo.grippers[k], cfg.collection.move_speed)
                    .await?;
            }
            svc.robot
                .move_to(w, demo.grippers[k], cfg.collection.move_speed)
                .await?;
            if checked.contains(&k) {
                let s = self.replaced_check(svc, scene, seed, k, &moved).await?;
                self.rep.emit(
                    "check",
                    format!(
                        "{} scene {seed} waypoint {k} (re-placed): similarity {:.3}, {}",
                        scene.task,
                        s.mean_similarity,
                        if s.disturbed { "disturbed" } else { "intact" }
                    ),
                    (samples.len() + 1, self.total),
                    serde_json::to_value(&s)?,
                );
                samples.push(s);
            }
        }
        Ok(())
    }

    /// One check at waypoint `k` of the re-placed scene `seed`: scored by perception,
    /// labelled disturbed when the objects were re-placed by more than 5 mm or 3° (`moved`)
    /// or the simulator says the scene is disturbed.
    async fn replaced_check(
        &self,
        svc: &mut Services,
        scene: &DemoScene,
        seed: u64,
        k: usize,
        moved: &(f64, f64, String),
    ) -> Result<Sample, JobError> {
        let (dt, dr, which) = moved;
        let o = svc.robot.observe().await?;
        let gt = svc.sim.ground_truth().await?;
        let (disturbed, why) = if *dt > 0.005 || *dr > 3f64.to_radians() {
            (
                true,
                format!(
                    "re-placed scene: {which} moved {:.1} mm / {:.1}°",
                    dt * 1e3,
                    dr.to_degrees()
                ),
            )
        } else if gt.disturbed {
            (true, gt.disturbance.clone())
        } else {
            (false, String::new())
        };
        let cuts = &self.cfg.calibration.patch_cuts;
        let (mean, fractions) = score(svc, &format!("calib-{k}"), &o.wrist_rgb, cuts).await?;
        Ok(Sample {
            task: scene.task.clone(),
            seed,
            waypoint: k,
            replaced: true,
            post_contact: false,
            disturbed,
            why,
            mean_similarity: mean,
            fractions,
        })
    }
}

/// The report as markdown: confusion matrices of the paper's rule and the calibrated ones.
pub fn markdown(r: &CalibrationReport) -> String {
    let mut s = format!(
        "{} checks with trusted labels: {} disturbed, {} intact. Best rule: **{}**\n\n| rule | TP | FP (false alarm) | TN | FN (missed) | balanced accuracy |\n|---|---|---|---|---|---|\n",
        r.positives + r.negatives,
        r.positives,
        r.negatives,
        r.best
    );
    let mut row = |name: String, x: &Rule| {
        let c = x.confusion;
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {:.3} |\n",
            c.tp, c.fp, c.tn, c.fn_, x.balanced_accuracy
        ));
    };
    row("paper: mean < 0.94".into(), &r.paper_rule);
    row(format!("mean < {:.3}", r.mean_rule.threshold), &r.mean_rule);
    if let Some(f) = &r.fraction_rule {
        row(
            format!(
                "fraction below {} > {:.3}",
                f.cut.unwrap_or(0.0),
                f.threshold
            ),
            f,
        );
    }
    let p = r.post_contact_flagged;
    s.push_str(&format!(
        "\n{} checks after the demonstration's first contact (labels not trusted, not above): flagged by the paper's rule {}, the mean rule {}, the fraction rule {}.\n",
        r.post_contact_checks, p.paper_rule, p.mean_rule, p.fraction_rule
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(disturbed: bool, mean: f64, fraction: f64) -> Sample {
        Sample {
            task: "t".into(),
            seed: 0,
            waypoint: 0,
            replaced: disturbed,
            post_contact: false,
            disturbed,
            why: String::new(),
            mean_similarity: mean,
            fractions: vec![(0.6, fraction)],
        }
    }

    #[test]
    fn the_threshold_that_separates_the_classes_is_found() {
        // Intact scenes at 0.93–0.97 (0.94 would raise one false alarm), disturbed at 0.80–0.90.
        let mut s = vec![];
        for m in [0.93, 0.95, 0.96, 0.97] {
            s.push(sample(false, m, 0.01));
        }
        for m in [0.80, 0.85, 0.90] {
            s.push(sample(true, m, 0.2));
        }
        // After contact, a low similarity the bottle flag calls intact stays out of the matrices.
        let mut held = sample(false, 0.5, 0.5);
        held.post_contact = true;
        s.push(held);
        let r = analyse(s, &[0.6]);
        assert_eq!(r.post_contact_checks, 1);
        assert_eq!(r.post_contact_flagged.paper_rule, 1);
        assert_eq!(r.positives + r.negatives, 7);
        assert_eq!(r.samples.len(), 8);
        assert_eq!(r.paper_rule.confusion.fp, 1);
        assert!(r.mean_rule.threshold > 0.90 && r.mean_rule.threshold < 0.93);
        assert_eq!(
            r.mean_rule.confusion,
            Confusion {
                tp: 3,
                fp: 0,
                tn: 4,
                fn_: 0
            }
        );
        assert_eq!(r.mean_rule.balanced_accuracy, 1.0);
        let f = r.fraction_rule.unwrap();
        assert!(f.threshold > 0.01 && f.threshold < 0.2, "{f:?}");
        assert!(r.best.starts_with("mean"), "{}", r.best);
    }
}
