//! PPO value targets and GAE advantages (SPEC §3.2; mask-lrl
//! `PPOContinualLearnerAgent.iteration` with `use_gae = True`).
//!
//! The value target is the rollout-bootstrapped n-step return, not the GAE-λ
//! return (SPEC §11 #2); GAE is used only for the advantages, which are then
//! normalised over the whole rollout by [`normalize_advantages`].

use ndarray::{Array2, ArrayView2, NdFloat};

use crate::error::{Error, ErrorKind, check_non_empty, check_shape};

/// The epsilon mask-lrl adds to the advantages' std (outside the square root).
pub const MASK_LRL_ADVANTAGE_STD_EPS: f64 = 1e-6;

/// Value targets and raw advantages of one rollout, both `[T, N]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PpoTargets<F> {
    /// R_t, the n-step returns bootstrapped from V(s_T): the value targets.
    pub returns: Array2<F>,
    /// A_t, the GAE advantages before normalisation.
    pub advantages: Array2<F>,
}

/// The statistics [`normalize_advantages`] used, computed in f64.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdvantageStats {
    /// mean(A) over all T·N entries.
    pub mean: f64,
    /// std(A) with Bessel's correction (divisor T·N − 1), as `torch.Tensor.std`.
    pub std_unbiased: f64,
}

/// n-step returns and GAE advantages, working backwards from t = T − 1.
///
/// ```text
/// R_T = V(s_T)             R_t = r_t + γ·m_t·R_{t+1}
/// δ_t = r_t + γ·m_t·V(s_{t+1}) − V(s_t)
/// A_T = 0                  A_t = A_{t+1}·τ·γ·m_t + δ_t
/// ```
/// Shapes: `rewards` `[T, N]`; `masks` `[T, N]`, m_t = 1 − done_t (the
/// original calls it `terminals`), so a done at step t cuts both the return and
/// the advantage at t; `values` `[T + 1, N]`, whose last row is V(s_T), the
/// bootstrap ("pending value"). `gae_tau` is τ, the GAE λ.
pub fn returns_and_advantages<F: NdFloat>(
    rewards: ArrayView2<F>,
    masks: ArrayView2<F>,
    values: ArrayView2<F>,
    gamma: F,
    gae_tau: F,
) -> Result<PpoTargets<F>, Error> {
    let (t_len, n_envs) = rewards.dim();
    check_non_empty("rewards", rewards.shape())?;
    check_shape(
        "masks",
        masks.shape(),
        &[t_len, n_envs],
        "[T, N] from rewards",
    )?;
    check_shape(
        "values",
        values.shape(),
        &[t_len + 1, n_envs],
        "[T + 1, N] from rewards",
    )?;
    check_unit_interval("gamma", gamma)?;
    check_unit_interval("gae_tau", gae_tau)?;

    let mut returns = Array2::zeros((t_len, n_envs));
    let mut advantages = Array2::zeros((t_len, n_envs));
    for n in 0..n_envs {
        let mut ret = values[[t_len, n]];
        let mut adv = F::zero();
        for t in (0..t_len).rev() {
            // Same association as the Python expressions, for f64 agreement.
            let discount = gamma * masks[[t, n]];
            ret = rewards[[t, n]] + discount * ret;
            let td_error = rewards[[t, n]] + discount * values[[t + 1, n]] - values[[t, n]];
            adv = adv * gae_tau * gamma * masks[[t, n]] + td_error;
            returns[[t, n]] = ret;
            advantages[[t, n]] = adv;
        }
    }
    Ok(PpoTargets {
        returns,
        advantages,
    })
}

/// Normalises the advantages of one rollout in place and returns the statistics used.
///
/// ```text
/// A ← (A − mean(A)) / (std(A) + std_eps)       std with divisor T·N − 1
/// ```
/// mask-lrl uses `std_eps` = [`MASK_LRL_ADVANTAGE_STD_EPS`]. The mean and std are
/// accumulated in f64 whatever `F` is. Needs at least two entries.
pub fn normalize_advantages<F: NdFloat>(
    advantages: &mut Array2<F>,
    std_eps: F,
) -> Result<AdvantageStats, Error> {
    let n = advantages.len();
    if n < 2 {
        return Err(ErrorKind::Shape {
            field: "advantages",
            actual: advantages.shape().to_vec(),
            expected: "at least 2 entries (the unbiased std divides by T·N − 1)".to_string(),
        }
        .into());
    }
    let eps = std_eps.to_f64().unwrap_or(f64::NAN);
    if !eps.is_finite() || eps < 0.0 {
        return Err(ErrorKind::Parameter {
            field: "std_eps",
            value: eps,
            rule: "must be finite and >= 0",
        }
        .into());
    }
    let as_f64 = |x: F| x.to_f64().unwrap_or(f64::NAN);
    let mean = advantages.iter().map(|&a| as_f64(a)).sum::<f64>() / n as f64;
    let sum_sq = advantages
        .iter()
        .map(|&a| (as_f64(a) - mean).powi(2))
        .sum::<f64>();
    let std_unbiased = (sum_sq / (n - 1) as f64).sqrt();
    let denom = std_unbiased + eps;
    advantages.mapv_inplace(|a| F::from((as_f64(a) - mean) / denom).unwrap_or(F::nan()));
    Ok(AdvantageStats { mean, std_unbiased })
}

