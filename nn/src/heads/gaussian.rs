//! Diagonal Gaussian policy head (CW10, SPEC §2.2): log-prob and entropy summed over the action
//! dimensions, sampling, the mean, the log-std clamp, and gradients.
//!
//! ```text
//! σ = exp(log σ)
//! log π(a) = Σ_d [ −(a_d − μ_d)² / (2σ_d²) − log σ_d − ½ log 2π ]     (torch Normal.log_prob)
//! H        = Σ_d [ ½ + ½ log 2π + log σ_d ]
//! ∂ log π / ∂μ_d     = (a_d − μ_d) / σ_d²
//! ∂ log π / ∂log σ_d = (a_d − μ_d)² / σ_d² − 1
//! ∂ H / ∂log σ_d     = 1
//! ```

use ndarray::{Array1, Array2, ArrayView1, ArrayView2, ArrayViewMut2, Zip};
use rand::Rng;

use crate::error::{Result, check_shape};

/// Lower clamp of the log-std head output (SPEC §2.2: σ ≥ 0.5). The original's literal,
/// not `-LN_2`.
#[allow(clippy::approx_constant)]
pub const LOG_STD_MIN: f32 = -0.6931;
/// Upper clamp of the log-std head output (SPEC §2.2: σ ≤ 1.5).
pub const LOG_STD_MAX: f32 = 0.4055;

const HALF_LN_2PI: f32 = 0.918_938_5;

/// `out ← clamp(raw, lo, hi)`.
pub fn clamp(
    raw: ArrayView2<'_, f32>,
    lo: f32,
    hi: f32,
    mut out: ArrayViewMut2<'_, f32>,
) -> Result<()> {
    check_shape("clamp output", out.shape(), raw.shape())?;
    Zip::from(&mut out)
        .and(&raw)
        .for_each(|o, &r| *o = r.clamp(lo, hi));
    Ok(())
}

/// `d ← d · 1[lo ≤ raw ≤ hi]`, PyTorch's clamp backward (the bounds themselves pass gradient).
pub fn clamp_backward(
    raw: ArrayView2<'_, f32>,
    lo: f32,
    hi: f32,
    mut d: ArrayViewMut2<'_, f32>,
) -> Result<()> {
    check_shape("clamp d_output", d.shape(), raw.shape())?;
    Zip::from(&mut d).and(&raw).for_each(|d, &r| {
        if !(lo..=hi).contains(&r) {
            *d = 0.0;
        }
    });
    Ok(())
}

