//! Feature statistics as LeRobot keeps them: per episode in the episodes table
//! (`stats/<feature>/<stat>`), aggregated over the dataset in `meta/stats.json`.
//!
//! Each feature gets `min, max, mean, std, count` and the quantiles `q01 q10 q50 q90 q99`, per
//! component; images per colour channel on `[0, 1]`. Aggregation follows LeRobot's
//! `aggregate_stats`: count-weighted means, the pooled variance, extreme min / max, and
//! count-weighted quantiles (an approximation LeRobot makes too).

use std::collections::BTreeMap;

use miles::dataset::Episode;

/// The quantiles LeRobot records, with their key names.
pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// One feature's statistics, per component.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: u64,
    /// In the order of [`QUANTILES`].
    pub quantiles: Vec<Vec<f64>>,
}

/// Every feature's statistics for one episode (or the dataset), by feature name.
pub type EpisodeStats = BTreeMap<String, FeatureStats>;

impl FeatureStats {
    /// Statistics of `rows` (each `dim` values long), per component.
    pub fn of_rows<'a>(rows: impl Iterator<Item = &'a [f64]>, dim: usize) -> Self {
        let mut columns: Vec<Vec<f64>> = vec![Vec::new(); dim];
        for r in rows {
            for (c, v) in columns.iter_mut().zip(r) {
                c.push(*v);
            }
        }
        let count = columns.first().map_or(0, Vec::len) as u64;
        let mut s = Self::empty(dim, count);
        for (i, c) in columns.iter_mut().enumerate() {
            c.sort_by(f64::total_cmp);
            let n = c.len().max(1) as f64;
            let mean = c.iter().sum::<f64>() / n;
            let var = c.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            s.min[i] = c.first().copied().unwrap_or(0.0);
            s.max[i] = c.last().copied().unwrap_or(0.0);
            s.mean[i] = mean;
            s.std[i] = var.sqrt();
            for (q, (p, _)) in s.quantiles.iter_mut().zip(QUANTILES) {
                q[i] = quantile(c.len(), p, |k| c[k]);
            }
        }
        s
    }

    /// Per-channel statistics of an episode's RGB images, scaled to `[0, 1]` as LeRobot's are.
    /// Exact, through one 256-bin histogram per channel; `count` is the number of images.
    pub fn of_images(episode: &Episode) -> Self {
        let mut hist = [[0u64; 256]; 3];
        for f in &episode.frames {
            for px in f.rgb.chunks_exact(3) {
                for (h, v) in hist.iter_mut().zip(px) {
                    h[*v as usize] += 1;
                }
            }
        }
        let mut s = Self::empty(3, episode.frames.len() as u64);
        for (c, h) in hist.iter().enumerate() {
            let n: u64 = h.iter().sum();
            let value = |k: usize| {
                let mut seen = 0u64;
                for (v, &count) in h.iter().enumerate() {
                    seen += count;
                    if seen > k as u64 {
                        return v as f64 / 255.0;
                    }
                }
                1.0
            };
            let nf = n.max(1) as f64;
            let mean = h
                .iter()
                .enumerate()
                .map(|(v, &k)| v as f64 / 255.0 * k as f64)
                .sum::<f64>()
                / nf;
            let var = h
                .iter()
                .enumerate()
                .map(|(v, &k)| (v as f64 / 255.0 - mean).powi(2) * k as f64)
                .sum::<f64>()
                / nf;
            s.min[c] = h.iter().position(|&k| k > 0).unwrap_or(0) as f64 / 255.0;
            s.max[c] = h.iter().rposition(|&k| k > 0).unwrap_or(0) as f64 / 255.0;
            s.mean[c] = mean;
            s.std[c] = var.sqrt();
            for (q, (p, _)) in s.quantiles.iter_mut().zip(QUANTILES) {
                q[c] = quantile(n as usize, p, value);
            }
        }
        s
    }

    fn empty(dim: usize, count: u64) -> Self {
        Self {
            min: vec![0.0; dim],
            max: vec![0.0; dim],
            mean: vec![0.0; dim],
            std: vec![0.0; dim],
            count,
            quantiles: vec![vec![0.0; dim]; QUANTILES.len()],
        }
    }

    /// The dataset's statistics from its episodes', as LeRobot's `aggregate_stats` computes them.
    pub fn aggregate(parts: &[&FeatureStats]) -> Option<Self> {
        let first = parts.first()?;
        let dim = first.mean.len();
        let shaped = |p: &FeatureStats| {
            [&p.min, &p.max, &p.mean, &p.std]
                .into_iter()
                .chain(&p.quantiles)
                .all(|v| v.len() == dim)
                && p.quantiles.len() == QUANTILES.len()
        };
        if !parts.iter().all(|p| shaped(p)) {
            return None;
        }
        let total: u64 = parts.iter().map(|p| p.count).sum();
        let n = total.max(1) as f64;
        let mut s = Self::empty(dim, total);
        for i in 0..dim {
            let mean = parts
                .iter()
                .map(|p| p.mean[i] * p.count as f64)
                .sum::<f64>()
                / n;
            let var = parts
                .iter()
                .map(|p| (p.std[i].powi(2) + (p.mean[i] - mean).powi(2)) * p.count as f64)
                .sum::<f64>()
                / n;
            s.mean[i] = mean;
            s.std[i] = var.sqrt();
            s.min[i] = parts.iter().map(|p| p.min[i]).fold(f64::INFINITY, f64::min);
            s.max[i] = parts
                .iter()
                .map(|p| p.max[i])
                .fold(f64::NEG_INFINITY, f64::max);
            for q in 0..QUANTILES.len() {
                s.quantiles[q][i] = parts
                    .iter()
                    .map(|p| p.quantiles[q][i] * p.count as f64)
                    .sum::<f64>()
                    / n;
            }
        }
        Some(s)
    }

    /// The statistics by name (`min`, …, `q99`), each a flat list of components; `count` is `[n]`.
    pub fn named(&self) -> Vec<(&'static str, Vec<f64>)> {
        let mut out = vec![
            ("min", self.min.clone()),
            ("max", self.max.clone()),
            ("mean", self.mean.clone()),
            ("std", self.std.clone()),
            ("count", vec![self.count as f64]),
        ];
        for ((_, name), q) in QUANTILES.iter().zip(&self.quantiles) {
            out.push((name, q.clone()));
        }
        out
    }

    /// Rebuilds statistics from [`named`](Self::named) lists; `None` when one is missing.
    /// Lists of unequal lengths are `None` too.
    pub fn from_named(get: impl Fn(&str) -> Option<Vec<f64>>) -> Option<Self> {
        let s = Self {
            min: get("min")?,
            max: get("max")?,
            mean: get("mean")?,
            std: get("std")?,
            count: get("count")?.first().copied()? as u64,
            quantiles: QUANTILES
                .iter()
                .map(|(_, name)| get(name))
                .collect::<Option<_>>()?,
        };
        let n = s.mean.len();
        let equal = [&s.min, &s.max, &s.std]
            .into_iter()
            .chain(&s.quantiles)
            .all(|v| v.len() == n);
        equal.then_some(s)
    }

    /// `meta/stats.json`'s entry: images as `[3, 1, 1]` nested lists, other features flat.
    pub fn to_json(&self, image: bool) -> serde_json::Value {
        let shape = |v: &[f64]| {
            if image {
                serde_json::json!(v.iter().map(|x| [[x]]).collect::<Vec<_>>())
            } else {
                serde_json::json!(v)
            }
        };
        let mut m = serde_json::Map::new();
        for (name, v) in self.named() {
            let value = if name == "count" {
                serde_json::json!([self.count])
            } else {
                shape(&v)
            };
            m.insert(name.to_string(), value);
        }
        serde_json::Value::Object(m)
    }
}

