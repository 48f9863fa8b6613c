//! From stored episodes to training tensors: the same preprocessing the perception service
//! applies at deployment (resize, centre crop, normalise), statistics for the manifest
//! (wrench standardisation, action min/max), fixed-length windows for the LSTM, and image
//! augmentation (MILES B.7: brightness, contrast, noise, random crops; and, for the keypoint
//! network, blobs of random colour pasted on — unseen objects to look past).

use miles::action::ActionScaling;
use miles::dataset::{Episode, Stats};
use miles::vision::{Preprocess, preprocess_rgb8};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::TrainError;

/// ImageNet statistics: what ResNet-18 expects, and fine for the compact net.
pub const IMAGE_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGE_STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct AugmentConfig {
    pub enabled: bool,
    /// Additive brightness, ± this fraction of full scale.
    pub brightness: f32,
    /// Contrast factor in [1 − c, 1 + c].
    pub contrast: f32,
    /// Gaussian pixel noise σ, fraction of full scale.
    pub noise: f32,
    /// Random translation of the crop window, ± pixels.
    pub crop_px: usize,
    /// Up to this many blobs of a random colour pasted on the input (0 = off): unseen objects
    /// the network learns to look past when the reconstruction target stays clean (a denoising
    /// autoencoder). Off for MILES' policy; the keypoint trainer turns it on.
    pub patches: usize,
    /// Chance that an image gets any blobs at all.
    pub patch_probability: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            brightness: 0.1,
            contrast: 0.15,
            noise: 0.02,
            crop_px: 3,
            patches: 0,
            patch_probability: 0.5,
        }
    }
}

/// Scaling constants the trained model is paired with (they go into the manifest).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Normalisation {
    pub wrench_mean: [f32; 6],
    pub wrench_std: [f32; 6],
    pub action: ActionScaling,
}

impl Normalisation {
    pub fn from_episodes(episodes: &[Episode]) -> Self {
        let frames = || episodes.iter().flat_map(|e| e.frames.iter());
        let w = Stats::of(frames().map(|f| f.wrench));
        let a = Stats::of(frames().map(|f| f.action));
        // A component that never varied (no torque about z, say) still needs a scale; the
        // floors are below what the sensor resolves and below the controller's precision.
        let wrench_std = std::array::from_fn(|i| w.std[i].max(0.05));
        let mut min = [0f64; 7];
        let mut max = [0f64; 7];
        for i in 0..6 {
            let (lo, hi) = (a.min[i] as f64, a.max[i] as f64);
            let pad = ((hi - lo) * 0.05).max(1e-4);
            min[i] = lo - pad;
            max[i] = hi + pad;
        }
        // Gripper: 0 open, 1 closed, always.
        min[6] = 0.0;
        max[6] = 1.0;
        Self {
            wrench_mean: std::array::from_fn(|i| w.mean[i]),
            wrench_std,
            action: ActionScaling { min, max },
        }
    }
}

/// One episode, preprocessed: images at the policy's size (normalised CHW), standardised
/// wrenches, normalised actions, labels.
pub struct PreparedEpisode {
    pub images: Vec<f32>,
    pub wrench: Vec<f32>,
    pub action: Vec<f32>,
    pub stage: Vec<u32>,
    pub reached: Vec<bool>,
    pub len: usize,
}

pub fn preprocess(size: u32) -> Preprocess {
    Preprocess {
        size,
        resize: size,
        mean: IMAGE_MEAN,
        std: IMAGE_STD,
    }
}

pub fn prepare(
    episodes: &[Episode],
    norm: &Normalisation,
    size: u32,
) -> Result<Vec<PreparedEpisode>, TrainError> {
    let p = preprocess(size);
    episodes
        .iter()
        .filter(|e| !e.frames.is_empty())
        .map(|e| {
            let mut out = PreparedEpisode {
                images: Vec::with_capacity(e.frames.len() * 3 * (size * size) as usize),
                wrench: Vec::with_capacity(e.frames.len() * 6),
                action: Vec::with_capacity(e.frames.len() * 7),
                stage: Vec::new(),
                reached: Vec::new(),
                len: e.frames.len(),
            };
            for f in &e.frames {
                let img = preprocess_rgb8(e.width, e.height, &f.rgb, &p)
                    .map_err(|err| TrainError::BadInput(format!("episode {}: {err}", e.index)))?;
                out.images.extend(img);
                for i in 0..6 {
                    out.wrench
                        .push((f.wrench[i] - norm.wrench_mean[i]) / norm.wrench_std[i]);
                }
                let a = norm
                    .action
                    .normalise(&std::array::from_fn(|i| f.action[i] as f64));
                out.action.extend(a.iter().map(|v| *v as f32));
                out.stage.push(f.stage);
                out.reached.push(f.reached);
            }
            Ok(out)
        })
        .collect()
}

/// A batch of windows, flattened row-major: images [b, t, 3, s, s], wrench [b, t, 6],
/// actions [b, t, 7], mask [b, t] (0 where a short episode was padded).
#[derive(Clone)]
pub struct Batch {
    pub b: usize,
    pub t: usize,
    pub images: Vec<f32>,
    pub wrench: Vec<f32>,
    pub action: Vec<f32>,
    pub mask: Vec<f32>,
}