/// γ and τ are discount-like factors: anything outside [0, 1] is a config bug.
fn check_unit_interval<F: NdFloat>(field: &'static str, value: F) -> Result<(), Error> {
    if value >= F::zero() && value <= F::one() {
        return Ok(());
    }
    Err(ErrorKind::Parameter {
        field,
        value: value.to_f64().unwrap_or(f64::NAN),
        rule: "must lie in [0, 1]",
    }
    .into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    /// Hand-computed: T = 2, one worker, done at t = 0, γ = 0.5, τ = 0.5.
    #[test]
    fn done_cuts_return_and_advantage() {
        let rewards = array![[1.0f64], [2.0]];
        let masks = array![[0.0], [1.0]];
        let values = array![[0.5], [1.0], [4.0]];
        let out =
            returns_and_advantages(rewards.view(), masks.view(), values.view(), 0.5, 0.5).unwrap();
        // R_1 = 2 + 0.5·4 = 4; R_0 = 1 + 0 = 1.
        assert_eq!(out.returns, array![[1.0], [4.0]]);
        // δ_1 = 2 + 0.5·4 − 1 = 3 = A_1; δ_0 = 1 − 0.5 = 0.5 = A_0 (cut by the done).
        assert_eq!(out.advantages, array![[0.5], [3.0]]);
    }

    #[test]
    fn normalisation_uses_bessel_and_eps_outside_sqrt() {
        let mut adv = array![[1.0f64, 3.0]];
        let stats = normalize_advantages(&mut adv, 1e-6).unwrap();
        assert_eq!(stats.mean, 2.0);
        assert_eq!(stats.std_unbiased, 2f64.sqrt());
        let d = 2f64.sqrt() + 1e-6;
        assert_eq!(adv, array![[-1.0 / d, 1.0 / d]]);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let z = Array2::<f64>::zeros((3, 2));
        let err = returns_and_advantages(z.view(), z.view(), z.view(), 0.99, 0.95).unwrap_err();
        assert!(
            err.to_string()
                .starts_with("values has shape [3, 2], expected [4, 2]"),
            "{err}"
        );
        let v = Array2::<f64>::zeros((4, 2));
        let err = returns_and_advantages(z.view(), z.view(), v.view(), 1.5, 0.95).unwrap_err();
        assert!(
            matches!(err.kind(), ErrorKind::Parameter { field: "gamma", .. }),
            "{err}"
        );
        let mut one = array![[1.0f32]];
        assert!(normalize_advantages(&mut one, 1e-6).is_err());
    }

    mod properties {
        use super::*;
        use proptest::prelude::*;

        type Rollout = (Array2<f64>, Array2<f64>, Array2<f64>, f64);

        fn rollout() -> impl Strategy<Value = Rollout> {
            (1usize..40, 1usize..5).prop_flat_map(|(t, n)| {
                (
                    proptest::collection::vec(-2.0..2.0f64, t * n),
                    proptest::collection::vec(prop_oneof![3 => Just(1.0), 1 => Just(0.0)], t * n),
                    proptest::collection::vec(-3.0..3.0f64, (t + 1) * n),
                    0.0..=1.0f64,
                )
                    .prop_map(move |(r, m, v, gamma)| {
                        (
                            Array2::from_shape_vec((t, n), r).unwrap(),
                            Array2::from_shape_vec((t, n), m).unwrap(),
                            Array2::from_shape_vec((t + 1, n), v).unwrap(),
                            gamma,
                        )
                    })
            })
        }

        proptest! {
            /// GAE with τ = 1 telescopes to the n-step return minus the value:
            /// A_t = R_t − V(s_t).
            #[test]
            fn gae_with_tau_one_is_return_minus_value((rewards, masks, values, gamma) in rollout()) {
                let out = returns_and_advantages(
                    rewards.view(), masks.view(), values.view(), gamma, 1.0,
                ).unwrap();
                for ((t, n), &adv) in out.advantages.indexed_iter() {
                    let expected = out.returns[[t, n]] - values[[t, n]];
                    let scale = 1.0 + out.returns[[t, n]].abs() + values[[t, n]].abs();
                    prop_assert!((adv - expected).abs() <= 1e-12 * scale,
                        "A[{}][{}] = {}, R − V = {}", t, n, adv, expected);
                }
            }

            /// After normalisation the advantages have mean 0 and, up to the
            /// epsilon, unbiased std 1.
            #[test]
            fn normalised_advantages_are_standardised((rewards, masks, values, gamma) in rollout()) {
                prop_assume!(rewards.len() >= 2);
                let mut adv = returns_and_advantages(
                    rewards.view(), masks.view(), values.view(), gamma, 0.95,
                ).unwrap().advantages;
                let stats = normalize_advantages(&mut adv, 0.0).unwrap();
                prop_assume!(stats.std_unbiased > 1e-6);
                let n = adv.len() as f64;
                let mean = adv.sum() / n;
                let var = adv.mapv(|a| (a - mean).powi(2)).sum() / (n - 1.0);
                prop_assert!(mean.abs() < 1e-12);
                prop_assert!((var - 1.0).abs() < 1e-9);
            }
        }
    }
}
