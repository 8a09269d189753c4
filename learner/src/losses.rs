//! Policy-gradient losses with their gradients with respect to the network's
//! outputs (logits and values), so any network can backpropagate them.
//!
//! Both are pure: arrays in, loss terms and output gradients out.

use ndarray::{Array1, Array2, ArrayView1, ArrayView2};

/// Gradients of a loss with respect to the network outputs.
#[derive(Clone, Debug, PartialEq)]
pub struct OutputGrads {
    /// dL/dlogits, `[B, A]`.
    pub d_logits: Array2<f32>,
    /// dL/dV, `[B]`.
    pub d_values: Array1<f32>,
}

/// PPO loss terms and diagnostics of one minibatch (SPEC §3.3).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PpoLoss {
    /// L_pi without the entropy term: −mean(min(ρA, clip(ρ)A)).
    pub pg: f32,
    /// L_v = 0.5·mean((R − V)²).
    pub value: f32,
    /// mean H[π] (the loss adds −c_ent times this).
    pub entropy: f32,
    /// The whole loss L_pi + L_v.
    pub total: f32,
    /// mean(log π_old − log π): the usual approximate KL.
    pub approx_kl: f32,
    /// Fraction of samples whose ratio fell outside [1−ε, 1+ε].
    pub clipfrac: f32,
}

/// The PPO hyper-parameters that enter the loss.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PpoCoefficients {
    /// ε (`ppo_ratio_clip`): 0.1 for CT/MG, 0.2 for CW (SPEC §3.8).
    pub ratio_clip: f32,
    /// c_ent (`entropy_weight`): 0.1 for CT/MG, 0.005 for CW.
    pub entropy_weight: f32,
}

/// Clipped-surrogate PPO loss for a categorical policy (mask-lrl
/// `PPOContinualLearnerAgent.iteration`, SPEC §3.3):
/// ```text
/// ρ    = exp(log π_θ(a|s) − log π_old(a|s))
/// L_pi = −mean(min(ρ·A, clip(ρ, 1−ε, 1+ε)·A)) − c_ent·mean(H[π_θ(·|s)])
/// L_v  = 0.5·mean((R − V_θ(s))²)
/// ```
/// Shapes: `logits [B, A]`, the others `[B]`.
pub fn ppo_categorical(
    logits: ArrayView2<f32>,
    values: ArrayView1<f32>,
    actions: &[usize],
    log_prob_old: ArrayView1<f32>,
    advantages: ArrayView1<f32>,
    returns: ArrayView1<f32>,
    coef: PpoCoefficients,
) -> (PpoLoss, OutputGrads) {
    let (b, n_actions) = logits.dim();
    assert!(b > 0, "empty minibatch");
    assert_eq!(actions.len(), b, "actions: one per sample");
    let inv_b = 1.0 / b as f32;
    let (lo, hi) = (1.0 - coef.ratio_clip, 1.0 + coef.ratio_clip);

    let mut d_logits = Array2::<f32>::zeros((b, n_actions));
    let mut d_values = Array1::<f32>::zeros(b);
    let mut loss = PpoLoss::default();
    let mut log_p = vec![0.0f32; n_actions];
    for i in 0..b {
        let row = logits.row(i);
        log_softmax_into(row, &mut log_p);
        let a = actions[i];
        assert!(a < n_actions, "action {a} out of range 0..{n_actions}");
        let ratio = (log_p[a] - log_prob_old[i]).exp();
        let adv = advantages[i];
        let surr1 = ratio * adv;
        let surr2 = ratio.clamp(lo, hi) * adv;
        // torch.min sends the gradient to the smaller branch; inside the clip
        // range both branches are equal and have the same gradient ρ·A.
        let d_obj_d_logp = if surr1 <= surr2 || (lo < ratio && ratio < hi) {
            surr1
        } else {
            0.0
        };
        loss.pg -= surr1.min(surr2) * inv_b;
        loss.approx_kl += (log_prob_old[i] - log_p[a]) * inv_b;
        loss.clipfrac += f32::from(u8::from(ratio < lo || ratio > hi)) * inv_b;

        let entropy: f32 = -log_p.iter().map(|&l| l.exp() * l).sum::<f32>();
        loss.entropy += entropy * inv_b;

        let mut d_row = d_logits.row_mut(i);
        for j in 0..n_actions {
            let p = log_p[j].exp();
            let onehot = f32::from(u8::from(j == a));
            // d(−obj/B)/dlogit_j  +  d(−c_ent·H/B)/dlogit_j, with
            // dlogp_a/dlogit_j = 1[j=a] − p_j and dH/dlogit_j = −p_j(log p_j + H).
            d_row[j] = -d_obj_d_logp * (onehot - p) * inv_b
                + coef.entropy_weight * p * (log_p[j] + entropy) * inv_b;
        }

        let err = returns[i] - values[i];
        loss.value += 0.5 * err * err * inv_b;
        d_values[i] = -err * inv_b;
    }
    loss.total = loss.pg - coef.entropy_weight * loss.entropy + loss.value;
    (loss, OutputGrads { d_logits, d_values })
}

