//! Summary statistics the reports and benchmarks share.

/// The median of `v` (the mean of the two middle values for an even count); NaN when empty.
pub fn median(v: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = v.collect();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// The smallest and largest of `v`; (+∞, −∞) when empty.
pub fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    v.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    })
}

/// The lower and upper quartiles: the sorted values at the rounded linear index (NaN when
/// empty).
pub fn quartiles(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let mut s: Vec<f64> = v.collect();
    if s.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    s.sort_by(f64::total_cmp);
    let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize];
    (at(0.25), at(0.75))
}

#[cfg(test)]
mod tests {
    use super::{median, quartiles, range};

    #[test]
    fn the_quartiles_of_a_set() {
        assert_eq!(quartiles([5.0, 1.0, 4.0, 2.0, 3.0].into_iter()), (2.0, 4.0));
        assert_eq!(quartiles([7.0].into_iter()), (7.0, 7.0));
        assert!(quartiles(std::iter::empty()).0.is_nan());
    }

    #[test]
    fn the_range_of_a_set() {
        assert_eq!(range([3.0, 1.0, 2.0].into_iter()), (1.0, 3.0));
        assert_eq!(
            range(std::iter::empty()),
            (f64::INFINITY, f64::NEG_INFINITY)
        );
    }

    #[test]
    fn the_median_of_odd_even_and_empty_sets() {
        assert_eq!(median([3.0, 1.0, 2.0].into_iter()), 2.0);
        assert_eq!(median([4.0, 1.0, 3.0, 2.0].into_iter()), 2.5);
        assert!(median(std::iter::empty()).is_nan());
    }
}
