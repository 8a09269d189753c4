//! The Continual World actor-critic (SPEC §2.2, appendix Table 17): separate tanh bodies for
//! the actor and the critic, a linear mean head and a clamped log-std head.
//!
//! ```text
//! x = normalised obs ++ one-hot label                  [B, 49]
//! a = tanh(aL2 tanh(aL1 x)),  c = tanh(cL2 tanh(cL1 x))     128 each
//! mean = M a [B, 4],  log_std = clamp(S a, −0.6931, 0.4055) [B, 4],  value = V c [B]
//! ```
//! Mask order: aL1, aL2, cL1, cL2, mean, log-std, value (SPEC §1.4). Plain form: orthogonal
//! gain 1, the three heads ×1e-3, zero bias; multi-head plain form has per-task mean, log-std
//! and value heads (EWC_MH, SPEC §11 #8).

use ndarray::{Array1, ArrayD, ArrayView1, ArrayView2, ArrayViewD, Axis};
use rand::Rng;

use super::dense::{Act, Dense};
use super::impl_network;
use super::store::{LayerSpec, ParamStore};
use crate::buffer::Buffer;
use crate::error::{Error, Result, check_shape};
use crate::heads::gaussian::{LOG_STD_MAX, LOG_STD_MIN, clamp, clamp_backward};
use crate::init::orthogonal;
use crate::matmul::Threads;

/// Sizes of a [`GaussianActorCritic`].
#[derive(Debug, Clone, PartialEq)]
pub struct CwConfig {
    /// Observation width plus label width (39 + 10 = 49).
    pub input_dim: usize,
    /// Width of both layers of both bodies (128).
    pub hidden: usize,
    /// Action dimensions (4; SPEC §11 #4).
    pub action_dim: usize,
    /// Clamp of the log-std head output, `[lo, hi]` (SPEC §2.2: [−0.6931, 0.4055]).
    pub log_std_bounds: (f32, f32),
}

impl CwConfig {
    /// SPEC §2.2: 49 → 128 → 128 (tanh), 4 actions, log-std clamped to [−0.6931, 0.4055].
    pub fn cw10() -> Self {
        Self {
            input_dim: 49,
            hidden: 128,
            action_dim: 4,
            log_std_bounds: (LOG_STD_MIN, LOG_STD_MAX),
        }
    }

    /// Effective-weight shapes of the mask form, in order.
    pub fn masked_shapes(&self) -> Vec<Vec<usize>> {
        self.layers().into_iter().map(|l| l.weight_shape).collect()
    }

    fn layers(&self) -> Vec<LayerSpec> {
        let (i, h, a) = (self.input_dim, self.hidden, self.action_dim);
        vec![
            LayerSpec::new("actor_l1", &[h, i]),
            LayerSpec::new("actor_l2", &[h, h]),
            LayerSpec::new("critic_l1", &[h, i]),
            LayerSpec::new("critic_l2", &[h, h]),
            LayerSpec::new("mean", &[a, h]),
            LayerSpec::new("log_std", &[a, h]),
            LayerSpec::new("value", &[1, h]),
        ]
    }

    fn validate(&self) -> Result<()> {
        if self.input_dim == 0 || self.hidden == 0 || self.action_dim == 0 {
            return Err(Error::value(
                "cw sizes",
                format!("{self:?}"),
                "every width must be positive",
            ));
        }
        let (lo, hi) = self.log_std_bounds;
        if lo.is_nan() || hi.is_nan() || lo > hi {
            return Err(Error::value(
                "log_std_bounds",
                format!("[{lo}, {hi}]"),
                "need lo ≤ hi",
            ));
        }
        Ok(())
    }
}

/// Mean, clamped log-std and value of a batch, borrowed from the network's buffers.
#[derive(Debug, Clone)]
pub struct GaussianValue<'a> {
    /// μ `[B, D]`.
    pub mean: ArrayView2<'a, f32>,
    /// Clamped log σ `[B, D]`.
    pub log_std: ArrayView2<'a, f32>,
    /// State values `[B]`.
    pub value: ArrayView1<'a, f32>,
}

const N_BODY: usize = 4;
const MEAN: usize = 4;
const LOG_STD: usize = 5;
const VALUE: usize = 6;

/// The §2.2 Gaussian actor-critic in mask or plain form.
#[derive(Debug, Clone)]
pub struct GaussianActorCritic {
    config: CwConfig,
    store: ParamStore,
    threads: Threads,
    input: Buffer,
    /// aL1, aL2, cL1, cL2.
    body: [Dense; 4],
    mean: Dense,
    /// Its `y` holds the raw (unclamped) head output.
    log_std: Dense,
    value: Dense,
    log_std_clamped: Buffer,
    d_scratch: Buffer,
}

