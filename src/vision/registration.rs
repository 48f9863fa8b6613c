//! Image registration for the fine alignment: the image-plane similarity (shift, turn) that
//! carries a reference image onto the live one, by colour zero-mean normalised
//! cross-correlation over a pyramid, and the mask of pixels that move with the camera.

use std::collections::HashMap;

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::VisionError;
use crate::codec::decode_png;
use crate::robot::{Image, ImageEncoding};

/// An RGB image as floats in [0, 1], row-major, for registration.
#[derive(Debug, Clone, PartialEq)]
pub struct ServoImage {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<f32>,
}

impl ServoImage {
    pub fn from_image(img: &Image) -> Result<Self, VisionError> {
        let (w, h) = (img.width as usize, img.height as usize);
        let data = match img.encoding {
            ImageEncoding::Rgb8 => img.data.clone(),
            ImageEncoding::Png => decode_png(&img.data).map_err(VisionError::Image)?.0,
        };
        if w < 16 || h < 16 || data.len() != w * h * 3 {
            return Err(VisionError::Image(format!(
                "{w}x{h} image with {} bytes: need RGB8, at least 16x16",
                data.len()
            )));
        }
        Ok(Self {
            width: w,
            height: h,
            rgb: data.iter().map(|&b| f32::from(b) / 255.0).collect(),
        })
    }

    fn px(&self, x: usize, y: usize) -> [f32; 3] {
        let i = (y * self.width + x) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// 2×2 box downsampling.
    fn half(&self) -> Self {
        let (w, h) = (self.width / 2, self.height / 2);
        let mut rgb = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let p = [
                    self.px(2 * x, 2 * y),
                    self.px(2 * x + 1, 2 * y),
                    self.px(2 * x, 2 * y + 1),
                    self.px(2 * x + 1, 2 * y + 1),
                ];
                rgb.extend((0..3).map(|k| (p[0][k] + p[1][k] + p[2][k] + p[3][k]) / 4.0));
            }
        }
        Self {
            width: w,
            height: h,
            rgb,
        }
    }
}

/// Where the reference's content lies in the live image: the reference pixel `x` is seen at
/// `R(theta) (x − c) + c + (u, v)` (c the image centre, pixels of the full-size image).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ImageShift {
    pub u: f64,
    pub v: f64,
    pub theta: f64,
}

impl ImageShift {
    pub(crate) fn as_vector(&self) -> Vector3<f64> {
        Vector3::new(self.u, self.v, self.theta)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    pub shift: ImageShift,
    /// Colour zero-mean normalised cross-correlation at the shift, in [−1, 1].
    pub score: f64,
}

/// How far [`register`] searches.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RegisterConfig {
    /// Largest shift searched, as a fraction of the image width.
    pub max_shift: f64,
    pub max_rotation_rad: f64,
    /// The coarsest pyramid level is about this wide (the exhaustive search runs there).
    pub coarse_width: usize,
    /// Reference pixels are weighted by a Gaussian about the image centre of this standard
    /// deviation (fraction of the width; 0 = uniform): at a bottleneck the camera looks at the
    /// object of the interaction, while the rest of the view (the table's grain, the other
    /// objects) keeps the room's layout. On stack_blocks' first bottleneck (12 scenes, starts
    /// 4–14 mm off) 0.3 left 0.8 mm (median) / 7.0 mm (worst) against 1.1 / 9.0 uniform.
    pub centre_sigma: f64,
}

impl Default for RegisterConfig {
    fn default() -> Self {
        Self {
            max_shift: 0.3,
            max_rotation_rad: 12f64.to_radians(),
            coarse_width: 32,
            centre_sigma: 0.3,
        }
    }
}

