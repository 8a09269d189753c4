//! Welch's unequal-variance t-test (SPEC §9), as
//! `scipy.stats.ttest_ind(a, b, equal_var=False)`, two-sided.
//!
//! scipy returns NaN or infinities in degenerate cases; here each case is a
//! named [`WelchOutcome`] variant, so a report never has to print NaN.

use statrs::distribution::{ContinuousCDF, StudentsT};

use crate::error::{Error, check_finite, check_len};
use crate::moments::{mean, sample_variance};

/// The test's summary statistics and its outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WelchTest {
    /// x̄_a.
    pub mean_a: f64,
    /// x̄_b.
    pub mean_b: f64,
    /// x̄_a − x̄_b.
    pub mean_diff: f64,
    /// s_a², unbiased (divisor n_a − 1).
    pub var_a: f64,
    /// s_b², unbiased (divisor n_b − 1).
    pub var_b: f64,
    /// t, ν and p, or why they are degenerate.
    pub outcome: WelchOutcome,
}

/// What the test concluded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WelchOutcome {
    /// The ordinary case, including one zero variance (then ν = n − 1 of the other sample).
    Finite {
        /// t = (x̄_a − x̄_b) / √(s_a²/n_a + s_b²/n_b).
        t: f64,
        /// ν, the Welch–Satterthwaite degrees of freedom.
        dof: f64,
        /// Two-sided p-value, 2·P(T_ν > |t|).
        p_value: f64,
    },
    /// Both variances are 0 and the means differ. scipy gives t = ±inf and
    /// p = 0 (with a placeholder ν = 1): the samples are perfectly separated.
    Separated {
        /// Whether x̄_a > x̄_b (scipy's t = +inf).
        a_greater: bool,
    },
    /// Both samples are constant with equal means. scipy gives t = p = NaN:
    /// there is no evidence either way and nothing to test.
    IdenticalConstants,
}

impl WelchTest {
    /// The two-sided p-value, if the test defines one (scipy's p = 0 for
    /// [`WelchOutcome::Separated`]; `None` where scipy gives NaN).
    pub fn p_value(&self) -> Option<f64> {
        match self.outcome {
            WelchOutcome::Finite { p_value, .. } => Some(p_value),
            WelchOutcome::Separated { .. } => Some(0.0),
            WelchOutcome::IdenticalConstants => None,
        }
    }
}

/// Welch's t-test of `a` against `b`, two-sided.
///
/// ```text
/// t = (x̄_a − x̄_b) / √(s_a²/n_a + s_b²/n_b)
/// ν = (s_a²/n_a + s_b²/n_b)² / [ (s_a²/n_a)²/(n_a − 1) + (s_b²/n_b)²/(n_b − 1) ]
/// p = 2·sf_t(|t|; ν)
/// ```
/// The survival function comes straight from the regularised incomplete beta
/// function (statrs), so small p-values keep their relative precision.
/// Each sample needs at least 2 finite values (scipy returns NaN below that).
pub fn welch_t_test(a: &[f64], b: &[f64]) -> Result<WelchTest, Error> {
    check_len("a", a.len(), 2)?;
    check_len("b", b.len(), 2)?;
    check_finite("a", a)?;
    check_finite("b", b)?;
    let (n_a, n_b) = (a.len() as f64, b.len() as f64);
    let (mean_a, mean_b) = (mean(a), mean(b));
    let (var_a, var_b) = (sample_variance(a, mean_a), sample_variance(b, mean_b));
    let mean_diff = mean_a - mean_b;
    // Finite inputs can still overflow the sums (values near f64::MAX).
    check_finite(
        "moments [mean_a, mean_b, var_a, var_b, mean_diff]",
        &[mean_a, mean_b, var_a, var_b, mean_diff],
    )?;

    // scipy `_unequal_var_ttest_denom`.
    let vn_a = var_a / n_a;
    let vn_b = var_b / n_b;
    let t = mean_diff / (vn_a + vn_b).sqrt();
    let outcome = if vn_a + vn_b == 0.0 {
        if mean_diff == 0.0 {
            WelchOutcome::IdenticalConstants
        } else {
            WelchOutcome::Separated {
                a_greater: mean_diff > 0.0,
            }
        }
    } else if t.is_infinite() {
        // d / √(…) overflowed: as separated as a sample can be, p = 0.
        WelchOutcome::Separated {
            a_greater: mean_diff > 0.0,
        }
    } else {
        let dof = welch_satterthwaite_dof(vn_a, vn_b, n_a, n_b);
        WelchOutcome::Finite {
            t,
            dof,
            p_value: two_sided_p(t, dof),
        }
    };
    Ok(WelchTest {
        mean_a,
        mean_b,
        mean_diff,
        var_a,
        var_b,
        outcome,
    })
}