/// numpy's default (linear) quantile of `n` sorted values read through `value(k)`.
fn quantile(n: usize, p: f64, value: impl Fn(usize) -> f64) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let pos = p * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let a = value(lo);
    a + (value(hi) - a) * (pos - lo as f64)
}

/// Every numeric feature's statistics for one episode, as stored with it.
pub fn episode_stats(
    e: &Episode,
    episode_index: u64,
    task_index: i64,
    first_global: u64,
) -> EpisodeStats {
    let rows = |get: &dyn Fn(usize) -> Vec<f64>| -> Vec<Vec<f64>> {
        (0..e.frames.len()).map(get).collect()
    };
    let of = |rows: Vec<Vec<f64>>| {
        let dim = rows.first().map_or(1, Vec::len);
        FeatureStats::of_rows(rows.iter().map(Vec::as_slice), dim)
    };
    let fps = f64::from(e.fps.max(1e-6));
    let f = &e.frames;
    let mut s = EpisodeStats::new();
    s.insert(crate::frames::IMAGE.into(), FeatureStats::of_images(e));
    let widen = |v: &[f32]| v.iter().map(|x| f64::from(*x)).collect::<Vec<_>>();
    s.insert(
        "observation.state".into(),
        of(rows(&|i| widen(&f[i].ee_pose))),
    );
    s.insert(
        "observation.wrench".into(),
        of(rows(&|i| widen(&f[i].wrench))),
    );
    s.insert("action".into(), of(rows(&|i| widen(&f[i].action))));
    s.insert("stage".into(), of(rows(&|i| vec![f64::from(f[i].stage)])));
    s.insert(
        "reached".into(),
        of(rows(&|i| vec![f64::from(u8::from(f[i].reached))])),
    );
    s.insert("timestamp".into(), of(rows(&|i| vec![i as f64 / fps])));
    s.insert("frame_index".into(), of(rows(&|i| vec![i as f64])));
    s.insert(
        "episode_index".into(),
        of(rows(&|_| vec![episode_index as f64])),
    );
    s.insert(
        "index".into(),
        of(rows(&|i| vec![(first_global + i as u64) as f64])),
    );
    s.insert("task_index".into(), of(rows(&|_| vec![task_index as f64])));
    s
}

