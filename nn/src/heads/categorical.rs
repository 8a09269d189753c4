//! Categorical distribution over logits: log-softmax, log-prob, entropy, sampling, argmax, and
//! the gradients of all of them with respect to the logits.
//!
//! ```text
//! log p_j  = z_j − log Σ_i exp z_i                 (computed as (z_j − max) − log Σ exp(z_i − max))
//! H        = −Σ_j p_j log p_j
//! d log p_a / d z_j = 1[j = a] − p_j
//! d H / d z_j       = −p_j (log p_j + H)
//! for an upstream G = dL/d(log p):   dL/dz = G − p · Σ_j G_j
//! ```

use ndarray::{Array1, Array2, ArrayView1, ArrayView2, ArrayViewMut2, Axis, Zip};
use rand::Rng;

use crate::error::{Error, Result, check_shape};

/// `out ← log_softmax(logits)` row by row.
pub fn log_softmax(logits: ArrayView2<'_, f32>, mut out: ArrayViewMut2<'_, f32>) -> Result<()> {
    check_shape("log_softmax output", out.shape(), logits.shape())?;
    Zip::from(out.rows_mut())
        .and(logits.rows())
        .for_each(|mut o, z| {
            let max = z.fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            let log_sum = z.fold(0.0f32, |s, &v| s + (v - max).exp()).ln();
            Zip::from(&mut o)
                .and(&z)
                .for_each(|o, &v| *o = (v - max) - log_sum);
        });
    Ok(())
}

/// `d_logits ← G − softmax · Σ_j G_j` row by row, the backward of [`log_softmax`] given its
/// output `log_probs` and the upstream gradient `d_log_probs` = G.
pub fn log_softmax_backward(
    log_probs: ArrayView2<'_, f32>,
    d_log_probs: ArrayView2<'_, f32>,
    mut d_logits: ArrayViewMut2<'_, f32>,
) -> Result<()> {
    check_shape(
        "log_softmax d_output",
        d_log_probs.shape(),
        log_probs.shape(),
    )?;
    check_shape("log_softmax d_input", d_logits.shape(), log_probs.shape())?;
    Zip::from(d_logits.rows_mut())
        .and(log_probs.rows())
        .and(d_log_probs.rows())
        .for_each(|mut dz, lp, g| {
            let g_sum = g.sum();
            Zip::from(&mut dz)
                .and(&lp)
                .and(&g)
                .for_each(|dz, &lp, &g| *dz = g - lp.exp() * g_sum);
        });
    Ok(())
}

/// A batch of categorical distributions, `[B, A]`, held as log-probabilities.
#[derive(Debug, Clone)]
pub struct Categorical {
    log_probs: Array2<f32>,
}

impl Categorical {
    /// From logits `[B, A]`.
    pub fn from_logits(logits: ArrayView2<'_, f32>) -> Result<Self> {
        if logits.ncols() == 0 {
            return Err(Error::shape(
                "categorical logits",
                logits.shape(),
                &[logits.nrows(), 1],
            ));
        }
        let mut log_probs = Array2::zeros(logits.raw_dim());
        log_softmax(logits, log_probs.view_mut())?;
        Ok(Self { log_probs })
    }