/// One pyramid level of both images and the mask.
struct Level {
    reference: ServoImage,
    current: ServoImage,
    /// Per pixel of the level: used (not static in the camera).
    mask: Vec<bool>,
    /// Per reference pixel: its weight (0 where masked).
    weights: Vec<f32>,
    /// Full-size pixels per pixel of this level.
    scale: f64,
    /// The reference pixels of positive weight, row-major, as [`score_at`] reads them.
    active: Vec<ActivePixel>,
}

/// Scores already computed at one level, by the shift's bits: the hill climb revisits most of
/// its neighbourhood after every step, and at the coarsest level the exhaustive search has
/// scored every shift it visits.
#[derive(Default)]
struct Scores {
    known: HashMap<[u64; 3], Option<f64>>,
}

impl Scores {
    fn key(s: &ImageShift) -> [u64; 3] {
        [s.u.to_bits(), s.v.to_bits(), s.theta.to_bits()]
    }

    /// [`score_at`], from `shared` or this cache when already computed.
    fn score(&mut self, shared: &Scores, l: &Level, s: &ImageShift) -> Option<f64> {
        let key = Self::key(s);
        if let Some(&known) = shared.known.get(&key).or_else(|| self.known.get(&key)) {
            return known;
        }
        let score = score_at(l, s);
        self.known.insert(key, score);
        score
    }
}

/// A reference pixel of positive weight: its offset from the image centre, weight and colour.
struct ActivePixel {
    dx: f32,
    dy: f32,
    weight: f64,
    rgb: [f64; 3],
}

impl Level {
    fn new(
        reference: ServoImage,
        current: ServoImage,
        mask: Vec<bool>,
        weights: Vec<f32>,
        scale: f64,
    ) -> Self {
        let (w, h) = (reference.width, reference.height);
        let (cx, cy) = ((w as f32 - 1.0) / 2.0, (h as f32 - 1.0) / 2.0);
        let active = (0..w * h)
            .filter(|&i| weights[i] > 0.0)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let a = reference.px(x, y);
                ActivePixel {
                    dx: x as f32 - cx,
                    dy: y as f32 - cy,
                    weight: f64::from(weights[i]),
                    rgb: a.map(f64::from),
                }
            })
            .collect();
        Self {
            reference,
            current,
            mask,
            weights,
            scale,
            active,
        }
    }
}

/// `t.round()` for `t ≥ 0` (half away from zero), without the libm call: `t − ⌊t⌋` is exact.
fn round_non_negative(t: f32) -> usize {
    let whole = t as usize;
    whole + usize::from(t - whole as f32 >= 0.5)
}

/// The reference's active pixels turned by `theta` about the image centre, in the current
/// image's pixel coordinates before the shift: what every shift at one turn shares.
fn rotated(l: &Level, theta: f64) -> Vec<(f32, f32)> {
    let (w, h) = (l.reference.width, l.reference.height);
    let (cx, cy) = ((w as f32 - 1.0) / 2.0, (h as f32 - 1.0) / 2.0);
    let (sin, cos) = (theta as f32).sin_cos();
    l.active
        .iter()
        .map(|p| (cos * p.dx - sin * p.dy + cx, sin * p.dx + cos * p.dy + cy))
        .collect()
}

/// The weighted colour ZNCC of the reference's active pixels against the current image carried
/// by `s` (bilinear samples; a pixel counts where its nearest current pixel is unmasked).
fn score_at(l: &Level, s: &ImageShift) -> Option<f64> {
    score_rotated(l, &rotated(l, s.theta), s)
}