/// The dataset's statistics (`meta/stats.json`) from its episodes' that carry them.
pub fn dataset_stats<'a>(episodes: impl Iterator<Item = &'a EpisodeStats>) -> serde_json::Value {
    let mut by_feature: BTreeMap<&str, Vec<&FeatureStats>> = BTreeMap::new();
    for e in episodes {
        for (k, v) in e {
            by_feature.entry(k.as_str()).or_default().push(v);
        }
    }
    let mut out = serde_json::Map::new();
    for (k, parts) in by_feature {
        if let Some(s) = FeatureStats::aggregate(&parts) {
            out.insert(k.to_string(), s.to_json(k == crate::frames::IMAGE));
        }
    }
    serde_json::Value::Object(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpys_linear_rule() {
        let v: Vec<f64> = (0..11).map(f64::from).collect();
        let rows: Vec<[f64; 1]> = v.iter().map(|x| [*x]).collect();
        let s = FeatureStats::of_rows(rows.iter().map(|r| r.as_slice()), 1);
        // np.quantile(np.arange(11), [.01, .1, .5, .9, .99]) = [0.1, 1, 5, 9, 9.9]
        let q: Vec<f64> = s.quantiles.iter().map(|q| q[0]).collect();
        for (a, b) in q.iter().zip([0.1, 1.0, 5.0, 9.0, 9.9]) {
            assert!((a - b).abs() < 1e-12, "{q:?}");
        }
        assert_eq!(
            (s.min[0], s.max[0], s.mean[0], s.count),
            (0.0, 10.0, 5.0, 11)
        );
        assert!((s.std[0] - 10f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn aggregating_two_halves_gives_the_whole() {
        let all: Vec<[f64; 2]> = (0..20).map(|i| [i as f64, (i * i) as f64]).collect();
        let stats = |r: &[[f64; 2]]| FeatureStats::of_rows(r.iter().map(|x| x.as_slice()), 2);
        let whole = stats(&all);
        let agg = FeatureStats::aggregate(&[&stats(&all[..7]), &stats(&all[7..])]).unwrap();
        for i in 0..2 {
            assert!((agg.mean[i] - whole.mean[i]).abs() < 1e-9);
            assert!((agg.std[i] - whole.std[i]).abs() < 1e-9);
            assert_eq!((agg.min[i], agg.max[i]), (whole.min[i], whole.max[i]));
        }
        assert_eq!(agg.count, 20);
    }

    #[test]
    fn image_statistics_are_per_channel_on_the_unit_range() {
        let mut e = miles::testing::test_episode(0, 2, 2);
        for f in &mut e.frames {
            f.rgb = [0u8, 255, 51].repeat(4);
        }
        let s = FeatureStats::of_images(&e);
        assert_eq!(s.mean, vec![0.0, 1.0, 0.2]);
        assert_eq!(s.std, vec![0.0, 0.0, 0.0]);
        assert_eq!(s.quantiles[2], vec![0.0, 1.0, 0.2]);
        assert_eq!(s.count, 2);
        let json = s.to_json(true);
        assert_eq!(json["mean"], serde_json::json!([[[0.0]], [[1.0]], [[0.2]]]));
        assert_eq!(json["count"], serde_json::json!([2]));
    }
}