    /// `log p`, `[B, A]`.
    pub fn log_probs(&self) -> ArrayView2<'_, f32> {
        self.log_probs.view()
    }

    /// Number of actions A.
    pub fn n_actions(&self) -> usize {
        self.log_probs.ncols()
    }

    /// `log p(a_b)` for one action per row.
    pub fn log_prob(&self, actions: &[usize]) -> Result<Array1<f32>> {
        self.check_actions(actions)?;
        Ok(actions
            .iter()
            .enumerate()
            .map(|(b, &a)| self.log_probs[[b, a]])
            .collect())
    }

    /// `H = −Σ p log p` per row.
    pub fn entropy(&self) -> Array1<f32> {
        self.log_probs
            .rows()
            .into_iter()
            .map(|lp| -lp.fold(0.0f32, |s, &l| s + l.exp() * l))
            .collect()
    }

    /// The first maximum of each row (deterministic evaluation, SPEC §3.7).
    pub fn argmax(&self) -> Vec<usize> {
        self.log_probs
            .rows()
            .into_iter()
            .map(|lp| {
                let mut best = 0;
                for (j, &v) in lp.iter().enumerate() {
                    if v > lp[best] {
                        best = j;
                    }
                }
                best
            })
            .collect()
    }

    /// One action per row by inverse-CDF sampling with `u ~ U[0, 1)` from `rng`.
    pub fn sample(&self, rng: &mut impl Rng) -> Vec<usize> {
        self.log_probs
            .rows()
            .into_iter()
            .map(|lp| {
                let u: f32 = rng.random();
                let mut cum = 0.0f32;
                let mut last_positive = 0;
                for (j, &l) in lp.iter().enumerate() {
                    let p = l.exp();
                    if p > 0.0 {
                        last_positive = j;
                    }
                    cum += p;
                    if u < cum {
                        return j;
                    }
                }
                // Rounding left Σp slightly below u: take the last action with mass.
                last_positive
            })
            .collect()
    }

    /// `d_logits ← d_log_prob_b · (1[j = a_b] − p_j) + d_entropy_b · (−p_j (log p_j + H_b))`,
    /// the gradient of `Σ_b d_log_prob_b · log p(a_b) + d_entropy_b · H_b`.
    pub fn backward(
        &self,
        actions: &[usize],
        d_log_prob: ArrayView1<'_, f32>,
        d_entropy: ArrayView1<'_, f32>,
        mut d_logits: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let b = self.log_probs.nrows();
        self.check_actions(actions)?;
        check_shape("categorical d_log_prob", d_log_prob.shape(), &[b])?;
        check_shape("categorical d_entropy", d_entropy.shape(), &[b])?;
        check_shape(
            "categorical d_logits",
            d_logits.shape(),
            self.log_probs.shape(),
        )?;
        let entropy = self.entropy();
        for (row, mut dz) in d_logits.axis_iter_mut(Axis(0)).enumerate() {
            let (gl, ge, h) = (d_log_prob[row], d_entropy[row], entropy[row]);
            for (j, d) in dz.iter_mut().enumerate() {
                let lp = self.log_probs[[row, j]];
                let p = lp.exp();
                let onehot = if j == actions[row] { 1.0 } else { 0.0 };
                *d = gl * (onehot - p) - ge * p * (lp + h);
            }
        }
        Ok(())
    }

    fn check_actions(&self, actions: &[usize]) -> Result<()> {
        if actions.len() != self.log_probs.nrows() {
            return Err(Error::count(
                "categorical actions",
                actions.len(),
                self.log_probs.nrows(),
            ));
        }
        if let Some(&a) = actions.iter().find(|&&a| a >= self.n_actions()) {
            return Err(Error::value(
                "categorical action",
                a,
                format!("must be < {}", self.n_actions()),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{assert_close, numeric_grad, random_array};
    use ndarray::{ArrayD, Ix2};
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    fn log_softmax64(z: &Array2<f64>) -> Array2<f64> {
        let mut out = z.clone();
        for mut row in out.rows_mut() {
            let max = row.fold(f64::NEG_INFINITY, |m, &v| m.max(v));
            let lse = row.mapv(|v| (v - max).exp()).sum().ln() + max;
            row.mapv_inplace(|v| v - lse);
        }
        out
    }

    #[test]
    fn log_prob_and_entropy_gradients() {
        let z = random_array(&[4, 5], 21).mapv(|v| 3.0 * v);
        let actions = [0usize, 4, 2, 2];
        let gl = random_array(&[4], 22);
        let ge = random_array(&[4], 23);
        let loss = |z: &ArrayD<f64>| {
            let lp = log_softmax64(&z.clone().into_dimensionality::<Ix2>().unwrap());
            (0..4)
                .map(|b| {
                    let h: f64 = -lp.row(b).iter().map(|&l| l.exp() * l).sum::<f64>();
                    gl[b] * lp[[b, actions[b]]] + ge[b] * h
                })
                .sum::<f64>()
        };
        let z32 = z.mapv(|v| v as f32).into_dimensionality::<Ix2>().unwrap();
        let dist = Categorical::from_logits(z32.view()).unwrap();
        let lp64 = log_softmax64(&z.clone().into_dimensionality().unwrap());
        assert_close(
            "log_probs",
            &dist.log_probs().mapv(f64::from).into_dyn(),
            &lp64.into_dyn(),
            1e-6,
        );
        let mut dz = Array2::<f32>::zeros((4, 5));
        let (gl32, ge32) = (
            gl.mapv(|v| v as f32).into_dimensionality().unwrap(),
            ge.mapv(|v| v as f32).into_dimensionality().unwrap(),
        );
        dist.backward(&actions, gl32.view(), ge32.view(), dz.view_mut())
            .unwrap();
        assert_close(
            "d_logits",
            &dz.mapv(f64::from).into_dyn(),
            &numeric_grad(&z, loss),
            1e-5,
        );
    }

    #[test]
    fn log_softmax_backward_matches_finite_differences() {
        let z = random_array(&[3, 6], 24);
        let g = random_array(&[3, 6], 25);
        let loss = |z: &ArrayD<f64>| {
            (log_softmax64(&z.clone().into_dimensionality().unwrap()).into_dyn() * &g).sum()
        };
        let z32 = z.mapv(|v| v as f32).into_dimensionality::<Ix2>().unwrap();
        let mut lp = Array2::<f32>::zeros((3, 6));
        log_softmax(z32.view(), lp.view_mut()).unwrap();
        let mut dz = Array2::<f32>::zeros((3, 6));
        let g32 = g.mapv(|v| v as f32).into_dimensionality::<Ix2>().unwrap();
        log_softmax_backward(lp.view(), g32.view(), dz.view_mut()).unwrap();
        assert_close(
            "d_logits",
            &dz.mapv(f64::from).into_dyn(),
            &numeric_grad(&z, loss),
            1e-5,
        );
    }

    #[test]
    fn log_softmax_is_stable_for_large_logits() {
        let z = ndarray::arr2(&[[1000.0f32, 0.0], [-1000.0, -1000.0]]);
        let d = Categorical::from_logits(z.view()).unwrap();
        assert_eq!(d.log_probs()[[0, 0]], 0.0);
        assert!((d.log_probs()[[1, 0]] - (-std::f32::consts::LN_2)).abs() < 1e-6);
    }

    #[test]
    fn argmax_takes_first_maximum() {
        let z = ndarray::arr2(&[[1.0f32, 3.0, 3.0], [5.0, 5.0, 0.0]]);
        assert_eq!(
            Categorical::from_logits(z.view()).unwrap().argmax(),
            vec![1, 0]
        );
    }

    #[test]
    fn sampling_frequencies_follow_probabilities() {
        let z = ndarray::arr2(&[[0.0f32, (2.0f32).ln(), (5.0f32).ln()]]); // p = 1/8, 2/8, 5/8
        let d = Categorical::from_logits(z.view()).unwrap();
        let mut rng = Pcg64::seed_from_u64(3);
        let mut counts = [0usize; 3];
        let n = 40_000;
        for _ in 0..n {
            counts[d.sample(&mut rng)[0]] += 1;
        }
        for (c, p) in counts.iter().zip([0.125, 0.25, 0.625]) {
            let freq = *c as f64 / n as f64;
            // 5 standard deviations of a binomial proportion.
            assert!(
                (freq - p).abs() < 5.0 * (p * (1.0 - p) / n as f64).sqrt(),
                "{counts:?}"
            );
        }
        // Same seed, same draws.
        let a = d.sample(&mut Pcg64::seed_from_u64(9));
        assert_eq!(a, d.sample(&mut Pcg64::seed_from_u64(9)));
    }

    #[test]
    fn bad_actions_are_errors() {
        let d = Categorical::from_logits(Array2::<f32>::zeros((2, 3)).view()).unwrap();
        assert!(d.log_prob(&[0]).is_err());
        assert!(d.log_prob(&[0, 3]).is_err());
    }
}
