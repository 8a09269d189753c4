//! The CT-graph / Minigrid actor-critic MLP (SPEC §2.1, appendix Table 16).
//!
//! ```text
//! x = obs ++ one-hot label                         [B, input_dim]
//! h = relu(L3(relu(L2(relu(L1 x)))))               200 × 3
//! logits = actor(h) [B, 3],   value = critic(h) [B]
//! ```
//! Mask form: L1, L2, L3, actor, critic all masked (no bias). Plain form (PPO, EWC):
//! `orthogonal_` gain 1, heads ×1e-3, zero biases (SPEC §2.4); EWC_MH has one actor and one
//! critic head per task.

use ndarray::{Array1, ArrayD, ArrayView1, ArrayView2, ArrayViewD, Axis};
use rand::Rng;

use super::dense::{Act, Dense};
use super::impl_network;
use super::store::{LayerSpec, ParamStore};
use crate::buffer::Buffer;
use crate::error::{Error, Result, check_shape};
use crate::init::orthogonal;
use crate::matmul::Threads;

/// Sizes of an [`MlpActorCritic`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MlpConfig {
    /// Observation width plus label width (CT8 152, CT12 156, CT8MD 204, MG10 157).
    pub input_dim: usize,
    /// Hidden widths, each followed by ReLU.
    pub hidden: Vec<usize>,
    /// Number of discrete actions.
    pub n_actions: usize,
}

impl MlpConfig {
    /// SPEC §2.1: hidden 200 × 3, 3 actions.
    pub fn ctgraph_minigrid(input_dim: usize) -> Self {
        Self {
            input_dim,
            hidden: vec![200, 200, 200],
            n_actions: 3,
        }
    }

    /// Effective-weight shapes of the mask form, in order: hidden layers, actor, critic.
    pub fn masked_shapes(&self) -> Vec<Vec<usize>> {
        self.layers().into_iter().map(|l| l.weight_shape).collect()
    }

    /// The matrix-product FLOPs of a forward and backward pass over `batch` rows.
    pub fn product_flops(&self, batch: usize) -> super::ProductFlops {
        let mut flops = super::ProductFlops::default();
        for (l, spec) in self.layers().iter().enumerate() {
            let [out, inner] = spec.weight_shape[..] else {
                unreachable!("linear layers have 2-D weights")
            };
            // Both heads read the last hidden layer; only L1 reads the data.
            flops.add(batch, inner, out, l == 0);
        }
        flops
    }

    fn layers(&self) -> Vec<LayerSpec> {
        const NAMES: [&str; 8] = ["l1", "l2", "l3", "l4", "l5", "l6", "l7", "l8"];
        let mut layers = Vec::new();
        let mut width = self.input_dim;
        for (i, &h) in self.hidden.iter().enumerate() {
            layers.push(LayerSpec::new(NAMES[i], &[h, width]));
            width = h;
        }
        layers.push(LayerSpec::new("actor", &[self.n_actions, width]));
        layers.push(LayerSpec::new("critic", &[1, width]));
        layers
    }

    fn validate(&self) -> Result<()> {
        if self.hidden.is_empty() || self.hidden.len() > 8 {
            return Err(Error::value(
                "mlp hidden layers",
                self.hidden.len(),
                "must be 1..=8",
            ));
        }
        if self.input_dim == 0 || self.n_actions == 0 || self.hidden.contains(&0) {
            return Err(Error::value(
                "mlp sizes",
                format!("{self:?}"),
                "every width must be positive",
            ));
        }
        Ok(())
    }
}

/// Logits and values of a batch, borrowed from the network's buffers.
#[derive(Debug, Clone)]
pub struct PolicyValue<'a> {
    /// Action logits `[B, A]`.
    pub logits: ArrayView2<'a, f32>,
    /// State values `[B]`.
    pub value: ArrayView1<'a, f32>,
}

/// The §2.1 actor-critic MLP in mask or plain form.
#[derive(Debug, Clone)]
pub struct MlpActorCritic {
    config: MlpConfig,
    store: ParamStore,
    threads: Threads,
    input: Buffer,
    body: Vec<Dense>,
    actor: Dense,
    critic: Dense,
    /// The critic's input gradient, added to the actor's.
    d_critic_in: Buffer,
}

impl MlpActorCritic {
    /// Mask form: every layer takes an effective weight.
    pub fn masked(config: MlpConfig) -> Result<Self> {
        config.validate()?;
        let n_body = config.hidden.len();
        Ok(Self::with_store(
            ParamStore::masked(config.layers(), n_body),
            config,
        ))
    }

