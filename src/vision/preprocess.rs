//! ViT input preprocessing: resize the shorter side, centre-crop, normalise per channel.

use serde::{Deserialize, Serialize};

use super::VisionError;

/// How a model wants its input: resize the shorter side to `resize`, centre-crop `size`²,
/// normalise each channel with ImageNet-style mean and std. Declared in the model manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    pub size: u32,
    pub resize: u32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// RGB8 (row-major) → normalised CHW f32 of `size`², bilinear resampling.
pub fn preprocess_rgb8(
    width: u32,
    height: u32,
    rgb: &[u8],
    p: &Preprocess,
) -> Result<Vec<f32>, VisionError> {
    if width == 0 || height == 0 {
        return Err(VisionError::Empty { width, height });
    }
    let expected = (width * height * 3) as usize;
    if rgb.len() != expected {
        return Err(VisionError::BadBuffer {
            width,
            height,
            expected,
            got: rgb.len(),
        });
    }
    // Scale so the shorter side becomes `resize`, then crop the centre `size`² window.
    let scale = p.resize as f32 / width.min(height) as f32;
    let (sw, sh) = (width as f32 * scale, height as f32 * scale);
    let (ox, oy) = ((sw - p.size as f32) / 2.0, (sh - p.size as f32) / 2.0);
    let size = p.size as usize;
    let n = size * size;
    let mut out = vec![0f32; 3 * n];
    let (w, h) = (width as usize, height as usize);
    // The columns' taps are the same on every row: computed once.
    let columns: Vec<Tap> = (0..size).map(|x| Tap::at(x, ox, scale, w)).collect();
    // `(v / 255 − mean) / std` as one multiply and one add a value: no division in the loop.
    let gain: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * p.std[c]));
    let offset: [f32; 3] = std::array::from_fn(|c| -p.mean[c] / p.std[c]);
    // Bilinear is separable: each output row blends its two source rows first (over whole
    // rows, which vectorises), then reads two taps per column from the blend.
    // Only the source columns the taps read (the crop's, not a wide frame's whole row).
    let first = columns.first().map_or(0, |t| t.i0);
    let last = columns.last().map_or(0, |t| t.i1);
    let span = (first * 3)..((last + 1) * 3);
    let mut blend = vec![0f32; span.len()];
    for y in 0..size {
        let row = Tap::at(y, oy, scale, h);
        let (r0, r1) = (
            &rgb[row.i0 * w * 3..][span.clone()],
            &rgb[row.i1 * w * 3..][span.clone()],
        );
        for ((v, &a), &b) in blend.iter_mut().zip(r0).zip(r1) {
            *v = a as f32 * (1.0 - row.f) + b as f32 * row.f;
        }
        // One channel's plane at a time: each output row is written in order.
        for (c, plane) in out.chunks_exact_mut(n).enumerate() {
            let dst = &mut plane[y * size..][..size];
            for (d, col) in dst.iter_mut().zip(&columns) {
                let (a, b) = ((col.i0 - first) * 3 + c, (col.i1 - first) * 3 + c);
                let v = blend[a] * (1.0 - col.f) + blend[b] * col.f;
                *d = v * gain[c] + offset[c];
            }
        }
    }
    Ok(out)
}

/// One output coordinate's two source taps and the weight of the second.
struct Tap {
    i0: usize,
    i1: usize,
    f: f32,
}