/// [`score_at`] with the turn already applied (`rot` from [`rotated`] at `s.theta`).
fn score_rotated(l: &Level, rot: &[(f32, f32)], s: &ImageShift) -> Option<f64> {
    let (w, h) = (l.reference.width, l.reference.height);
    let (u, v) = ((s.u / l.scale) as f32, (s.v / l.scale) as f32);
    let mut n = 0usize;
    let mut sw = 0f64;
    let (mut sa, mut sb) = ([0f64; 3], [0f64; 3]);
    let (mut saa, mut sbb, mut sab) = (0f64, 0f64, 0f64);
    let current = &l.current.rgb;
    for (p, &(rx, ry)) in l.active.iter().zip(rot) {
        let (tx, ty) = (rx + u, ry + v);
        // Outside the image: no bilinear sample there (and the rounding below stays in range).
        if tx < 0.0 || ty < 0.0 || tx >= w as f32 || ty >= h as f32 {
            continue;
        }
        let (ix, iy) = (round_non_negative(tx), round_non_negative(ty));
        if ix >= w || iy >= h || !l.mask[iy * w + ix] {
            continue;
        }
        // The bilinear sample (pixel centres at integers), as `ServoImage::sample`.
        let (x0, y0) = (tx as usize, ty as usize);
        if x0 + 1 >= w || y0 + 1 >= h {
            continue;
        }
        let (fx, fy) = (tx - x0 as f32, ty - y0 as f32);
        let (i00, i01) = ((y0 * w + x0) * 3, ((y0 + 1) * w + x0) * 3);
        let wt = p.weight;
        n += 1;
        sw += wt;
        for k in 0..3 {
            let (pa, pb) = (current[i00 + k], current[i00 + 3 + k]);
            let (pc, pd) = (current[i01 + k], current[i01 + 3 + k]);
            let top = pa + (pb - pa) * fx;
            let bottom = pc + (pd - pc) * fx;
            let (a, b) = (p.rgb[k], f64::from(top + (bottom - top) * fy));
            sa[k] += wt * a;
            sb[k] += wt * b;
            saa += wt * a * a;
            sbb += wt * b * b;
            sab += wt * a * b;
        }
    }
    let used = l.active.len();
    if n < 16 || (n as f64) < 0.3 * used as f64 {
        return None;
    }
    let nf = sw;
    let (mut va, mut vb, mut cov) = (saa, sbb, sab);
    for k in 0..3 {
        va -= sa[k] * sa[k] / nf;
        vb -= sb[k] * sb[k] / nf;
        cov -= sa[k] * sb[k] / nf;
    }
    if va <= 1e-9 || vb <= 1e-9 {
        return None;
    }
    Some(cov / (va * vb).sqrt())
}

fn half_weights(weights: &[f32], w: usize, h: usize) -> Vec<f32> {
    let (hw, hh) = (w / 2, h / 2);
    let mut out = Vec::with_capacity(hw * hh);
    for y in 0..hh {
        for x in 0..hw {
            let i = 2 * y * w + 2 * x;
            out.push((weights[i] + weights[i + 1] + weights[i + w] + weights[i + w + 1]) / 4.0);
        }
    }
    out
}

