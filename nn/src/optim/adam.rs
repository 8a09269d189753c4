//! Adam as `torch.optim.Adam` 1.12 (`_single_tensor_adam`: no amsgrad, no weight decay).
//!
//! ```text
//! t ← t + 1   (per parameter)
//! m ← β1·m + (1 − β1)·g
//! v ← β2·v + (1 − β2)·g²
//! step_size = lr / (1 − β1^t)          bc2_sqrt = √(1 − β2^t)       (both in f64, as Python)
//! θ ← θ − step_size · m / (√v / bc2_sqrt + ε)
//! ```

use ndarray::{ArrayD, Zip};

use super::{ParamGrad, check_param, check_state, flush_subnormal, grow_state};
use crate::error::{Error, Result};
use crate::simd::with_avx2;

/// Adam hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f32,
    /// β1.
    pub beta1: f32,
    /// β2.
    pub beta2: f32,
    /// ε, added after the bias-corrected square root.
    pub eps: f32,
}

impl AdamConfig {
    /// CW10 PPO (SPEC §3.4): lr 5e-4, β (0.9, 0.999), ε 1e-8.
    pub fn cw10() -> Self {
        Self {
            lr: 5e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    fn validate(&self) -> Result<()> {
        if self.lr.is_nan() || self.lr < 0.0 {
            return Err(Error::value("adam lr", self.lr, "must be ≥ 0"));
        }
        for (name, b) in [("adam beta1", self.beta1), ("adam beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return Err(Error::value(name, b, "must be in [0, 1)"));
            }
        }
        if self.eps.is_nan() || self.eps < 0.0 {
            return Err(Error::value("adam eps", self.eps, "must be ≥ 0"));
        }
        Ok(())
    }
}

/// One parameter's Adam state.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamState {
    /// Steps taken by this parameter.
    pub step: u64,
    /// First moment m.
    pub exp_avg: ArrayD<f32>,
    /// Second moment v.
    pub exp_avg_sq: ArrayD<f32>,
}

/// Adam with per-parameter state.
#[derive(Debug, Clone)]
pub struct Adam {
    config: AdamConfig,
    state: Vec<Option<AdamState>>,
}

impl Adam {
    /// A fresh optimiser.
    pub fn new(config: AdamConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            state: Vec::new(),
        })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> AdamConfig {
        self.config
    }

