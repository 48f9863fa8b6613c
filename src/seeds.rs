//! The evaluation protocol's seed split (version 2; `docs/evaluation.md#seeds`): which scenes
//! a demonstration, a choice and a reported table may use. A seed names one scene of a task
//! (its objects' placement, the starting grasp, distractors, the start's perturbation).
//!
//! - Demonstration and collection scenes: below [`DEMO_END`] (the default demo is seed 0).
//! - Validation — every choice (thresholds, defaults, benchmarks, examples, tests, debugging):
//!   [`VALIDATION`]. Evaluations default to its first seeds.
//! - Calibration of the disturbance check: [`CALIBRATION`] (validation use, separate scenes).
//! - Test: one fresh block of [`TEST_BLOCK_LEN`] seeds per reported table, from [`TEST_START`],
//!   run once after the choices are frozen. A block looked at while changing anything is spent.
//!   The blocks spent so far are listed in `docs/results.md`; protocol version 1's
//!   test seeds (10000–10999, 30000–30999) were tuned on and count as validation now.

use std::ops::Range;

pub const DEMO_END: u64 = 10_000;
pub const VALIDATION: Range<u64> = 11_000..20_000;
pub const CALIBRATION: Range<u64> = 20_000..30_000;
pub const TEST_START: u64 = 40_000;
pub const TEST_BLOCK_LEN: u64 = 1_000;
const _: () = assert!(DEMO_END <= VALIDATION.start && VALIDATION.end <= CALIBRATION.start);
const _: () = assert!(CALIBRATION.end <= TEST_START);

/// The first `n` validation seeds.
pub fn validation(n: u64) -> Vec<u64> {
    (VALIDATION.start..VALIDATION.start + n.min(VALIDATION.end - VALIDATION.start)).collect()
}

/// The first `n` seeds of test block `k` (block 0 = 40000–40999, block 1 = 41000–…); `None`
/// when `n` is more than a block holds.
pub fn test_block(k: u64, n: u64) -> Option<Vec<u64>> {
    let start = TEST_START.checked_add(k.checked_mul(TEST_BLOCK_LEN)?)?;
    (n <= TEST_BLOCK_LEN).then(|| (start..start + n).collect())
}

/// Whether `seed` belongs to a test block.
pub fn is_test(seed: u64) -> bool {
    seed >= TEST_START
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_splits_do_not_overlap() {
        let v = validation(50);
        assert_eq!((v[0], v[49]), (11_000, 11_049));
        assert!(v.iter().all(|s| !is_test(*s) && *s >= DEMO_END));
        let t = test_block(1, 50).unwrap();
        assert_eq!((t[0], t[49]), (41_000, 41_049));
        assert!(t.iter().all(|s| is_test(*s)));
        assert!(test_block(0, 1001).is_none());
    }
}
