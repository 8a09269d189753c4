//! V-trace off-policy targets (SPEC §4.4; torchbeast `core/vtrace.py`, λ = 1).
//!
//! Two entry points mirror torchbeast: [`from_logits`] computes the action
//! log-probabilities and log importance weights from the two policies' logits,
//! then calls [`from_importance_weights`], which runs the backward recursion.
//! Everything is time-major `[T, B]`; the results carry no gradient (torchbeast
//! runs this under `torch.no_grad()`).
//!
//! The functions are generic over the float type: `f32` is what the learner's
//! tensors hold (golden tolerance 1e-5 relative), `f64` is the reference
//! precision (golden tolerance 1e-10).

use ndarray::{Array2, ArrayView1, ArrayView2, ArrayView3, NdFloat};

use crate::error::{Error, ErrorKind, check_non_empty, check_shape};

/// The clipping thresholds of V-trace.
///
/// torchbeast's `clip_rho_threshold` and `clip_pg_rho_threshold` may be `None`
/// (no clipping); its trace clip c̄ is hard-coded to 1. [`VtraceClip::torchbeast`]
/// gives the values SPEC §4.4 uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VtraceClip<F> {
    /// ρ̄ (`clip_rho_threshold`): clip of ρ in the TD errors δ; `None` leaves ρ unclipped.
    pub rho_bar: Option<F>,
    /// ρ̄_pg (`clip_pg_rho_threshold`): clip of ρ in the policy-gradient advantage; `None` leaves it unclipped.
    pub rho_bar_pg: Option<F>,
    /// c̄: clip of the trace coefficients c_s.
    pub c_bar: F,
}

/// V-trace targets and policy-gradient advantages, both `[T, B]`.
#[derive(Debug, Clone, PartialEq)]
pub struct VtraceReturns<F> {
    /// v_s, the value targets.
    pub vs: Array2<F>,
    /// A^pg_s = min(ρ̄_pg, ρ_s) · (r_s + γ_s·v_{s+1} − V_s).
    pub pg_advantages: Array2<F>,
}

/// Everything [`from_logits`] computes, all `[T, B]`.
#[derive(Debug, Clone, PartialEq)]
pub struct VtraceFromLogitsReturns<F> {
    /// v_s, the value targets.
    pub vs: Array2<F>,
    /// The policy-gradient advantages.
    pub pg_advantages: Array2<F>,
    /// log ρ_s = log π(a_s|x_s) − log μ(a_s|x_s).
    pub log_rhos: Array2<F>,
    /// log μ(a_s|x_s): log-softmax of the behaviour logits at the taken action.
    pub behaviour_action_log_probs: Array2<F>,
    /// log π(a_s|x_s): log-softmax of the target logits at the taken action.
    pub target_action_log_probs: Array2<F>,
}

/// The per-step policy inputs of [`from_logits`].
#[derive(Debug, Clone, Copy)]
pub struct PolicyLogits<'a, F> {
    /// Logits of the behaviour (actor) policy μ, `[T, B, A]`.
    pub behaviour_logits: ArrayView3<'a, F>,
    /// Logits of the target (learner) policy π, `[T, B, A]`.
    pub target_logits: ArrayView3<'a, F>,
    /// a_s, the action taken at each step, `[T, B]`, each in `0..A`.
    pub actions: ArrayView2<'a, usize>,
}

impl<F: NdFloat> VtraceClip<F> {
    /// ρ̄ = ρ̄_pg = c̄ = 1: torchbeast's defaults, used by SPEC §4.4.
    pub fn torchbeast() -> Self {
        Self {
            rho_bar: Some(F::one()),
            rho_bar_pg: Some(F::one()),
            c_bar: F::one(),
        }
    }

