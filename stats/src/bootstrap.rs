//! Bootstrap confidence interval of μ_a − μ_b (SPEC §9, "BCI").
//!
//! Each resample draws n_a indices into `a` and, independently, n_b indices
//! into `b`, uniformly with replacement; the statistic is
//! mean(resampled a) − mean(resampled b). The interval comes from the
//! percentiles of those values (numpy's linear interpolation).

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::error::{Error, ErrorKind, check_finite, check_len};
use crate::moments::mean;

/// The resample count Colas et al.'s script and SPEC §9 use.
pub const DEFAULT_N_RESAMPLES: usize = 10_000;

/// Which interval to read off the bootstrap distribution d_b.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CiMethod {
    /// [q_lo(d_b), q_hi(d_b)]: the percentile interval.
    Percentile,
    /// [2d − q_hi(d_b), 2d − q_lo(d_b)], d = x̄_a − x̄_b: the pivotal ("basic")
    /// interval of `bootstrapped.bootstrap_ab`, SPEC §9's default (unconfirmed).
    Pivotal,
}

/// How to run the bootstrap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BootstrapConfig {
    /// Number of resamples (≥ 2).
    pub n_resamples: usize,
    /// Coverage of the interval, in (0, 1): 0.95 gives the 2.5th and 97.5th percentiles.
    pub confidence_level: f64,
    /// Seed of the PCG64 stream that draws the indices.
    pub seed: u64,
    /// Percentile or pivotal interval.
    pub method: CiMethod,
}

/// A bootstrap interval and the distribution it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BootstrapCi {
    /// Lower end of the interval.
    pub low: f64,
    /// Upper end of the interval.
    pub high: f64,
    /// d = x̄_a − x̄_b, the point estimate.
    pub mean_diff: f64,
    /// Standard deviation of the bootstrap distribution d_b.
    pub bootstrap_sd: f64,
}

impl BootstrapConfig {
    /// 10,000 resamples at 95 %, with the given method and seed.
    pub fn new(method: CiMethod, seed: u64) -> Self {
        Self {
            n_resamples: DEFAULT_N_RESAMPLES,
            confidence_level: 0.95,
            seed,
            method,
        }
    }

    fn validate(&self) -> Result<(), Error> {
        if self.n_resamples < 2 {
            return Err(ErrorKind::Parameter {
                field: "n_resamples",
                value: self.n_resamples as f64,
                rule: "needs at least 2 resamples",
            }
            .into());
        }
        let cl = self.confidence_level;
        if !(cl > 0.0 && cl < 1.0) {
            return Err(ErrorKind::Parameter {
                field: "confidence_level",
                value: cl,
                rule: "must lie strictly between 0 and 1",
            }
            .into());
        }
        Ok(())
    }
}

impl BootstrapCi {
    /// Whether 0 lies outside the interval: the difference is significant at
    /// the interval's level (SPEC §9).
    pub fn excludes_zero(&self) -> bool {
        self.low > 0.0 || self.high < 0.0
    }
}

/// Bootstrap CI of x̄_a − x̄_b, resampling each sample independently at its own size.
///
/// ```text
/// d_b = mean(a[ia_b]) − mean(b[ib_b]),   b = 1..n_resamples
/// percentile: [q_α/2(d_b), q_1−α/2(d_b)]      pivotal: [2d − q_1−α/2(d_b), 2d − q_α/2(d_b)]
/// ```
/// with α = 1 − confidence_level and numpy's linear percentile interpolation.
/// The result is a function of the inputs and `config.seed` only.
pub fn bootstrap_mean_diff_ci(
    a: &[f64],
    b: &[f64],
    config: &BootstrapConfig,
) -> Result<BootstrapCi, Error> {
    config.validate()?;
    check_len("a", a.len(), 1)?;
    check_len("b", b.len(), 1)?;
    check_finite("a", a)?;
    check_finite("b", b)?;

    let mut rng = Pcg64::seed_from_u64(config.seed);
    let mut resampled_mean = |x: &[f64]| {
        let sum: f64 = (0..x.len()).map(|_| x[rng.random_range(0..x.len())]).sum();
        sum / x.len() as f64
    };
    let mut diffs: Vec<f64> = (0..config.n_resamples)
        .map(|_| resampled_mean(a) - resampled_mean(b))
        .collect();
    diffs.sort_by(f64::total_cmp);

    let alpha = 1.0 - config.confidence_level;
    let q_lo = percentile_sorted(&diffs, alpha / 2.0);
    let q_hi = percentile_sorted(&diffs, 1.0 - alpha / 2.0);
    let mean_diff = mean(a) - mean(b);
    let (low, high) = match config.method {
        CiMethod::Percentile => (q_lo, q_hi),
        CiMethod::Pivotal => (2.0 * mean_diff - q_hi, 2.0 * mean_diff - q_lo),
    };
    let d_mean = mean(&diffs);
    let bootstrap_sd =
        (diffs.iter().map(|d| (d - d_mean).powi(2)).sum::<f64>() / (diffs.len() - 1) as f64).sqrt();
    Ok(BootstrapCi {
        low,
        high,
        mean_diff,
        bootstrap_sd,
    })
}