/// Clipped-surrogate PPO loss for a diagonal Gaussian policy (CW10, SPEC §3.3): as
/// [`ppo_categorical`], with log π and H summed over the action dimensions. `rows` is the
/// network's output row, μ then the clamped log σ (`[B, 2D]`); `actions` are the unclipped
/// samples the actor stored, `[B, D]`. The output gradient row is ∂L/∂μ then ∂L/∂log σ.
pub fn ppo_gaussian(
    rows: ArrayView2<f32>,
    values: ArrayView1<f32>,
    actions: ArrayView2<f32>,
    log_prob_old: ArrayView1<f32>,
    advantages: ArrayView1<f32>,
    returns: ArrayView1<f32>,
    coef: PpoCoefficients,
) -> (PpoLoss, OutputGrads) {
    let (b, width) = rows.dim();
    let dim = actions.ncols();
    assert!(b > 0, "empty minibatch");
    assert_eq!(width, 2 * dim, "the output row is μ then log σ");
    assert_eq!(actions.nrows(), b, "actions: one row per sample");
    let inv_b = 1.0 / b as f32;
    let (lo, hi) = (1.0 - coef.ratio_clip, 1.0 + coef.ratio_clip);
    let (mean, log_std) = rows.split_at(ndarray::Axis(1), dim);
    let dist = nn::heads::gaussian::DiagGaussian::new(mean, log_std).expect("one shape");
    let log_p = dist.log_prob(actions).expect("one shape");
    let entropy = dist.entropy();

    let mut d_log_p = Array1::<f32>::zeros(b);
    let mut loss = PpoLoss::default();
    let mut d_values = Array1::<f32>::zeros(b);
    for i in 0..b {
        let ratio = (log_p[i] - log_prob_old[i]).exp();
        let adv = advantages[i];
        let surr1 = ratio * adv;
        let surr2 = ratio.clamp(lo, hi) * adv;
        // As in `ppo_categorical`: the gradient goes to the smaller branch.
        let d_obj_d_logp = if surr1 <= surr2 || (lo < ratio && ratio < hi) {
            surr1
        } else {
            0.0
        };
        loss.pg -= surr1.min(surr2) * inv_b;
        loss.approx_kl += (log_prob_old[i] - log_p[i]) * inv_b;
        loss.clipfrac += f32::from(u8::from(ratio < lo || ratio > hi)) * inv_b;
        loss.entropy += entropy[i] * inv_b;
        d_log_p[i] = -d_obj_d_logp * inv_b;
        let err = returns[i] - values[i];
        loss.value += 0.5 * err * err * inv_b;
        d_values[i] = -err * inv_b;
    }
    loss.total = loss.pg - coef.entropy_weight * loss.entropy + loss.value;
    let d_entropy = Array1::from_elem(b, -coef.entropy_weight * inv_b);
    let mut d_rows = Array2::<f32>::zeros((b, width));
    let (d_mean, d_log_std) = d_rows.view_mut().split_at(ndarray::Axis(1), dim);
    dist.backward(actions, d_log_p.view(), d_entropy.view(), d_mean, d_log_std)
        .expect("one shape");
    (
        loss,
        OutputGrads {
            d_logits: d_rows,
            d_values,
        },
    )
}

/// IMPALA loss terms (SPEC §4.5): **sums** over the T×B samples.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImpalaLoss {
    /// L_pg = Σ −log π(a|x)·A^pg.
    pub pg: f32,
    /// L_v = baseline_cost·0.5·Σ (v_s − V)².
    pub baseline: f32,
    /// L_ent = entropy_cost·Σ Σ_a π log π.
    pub entropy: f32,
    pub total: f32,
}

/// The IMPALA cost weights (SPEC §4.9: baseline_cost 0.5, entropy_cost 0.01).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImpalaCoefficients {
    pub baseline_cost: f32,
    pub entropy_cost: f32,
}