impl Tap {
    /// Output pixel `i`'s centre mapped back into a source side of `len` pixels (offset `o`
    /// after scaling by `scale`), clamped to the edge.
    fn at(i: usize, o: f32, scale: f32, len: usize) -> Self {
        let s = ((i as f32 + 0.5 + o) / scale - 0.5).clamp(0.0, (len - 1) as f32);
        let i0 = s.floor() as usize;
        Tap {
            i0,
            i1: (i0 + 1).min(len - 1),
            f: s.fract(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imagenet(size: u32) -> Preprocess {
        Preprocess {
            size,
            resize: size,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }

    #[test]
    fn preprocessing_a_flat_image_gives_its_normalised_value() {
        let rgb = vec![128u8; 64 * 64 * 3];
        let out = preprocess_rgb8(64, 64, &rgb, &imagenet(224)).unwrap();
        assert_eq!(out.len(), 3 * 224 * 224);
        let expected_r = (128.0 / 255.0 - 0.485) / 0.229;
        assert!((out[0] - expected_r).abs() < 1e-5);
        let expected_b = (128.0 / 255.0 - 0.406) / 0.225;
        assert!((out[2 * 224 * 224 + 1000] - expected_b).abs() < 1e-5);
    }

    #[test]
    fn identity_resize_keeps_pixels() {
        let mut rgb = vec![0u8; 4 * 4 * 3];
        rgb[(2 * 4 + 1) * 3] = 255; // red pixel at (1, 2)
        let p = Preprocess {
            size: 4,
            resize: 4,
            mean: [0.0; 3],
            std: [1.0; 3],
        };
        let out = preprocess_rgb8(4, 4, &rgb, &p).unwrap();
        assert!((out[2 * 4 + 1] - 1.0).abs() < 1e-6);
        assert!(out[2 * 4 + 2].abs() < 1e-6);
    }

    #[test]
    fn centre_crop_of_a_wide_image() {
        // 8x4, left half black, right half white: the centre 4x4 crop straddles the edge.
        let mut rgb = vec![0u8; 8 * 4 * 3];
        for y in 0..4 {
            for x in 4..8 {
                for c in 0..3 {
                    rgb[(y * 8 + x) * 3 + c] = 255;
                }
            }
        }
        let p = Preprocess {
            size: 4,
            resize: 4,
            mean: [0.0; 3],
            std: [1.0; 3],
        };
        let out = preprocess_rgb8(8, 4, &rgb, &p).unwrap();
        assert!(out[0] < 0.01 && out[3] > 0.99, "{:?}", &out[..4]);
    }

    /// The per-pixel formula the loop hoists: every value within 1e-5 (the loop blends rows
    /// before columns and folds the normalisation into one multiply and one add, which round
    /// differently).
    #[test]
    fn resampling_equals_the_per_pixel_formula() {
        let (w, h) = (37usize, 23usize);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7919 % 251) as u8).collect();
        let p = Preprocess {
            size: 16,
            resize: 19,
            ..imagenet(16)
        };
        let out = preprocess_rgb8(w as u32, h as u32, &rgb, &p).unwrap();
        let scale = p.resize as f32 / h as f32;
        let (ox, oy) = (
            (w as f32 * scale - 16.0) / 2.0,
            (h as f32 * scale - 16.0) / 2.0,
        );
        let n = 16 * 16;
        for y in 0..16 {
            let sy = ((y as f32 + 0.5 + oy) / scale - 0.5).clamp(0.0, (h - 1) as f32);
            let (y0, fy) = (sy.floor() as usize, sy.fract());
            let y1 = (y0 + 1).min(h - 1);
            for x in 0..16 {
                let sx = ((x as f32 + 0.5 + ox) / scale - 0.5).clamp(0.0, (w - 1) as f32);
                let (x0, fx) = (sx.floor() as usize, sx.fract());
                let x1 = (x0 + 1).min(w - 1);
                for c in 0..3 {
                    let at = |xx: usize, yy: usize| rgb[(yy * w + xx) * 3 + c] as f32;
                    let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
                    let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
                    let v = (top * (1.0 - fy) + bottom * fy) / 255.0;
                    let expected = (v - p.mean[c]) / p.std[c];
                    let got = out[c * n + y * 16 + x];
                    assert!(
                        (got - expected).abs() <= 1e-5,
                        "({x}, {y}, {c}): {got} against {expected}"
                    );
                }
            }
        }
    }

    #[test]
    fn bad_buffers_are_errors() {
        assert!(preprocess_rgb8(4, 4, &[0; 10], &imagenet(224)).is_err());
        assert!(preprocess_rgb8(0, 4, &[], &imagenet(224)).is_err());
    }
}