/// One draw from N(0, 1) by Box–Muller, using two uniforms from `rng`.
pub fn standard_normal(rng: &mut impl Rng) -> f32 {
    // u1 ∈ (0, 1] keeps the logarithm finite.
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// A batch of diagonal Gaussians: mean and log-std, both `[B, D]`.
#[derive(Debug, Clone)]
pub struct DiagGaussian {
    mean: Array2<f32>,
    log_std: Array2<f32>,
}

impl DiagGaussian {
    /// From the mean and the (already clamped) log-std.
    pub fn new(mean: ArrayView2<'_, f32>, log_std: ArrayView2<'_, f32>) -> Result<Self> {
        check_shape("gaussian log_std", log_std.shape(), mean.shape())?;
        Ok(Self {
            mean: mean.to_owned(),
            log_std: log_std.to_owned(),
        })
    }

    /// μ, `[B, D]` (also the deterministic action).
    pub fn mean(&self) -> ArrayView2<'_, f32> {
        self.mean.view()
    }

    /// log σ, `[B, D]`.
    pub fn log_std(&self) -> ArrayView2<'_, f32> {
        self.log_std.view()
    }

    /// `log π(a)` summed over D, per row.
    pub fn log_prob(&self, actions: ArrayView2<'_, f32>) -> Result<Array1<f32>> {
        check_shape("gaussian actions", actions.shape(), self.mean.shape())?;
        let mut out = Array1::zeros(self.mean.nrows());
        Zip::from(&mut out)
            .and(actions.rows())
            .and(self.mean.rows())
            .and(self.log_std.rows())
            .for_each(|o, a, m, ls| {
                *o = Zip::from(&a)
                    .and(&m)
                    .and(&ls)
                    .fold(0.0f32, |s, &a, &m, &ls| {
                        let var = (2.0 * ls).exp();
                        s - (a - m) * (a - m) / (2.0 * var) - ls - HALF_LN_2PI
                    });
            });
        Ok(out)
    }

    /// Entropy summed over D, per row.
    pub fn entropy(&self) -> Array1<f32> {
        self.log_std
            .rows()
            .into_iter()
            .map(|ls| ls.fold(0.0f32, |s, &l| s + 0.5 + HALF_LN_2PI + l))
            .collect()
    }

    /// `μ + σ·ε`, ε ~ N(0, I), drawn row-major from `rng`.
    pub fn sample(&self, rng: &mut impl Rng) -> Array2<f32> {
        let mut out = self.mean.clone();
        Zip::from(&mut out)
            .and(&self.log_std)
            .for_each(|o, &ls| *o += ls.exp() * standard_normal(rng));
        out
    }

    /// Gradient of `Σ_b d_log_prob_b · log π(a_b) + d_entropy_b · H_b` with respect to μ and
    /// log σ (the clamped value; apply [`clamp_backward`] for the raw head output).
    pub fn backward(
        &self,
        actions: ArrayView2<'_, f32>,
        d_log_prob: ArrayView1<'_, f32>,
        d_entropy: ArrayView1<'_, f32>,
        mut d_mean: ArrayViewMut2<'_, f32>,
        mut d_log_std: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let b = self.mean.nrows();
        check_shape("gaussian actions", actions.shape(), self.mean.shape())?;
        check_shape("gaussian d_log_prob", d_log_prob.shape(), &[b])?;
        check_shape("gaussian d_entropy", d_entropy.shape(), &[b])?;
        check_shape("gaussian d_mean", d_mean.shape(), self.mean.shape())?;
        check_shape("gaussian d_log_std", d_log_std.shape(), self.mean.shape())?;
        for row in 0..b {
            let (gl, ge) = (d_log_prob[row], d_entropy[row]);
            for d in 0..self.mean.ncols() {
                let ls = self.log_std[[row, d]];
                let inv_var = (-2.0 * ls).exp();
                let diff = actions[[row, d]] - self.mean[[row, d]];
                d_mean[[row, d]] = gl * diff * inv_var;
                d_log_std[[row, d]] = gl * (diff * diff * inv_var - 1.0) + ge;
            }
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

    #[test]
    fn log_prob_and_entropy_gradients() {
        let mean = random_array(&[3, 4], 31);
        let log_std = random_array(&[3, 4], 32).mapv(|v| 0.5 * v);
        let actions = random_array(&[3, 4], 33).mapv(|v| 2.0 * v);
        let gl = random_array(&[3], 34);
        let ge = random_array(&[3], 35);
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let loss = |m: &ArrayD<f64>, ls: &ArrayD<f64>| {
            (0..3)
                .map(|b| {
                    let mut lp = 0.0;
                    let mut h = 0.0;
                    for d in 0..4 {
                        let (mu, l, a) = (m[[b, d]], ls[[b, d]], actions[[b, d]]);
                        lp += -(a - mu).powi(2) / (2.0 * (2.0 * l).exp()) - l - half_ln_2pi;
                        h += 0.5 + half_ln_2pi + l;
                    }
                    gl[b] * lp + ge[b] * h
                })
                .sum::<f64>()
        };
        let f32v = |a: &ArrayD<f64>| a.mapv(|v| v as f32).into_dimensionality::<Ix2>().unwrap();
        let dist = DiagGaussian::new(f32v(&mean).view(), f32v(&log_std).view()).unwrap();
        let lp = dist.log_prob(f32v(&actions).view()).unwrap();
        let want0: f64 = (0..4)
            .map(|d| {
                -(actions[[0, d]] - mean[[0, d]]).powi(2) / (2.0 * (2.0 * log_std[[0, d]]).exp())
                    - log_std[[0, d]]
                    - half_ln_2pi
            })
            .sum();
        assert!((f64::from(lp[0]) - want0).abs() < 1e-5);
        let mut dm = Array2::<f32>::zeros((3, 4));
        let mut dls = Array2::<f32>::zeros((3, 4));
        let (gl32, ge32) = (
            gl.mapv(|v| v as f32).into_dimensionality().unwrap(),
            ge.mapv(|v| v as f32).into_dimensionality().unwrap(),
        );
        dist.backward(
            f32v(&actions).view(),
            gl32.view(),
            ge32.view(),
            dm.view_mut(),
            dls.view_mut(),
        )
        .unwrap();
        assert_close(
            "d_mean",
            &dm.mapv(f64::from).into_dyn(),
            &numeric_grad(&mean, |m| loss(m, &log_std)),
            1e-4,
        );
        assert_close(
            "d_log_std",
            &dls.mapv(f64::from).into_dyn(),
            &numeric_grad(&log_std, |ls| loss(&mean, ls)),
            1e-4,
        );
    }

    #[test]
    fn clamp_passes_gradient_inside_and_on_bounds() {
        let raw = ndarray::arr2(&[[-1.0f32, LOG_STD_MIN, 0.0, LOG_STD_MAX, 1.0]]);
        let mut out = Array2::<f32>::zeros((1, 5));
        clamp(raw.view(), LOG_STD_MIN, LOG_STD_MAX, out.view_mut()).unwrap();
        assert_eq!(
            out.row(0).to_vec(),
            vec![LOG_STD_MIN, LOG_STD_MIN, 0.0, LOG_STD_MAX, LOG_STD_MAX]
        );
        let mut d = Array2::<f32>::ones((1, 5));
        clamp_backward(raw.view(), LOG_STD_MIN, LOG_STD_MAX, d.view_mut()).unwrap();
        assert_eq!(d.row(0).to_vec(), vec![0.0, 1.0, 1.0, 1.0, 0.0]);
    }

    #[test]
    fn samples_have_the_right_moments() {
        let mean = ndarray::arr2(&[[0.5f32, -1.0]]);
        let log_std = ndarray::arr2(&[[(0.5f32).ln(), (1.5f32).ln()]]);
        let dist = DiagGaussian::new(mean.view(), log_std.view()).unwrap();
        let mut rng = Pcg64::seed_from_u64(4);
        let n = 50_000;
        let mut sum = [0.0f64; 2];
        let mut sq = [0.0f64; 2];
        for _ in 0..n {
            let s = dist.sample(&mut rng);
            for d in 0..2 {
                sum[d] += f64::from(s[[0, d]]);
                sq[d] += f64::from(s[[0, d]]).powi(2);
            }
        }
        for (d, (m, sd)) in [(0.5, 0.5), (-1.0, 1.5)].into_iter().enumerate() {
            let mu = sum[d] / n as f64;
            let var = sq[d] / n as f64 - mu * mu;
            assert!((mu - m).abs() < 5.0 * sd / (n as f64).sqrt(), "mean {mu}");
            assert!((var.sqrt() - sd).abs() < 0.02 * sd, "std {}", var.sqrt());
        }
    }

    #[test]
    fn entropy_formula() {
        let dist = DiagGaussian::new(
            Array2::<f32>::zeros((1, 4)).view(),
            Array2::<f32>::zeros((1, 4)).view(),
        )
        .unwrap();
        let want = 4.0 * (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
        assert!((f64::from(dist.entropy()[0]) - want).abs() < 1e-5);
    }
}
