//! The patch-similarity statistics of MILES' environment-disturbance check (MILES
//! Algorithm 5): per-patch cosine similarity of two feature maps, and the rule on them.

use serde::{Deserialize, Serialize};

use super::VisionError;

/// Normalises each `dim`-long patch vector to unit length in place, so a cosine is a dot product.
pub fn normalise_patches(features: &mut [f32], dim: usize) {
    for patch in features.chunks_mut(dim) {
        let norm = patch.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        for v in patch {
            *v /= norm;
        }
    }
}

/// Per-patch cosine similarities between corresponding patches of two unit-normalised feature
/// maps, summarised.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PatchSimilarity {
    /// Mean over patches: the MILES similarity `sim`.
    pub mean: f64,
    pub min: f64,
    /// 5th percentile over patches.
    pub p05: f64,
    /// Fraction of patches whose similarity is below the threshold.
    pub fraction_below: f64,
    pub threshold: f64,
    pub patches: usize,
}

/// Compares patch i of the reference with patch i of the live image (both unit-normalised).
pub fn patch_similarity(
    reference: &[f32],
    live: &[f32],
    dim: usize,
    threshold: f64,
) -> Result<PatchSimilarity, VisionError> {
    if reference.len() != live.len() || reference.is_empty() || !reference.len().is_multiple_of(dim)
    {
        return Err(VisionError::Mismatch {
            reference: reference.len(),
            live: live.len(),
        });
    }
    let mut sims: Vec<f64> = reference
        .chunks(dim)
        .zip(live.chunks(dim))
        .map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x * y) as f64).sum::<f64>())
        .collect();
    let patches = sims.len();
    let mean = sims.iter().sum::<f64>() / patches as f64;
    let below = sims.iter().filter(|s| **s < threshold).count();
    sims.sort_by(f64::total_cmp);
    let p05 = sims[((patches - 1) as f64 * 0.05).round() as usize];
    Ok(PatchSimilarity {
        mean,
        min: sims[0],
        p05,
        fraction_below: below as f64 / patches as f64,
        threshold,
        patches,
    })
}

impl PatchSimilarity {
    /// MILES' rule (MILES Algorithm 5): the scene is disturbed when the mean patch similarity
    /// is below θ.
    pub fn disturbed(&self) -> bool {
        self.mean < self.threshold
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn similarity_statistics() {
        let dim = 2;
        let mut a = vec![1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0];
        let mut b = vec![1.0, 0.0, 1.0, 0.0, 1.0, 1.0, -1.0, 0.0];
        normalise_patches(&mut a, dim);
        normalise_patches(&mut b, dim);
        let s = patch_similarity(&a, &b, dim, 0.94).unwrap();
        assert_eq!(s.patches, 4);
        // Patch sims: 1, 0, 1, -1.
        assert!((s.mean - 0.25).abs() < 1e-6);
        assert!((s.min + 1.0).abs() < 1e-6);
        assert!((s.fraction_below - 0.5).abs() < 1e-12);
        assert!(s.disturbed());
        let same = patch_similarity(&a, &a, dim, 0.94).unwrap();
        assert!((same.mean - 1.0).abs() < 1e-6 && !same.disturbed());
        assert!(patch_similarity(&a, &b[..6], dim, 0.94).is_err());
    }
}