    /// Plain form with `n_heads` actor/critic head pairs (1, or K for EWC_MH), initialised
    /// as `layer_init`: orthogonal gain 1, heads ×1e-3, zero bias.
    pub fn plain(config: MlpConfig, n_heads: usize, rng: &mut impl Rng) -> Result<Self> {
        config.validate()?;
        let n_body = config.hidden.len();
        let store = ParamStore::plain(
            config.layers(),
            n_body,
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

    fn with_store(store: ParamStore, config: MlpConfig) -> Self {
        let mut width = config.input_dim;
        let body = config
            .hidden
            .iter()
            .map(|&h| {
                let d = Dense::new(width, h, Act::Relu);
                width = h;
                d
            })
            .collect();
        Self {
            actor: Dense::new(width, config.n_actions, Act::Identity),
            critic: Dense::new(width, 1, Act::Identity),
            config,
            store,
            threads: Threads::single(),
            input: Buffer::new(),
            body,
            d_critic_in: Buffer::new(),
        }
    }

    /// The sizes.
    pub fn config(&self) -> &MlpConfig {
        &self.config
    }

    /// Logits and value for `x` (`[B, input_dim]`), keeping activations for `backward`.
    pub fn forward(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        x: ArrayView2<'_, f32>,
    ) -> Result<PolicyValue<'_>> {
        self.store.check_effective(effective)?;
        check_shape("mlp input", x.shape(), &[x.nrows(), self.config.input_dim])?;
        self.input.reshape(x.shape());
        self.input.view2_mut().assign(&x);
        let n_body = self.body.len();
        for l in 0..n_body {
            let (done, rest) = self.body.split_at_mut(l);
            let x = if l == 0 {
                self.input.view2()
            } else {
                done[l - 1].y.view2()
            };
            rest[0].forward(
                x,
                self.store.weight(effective, l),
                self.store.bias(l),
                self.threads,
            )?;
        }
        let h = self.body[n_body - 1].y.view2();
        self.actor.forward(
            h,
            self.store.weight(effective, n_body),
            self.store.bias(n_body),
            self.threads,
        )?;
        self.critic.forward(
            h,
            self.store.weight(effective, n_body + 1),
            self.store.bias(n_body + 1),
            self.threads,
        )?;
        Ok(PolicyValue {
            logits: self.actor.y.view2(),
            value: self.critic.y.view2().index_axis_move(Axis(1), 0),
        })
    }

    /// Gradients of the last forward's loss given `d_logits` (`[B, A]`) and `d_value`
    /// (`[B]`); aligned with `effective` (mask form) or [`super::Network::params`] (plain).
    pub fn backward(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        d_logits: ArrayView2<'_, f32>,
        d_value: ArrayView1<'_, f32>,
    ) -> Result<&[ArrayD<f32>]> {
        self.store.check_effective(effective)?;
        let batch = self.input.shape()[0];
        check_shape(
            "mlp d_logits",
            d_logits.shape(),
            &[batch, self.config.n_actions],
        )?;
        check_shape("mlp d_value", d_value.shape(), &[batch])?;
        self.store.zero_inactive_head_grads();
        let n_body = self.body.len();
        let threads = self.threads;
        self.actor.dy.view2_mut().assign(&d_logits);
        self.critic
            .dy
            .view2_mut()
            .index_axis_mut(Axis(1), 0)
            .assign(&d_value);
        self.d_critic_in
            .reshape(&[batch, self.actor.lin.in_features]);
        {
            let last = &mut self.body[n_body - 1];
            let (w, dw, db) = self.store.backward_refs(effective, n_body);
            self.actor.backward(
                last.y.view2(),
                w,
                Some(last.dy.view2_mut()),
                dw,
                db,
                threads,
            )?;
            let (w, dw, db) = self.store.backward_refs(effective, n_body + 1);
            self.critic.backward(
                last.y.view2(),
                w,
                Some(self.d_critic_in.view2_mut()),
                dw,
                db,
                threads,
            )?;
            last.dy
                .view2_mut()
                .zip_mut_with(&self.d_critic_in.view2(), |a, &b| *a += b);
        }
        for l in (0..n_body).rev() {
            let (before, rest) = self.body.split_at_mut(l);
            let (w, dw, db) = self.store.backward_refs(effective, l);
            match before.last_mut() {
                Some(prev) => rest[0].backward(
                    prev.y.view2(),
                    w,
                    Some(prev.dy.view2_mut()),
                    dw,
                    db,
                    threads,
                )?,
                None => rest[0].backward(self.input.view2(), w, None, dw, db, threads)?,
            }
        }
        Ok(self.store.grads())
    }
}

impl_network!(
    MlpActorCritic,
    fn set_team(&mut self, team: Option<std::sync::Arc<crate::team::Team>>) {
        for d in self
            .body
            .iter_mut()
            .chain([&mut self.actor, &mut self.critic])
        {
            d.team = team.clone();
        }
    }
);