/// numpy's default ("linear") percentile of sorted values, at level `q` in [0, 1]:
/// position h = q·(n − 1), interpolated between its neighbours.
fn percentile_sorted(sorted: &[f64], q: f64) -> f64 {
    let h = q * (sorted.len() - 1) as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let frac = h - lo as f64;
    sorted[lo] + frac * (sorted[hi] - sorted[lo])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_percentile_matches_numpy() {
        let x = [1.0, 2.0, 4.0, 8.0];
        // numpy.percentile([1,2,4,8], [0, 25, 50, 90, 100]) = [1, 1.75, 3, 6.8, 8]
        let got: Vec<f64> = [0.0, 0.25, 0.5, 0.9, 1.0]
            .iter()
            .map(|&q| percentile_sorted(&x, q))
            .collect();
        let want = [1.0, 1.75, 3.0, 6.8, 8.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{got:?}");
        }
    }

    #[test]
    fn same_seed_same_interval_and_pivotal_reflects_percentile() {
        let a = [3.0, 4.5, 5.0, 6.5];
        let b = [1.0, 2.0, 2.5];
        let pct =
            bootstrap_mean_diff_ci(&a, &b, &BootstrapConfig::new(CiMethod::Percentile, 7)).unwrap();
        let again =
            bootstrap_mean_diff_ci(&a, &b, &BootstrapConfig::new(CiMethod::Percentile, 7)).unwrap();
        assert_eq!(pct, again);
        let piv =
            bootstrap_mean_diff_ci(&a, &b, &BootstrapConfig::new(CiMethod::Pivotal, 7)).unwrap();
        let d = pct.mean_diff;
        assert_eq!(d, 4.75 - 11.0 / 6.0);
        assert_eq!((piv.low, piv.high), (2.0 * d - pct.high, 2.0 * d - pct.low));
        assert!(pct.excludes_zero());
        let other =
            bootstrap_mean_diff_ci(&a, &b, &BootstrapConfig::new(CiMethod::Percentile, 8)).unwrap();
        assert_ne!(pct, other);
    }

    /// Constant samples have a one-point bootstrap distribution.
    #[test]
    fn constant_samples_give_a_point_interval() {
        let ci = bootstrap_mean_diff_ci(
            &[2.0; 3],
            &[0.5; 4],
            &BootstrapConfig::new(CiMethod::Percentile, 1),
        )
        .unwrap();
        assert_eq!((ci.low, ci.high, ci.bootstrap_sd), (1.5, 1.5, 0.0));
    }

    #[test]
    fn bad_config_is_an_error() {
        let mut config = BootstrapConfig::new(CiMethod::Percentile, 1);
        config.confidence_level = 1.0;
        let err = bootstrap_mean_diff_ci(&[1.0], &[2.0], &config).unwrap_err();
        assert!(matches!(
            err.kind(),
            ErrorKind::Parameter {
                field: "confidence_level",
                ..
            }
        ));
        let err = bootstrap_mean_diff_ci(&[], &[2.0], &BootstrapConfig::new(CiMethod::Pivotal, 1))
            .unwrap_err();
        assert_eq!(err.to_string(), "a has 0 value(s), needs at least 1");
    }
}