    fn validate(&self) -> Result<(), Error> {
        let thresholds = [
            ("rho_bar", self.rho_bar),
            ("rho_bar_pg", self.rho_bar_pg),
            ("c_bar", Some(self.c_bar)),
        ];
        for (field, value) in thresholds {
            // Written so that NaN is rejected too.
            if let Some(v) = value
                && v.partial_cmp(&F::zero()) != Some(std::cmp::Ordering::Greater)
            {
                return Err(ErrorKind::Parameter {
                    field,
                    value: v.to_f64().unwrap_or(f64::NAN),
                    rule: "a clipping threshold must be > 0 (use None for no clipping)",
                }
                .into());
            }
        }
        Ok(())
    }
}

/// log_softmax(logits_s)[a_s] for every step (torchbeast `action_log_probs`).
///
/// ```text
/// log_softmax(x)_a = (x_a − max x) − log Σ_j exp(x_j − max x)
/// ```
/// Shapes: `logits` `[T, B, A]`, `actions` `[T, B]` → `[T, B]`.
pub fn action_log_probs<F: NdFloat>(
    logits: ArrayView3<F>,
    actions: ArrayView2<usize>,
) -> Result<Array2<F>, Error> {
    let (t_len, b_len, n_actions) = logits.dim();
    check_non_empty("logits", logits.shape())?;
    check_shape(
        "actions",
        actions.shape(),
        &[t_len, b_len],
        "[T, B] from logits",
    )?;
    let mut out = Array2::zeros((t_len, b_len));
    for ((t, b), &action) in actions.indexed_iter() {
        if action >= n_actions {
            return Err(ErrorKind::ActionOutOfRange {
                t,
                b,
                action,
                n_actions,
            }
            .into());
        }
        let row = logits.slice(ndarray::s![t, b, ..]);
        // Same order of operations as torch's CPU log_softmax kernel.
        let max = row.fold(F::neg_infinity(), |m, &x| m.max(x));
        let sum_exp = row.fold(F::zero(), |s, &x| s + (x - max).exp());
        out[[t, b]] = (row[action] - max) - sum_exp.ln();
    }
    Ok(out)
}

/// V-trace from the two policies' logits (torchbeast `vtrace.from_logits`).
///
/// ```text
/// log ρ_s = log_softmax(target_logits_s)[a_s] − log_softmax(behaviour_logits_s)[a_s]
/// ```
/// then [`from_importance_weights`]. `discounts`, `rewards`, `values` are
/// `[T, B]` (γ_s = γ·(1 − done_{s+1}) is the caller's job), `bootstrap_value` is `[B]`.
pub fn from_logits<F: NdFloat>(
    policy: PolicyLogits<F>,
    discounts: ArrayView2<F>,
    rewards: ArrayView2<F>,
    values: ArrayView2<F>,
    bootstrap_value: ArrayView1<F>,
    clip: VtraceClip<F>,
) -> Result<VtraceFromLogitsReturns<F>, Error> {
    check_shape(
        "target_logits",
        policy.target_logits.shape(),
        policy.behaviour_logits.shape(),
        "[T, B, A] from behaviour_logits",
    )?;
    let (t_len, b_len, _) = policy.behaviour_logits.dim();
    check_shape(
        "discounts",
        discounts.shape(),
        &[t_len, b_len],
        "[T, B] from behaviour_logits",
    )?;
    let target_action_log_probs = action_log_probs(policy.target_logits, policy.actions)?;
    let behaviour_action_log_probs = action_log_probs(policy.behaviour_logits, policy.actions)?;
    let log_rhos = &target_action_log_probs - &behaviour_action_log_probs;
    let returns = from_importance_weights(
        log_rhos.view(),
        discounts,
        rewards,
        values,
        bootstrap_value,
        clip,
    )?;
    Ok(VtraceFromLogitsReturns {
        vs: returns.vs,
        pg_advantages: returns.pg_advantages,
        log_rhos,
        behaviour_action_log_probs,
        target_action_log_probs,
    })
}