/// Reference pixel weights (see [`RegisterConfig::centre_sigma`]); 0 where `mask` is false.
pub fn reference_weights(reference: &ServoImage, mask: &[bool], cfg: &RegisterConfig) -> Vec<f32> {
    let (w, h) = (reference.width, reference.height);
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let sigma = cfg.centre_sigma * w as f64;
    (0..w * h)
        .map(|i| {
            if !mask[i] {
                0.0
            } else if sigma > 0.0 {
                let (dx, dy) = ((i % w) as f64 - cx, (i / w) as f64 - cy);
                (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp() as f32
            } else {
                1.0
            }
        })
        .collect()
}

fn half_mask(mask: &[bool], w: usize, h: usize) -> Vec<bool> {
    let (hw, hh) = (w / 2, h / 2);
    let mut out = Vec::with_capacity(hw * hh);
    for y in 0..hh {
        for x in 0..hw {
            out.push(
                mask[2 * y * w + 2 * x]
                    && mask[2 * y * w + 2 * x + 1]
                    && mask[(2 * y + 1) * w + 2 * x]
                    && mask[(2 * y + 1) * w + 2 * x + 1],
            );
        }
    }
    out
}

/// Hill-climbs the score from `start` in steps of `step_px` (full-size pixels) and `step_rad`.
fn refine(
    l: &Level,
    shared: &Scores,
    scores: &mut Scores,
    start: Registration,
    step_px: f64,
    step_rad: f64,
) -> Registration {
    let mut best = start;
    for _ in 0..32 {
        let mut moved = false;
        for du in [-1.0, 0.0, 1.0] {
            for dv in [-1.0, 0.0, 1.0] {
                for dt in [-1.0, 0.0, 1.0] {
                    if du == 0.0 && dv == 0.0 && dt == 0.0 {
                        continue;
                    }
                    let s = ImageShift {
                        u: best.shift.u + du * step_px,
                        v: best.shift.v + dv * step_px,
                        theta: best.shift.theta + dt * step_rad,
                    };
                    if let Some(score) = scores.score(shared, l, &s)
                        && score > best.score + 1e-9
                    {
                        best = Registration { shift: s, score };
                        moved = true;
                    }
                }
            }
        }
        if !moved {
            break;
        }
    }
    best
}

/// The similarity that carries `reference` onto `current` (both the same size), over the
/// pixels `mask` allows (`None`: all): an exhaustive search on the coarsest pyramid level, its
/// three best candidates refined level by level down to half a pixel. `None` when nothing
/// overlaps or an image is flat.
pub fn register(
    reference: &ServoImage,
    current: &ServoImage,
    mask: Option<&[bool]>,
    cfg: &RegisterConfig,
) -> Option<Registration> {
    if reference.width != current.width || reference.height != current.height {
        return None;
    }
    let full_mask = mask.map_or_else(
        || vec![true; reference.width * reference.height],
        <[bool]>::to_vec,
    );
    let weights = reference_weights(reference, &full_mask, cfg);
    let mut levels = vec![Level::new(
        reference.clone(),
        current.clone(),
        full_mask,
        weights,
        1.0,
    )];
    while levels.last().is_some_and(|l| {
        l.reference.width / 2 >= cfg.coarse_width.max(8) && l.reference.height / 2 >= 8
    }) {
        let l = levels.last().expect("a level");
        let next = Level::new(
            l.reference.half(),
            l.current.half(),
            half_mask(&l.mask, l.reference.width, l.reference.height),
            half_weights(&l.weights, l.reference.width, l.reference.height),
            l.scale * 2.0,
        );
        levels.push(next);
    }
    let coarse = levels.last().expect("a level");
    let radius = (coarse.reference.width as f64 / 2.0).max(1.0);
    // One coarse pixel of arc at the image's edge.
    let step_rad = 1.0 / radius;
    let reach = (cfg.max_shift * coarse.reference.width as f64).ceil() as i64;
    let turns = (cfg.max_rotation_rad / step_rad).ceil() as i64;
    // Every turn on its own core; collected in turn order, so the result does not depend on
    // the number of threads.
    let per_turn: Vec<Vec<(ImageShift, Option<f64>)>> = (-turns..=turns)
        .into_par_iter()
        .map(|t| {
            let theta = t as f64 * step_rad;
            let rot = rotated(coarse, theta);
            let mut out = Vec::with_capacity(((2 * reach + 1) * (2 * reach + 1)) as usize);
            for v in -reach..=reach {
                for u in -reach..=reach {
                    let s = ImageShift {
                        u: u as f64 * coarse.scale,
                        v: v as f64 * coarse.scale,
                        theta,
                    };
                    out.push((s, score_rotated(coarse, &rot, &s)));
                }
            }
            out
        })
        .collect();
    let mut coarse_scores = Scores::default();
    let mut found: Vec<Registration> = Vec::new();
    for (s, score) in per_turn.into_iter().flatten() {
        coarse_scores.known.insert(Scores::key(&s), score);
        if let Some(score) = score {
            found.push(Registration { shift: s, score });
        }
    }
    found.sort_by(|a, b| b.score.total_cmp(&a.score));
    // Three candidates at least a few coarse pixels apart.
    let mut seeds: Vec<Registration> = Vec::new();
    for r in found {
        let apart = seeds.iter().all(|s| {
            (s.shift.u - r.shift.u).abs() + (s.shift.v - r.shift.v).abs() > 2.5 * coarse.scale
        });
        if apart {
            seeds.push(r);
        }
        if seeds.len() == 3 {
            break;
        }
    }
    // The candidates refined side by side, each with its own caches (the coarse scores shared);
    // the best picked in candidate order as before.
    let no_shared = Scores::default();
    let refined: Vec<Registration> = seeds
        .into_par_iter()
        .map(|seed| {
            let mut r = seed;
            let mut caches: Vec<Scores> = levels.iter().map(|_| Scores::default()).collect();
            let coarsest = levels.len() - 1;
            for (i, l) in levels.iter().enumerate().rev() {
                let shared = if i == coarsest {
                    &coarse_scores
                } else {
                    &no_shared
                };
                r.score = caches[i].score(shared, l, &r.shift).unwrap_or(r.score);
                let rad = (l.reference.width as f64 / 2.0).max(1.0);
                r = refine(l, shared, &mut caches[i], r, l.scale, 1.0 / rad);
            }
            let finest = &levels[0];
            let shared = if coarsest == 0 {
                &coarse_scores
            } else {
                &no_shared
            };
            let rad = (finest.reference.width as f64 / 2.0).max(1.0);
            refine(finest, shared, &mut caches[0], r, 0.5, 0.5 / rad)
        })
        .collect();
    let mut best: Option<Registration> = None;
    for r in refined {
        if best.is_none_or(|b| r.score > b.score) {
            best = Some(r);
        }
    }
    best
}

/// Pixels to use: all but the edges of the camera's own rig — fingers, a held object — which
/// stay where they are in the image when the hand moves (`moved`: images taken after small
/// moves from where `still` was); they would anchor the registration at zero. Flat pixels
/// carry no shift either way and stay in; the rig's edges are masked one pixel around.
pub fn static_mask(still: &ServoImage, moved: &[ServoImage]) -> Vec<bool> {
    let (w, h) = (still.width, still.height);
    let diff = |a: [f32; 3], b: [f32; 3]| (0..3).map(|k| (a[k] - b[k]).abs()).fold(0f32, f32::max);
    let mut rig = vec![false; w * h];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let c = still.px(x, y);
            let grad = [
                still.px(x + 1, y),
                still.px(x - 1, y),
                still.px(x, y + 1),
                still.px(x, y - 1),
            ]
            .iter()
            .map(|n| diff(*n, c))
            .fold(0f32, f32::max);
            if grad < 0.04 {
                continue;
            }
            let changed = moved
                .iter()
                .any(|m| m.width == w && m.height == h && diff(m.px(x, y), c) > 0.03);
            rig[y * w + x] = !changed;
        }
    }
    let mut mask = vec![true; w * h];
    for y in 0..h {
        for x in 0..w {
            if rig[y * w + x] {
                for yy in y.saturating_sub(1)..(y + 2).min(h) {
                    for xx in x.saturating_sub(1)..(x + 2).min(w) {
                        mask[yy * w + xx] = false;
                    }
                }
            }
        }
    }
    mask
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The score as first written: every pixel, `round`, a bilinear sample; the fast path must
    /// return the same bits.
    fn score_naive(l: &Level, s: &ImageShift) -> Option<f64> {
        let (w, h) = (l.reference.width, l.reference.height);
        let (cx, cy) = ((w as f32 - 1.0) / 2.0, (h as f32 - 1.0) / 2.0);
        let (sin, cos) = (s.theta as f32).sin_cos();
        let (u, v) = ((s.u / l.scale) as f32, (s.v / l.scale) as f32);
        let sample = |x: f32, y: f32| -> Option<[f32; 3]> {
            if x < 0.0 || y < 0.0 {
                return None;
            }
            let (x0, y0) = (x as usize, y as usize);
            if x0 + 1 >= w || y0 + 1 >= h {
                return None;
            }
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            let c = &l.current;
            let (a, b, cc, d) = (
                c.px(x0, y0),
                c.px(x0 + 1, y0),
                c.px(x0, y0 + 1),
                c.px(x0 + 1, y0 + 1),
            );
            Some(std::array::from_fn(|k| {
                let top = a[k] + (b[k] - a[k]) * fx;
                let bottom = cc[k] + (d[k] - cc[k]) * fx;
                top + (bottom - top) * fy
            }))
        };
        let (mut n, mut sw) = (0usize, 0f64);
        let (mut sa, mut sb) = ([0f64; 3], [0f64; 3]);
        let (mut saa, mut sbb, mut sab) = (0f64, 0f64, 0f64);
        for y in 0..h {
            for x in 0..w {
                let wt = f64::from(l.weights[y * w + x]);
                if wt <= 0.0 {
                    continue;
                }
                let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                let tx = cos * dx - sin * dy + cx + u;
                let ty = sin * dx + cos * dy + cy + v;
                let (ix, iy) = (tx.round(), ty.round());
                if ix < 0.0 || iy < 0.0 || ix as usize >= w || iy as usize >= h {
                    continue;
                }
                if !l.mask[iy as usize * w + ix as usize] {
                    continue;
                }
                let Some(b) = sample(tx, ty) else { continue };
                let a = l.reference.px(x, y);
                n += 1;
                sw += wt;
                for k in 0..3 {
                    let (a, b) = (f64::from(a[k]), f64::from(b[k]));
                    sa[k] += wt * a;
                    sb[k] += wt * b;
                    saa += wt * a * a;
                    sbb += wt * b * b;
                    sab += wt * a * b;
                }
            }
        }
        let used = l.weights.iter().filter(|&&m| m > 0.0).count();
        if n < 16 || (n as f64) < 0.3 * used as f64 {
            return None;
        }
        let (mut va, mut vb, mut cov) = (saa, sbb, sab);
        for k in 0..3 {
            va -= sa[k] * sa[k] / sw;
            vb -= sb[k] * sb[k] / sw;
            cov -= sa[k] * sb[k] / sw;
        }
        if va <= 1e-9 || vb <= 1e-9 {
            return None;
        }
        Some(cov / (va * vb).sqrt())
    }

    fn noise(w: usize, h: usize, rng: &mut impl Rng) -> ServoImage {
        ServoImage {
            width: w,
            height: h,
            rgb: (0..w * h * 3).map(|_| rng.random_range(0.0..1.0)).collect(),
        }
    }

    #[test]
    fn the_fast_score_returns_the_naive_scores_bits() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for (w, h) in [(32, 32), (48, 40)] {
            let (a, b) = (noise(w, h, &mut rng), noise(w, h, &mut rng));
            let mask: Vec<bool> = (0..w * h).map(|_| rng.random_bool(0.9)).collect();
            let weights = reference_weights(&a, &mask, &RegisterConfig::default());
            let l = Level::new(a, b, mask, weights, 2.0);
            for _ in 0..300 {
                let s = ImageShift {
                    u: rng.random_range(-20.0..20.0),
                    v: rng.random_range(-20.0..20.0),
                    theta: rng.random_range(-0.3..0.3),
                };
                let (fast, naive) = (score_at(&l, &s), score_naive(&l, &s));
                assert_eq!(fast.map(f64::to_bits), naive.map(f64::to_bits), "{s:?}");
            }
        }
    }

    #[test]
    fn round_non_negative_is_round() {
        for t in [
            0.0f32, 0.49999997, 0.5, 1.5, 2.4999998, 2.5, 63.5, 127.49999,
        ] {
            assert_eq!(round_non_negative(t), t.round() as usize, "{t}");
        }
    }
}