impl Batch {
    /// Uniform noise of the right shapes (benchmarks, export tests).
    pub fn random(b: usize, t: usize, size: usize, seed: u64) -> Self {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
        let n = b * t;
        Self {
            b,
            t,
            images: (0..n * 3 * size * size)
                .map(|_| rng.random_range(-2.0..2.0))
                .collect(),
            wrench: (0..n * 6).map(|_| rng.random_range(-1.0..1.0)).collect(),
            action: (0..n * 7).map(|_| rng.random_range(-1.0..1.0)).collect(),
            mask: vec![1.0; n],
        }
    }
}

/// Draws `b` windows of `t` frames, episodes weighted by length; a window runs off the end of a
/// short episode by repeating its last frame with mask 0.
pub fn sample_batch(
    eps: &[&PreparedEpisode],
    b: usize,
    t: usize,
    size: usize,
    aug: &AugmentConfig,
    rng: &mut impl Rng,
) -> Batch {
    let total: usize = eps.iter().map(|e| e.len).sum();
    let px = 3 * size * size;
    let mut batch = Batch {
        b,
        t,
        images: Vec::with_capacity(b * t * px),
        wrench: Vec::with_capacity(b * t * 6),
        action: Vec::with_capacity(b * t * 7),
        mask: Vec::with_capacity(b * t),
    };
    for _ in 0..b {
        let mut pick = rng.random_range(0..total);
        let e = eps
            .iter()
            .find(|e| {
                if pick < e.len {
                    true
                } else {
                    pick -= e.len;
                    false
                }
            })
            .expect("weighted pick");
        let start = if e.len > t {
            rng.random_range(0..=e.len - t)
        } else {
            0
        };
        for k in 0..t {
            let i = (start + k).min(e.len - 1);
            let img = &e.images[i * px..(i + 1) * px];
            if aug.enabled {
                batch.images.extend(augment(img, size, aug, rng));
            } else {
                batch.images.extend_from_slice(img);
            }
            batch.wrench.extend_from_slice(&e.wrench[i * 6..i * 6 + 6]);
            batch.action.extend_from_slice(&e.action[i * 7..i * 7 + 7]);
            batch.mask.push(if start + k < e.len { 1.0 } else { 0.0 });
        }
    }
    batch
}

/// Brightness, contrast, Gaussian noise and a shifted crop (edge-replicated), on one normalised
/// CHW image. Amounts are in fractions of full scale, converted per channel by its std.
pub fn augment(img: &[f32], size: usize, a: &AugmentConfig, rng: &mut impl Rng) -> Vec<f32> {
    let n = size * size;
    let bright = rng.random_range(-a.brightness..=a.brightness);
    let contrast = rng.random_range(1.0 - a.contrast..=1.0 + a.contrast);
    let c = a.crop_px as i64;
    let (dx, dy) = (rng.random_range(-c..=c), rng.random_range(-c..=c));
    let noise = Normal::new(0.0f32, a.noise.max(1e-9)).expect("finite σ");
    let mut out = vec![0f32; 3 * n];
    for ch in 0..3 {
        let std = IMAGE_STD[ch];
        // In normalised units the channel mean of a mid-grey image is (0.5 − mean) / std.
        let centre = (0.5 - IMAGE_MEAN[ch]) / std;
        for y in 0..size {
            let sy = (y as i64 + dy).clamp(0, size as i64 - 1) as usize;
            for x in 0..size {
                let sx = (x as i64 + dx).clamp(0, size as i64 - 1) as usize;
                let v = img[ch * n + sy * size + sx];
                let v = centre + (v - centre) * contrast + bright / std;
                out[ch * n + y * size + x] = v + noise.sample(rng) / std;
            }
        }
    }
    if a.patches > 0 && rng.random::<f32>() < a.patch_probability {
        for _ in 0..rng.random_range(1..=a.patches) {
            paste_blob(&mut out, size, rng);
        }
    }
    out
}

/// One opaque blob of a random saturated colour (an ellipse or a box, 1/16 to 1/4 of the
/// image across, shaded top to bottom like a lit object), on a normalised CHW image.
fn paste_blob(img: &mut [f32], size: usize, rng: &mut impl Rng) {
    let n = size * size;
    let s = size as f32;
    let (rx, ry) = (
        rng.random_range(s / 32.0..=s / 8.0),
        rng.random_range(s / 32.0..=s / 8.0),
    );
    let (cx, cy) = (rng.random_range(0.0..s), rng.random_range(0.0..s));
    let ellipse = rng.random::<bool>();
    let rgb = hsv(
        rng.random_range(0.0..1.0),
        rng.random_range(0.5..1.0),
        rng.random_range(0.3..1.0),
    );
    let (x0, x1) = (
        (cx - rx).max(0.0) as usize,
        ((cx + rx).ceil() as usize).min(size),
    );
    let (y0, y1) = (
        (cy - ry).max(0.0) as usize,
        ((cy + ry).ceil() as usize).min(size),
    );
    for y in y0..y1 {
        let v = (y as f32 + 0.5 - cy) / ry;
        let shade = 1.0 - 0.15 * v;
        for x in x0..x1 {
            let u = (x as f32 + 0.5 - cx) / rx;
            if (ellipse && u * u + v * v > 1.0) || u.abs() > 1.0 || v.abs() > 1.0 {
                continue;
            }
            for (ch, c) in rgb.iter().enumerate() {
                let lit = (c * shade).clamp(0.0, 1.0);
                img[ch * n + y * size + x] = (lit - IMAGE_MEAN[ch]) / IMAGE_STD[ch];
            }
        }
    }
}