/// V-trace targets (SPEC §4.4; torchbeast `vtrace.from_importance_weights`, λ = 1).
///
/// ```text
/// ρ_s = exp(log ρ_s)    ρ̄_s = min(rho_bar, ρ_s)    c_s = min(c_bar, ρ_s)
/// V_T = bootstrap_value
/// δ_s = ρ̄_s · (r_s + γ_s·V_{s+1} − V_s)
/// v_s − V_s = δ_s + γ_s·c_s·(v_{s+1} − V_{s+1}),   v_T − V_T = 0
/// v_T := bootstrap_value
/// A^pg_s = min(rho_bar_pg, ρ_s) · (r_s + γ_s·v_{s+1} − V_s)
/// ```
/// Shapes: `log_rhos`, `discounts`, `rewards`, `values` `[T, B]`, time-major;
/// `bootstrap_value` `[B]`.
pub fn from_importance_weights<F: NdFloat>(
    log_rhos: ArrayView2<F>,
    discounts: ArrayView2<F>,
    rewards: ArrayView2<F>,
    values: ArrayView2<F>,
    bootstrap_value: ArrayView1<F>,
    clip: VtraceClip<F>,
) -> Result<VtraceReturns<F>, Error> {
    clip.validate()?;
    let (t_len, b_len) = discounts.dim();
    check_non_empty("discounts", discounts.shape())?;
    let origin = "[T, B] from discounts";
    check_shape("log_rhos", log_rhos.shape(), &[t_len, b_len], origin)?;
    check_shape("rewards", rewards.shape(), &[t_len, b_len], origin)?;
    check_shape("values", values.shape(), &[t_len, b_len], origin)?;
    check_shape(
        "bootstrap_value",
        bootstrap_value.shape(),
        &[b_len],
        "[B] from discounts",
    )?;

    let rhos = log_rhos.mapv(F::exp);
    let clipped_rhos = clip_max(&rhos, clip.rho_bar);
    let cs = rhos.mapv(|rho| rho.min(clip.c_bar));
    // x_{t+1}, with the bootstrap value standing in after the last step.
    let next = |a: ArrayView2<F>, t: usize, b: usize| {
        if t + 1 < t_len {
            a[[t + 1, b]]
        } else {
            bootstrap_value[b]
        }
    };

    // Backward recursion on acc_s = v_s − V_s, one batch column at a time.
    let mut vs = Array2::zeros((t_len, b_len));
    for b in 0..b_len {
        let mut acc = F::zero();
        for t in (0..t_len).rev() {
            let delta = clipped_rhos[[t, b]]
                * (rewards[[t, b]] + discounts[[t, b]] * next(values, t, b) - values[[t, b]]);
            acc = delta + discounts[[t, b]] * cs[[t, b]] * acc;
            vs[[t, b]] = acc + values[[t, b]];
        }
    }

    let clipped_pg_rhos = clip_max(&rhos, clip.rho_bar_pg);
    let mut pg_advantages = Array2::zeros((t_len, b_len));
    for ((t, b), pg) in pg_advantages.indexed_iter_mut() {
        *pg = clipped_pg_rhos[[t, b]]
            * (rewards[[t, b]] + discounts[[t, b]] * next(vs.view(), t, b) - values[[t, b]]);
    }
    Ok(VtraceReturns { vs, pg_advantages })
}