impl GaussianActorCritic {
    /// Mask form.
    pub fn masked(config: CwConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self::with_store(
            ParamStore::masked(config.layers(), N_BODY),
            config,
        ))
    }

    /// Plain form with `n_heads` head sets, `layer_init` as in SPEC §2.4.
    pub fn plain(config: CwConfig, n_heads: usize, rng: &mut impl Rng) -> Result<Self> {
        config.validate()?;
        let store = ParamStore::plain(
            config.layers(),
            N_BODY,
            n_heads,
            rng,
            &mut |spec, is_head, rng| {
                let scale = if is_head { 1e-3 } else { 1.0 };
                let w = orthogonal(&spec.weight_shape, 1.0, rng).mapv(|v| v * scale);
                (w, Array1::zeros(spec.weight_shape[0]))
            },
        )?;
        Ok(Self::with_store(store, config))
    }

    fn with_store(store: ParamStore, config: CwConfig) -> Self {
        let (i, h, a) = (config.input_dim, config.hidden, config.action_dim);
        Self {
            store,
            threads: Threads::single(),
            input: Buffer::new(),
            body: [
                Dense::new(i, h, Act::Tanh),
                Dense::new(h, h, Act::Tanh),
                Dense::new(i, h, Act::Tanh),
                Dense::new(h, h, Act::Tanh),
            ],
            mean: Dense::new(h, a, Act::Identity),
            log_std: Dense::new(h, a, Act::Identity),
            value: Dense::new(h, 1, Act::Identity),
            log_std_clamped: Buffer::new(),
            d_scratch: Buffer::new(),
            config,
        }
    }

    /// The sizes.
    pub fn config(&self) -> &CwConfig {
        &self.config
    }

    /// Mean, clamped log-std and value for `x` (`[B, input_dim]`).
    pub fn forward(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        x: ArrayView2<'_, f32>,
    ) -> Result<GaussianValue<'_>> {
        self.store.check_effective(effective)?;
        check_shape("cw input", x.shape(), &[x.nrows(), self.config.input_dim])?;
        self.input.reshape(x.shape());
        self.input.view2_mut().assign(&x);
        let (s, t) = (&self.store, self.threads);
        let [a1, a2, c1, c2] = &mut self.body;
        a1.forward(self.input.view2(), s.weight(effective, 0), s.bias(0), t)?;
        a2.forward(a1.y.view2(), s.weight(effective, 1), s.bias(1), t)?;
        c1.forward(self.input.view2(), s.weight(effective, 2), s.bias(2), t)?;
        c2.forward(c1.y.view2(), s.weight(effective, 3), s.bias(3), t)?;
        self.mean
            .forward(a2.y.view2(), s.weight(effective, MEAN), s.bias(MEAN), t)?;
        self.log_std.forward(
            a2.y.view2(),
            s.weight(effective, LOG_STD),
            s.bias(LOG_STD),
            t,
        )?;
        self.value
            .forward(c2.y.view2(), s.weight(effective, VALUE), s.bias(VALUE), t)?;
        self.log_std_clamped.reshape(self.log_std.y.shape());
        let (lo, hi) = self.config.log_std_bounds;
        clamp(
            self.log_std.y.view2(),
            lo,
            hi,
            self.log_std_clamped.view2_mut(),
        )?;
        Ok(GaussianValue {
            mean: self.mean.y.view2(),
            log_std: self.log_std_clamped.view2(),
            value: self.value.y.view2().index_axis_move(Axis(1), 0),
        })
    }

    /// Gradients given `d_mean`, `d_log_std` (w.r.t. the *clamped* log-std; the clamp's
    /// backward is applied here) and `d_value`.
    pub fn backward(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        d_mean: ArrayView2<'_, f32>,
        d_log_std: ArrayView2<'_, f32>,
        d_value: ArrayView1<'_, f32>,
    ) -> Result<&[ArrayD<f32>]> {
        self.store.check_effective(effective)?;
        let batch = self.input.shape()[0];
        let a = self.config.action_dim;
        check_shape("cw d_mean", d_mean.shape(), &[batch, a])?;
        check_shape("cw d_log_std", d_log_std.shape(), &[batch, a])?;
        check_shape("cw d_value", d_value.shape(), &[batch])?;
        self.store.zero_inactive_head_grads();
        let t = self.threads;
        let (lo, hi) = self.config.log_std_bounds;
        self.mean.dy.view2_mut().assign(&d_mean);
        self.log_std.dy.view2_mut().assign(&d_log_std);
        clamp_backward(self.log_std.y.view2(), lo, hi, self.log_std.dy.view2_mut())?;
        self.value
            .dy
            .view2_mut()
            .index_axis_mut(Axis(1), 0)
            .assign(&d_value);
        self.d_scratch.reshape(&[batch, self.config.hidden]);

        let [a1, a2, c1, c2] = &mut self.body;
        let (w, dw, db) = self.store.backward_refs(effective, MEAN);
        self.mean
            .backward(a2.y.view2(), w, Some(a2.dy.view2_mut()), dw, db, t)?;
        let (w, dw, db) = self.store.backward_refs(effective, LOG_STD);
        self.log_std
            .backward(a2.y.view2(), w, Some(self.d_scratch.view2_mut()), dw, db, t)?;
        a2.dy
            .view2_mut()
            .zip_mut_with(&self.d_scratch.view2(), |d, &s| *d += s);
        let (w, dw, db) = self.store.backward_refs(effective, VALUE);
        self.value
            .backward(c2.y.view2(), w, Some(c2.dy.view2_mut()), dw, db, t)?;

        let (w, dw, db) = self.store.backward_refs(effective, 1);
        a2.backward(a1.y.view2(), w, Some(a1.dy.view2_mut()), dw, db, t)?;
        let (w, dw, db) = self.store.backward_refs(effective, 0);
        a1.backward(self.input.view2(), w, None, dw, db, t)?;
        let (w, dw, db) = self.store.backward_refs(effective, 3);
        c2.backward(c1.y.view2(), w, Some(c1.dy.view2_mut()), dw, db, t)?;
        let (w, dw, db) = self.store.backward_refs(effective, 2);
        c1.backward(self.input.view2(), w, None, dw, db, t)?;
        Ok(self.store.grads())
    }
}

impl_network!(GaussianActorCritic);