/// HSV (all in [0, 1]) to RGB.
fn hsv(h: f32, s: f32, v: f32) -> [f32; 3] {
    let k = |n: f32| {
        let k = (n + h * 6.0) % 6.0;
        v - v * s * k.min(4.0 - k).clamp(0.0, 1.0)
    };
    [k(5.0), k(3.0), k(1.0)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use miles::dataset::{EpisodeKind, Frame};
    use rand::SeedableRng;

    fn episode(len: usize) -> Episode {
        Episode {
            index: 0,
            kind: EpisodeKind::Demo,
            task: "t".into(),
            waypoint: None,
            width: 16,
            height: 16,
            fps: 10.0,
            frames: (0..len)
                .map(|i| Frame {
                    rgb: vec![(i * 20) as u8; 16 * 16 * 3],
                    wrench: [i as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
                    ee_pose: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                    action: [0.01 * i as f32, 0.0, 0.0, 0.0, 0.0, 0.0, (i % 2) as f32],
                    stage: 0,
                    reached: false,
                })
                .collect(),
        }
    }

    #[test]
    fn normalisation_maps_actions_into_the_unit_box() {
        let eps = [episode(5)];
        let norm = Normalisation::from_episodes(&eps);
        let prepared = prepare(&eps, &norm, 8).unwrap();
        let a = &prepared[0].action;
        assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)), "{a:?}");
        // Gripper open → -1, closed → +1.
        assert_eq!(a[6], -1.0);
        assert_eq!(a[13], 1.0);
        // The constant components map to 0, their scale is padded, never zero.
        assert!(norm.action.max[1] > norm.action.min[1]);
        assert!(norm.wrench_std.iter().all(|s| *s > 0.0));
    }

    #[test]
    fn short_episodes_are_padded_and_masked() {
        let eps = [episode(3)];
        let norm = Normalisation::from_episodes(&eps);
        let prepared = prepare(&eps, &norm, 8).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let refs: Vec<&PreparedEpisode> = prepared.iter().collect();
        let b = sample_batch(&refs, 2, 5, 8, &AugmentConfig::default(), &mut rng);
        assert_eq!(
            b.mask,
            vec![1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0]
        );
        assert_eq!(b.images.len(), 2 * 5 * 3 * 64);
    }

    #[test]
    fn augmentation_changes_the_image_but_not_its_shape() {
        let img: Vec<f32> = (0..3 * 64).map(|i| (i % 7) as f32 * 0.1).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let out = augment(&img, 8, &AugmentConfig::default(), &mut rng);
        assert_eq!(out.len(), img.len());
        assert!(out.iter().zip(&img).any(|(a, b)| (a - b).abs() > 1e-3));
        let off = AugmentConfig {
            brightness: 0.0,
            contrast: 0.0,
            noise: 0.0,
            crop_px: 0,
            ..Default::default()
        };
        let same = augment(&img, 8, &off, &mut rng);
        assert!(same.iter().zip(&img).all(|(a, b)| (a - b).abs() < 1e-5));
    }

    #[test]
    fn blobs_cover_part_of_the_image_in_one_colour_each() {
        let size = 32;
        let n = size * size;
        let img = vec![0f32; 3 * n];
        let blobs = AugmentConfig {
            brightness: 0.0,
            contrast: 0.0,
            noise: 0.0,
            crop_px: 0,
            patches: 1,
            patch_probability: 1.0,
            ..Default::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..20 {
            let out = augment(&img, size, &blobs, &mut rng);
            let covered: Vec<usize> = (0..n)
                .filter(|&p| (0..3).any(|c| out[c * n + p].abs() > 1e-6))
                .collect();
            // At least a pixel, at most a quarter of the image across in each direction.
            assert!(
                !covered.is_empty() && covered.len() <= n / 16 + 2 * size,
                "{}",
                covered.len()
            );
            // Pixels outside the blob are untouched; inside, the colour is a valid one.
            for &p in &covered {
                for (c, (m, sd)) in IMAGE_MEAN.iter().zip(IMAGE_STD).enumerate() {
                    let rgb = out[c * n + p] * sd + m;
                    assert!((-1e-5..=1.0 + 1e-5).contains(&rgb), "{rgb}");
                }
            }
        }
        let never = AugmentConfig {
            patch_probability: 0.0,
            ..blobs
        };
        let out = augment(&img, size, &never, &mut rng);
        assert!(out.iter().all(|v| v.abs() < 1e-6));
    }
}
