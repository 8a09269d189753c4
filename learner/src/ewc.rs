//! Elastic weight consolidation for PPO (SPEC §5.2; mask-lrl branch `ewc`, `LLAgentEWC`):
//! the Fisher pass at a task's end, its moving-average merge, and the penalty every later
//! minibatch pays. Arrays in, arrays out, in the network's parameter order; the method that
//! stores the task's rollouts and calls these at the right moments is built on them.
//!
//! ```text
//! task end:   F_new = Σ_rollouts Σ_minibatches (∇θ L_ppo)² / |minibatch|   at θ_end
//!             F ← α·F + (1 − α)·F_new,   θ* ← θ_end
//! every step: L += λ·Σ F ⊙ (θ − θ*)²,    ∇θ += (2λ·F) ⊙ (θ − θ*)
//! ```
//! L_ppo is the full PPO loss of the training step (clipped surrogate, −c_ent·mean(H),
//! 0.5·mean((R − V)²)) against each stored rollout's own behaviour log-probabilities and
//! returns, its advantages standardised per rollout. The Fisher is a sum over every
//! minibatch of every rollout of the task, never averaged; only one anchor θ* is kept.

use ndarray::{ArrayD, Zip};

use crate::{Error, ErrorKind};

/// What consolidation keeps between tasks: the merged Fisher and the anchor, both aligned
/// with the network's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Consolidated {
    pub fisher: Vec<ArrayD<f32>>,
    pub anchor: Vec<ArrayD<f32>>,
}

/// Adds one minibatch's squared gradients: `F += g² / batch` (torch: `grad ** 2 / batch`).
pub fn accumulate_fisher(
    fisher: &mut [ArrayD<f32>],
    grads: &[ArrayD<f32>],
    batch: usize,
) -> Result<(), Error> {
    check_aligned("grads", fisher, grads)?;
    let b = batch as f32;
    for (f, g) in fisher.iter_mut().zip(grads) {
        Zip::from(f).and(g).for_each(|f, &g| *f += g * g / b);
    }
    Ok(())
}

/// The moving-average merge `α·F_old + (1 − α)·F_new`, in f32 as the original computes it.
pub fn merge(
    old: &[ArrayD<f32>],
    new: &[ArrayD<f32>],
    alpha: f32,
) -> Result<Vec<ArrayD<f32>>, Error> {
    check_aligned("fisher_new", old, new)?;
    let beta = 1.0 - alpha;
    Ok(old
        .iter()
        .zip(new)
        .map(|(o, n)| {
            let mut out = o.clone();
            Zip::from(&mut out)
                .and(n)
                .for_each(|m, &n| *m = alpha * *m + beta * n);
            out
        })
        .collect())
}

impl Consolidated {
    /// Nothing consolidated yet: F = 0 (no penalty) and the anchor at `params`.
    pub fn empty(params: &[ArrayD<f32>]) -> Self {
        Self {
            fisher: params.iter().map(|p| ArrayD::zeros(p.raw_dim())).collect(),
            anchor: params.to_vec(),
        }
    }

    /// The penalty `λ·Σ F ⊙ (θ − θ*)²` at `params`, in f64 (the original's f32 sums are
    /// within 1e-6 of it).
    pub fn penalty(&self, params: &[ArrayD<f32>], lambda: f32) -> Result<f64, Error> {
        check_aligned("params", &self.fisher, params)?;
        let mut total = 0.0f64;
        for ((f, a), p) in self.fisher.iter().zip(&self.anchor).zip(params) {
            let mut sum = 0.0f64;
            Zip::from(f).and(a).and(p).for_each(|&f, &a, &p| {
                let d = f64::from(p) - f64::from(a);
                sum += f64::from(f) * d * d;
            });
            total += sum;
        }
        Ok(f64::from(lambda) * total)
    }

    /// Adds the penalty's gradient `(2λ·F) ⊙ (θ − θ*)` to `grads`.
    pub fn add_penalty_grad(
        &self,
        params: &[ArrayD<f32>],
        grads: &mut [ArrayD<f32>],
        lambda: f32,
    ) -> Result<(), Error> {
        check_aligned("params", &self.fisher, params)?;
        check_aligned("grads", &self.fisher, grads)?;
        let two_lambda = 2.0 * lambda;
        for (((f, a), p), g) in self
            .fisher
            .iter()
            .zip(&self.anchor)
            .zip(params)
            .zip(grads.iter_mut())
        {
            Zip::from(g)
                .and(f)
                .and(a)
                .and(p)
                .for_each(|g, &f, &a, &p| *g += (two_lambda * f) * (p - a));
        }
        Ok(())
    }

    /// The task-end consolidation: F ← α·F + (1 − α)·F_new and θ* ← `params`.
    pub fn consolidate(
        &mut self,
        fisher_new: &[ArrayD<f32>],
        params: &[ArrayD<f32>],
        alpha: f32,
    ) -> Result<(), Error> {
        check_aligned("params", &self.fisher, params)?;
        self.fisher = merge(&self.fisher, fisher_new, alpha)?;
        self.anchor = params.to_vec();
        Ok(())
    }
}

fn check_aligned(
    field: &'static str,
    want: &[ArrayD<f32>],
    got: &[ArrayD<f32>],
) -> Result<(), Error> {
    let fits = want.len() == got.len() && want.iter().zip(got).all(|(a, b)| a.shape() == b.shape());
    if fits {
        return Ok(());
    }
    Err(ErrorKind::Shape {
        field,
        actual: got.iter().map(ArrayD::len).collect(),
        expected: format!(
            "{} tensors of sizes {:?} (the network's parameters)",
            want.len(),
            want.iter().map(ArrayD::len).collect::<Vec<_>>()
        ),
    }
    .into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::arr1;

    #[test]
    fn the_penalty_and_its_gradient_agree_with_finite_differences() {
        let params = vec![arr1(&[0.5f32, -1.0, 2.0]).into_dyn()];
        let mut c = Consolidated::empty(&params);
        c.fisher = vec![arr1(&[0.3f32, 1.2, 0.0]).into_dyn()];
        let theta = vec![arr1(&[0.6f32, -1.5, 7.0]).into_dyn()];
        let lambda = 100.0;
        let mut grad = vec![ArrayD::zeros(theta[0].raw_dim())];
        c.add_penalty_grad(&theta, &mut grad, lambda).unwrap();
        for i in 0..3 {
            let h = 1e-3f32;
            let (mut up, mut down) = (theta.clone(), theta.clone());
            up[0][i] += h;
            down[0][i] -= h;
            let fd = (c.penalty(&up, lambda).unwrap() - c.penalty(&down, lambda).unwrap())
                / f64::from(2.0 * h);
            assert!(
                (fd - f64::from(grad[0][i])).abs() < 1e-2,
                "{i}: {fd} vs {}",
                grad[0][i]
            );
        }
        // A zero Fisher costs nothing, wherever θ is.
        assert_eq!(
            Consolidated::empty(&params)
                .penalty(&theta, lambda)
                .unwrap(),
            0.0
        );
        let wrong = vec![arr1(&[1.0f32]).into_dyn()];
        assert!(c.penalty(&wrong, lambda).is_err());
    }
}