/// torchbeast MonoBeast losses, summed over all T×B samples (flattened to `[N]`):
/// ```text
/// L_pg  = Σ −log π_θ(a_s|x_s) · sg(A^pg_s)
/// L_v   = baseline_cost · 0.5 · Σ (sg(v_s) − V_θ(x_s))²
/// L_ent = entropy_cost · Σ Σ_a π_θ(a|x_s) · log π_θ(a|x_s)
/// ```
pub fn impala_categorical(
    logits: ArrayView2<f32>,
    values: ArrayView1<f32>,
    actions: &[usize],
    pg_advantages: ArrayView1<f32>,
    vs: ArrayView1<f32>,
    coef: ImpalaCoefficients,
) -> (ImpalaLoss, OutputGrads) {
    let (n, n_actions) = logits.dim();
    assert_eq!(actions.len(), n, "actions: one per sample");
    let mut d_logits = Array2::<f32>::zeros((n, n_actions));
    let mut d_values = Array1::<f32>::zeros(n);
    let mut loss = ImpalaLoss::default();
    let mut log_p = vec![0.0f32; n_actions];
    for i in 0..n {
        log_softmax_into(logits.row(i), &mut log_p);
        let a = actions[i];
        assert!(a < n_actions, "action {a} out of range 0..{n_actions}");
        let adv = pg_advantages[i];
        loss.pg -= log_p[a] * adv;
        // Σ_a p log p = −H; d/dlogit_j = p_j (log p_j + H).
        let neg_entropy: f32 = log_p.iter().map(|&l| l.exp() * l).sum();
        loss.entropy += coef.entropy_cost * neg_entropy;
        let mut d_row = d_logits.row_mut(i);
        for j in 0..n_actions {
            let p = log_p[j].exp();
            let onehot = f32::from(u8::from(j == a));
            d_row[j] = -adv * (onehot - p) + coef.entropy_cost * p * (log_p[j] - neg_entropy);
        }
        let err = vs[i] - values[i];
        loss.baseline += coef.baseline_cost * 0.5 * err * err;
        d_values[i] = -coef.baseline_cost * err;
    }
    loss.total = loss.pg + loss.baseline + loss.entropy;
    (loss, OutputGrads { d_logits, d_values })
}