/// `torch.clamp(x, max=threshold)`, or `x` itself when there is no threshold.
fn clip_max<F: NdFloat>(x: &Array2<F>, threshold: Option<F>) -> Array2<F> {
    match threshold {
        Some(max) => x.mapv(|v| v.min(max)),
        None => x.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array1, Array3, array};

    #[test]
    fn log_softmax_of_uniform_logits_is_minus_log_a() {
        let logits = Array3::<f64>::from_elem((2, 3, 4), 0.7);
        let actions = Array2::from_elem((2, 3), 3usize);
        let lp = action_log_probs(logits.view(), actions.view()).unwrap();
        for &x in &lp {
            assert!((x + 4f64.ln()).abs() < 1e-15, "{x}");
        }
    }

    #[test]
    fn huge_logits_do_not_overflow() {
        let logits = array![[[1000.0f32, 0.0]]];
        let actions = array![[1usize]];
        let lp = action_log_probs(logits.view(), actions.view()).unwrap();
        assert_eq!(lp[[0, 0]], -1000.0);
    }

    #[test]
    fn action_out_of_range_names_the_entry() {
        let logits = Array3::<f32>::zeros((2, 1, 3));
        let actions = array![[0usize], [3]];
        let err = action_log_probs(logits.view(), actions.view()).unwrap_err();
        assert_eq!(
            err.kind(),
            &ErrorKind::ActionOutOfRange {
                t: 1,
                b: 0,
                action: 3,
                n_actions: 3
            }
        );
        assert_eq!(err.to_string(), "actions[1][0] = 3 is out of range 0..3");
    }

    #[test]
    fn shape_mismatch_is_an_error() {
        let z = Array2::<f64>::zeros((3, 2));
        let short = Array2::<f64>::zeros((2, 2));
        let boot = Array1::<f64>::zeros(2);
        let clip = VtraceClip::torchbeast();
        let err = from_importance_weights(
            z.view(),
            z.view(),
            short.view(),
            z.view(),
            boot.view(),
            clip,
        )
        .unwrap_err();
        assert!(
            matches!(
                err.kind(),
                ErrorKind::Shape {
                    field: "rewards",
                    ..
                }
            ),
            "{err}"
        );
        let boot3 = Array1::<f64>::zeros(3);
        let err =
            from_importance_weights(z.view(), z.view(), z.view(), z.view(), boot3.view(), clip)
                .unwrap_err();
        assert!(
            err.to_string().starts_with("bootstrap_value has shape [3]"),
            "{err}"
        );
        let empty = Array2::<f64>::zeros((0, 2));
        let err = from_importance_weights(
            empty.view(),
            empty.view(),
            empty.view(),
            empty.view(),
            boot.view(),
            clip,
        )
        .unwrap_err();
        assert!(
            matches!(
                err.kind(),
                ErrorKind::Shape {
                    field: "discounts",
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn non_positive_threshold_is_rejected() {
        let z = Array2::<f64>::zeros((1, 1));
        let boot = Array1::<f64>::zeros(1);
        let clip = VtraceClip {
            c_bar: 0.0,
            ..VtraceClip::torchbeast()
        };
        let err =
            from_importance_weights(z.view(), z.view(), z.view(), z.view(), boot.view(), clip)
                .unwrap_err();
        assert!(
            matches!(err.kind(), ErrorKind::Parameter { field: "c_bar", .. }),
            "{err}"
        );
    }

    /// With a huge ρ every clip decides: ρ̄ = c̄ = ρ̄_pg = 1 reduce V-trace to
    /// on-policy n-step returns; unclipped, ρ scales the terms.
    #[test]
    fn clipping_decides_large_importance_weights() {
        let log_rhos = array![[5.0f64], [5.0]];
        let discounts = array![[0.5], [0.5]];
        let rewards = array![[1.0], [2.0]];
        let values = array![[0.0], [0.0]];
        let boot = array![4.0];
        let clipped = from_importance_weights(
            log_rhos.view(),
            discounts.view(),
            rewards.view(),
            values.view(),
            boot.view(),
            VtraceClip::torchbeast(),
        )
        .unwrap();
        // v_1 = 2 + 0.5·4 = 4, v_0 = 1 + 0.5·4 = 3.
        assert_eq!(clipped.vs, array![[3.0], [4.0]]);
        assert_eq!(clipped.pg_advantages, array![[3.0], [4.0]]);

        let rho = 5f64.exp();
        let unclipped = from_importance_weights(
            log_rhos.view(),
            discounts.view(),
            rewards.view(),
            values.view(),
            boot.view(),
            VtraceClip {
                rho_bar: None,
                rho_bar_pg: None,
                c_bar: 1.0,
            },
        )
        .unwrap();
        let v1 = rho * 4.0;
        let v0 = rho * 1.0 + 0.5 * v1;
        assert!((unclipped.vs[[1, 0]] - v1).abs() < 1e-12 * v1);
        assert!((unclipped.vs[[0, 0]] - v0).abs() < 1e-12 * v0);
        assert!((unclipped.pg_advantages[[0, 0]] - rho * (1.0 + 0.5 * v1)).abs() < 1e-9 * v0);
    }

    mod properties {
        use super::*;
        use proptest::prelude::*;

        /// A random unroll: (T, B, A), logits, actions, rewards, discounts, values, bootstrap.
        type Unroll = (
            Array3<f64>,
            Array2<usize>,
            Array2<f64>,
            Array2<f64>,
            Array2<f64>,
            Array1<f64>,
        );

        fn unroll() -> impl Strategy<Value = Unroll> {
            (1usize..12, 1usize..5, 1usize..6).prop_flat_map(|(t, b, a)| {
                let n = t * b;
                (
                    proptest::collection::vec(-5.0..5.0f64, n * a),
                    proptest::collection::vec(0..a, n),
                    proptest::collection::vec(-2.0..2.0f64, n),
                    // Some zero discounts (episode ends), the rest in [0.5, 1].
                    proptest::collection::vec(prop_oneof![Just(0.0), 0.5..=1.0f64], n),
                    proptest::collection::vec(-3.0..3.0f64, n),
                    proptest::collection::vec(-3.0..3.0f64, b),
                )
                    .prop_map(move |(l, ac, r, d, v, bo)| {
                        (
                            Array3::from_shape_vec((t, b, a), l).unwrap(),
                            Array2::from_shape_vec((t, b), ac).unwrap(),
                            Array2::from_shape_vec((t, b), r).unwrap(),
                            Array2::from_shape_vec((t, b), d).unwrap(),
                            Array2::from_shape_vec((t, b), v).unwrap(),
                            Array1::from_vec(bo),
                        )
                    })
            })
        }

        proptest! {
            /// On-policy data (π = μ): log ρ = 0 exactly, v_s is the n-step
            /// return G_s = r_s + γ_s·G_{s+1} (G_T = V(x_T)), and
            /// A^pg_s = r_s + γ_s·v_{s+1} − V_s.
            #[test]
            fn on_policy_vtrace_is_the_n_step_return(
                (logits, actions, rewards, discounts, values, boot) in unroll()
            ) {
                let policy = PolicyLogits {
                    behaviour_logits: logits.view(),
                    target_logits: logits.view(),
                    actions: actions.view(),
                };
                let out = from_logits(
                    policy, discounts.view(), rewards.view(), values.view(), boot.view(),
                    VtraceClip::torchbeast(),
                ).unwrap();
                prop_assert!(out.log_rhos.iter().all(|&x| x == 0.0));

                let (t_len, b_len) = rewards.dim();
                for b in 0..b_len {
                    let mut g = boot[b];
                    for t in (0..t_len).rev() {
                        let v_next = if t + 1 < t_len { out.vs[[t + 1, b]] } else { boot[b] };
                        let pg = rewards[[t, b]] + discounts[[t, b]] * v_next - values[[t, b]];
                        g = rewards[[t, b]] + discounts[[t, b]] * g;
                        let scale = 1.0 + g.abs();
                        prop_assert!((out.vs[[t, b]] - g).abs() <= 1e-12 * scale,
                            "vs[{}][{}] = {}, n-step return {}", t, b, out.vs[[t, b]], g);
                        prop_assert!((out.pg_advantages[[t, b]] - pg).abs() <= 1e-12 * scale);
                    }
                }
            }
        }
    }
}
