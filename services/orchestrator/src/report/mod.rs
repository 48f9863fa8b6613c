//! What an evaluation reports: per-method results, the statistics behind them (Wilson
//! intervals, means, medians), the markdown table and the plot ([`plot`]).

pub mod plot;

use serde::{Deserialize, Serialize};

use crate::config::{StartMode, Variation};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: String,
    pub episodes: usize,
    pub successes: usize,
    pub rate: f64,
    pub wilson95: (f64, f64),
    pub mean_policy_steps: f64,
    pub mean_wall_s: f64,
    pub mean_loop_hz: f64,
    /// The task's ground-truth progress in [0, 1] at the end (evaluation only), averaged.
    pub mean_progress: f64,
    /// Evaluation only: how far the task object ended from where the demonstration left it,
    /// relative to the fixture (first two scene objects), mm and degrees; mean and median.
    pub mean_object_error_mm: f64,
    pub median_object_error_mm: f64,
    pub mean_object_error_deg: f64,
    /// Evaluation only: where the policy stopped against w_R, relative to the fixture
    /// (medians; NaN for replay).
    pub median_stop_error_mm: f64,
    pub median_stop_error_deg: f64,
    /// Evaluation only: where the fine alignment left the hand against w_R (median, mm; NaN
    /// when it did not run).
    #[serde(default = "nan")]
    pub median_aligned_error_mm: f64,
    /// Contact-search probes per episode (mean).
    #[serde(default)]
    pub mean_probes: f64,
    /// Evaluation only: where MILES B.1 left the hand against the demonstration's start
    /// (medians; NaN when the episodes started at the oracle start).
    #[serde(default = "nan")]
    pub median_start_error_mm: f64,
    #[serde(default = "nan")]
    pub median_start_error_deg: f64,
}

fn oracle() -> StartMode {
    StartMode::OracleStart
}

fn nan() -> f64 {
    f64::NAN
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationReport {
    pub task: String,
    pub seeds: Vec<u64>,
    pub variation: Variation,
    /// How the episodes started (reports from before version 2 of the protocol: the oracle).
    #[serde(default = "oracle")]
    pub start: StartMode,
    pub r: usize,
    pub demo_waypoints: usize,
    pub methods: Vec<MethodResult>,
    pub wall_s: f64,
    /// Robots the episodes ran across (at once).
    #[serde(default = "one")]
    pub robots: usize,
    /// The runs every method ran over, when none is the evaluated run's own (a B.5 evaluation's
    /// training instances, a B.6 chain's stages): each has its own demonstration and R, so `r`
    /// and `demo_waypoints` are only the first one's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub over_runs: Vec<String>,
}

fn one() -> usize {
    1
}

/// 95% Wilson score interval.
pub fn wilson(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.96f64;
    let (s, n) = (successes as f64, n as f64);
    let p = s / n;
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

pub fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.collect();
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

pub use miles::stats::median;

/// A table's number: a dash, never NaN, where a value does not apply.
pub fn num(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "—".to_string()
    }
}

/// How an evaluation's episodes started, in the tables' words.
pub fn start_words(start: StartMode) -> &'static str {
    match start {
        StartMode::Anywhere => "starts from home ± perturbation, MILES B.1 to the demo's start",
        StartMode::OracleStart => "oracle start (the demo's start from the objects' true poses)",
    }
}

/// The evaluation table as markdown.
pub fn evaluation_markdown(r: &EvaluationReport) -> String {
    let start = start_words(r.start);
    let mut s = format!(
        "task `{}`, {} held-out seeds ({}–{}), {start}, {}{}, {:.0} s on {} robot{}\n\n| method | success | 95% CI | progress | B.1 start vs demo start mm (median) | policy stop vs w_R mm (median) | aligned vs w_R mm (median) | contact probes (mean) | object error mm (median) | mean policy steps | mean wall s | loop Hz |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        r.task,
        r.seeds.len(),
        r.seeds.first().copied().unwrap_or(0),
        r.seeds.last().copied().unwrap_or(0),
        match r.over_runs.as_slice() {
            [] => format!("R = {} of {} waypoints", r.r, r.demo_waypoints),
            runs => format!(
                "over the runs of {} (each its own demonstration and R)",
                runs.join(", ")
            ),
        },
        if r.variation == Variation::default() {
            String::new()
        } else {
            format!(", variation {:?}", r.variation)
        },
        r.wall_s,
        r.robots,
        if r.robots == 1 { "" } else { "s" }
    );
    for m in &r.methods {
        s.push_str(&format!(
            "| {} | {}/{} ({:.0}%) | {:.0}–{:.0}% | {:.2} | {} | {} | {} | {:.1} | {} | {:.1} | {:.2} | {:.1} |\n",
            m.method,
            m.successes,
            m.episodes,
            m.rate * 100.0,
            m.wilson95.0 * 100.0,
            m.wilson95.1 * 100.0,
            m.mean_progress,
            num(m.median_start_error_mm, 1),
            num(m.median_stop_error_mm, 1),
            num(m.median_aligned_error_mm, 1),
            m.mean_probes,
            num(m.median_object_error_mm, 1),
            m.mean_policy_steps,
            m.mean_wall_s,
            m.mean_loop_hz
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    #[test]
    fn wilson_interval_matches_the_textbook() {
        let (lo, hi) = super::wilson(8, 10);
        assert!(
            (lo - 0.490).abs() < 0.002 && (hi - 0.943).abs() < 0.002,
            "{lo} {hi}"
        );
        assert_eq!(super::wilson(0, 0), (0.0, 1.0));
    }
}
