//! Sample mean and unbiased variance, as numpy computes them (two passes).

/// Arithmetic mean; the caller guarantees a non-empty slice.
pub(crate) fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample variance with divisor n − 1 (`numpy.var(x, ddof=1)`): the mean
/// first, then the squared deviations, so a constant sample gives exactly 0
/// whenever its mean is exact.
pub(crate) fn sample_variance(x: &[f64], mean: f64) -> f64 {
    x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (x.len() - 1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_moments() {
        let x = [1.0, 2.0, 4.0];
        let m = mean(&x);
        assert_eq!(m, 7.0 / 3.0);
        // deviations −4/3, −1/3, 5/3 → squares sum 42/9 → / 2 = 7/3
        assert!((sample_variance(&x, m) - 7.0 / 3.0).abs() < 1e-15);
        assert_eq!(sample_variance(&[8.0; 6], 8.0), 0.0);
    }
}