/// ν = (v_a + v_b)² / (v_a²/(n_a − 1) + v_b²/(n_b − 1)), v = s²/n, not both 0.
///
/// ν does not change when v_a and v_b are scaled together, so it is computed
/// from their ratios to the larger one: the squares can then neither underflow
/// nor overflow (where scipy's 0/0 falls back to ν = 1). Within rounding this
/// is scipy's value; it lies in [min(n) − 1, n_a + n_b − 2].
fn welch_satterthwaite_dof(vn_a: f64, vn_b: f64, n_a: f64, n_b: f64) -> f64 {
    let scale = vn_a.max(vn_b);
    let (ra, rb) = (vn_a / scale, vn_b / scale);
    (ra + rb).powi(2) / (ra.powi(2) / (n_a - 1.0) + rb.powi(2) / (n_b - 1.0))
}

/// 2·P(T_ν > |t|) for a finite t and ν > 0.
fn two_sided_p(t: f64, dof: f64) -> f64 {
    let dist = StudentsT::new(0.0, 1.0, dof)
        .expect("ν > 0: it is a ratio of positive sums when some variance is non-zero");
    2.0 * dist.sf(t.abs())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ErrorKind;

    /// Hand-computed: a = [1, 2, 3], b = [2, 4, 6]: s_a² = 1, s_b² = 4,
    /// t = −2 / √(5/3), ν = (5/3)² / ((1/9)/2 + (16/9)/2) = 50/17.
    #[test]
    fn hand_computed_small_case() {
        let w = welch_t_test(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]).unwrap();
        assert_eq!((w.mean_a, w.mean_b, w.var_a, w.var_b), (2.0, 4.0, 1.0, 4.0));
        let WelchOutcome::Finite { t, dof, p_value } = w.outcome else {
            panic!("expected a finite outcome, got {:?}", w.outcome);
        };
        assert!((t + 2.0 / (5.0f64 / 3.0).sqrt()).abs() < 1e-14);
        assert!((dof - 50.0 / 17.0).abs() < 1e-13);
        // I_{ν/(ν+t²)}(ν/2, 1/2) by an independent Simpson quadrature (2·10⁵ panels).
        assert!((p_value - 0.22088084049409526).abs() < 1e-12, "{p_value}");
    }

    /// With ν = 1 the t distribution is Cauchy: p = 1 − (2/π)·atan(|t|).
    #[test]
    fn p_value_matches_the_cauchy_closed_form() {
        for t in [0.1, 1.0, 3.0, 50.0] {
            let exact = 1.0 - 2.0 / std::f64::consts::PI * f64::atan(t);
            let p = two_sided_p(t, 1.0);
            assert!(
                (p - exact).abs() <= 1e-13 * exact.max(1e-3),
                "t {t}: {p} vs {exact}"
            );
        }
    }

    /// Variances near 1e-300: the unscaled ν formula squares them to 0 and
    /// gets 0/0; the result must still be the scale-free 50/17.
    #[test]
    fn dof_survives_tiny_variances() {
        let k = 1e-150;
        let w = welch_t_test(&[k, 2.0 * k, 3.0 * k], &[2.0 * k, 4.0 * k, 6.0 * k]).unwrap();
        let WelchOutcome::Finite { t, dof, .. } = w.outcome else {
            panic!("{:?}", w.outcome)
        };
        assert!((dof - 50.0 / 17.0).abs() < 1e-13, "{dof}");
        assert!((t + 2.0 / (5.0f64 / 3.0).sqrt()).abs() < 1e-13, "{t}");
    }

    #[test]
    fn degenerate_cases_are_named() {
        let sep = welch_t_test(&[2.0, 2.0], &[1.0, 1.0, 1.0]).unwrap();
        assert_eq!(sep.outcome, WelchOutcome::Separated { a_greater: true });
        assert_eq!(sep.p_value(), Some(0.0));
        let same = welch_t_test(&[1.0, 1.0], &[1.0, 1.0, 1.0]).unwrap();
        assert_eq!(same.outcome, WelchOutcome::IdenticalConstants);
        assert_eq!(same.p_value(), None);
    }

    #[test]
    fn one_zero_variance_gives_the_other_samples_dof() {
        let w = welch_t_test(&[5.0; 4], &[1.0, 2.0, 4.0]).unwrap();
        let WelchOutcome::Finite { dof, .. } = w.outcome else {
            panic!("{:?}", w.outcome)
        };
        assert!((dof - 2.0).abs() < 1e-14);
    }

    #[test]
    fn bad_samples_are_errors() {
        let err = welch_t_test(&[1.0], &[1.0, 2.0]).unwrap_err();
        assert_eq!(
            err.kind(),
            &ErrorKind::TooFewValues {
                field: "a",
                n: 1,
                min: 2
            }
        );
        let err = welch_t_test(&[1.0, 2.0], &[1.0, f64::NAN]).unwrap_err();
        assert_eq!(err.to_string(), "b[1] = NaN is not finite");
        let err = welch_t_test(&[f64::MAX, f64::MAX], &[1.0, 2.0]).unwrap_err();
        assert!(
            matches!(err.kind(), ErrorKind::NonFinite { index: 0, .. }),
            "{err}"
        );
    }
}