/// Numerically stable log-softmax of one row.
fn log_softmax_into(row: ArrayView1<f32>, out: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let log_sum = row.iter().map(|&x| (x - max).exp()).sum::<f32>().ln() + max;
    for (o, &x) in out.iter_mut().zip(row) {
        *o = x - log_sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    /// Central finite differences in f64 of `f` around `x`.
    fn fd(
        x: &Array2<f32>,
        v: &Array1<f32>,
        f: &dyn Fn(&Array2<f32>, &Array1<f32>) -> f32,
    ) -> (Array2<f64>, Array1<f64>) {
        let h = 1e-3f32;
        let mut dl = Array2::<f64>::zeros(x.dim());
        for idx in ndarray::indices(x.dim()) {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[idx] += h;
            xm[idx] -= h;
            dl[idx] = (f64::from(f(&xp, v)) - f64::from(f(&xm, v))) / f64::from(2.0 * h);
        }
        let mut dv = Array1::<f64>::zeros(v.len());
        for i in 0..v.len() {
            let (mut vp, mut vm) = (v.clone(), v.clone());
            vp[i] += h;
            vm[i] -= h;
            dv[i] = (f64::from(f(x, &vp)) - f64::from(f(x, &vm))) / f64::from(2.0 * h);
        }
        (dl, dv)
    }

    fn close(a: &Array2<f32>, b: &Array2<f64>, tol: f64) {
        for (x, y) in a.iter().zip(b) {
            assert!((f64::from(*x) - y).abs() < tol, "{a:?}\nvs\n{b:?}");
        }
    }

    #[test]
    fn ppo_gradients_match_finite_differences() {
        let logits = array![
            [0.3f32, -0.2, 0.1],
            [1.0, 0.5, -1.0],
            [0.0, 0.2, 0.4],
            [-0.5, 0.7, 0.1]
        ];
        let values = array![0.5f32, -0.3, 0.2, 0.0];
        let actions = [0usize, 2, 1, 1];
        // Old log-probs chosen so that some ratios are clipped (sample 1 and 3).
        let log_prob_old = array![-1.0f32, -2.5, -1.1, -0.4];
        let adv = array![1.0f32, -0.7, 0.3, 1.5];
        let ret = array![1.0f32, 0.0, 0.5, -0.2];
        let coef = PpoCoefficients {
            ratio_clip: 0.1,
            entropy_weight: 0.1,
        };
        let f = |l: &Array2<f32>, v: &Array1<f32>| {
            ppo_categorical(
                l.view(),
                v.view(),
                &actions,
                log_prob_old.view(),
                adv.view(),
                ret.view(),
                coef,
            )
            .0
            .total
        };
        let (loss, g) = ppo_categorical(
            logits.view(),
            values.view(),
            &actions,
            log_prob_old.view(),
            adv.view(),
            ret.view(),
            coef,
        );
        assert!(loss.clipfrac > 0.0, "the case must exercise clipping");
        let (dl, dv) = fd(&logits, &values, &f);
        close(&g.d_logits, &dl, 2e-3);
        for (x, y) in g.d_values.iter().zip(&dv) {
            assert!((f64::from(*x) - y).abs() < 2e-3);
        }
    }

    #[test]
    fn gaussian_ppo_gradients_match_finite_differences() {
        // μ (2 dims) then log σ (2 dims) per row.
        let rows = array![
            [0.3f32, -0.2, -0.1, 0.2],
            [1.0, 0.5, 0.3, -0.4],
            [0.0, 0.2, -0.6, 0.0],
        ];
        let values = array![0.5f32, -0.3, 0.2];
        let actions = array![[0.5f32, -0.1], [0.2, 1.4], [-0.3, 0.1]];
        let log_prob_old = array![-1.9f32, -3.5, -0.9];
        let adv = array![1.0f32, -0.7, 0.3];
        let ret = array![1.0f32, 0.0, 0.5];
        let coef = PpoCoefficients {
            ratio_clip: 0.2,
            entropy_weight: 0.005,
        };
        let run = |r: &Array2<f32>, v: &Array1<f32>| {
            ppo_gaussian(
                r.view(),
                v.view(),
                actions.view(),
                log_prob_old.view(),
                adv.view(),
                ret.view(),
                coef,
            )
        };
        let (loss, g) = run(&rows, &values);
        assert!(loss.clipfrac > 0.0, "the case must exercise clipping");
        assert!(loss.clipfrac < 1.0, "and the unclipped branch");
        let (dr, dv) = fd(&rows, &values, &|r, v| run(r, v).0.total);
        close(&g.d_logits, &dr, 2e-3);
        for (x, y) in g.d_values.iter().zip(&dv) {
            assert!((f64::from(*x) - y).abs() < 2e-3);
        }
    }

    #[test]
    fn ppo_at_the_old_policy_has_ratio_one_and_zero_kl() {
        let logits = array![[0.3f32, -0.2, 0.1], [1.0, 0.5, -1.0]];
        let mut lp = [0.0f32; 3];
        let actions = [2usize, 0];
        let old: Array1<f32> = (0..2)
            .map(|i| {
                log_softmax_into(logits.row(i), &mut lp);
                lp[actions[i]]
            })
            .collect();
        let adv = array![1.0f32, -1.0];
        let (loss, _) = ppo_categorical(
            logits.view(),
            array![0.0f32, 0.0].view(),
            &actions,
            old.view(),
            adv.view(),
            array![0.0f32, 0.0].view(),
            PpoCoefficients {
                ratio_clip: 0.1,
                entropy_weight: 0.0,
            },
        );
        assert!(loss.approx_kl.abs() < 1e-6 && loss.clipfrac == 0.0);
        // −mean(ρA) with ρ = 1.
        assert!((loss.pg - 0.0).abs() < 1e-6);
    }

    #[test]
    fn impala_gradients_match_finite_differences() {
        let logits = array![
            [0.3f32, -0.2, 0.1, 0.9],
            [1.0, 0.5, -1.0, 0.0],
            [0.0, 0.2, 0.4, -0.3]
        ];
        let values = array![0.5f32, -0.3, 0.2];
        let actions = [3usize, 2, 0];
        let adv = array![0.4f32, -1.2, 0.8];
        let vs = array![1.0f32, 0.1, -0.5];
        let coef = ImpalaCoefficients {
            baseline_cost: 0.5,
            entropy_cost: 0.01,
        };
        let f = |l: &Array2<f32>, v: &Array1<f32>| {
            impala_categorical(l.view(), v.view(), &actions, adv.view(), vs.view(), coef)
                .0
                .total
        };
        let (_, g) = impala_categorical(
            logits.view(),
            values.view(),
            &actions,
            adv.view(),
            vs.view(),
            coef,
        );
        let (dl, dv) = fd(&logits, &values, &f);
        close(&g.d_logits, &dl, 2e-3);
        for (x, y) in g.d_values.iter().zip(&dv) {
            assert!((f64::from(*x) - y).abs() < 2e-3);
        }
        assert!(g.d_logits.iter().any(|x| x.abs() > 1e-3));
    }
}