    /// Sets the learning rate.
    pub fn set_lr(&mut self, lr: f32) -> Result<()> {
        let config = AdamConfig { lr, ..self.config };
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// All state, indexed by parameter id (for checkpoints).
    pub fn state(&self) -> &[Option<AdamState>] {
        &self.state
    }

    /// Replaces all state (checkpoint resume).
    pub fn load_state(&mut self, state: Vec<Option<AdamState>>) {
        self.state = state;
    }

    /// One step over the given parameters.
    pub fn step<'a>(&mut self, params: impl IntoIterator<Item = ParamGrad<'a>>) -> Result<()> {
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.config;
        for mut p in params {
            check_param(&p)?;
            if self.state.len() <= p.id {
                self.state.resize(p.id + 1, None);
            }
            let s = self.state[p.id].get_or_insert_with(|| AdamState {
                step: 0,
                exp_avg: ArrayD::zeros(p.param.raw_dim()),
                exp_avg_sq: ArrayD::zeros(p.param.raw_dim()),
            });
            grow_state(&mut s.exp_avg, p.param.shape());
            grow_state(&mut s.exp_avg_sq, p.param.shape());
            check_state(p.id, s.exp_avg.shape(), p.param.shape())?;
            check_state(p.id, s.exp_avg_sq.shape(), p.param.shape())?;
            s.step += 1;
            // Python floats: the bias corrections are computed in double precision, then the
            // tensor ops cast the scalars to f32.
            let t = s.step as i32;
            let bc1 = 1.0 - f64::from(beta1).powi(t);
            let bc2 = 1.0 - f64::from(beta2).powi(t);
            let step_size = (f64::from(lr) / bc1) as f32;
            let bc2_sqrt = bc2.sqrt() as f32;
            let update = |theta: &mut f32, m: &mut f32, v: &mut f32, g: f32| {
                *m = flush_subnormal(*m * beta1 + (1.0 - beta1) * g);
                *v = flush_subnormal(*v * beta2 + (1.0 - beta2) * (g * g));
                let denom = v.sqrt() / bc2_sqrt + eps;
                *theta += -step_size * (*m / denom);
            };
            match (
                p.param.as_slice_mut(),
                s.exp_avg.as_slice_mut(),
                s.exp_avg_sq.as_slice_mut(),
                p.grad.as_slice(),
            ) {
                (Some(theta), Some(m), Some(v), Some(g)) => with_avx2!(
                    theta
                        .iter_mut()
                        .zip(m.iter_mut())
                        .zip(v.iter_mut())
                        .zip(g)
                        .for_each(|(((t, m), v), &g)| update(t, m, v, g))
                ),
                _ => Zip::from(&mut p.param)
                    .and(&mut s.exp_avg)
                    .and(&mut s.exp_avg_sq)
                    .and(&p.grad)
                    .for_each(|t, m, v, &g| update(t, m, v, g)),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::arr1;

    fn reference(theta0: &[f64], grads: &[Vec<f64>], c: AdamConfig) -> Vec<f64> {
        let (lr, b1, b2, eps) = (
            f64::from(c.lr),
            f64::from(c.beta1),
            f64::from(c.beta2),
            f64::from(c.eps),
        );
        let mut theta = theta0.to_vec();
        let mut m = vec![0.0; theta.len()];
        let mut v = vec![0.0; theta.len()];
        for (t, g) in grads.iter().enumerate() {
            let t = (t + 1) as i32;
            for i in 0..theta.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let denom = v[i].sqrt() / (1.0 - b2.powi(t)).sqrt() + eps;
                theta[i] -= lr / (1.0 - b1.powi(t)) * m[i] / denom;
            }
        }
        theta
    }

    #[test]
    fn matches_pytorch_formula_over_steps() {
        let config = AdamConfig::cw10();
        let mut opt = Adam::new(config).unwrap();
        let theta0 = [0.5, -1.0, 2.0, 0.0];
        // The trailing zero gradients are the §3.5 case: the parameter keeps moving.
        let grads = vec![
            vec![0.1, -0.2, 3.0, 0.0],
            vec![-0.3, 0.2, 1.0, 0.5],
            vec![0.0, 0.0, 0.0, 0.0],
            vec![0.0, 0.0, 0.0, 0.0],
        ];
        let mut theta = arr1(&theta0.map(|v| v as f32)).into_dyn();
        let mut trail = Vec::new();
        for g in &grads {
            let g32 = arr1(&g.iter().map(|&v| v as f32).collect::<Vec<_>>()).into_dyn();
            opt.step([ParamGrad::new(0, theta.view_mut(), g32.view())])
                .unwrap();
            trail.push(theta[[0]]);
        }
        let want = reference(&theta0, &grads, config);
        for (got, want) in theta.iter().zip(&want) {
            assert!((f64::from(*got) - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert_ne!(
            trail[2], trail[3],
            "zero gradients still move Adam parameters"
        );
        assert_eq!(opt.state()[0].as_ref().unwrap().step, 4);
    }

    #[test]
    fn state_is_per_parameter() {
        let mut opt = Adam::new(AdamConfig::cw10()).unwrap();
        let mut a = arr1(&[1.0f32]).into_dyn();
        let mut b = arr1(&[1.0f32]).into_dyn();
        let g = arr1(&[1.0f32]).into_dyn();
        opt.step([ParamGrad::new(0, a.view_mut(), g.view())])
            .unwrap();
        opt.step([
            ParamGrad::new(0, a.view_mut(), g.view()),
            ParamGrad::new(2, b.view_mut(), g.view()),
        ])
        .unwrap();
        assert_eq!(opt.state()[0].as_ref().unwrap().step, 2);
        assert!(opt.state()[1].is_none());
        assert_eq!(opt.state()[2].as_ref().unwrap().step, 1);
        // Bias correction makes the first step exactly lr·sign(g) (up to ε).
        assert!((b[[0]] - (1.0 - 5e-4)).abs() < 1e-7);
        assert!(
            Adam::new(AdamConfig {
                beta1: 1.0,
                ..AdamConfig::cw10()
            })
            .is_err()
        );
    }
}
