//! RMSprop as `torch.optim.RMSprop` (not centred, no momentum, no weight decay).
//!
//! ```text
//! v ← α·v + (1 − α)·g²
//! θ ← θ − lr · g / (√v + ε)          (ε outside the square root)
//! ```

use ndarray::{ArrayD, Zip};

use super::{ParamGrad, check_param, check_state, flush_subnormal, grow_state};
use crate::error::{Error, Result};
use crate::simd::with_avx2;

/// RMSprop hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RmspropConfig {
    /// Learning rate.
    pub lr: f32,
    /// Smoothing constant α.
    pub alpha: f32,
    /// ε, added after the square root.
    pub eps: f32,
}

impl RmspropConfig {
    /// CT-graph / Minigrid PPO (SPEC §3.4): lr 1.5e-4, α 0.99, ε 1e-8.
    pub fn ppo() -> Self {
        Self {
            lr: 1.5e-4,
            alpha: 0.99,
            eps: 1e-8,
        }
    }

    /// ProcGen IMPALA (SPEC §4.6): lr 4e-4, α 0.99, ε 0.01.
    pub fn impala() -> Self {
        Self {
            lr: 4e-4,
            alpha: 0.99,
            eps: 0.01,
        }
    }

    /// One element's update: `v ← α·v + (1 − α)·g²` (moments below the normal range
    /// flushed to 0), `θ ← θ − lr · g / (√v + ε)`. Every RMSprop path goes through this.
    #[inline(always)]
    pub(crate) fn update(self, theta: &mut f32, v: &mut f32, g: f32) {
        let Self { lr, alpha, eps } = self;
        *v = flush_subnormal(alpha * *v + (1.0 - alpha) * (g * g));
        *theta -= lr * (g / (v.sqrt() + eps));
    }

    /// [`RmspropConfig::update`] over slices, each gradient scaled by `coef` first where one
    /// is given. Inlined into the caller's SIMD context, with the scaling decided once outside
    /// the loop: with a branch inside it, LLVM left the AVX2 loop scalar, and the scalar
    /// square roots and divisions were 72% of a CT8 batch-8 step on a Zen 3 CPU.
    #[inline(always)]
    pub(crate) fn update_slices(
        self,
        theta: &mut [f32],
        v: &mut [f32],
        g: &[f32],
        coef: Option<f32>,
    ) {
        let elements = theta.iter_mut().zip(v.iter_mut()).zip(g);
        match coef {
            Some(c) => elements.for_each(|((t, v), &g)| self.update(t, v, g * c)),
            None => elements.for_each(|((t, v), &g)| self.update(t, v, g)),
        }
    }

    fn validate(&self) -> Result<()> {
        if self.lr.is_nan() || self.lr < 0.0 {
            return Err(Error::value("rmsprop lr", self.lr, "must be ≥ 0"));
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return Err(Error::value(
                "rmsprop alpha",
                self.alpha,
                "must be in [0, 1]",
            ));
        }
        if self.eps.is_nan() || self.eps < 0.0 {
            return Err(Error::value("rmsprop eps", self.eps, "must be ≥ 0"));
        }
        Ok(())
    }
}

/// RMSprop with per-parameter square averages.
#[derive(Debug, Clone)]
pub struct Rmsprop {
    config: RmspropConfig,
    square_avg: Vec<Option<ArrayD<f32>>>,
}

impl Rmsprop {
    /// A fresh optimiser (no state yet).
    pub fn new(config: RmspropConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            square_avg: Vec::new(),
        })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> RmspropConfig {
        self.config
    }

    /// Sets the learning rate (the LR schedule, SPEC §4.6).
    pub fn set_lr(&mut self, lr: f32) -> Result<()> {
        let config = RmspropConfig { lr, ..self.config };
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// Parameter `id`'s square average, if it has been stepped.
    pub fn square_avg(&self, id: usize) -> Option<&ArrayD<f32>> {
        self.square_avg.get(id).and_then(Option::as_ref)
    }

    /// All state, indexed by parameter id (for checkpoints).
    pub fn state(&self) -> &[Option<ArrayD<f32>>] {
        &self.square_avg
    }

    /// Replaces all state (checkpoint resume).
    pub fn load_state(&mut self, square_avg: Vec<Option<ArrayD<f32>>>) {
        self.square_avg = square_avg;
    }

    /// The square average of parameter `id` with shape `shape`, created as zeros on its
    /// first step (as torch creates state lazily) and grown with a growing flat parameter.
    pub(crate) fn state_for(&mut self, id: usize, shape: &[usize]) -> Result<&mut ArrayD<f32>> {
        if self.square_avg.len() <= id {
            self.square_avg.resize(id + 1, None);
        }
        let v = self.square_avg[id].get_or_insert_with(|| ArrayD::zeros(shape));
        grow_state(v, shape);
        check_state(id, v.shape(), shape)?;
        Ok(v)
    }

    /// The step of parameter `id` (shape `shape`) with a zero gradient (PyTorch 1.12's
    /// retained `zero_grad`), as [`Rmsprop::step`] would take it: `v ← α·v + (1 − α)·0²`,
    /// and the parameter unchanged (`θ − lr·0/(√v + ε)` is θ), so neither it nor a gradient
    /// of zeros is read.
    pub(crate) fn zero_grad_step(&mut self, id: usize, shape: &[usize]) -> Result<()> {
        let config = self.config;
        let v = self.state_for(id, shape)?;
        let v = v.as_slice_mut().expect("state is kept contiguous");
        with_avx2!(v.iter_mut().for_each(|v| {
            let mut theta = 0.0f32;
            config.update(&mut theta, v, 0.0);
        }));
        Ok(())
    }

    /// One step over the given parameters.
    pub fn step<'a>(&mut self, params: impl IntoIterator<Item = ParamGrad<'a>>) -> Result<()> {
        let config = self.config;
        for mut p in params {
            check_param(&p)?;
            let v = self.state_for(p.id, p.param.shape())?;
            match (p.param.as_slice_mut(), v.as_slice_mut(), p.grad.as_slice()) {
                (Some(theta), Some(v), Some(g)) => {
                    with_avx2!(config.update_slices(theta, v, g, None))
                }
                _ => Zip::from(&mut p.param)
                    .and(v)
                    .and(&p.grad)
                    .for_each(|t, v, &g| config.update(t, v, g)),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::arr1;

    /// PyTorch's formulas in f64, for a few steps on one parameter.
    fn reference(theta0: &[f64], grads: &[Vec<f64>], lr: f64, alpha: f64, eps: f64) -> Vec<f64> {
        let mut theta = theta0.to_vec();
        let mut v = vec![0.0; theta.len()];
        for g in grads {
            for i in 0..theta.len() {
                v[i] = alpha * v[i] + (1.0 - alpha) * g[i] * g[i];
                theta[i] -= lr * g[i] / (v[i].sqrt() + eps);
            }
        }
        theta
    }

    #[test]
    fn matches_pytorch_formula_over_steps() {
        for config in [RmspropConfig::ppo(), RmspropConfig::impala()] {
            let mut opt = Rmsprop::new(config).unwrap();
            let theta0 = [0.5, -1.0, 2.0, 0.0];
            let grads = vec![
                vec![0.1, -0.2, 3.0, 0.0],
                vec![-0.3, 0.2, 1.0, 0.0],
                vec![0.0, 0.0, -2.0, 1e-3],
            ];
            let mut theta = arr1(&theta0.map(|v| v as f32)).into_dyn();
            for g in &grads {
                let g32 = arr1(&g.iter().map(|&v| v as f32).collect::<Vec<_>>()).into_dyn();
                opt.step([ParamGrad::new(0, theta.view_mut(), g32.view())])
                    .unwrap();
            }
            let want = reference(
                &theta0,
                &grads,
                config.lr.into(),
                config.alpha.into(),
                config.eps.into(),
            );
            for (got, want) in theta.iter().zip(&want) {
                assert!(
                    (f64::from(*got) - want).abs() < 1e-6,
                    "{got} vs {want} ({config:?})"
                );
            }
        }
    }

    #[test]
    fn zero_gradient_decays_state_without_moving() {
        let mut opt = Rmsprop::new(RmspropConfig::ppo()).unwrap();
        let mut theta = arr1(&[1.0f32]).into_dyn();
        opt.step([ParamGrad::new(
            3,
            theta.view_mut(),
            arr1(&[2.0f32]).into_dyn().view(),
        )])
        .unwrap();
        let after_first = theta[[0]];
        let v1 = opt.square_avg(3).unwrap()[[0]];
        opt.step([ParamGrad::new(
            3,
            theta.view_mut(),
            arr1(&[0.0f32]).into_dyn().view(),
        )])
        .unwrap();
        assert_eq!(theta[[0]], after_first);
        assert!((opt.square_avg(3).unwrap()[[0]] - 0.99 * v1).abs() < 1e-9);
        assert!(
            opt.square_avg(0).is_none(),
            "never-stepped parameters have no state"
        );
    }

    /// The slice update, compiled for the widest SIMD the CPU has, is the element-wise
    /// update bit for bit (no FMA contraction, no reordering): runs of ±0 gradients beside
    /// non-zero ones, moments that are 0, subnormal after decay, huge, infinite or NaN,
    /// parameters of −0, lengths with a tail, with and without a clip coefficient.
    #[test]
    fn slice_update_is_the_element_update_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
        let specials = [0.0, -0.0, 1e-39, 1e-30, 1e30, f32::INFINITY, f32::NAN];
        let pick = |rng: &mut rand_pcg::Pcg64Mcg| -> f32 {
            if rng.random_bool(0.2) {
                specials[rng.random_range(0..specials.len())]
            } else {
                rng.random_range(-1.0..1.0)
            }
        };
        for (config, coef) in [
            (RmspropConfig::ppo(), None),
            (RmspropConfig::ppo(), Some(0.37)),
            (RmspropConfig::impala(), Some(1.0)),
            (
                RmspropConfig {
                    lr: 0.0,
                    alpha: 1.0,
                    eps: 0.0,
                },
                None,
            ),
        ] {
            for n in [0, 1, 7, 8, 9, 64, 203] {
                let mut theta: Vec<f32> = (0..n).map(|_| pick(&mut rng)).collect();
                let mut v: Vec<f32> = (0..n).map(|_| pick(&mut rng).abs()).collect();
                // Runs of eight zero gradients (some of them −0), and scattered zeros.
                let g: Vec<f32> = (0..n)
                    .map(|i| match (i / 8) % 3 {
                        0 if i % 5 == 0 => -0.0,
                        0 => 0.0,
                        1 if rng.random_bool(0.5) => 0.0,
                        _ => pick(&mut rng),
                    })
                    .collect();
                let (mut theta_ref, mut v_ref) = (theta.clone(), v.clone());
                for ((t, m), &g) in theta_ref.iter_mut().zip(&mut v_ref).zip(&g) {
                    config.update(t, m, coef.map_or(g, |c| g * c));
                }
                with_avx2!(config.update_slices(&mut theta, &mut v, &g, coef));
                // NaN payloads depend on operand order, which the compiler may commute.
                let bits = |x: &[f32]| {
                    x.iter()
                        .map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() })
                        .collect::<Vec<_>>()
                };
                assert_eq!(
                    bits(&theta),
                    bits(&theta_ref),
                    "θ, n = {n}, {config:?}, {coef:?}"
                );
                assert_eq!(bits(&v), bits(&v_ref), "v, n = {n}, {config:?}, {coef:?}");
            }
        }
    }

    #[test]
    fn shape_mismatch_and_bad_config_are_errors() {
        let mut opt = Rmsprop::new(RmspropConfig::ppo()).unwrap();
        let mut theta = arr1(&[1.0f32, 2.0]).into_dyn();
        let g = arr1(&[1.0f32]).into_dyn();
        assert!(
            opt.step([ParamGrad::new(0, theta.view_mut(), g.view())])
                .is_err()
        );
        assert!(
            Rmsprop::new(RmspropConfig {
                alpha: 1.5,
                ..RmspropConfig::ppo()
            })
            .is_err()
        );
        assert!(opt.set_lr(-1.0).is_err());
    }
}
