//! The ProcGen network (SPEC §2.3, appendix Table 18): the Nature CNN with the clipped previous
//! reward and the one-hot previous action concatenated before the heads.
//!
//! ```text
//! x: [B, 3, 64, 64] = frame / 255
//! conv1 3→32 k8 s4 → 32×15×15, relu;  conv2 32→64 k4 s2 → 64×6×6, relu;
//! conv3 64→64 k3 s1 → 64×4×4, relu;   flatten (c·16 + h·4 + w) → 1024
//! h = relu(fc h) [B, 512];  z = [h, clamp(prev_reward, −1, 1), one_hot(prev_action, 15)] [B, 528]
//! logits = policy(z) [B, 15];  value = baseline(z) [B]
//! ```
//! Mask order: conv1, conv2, conv3, fc, policy, baseline (conv weights `[O, C, k, k]`).
//! Plain form (IMPALA baseline, SPEC §2.4): PyTorch default init, weights and biases
//! U(±1/√fan_in), heads not scaled. Conv activations are stored channels-last (NHWC);
//! see [`crate::layers::conv`].

use ndarray::{
    Array1, Array2, ArrayD, ArrayView1, ArrayView2, ArrayView4, ArrayViewD, ArrayViewMut2, Axis, s,
};
use rand::Rng;

use super::dense::{Act, Dense};
use super::impl_network;
use super::mlp::PolicyValue;
use super::store::{LayerSpec, ParamStore};
use crate::buffer::Buffer;
use crate::error::{Error, Result, check_shape};
use crate::init::{default_bias, kaiming_uniform};
use crate::layers::conv::{BlockScratch, nhwc_view, nhwc_view_mut};
use crate::layers::{
    Conv2d, SpaceToDepthConv, flatten_nchw, relu_backward, relu_inplace, unflatten_nchw,
};
use crate::matmul::Threads;

/// Sizes of a [`NatureCnn`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NatureCnnConfig {
    /// Input channels (3, RGB).
    pub in_channels: usize,
    /// Input height and width (64).
    pub image_size: usize,
    /// Discrete actions (15); also the width of the previous-action one-hot.
    pub n_actions: usize,
    /// Width of the fc layer (512).
    pub fc: usize,
}

impl NatureCnnConfig {
    /// SPEC §2.3: 3×64×64, 15 actions, fc 512.
    pub fn procgen() -> Self {
        Self {
            in_channels: 3,
            image_size: 64,
            n_actions: 15,
            fc: 512,
        }
    }

    /// Effective-weight shapes of the mask form, in order.
    pub fn masked_shapes(&self) -> Vec<Vec<usize>> {
        self.geometry()
            .map(|g| g.layers(self).into_iter().map(|l| l.weight_shape).collect())
            .unwrap_or_default()
    }

    /// The matrix-product FLOPs of a forward and backward pass over `batch` frames: each conv
    /// as its im2col product (`[B·H'·W', C·k·k] × [C·k·k, O]`), then fc and both heads.
    pub fn product_flops(&self, batch: usize) -> Result<super::ProductFlops> {
        let geom = self.geometry()?;
        let mut flops = super::ProductFlops::default();
        for (l, conv) in geom.convs.iter().enumerate() {
            let (oh, ow) = geom.hw[l + 1];
            let patch = conv.in_channels * conv.kernel * conv.kernel;
            flops.add(batch * oh * ow, patch, conv.out_channels, l == 0);
        }
        for spec in &geom.layers(self)[FC..] {
            let [out, inner] = spec.weight_shape[..] else {
                unreachable!("fc and heads have 2-D weights")
            };
            flops.add(batch, inner, out, false);
        }
        Ok(flops)
    }

    fn geometry(&self) -> Result<Geometry> {
        let convs = [
            Conv2d::new(self.in_channels, 32, 8, 4, 0),
            Conv2d::new(32, 64, 4, 2, 0),
            Conv2d::new(64, 64, 3, 1, 0),
        ];
        let mut hw = [(0, 0); 4];
        hw[0] = (self.image_size, self.image_size);
        for (i, c) in convs.iter().enumerate() {
            hw[i + 1] = c.output_hw(hw[i].0, hw[i].1)?;
        }
        if self.n_actions == 0 || self.fc == 0 {
            return Err(Error::value(
                "nature cnn sizes",
                format!("{self:?}"),
                "every width must be positive",
            ));
        }
        let first = SpaceToDepthConv::new(convs[0], hw[0].0, hw[0].1);
        Ok(Geometry { convs, hw, first })
    }
}

#[derive(Debug, Clone)]
struct Geometry {
    convs: [Conv2d; 3],
    /// Spatial size of the input of conv1 and of each conv output.
    hw: [(usize, usize); 4],
    /// conv1 without im2col, when its geometry allows (ProcGen's does).
    first: Option<SpaceToDepthConv>,
}

impl Geometry {
    fn flat(&self) -> usize {
        let (h, w) = self.hw[3];
        self.convs[2].out_channels * h * w
    }

    fn layers(&self, cfg: &NatureCnnConfig) -> Vec<LayerSpec> {
        let z = cfg.fc + 1 + cfg.n_actions;
        vec![
            LayerSpec::new("conv1", &self.convs[0].weight_shape()),
            LayerSpec::new("conv2", &self.convs[1].weight_shape()),
            LayerSpec::new("conv3", &self.convs[2].weight_shape()),
            LayerSpec::new("fc", &[cfg.fc, self.flat()]),
            LayerSpec::new("policy", &[cfg.n_actions, z]),
            LayerSpec::new("baseline", &[1, z]),
        ]
    }
}

/// The im2col block of an inference-only forward: past L2 but well within a core's share
/// of L3 (at batch 64 on the Zen 5 VM, 1 MB and 2 MB blocks ran the forward 6–9% faster
/// than the whole-batch matrices; 512 KB, 4%).
pub const INFERENCE_COLS_BYTES: usize = 2 * 1024 * 1024;

/// The im2col block of a training pass, per thread: the backward pass holds a block's rows
/// and their gradient at once.
pub const TRAIN_COLS_BYTES: usize = 1024 * 1024;

/// Weight sets whose patch-order conv weights a pinned network keeps: a ProcGen snapshot's
/// twelve tasks fit.
pub const PATCH_CACHE_SETS: usize = 16;

/// Patch-order conv weights of pinned weight sets, by the addresses of their conv weights.
#[derive(Debug, Default)]
struct PatchCache {
    sets: Vec<([usize; 3], [Array2<f32>; 3])>,
}

impl PatchCache {
    fn find(&self, key: [usize; 3]) -> Option<usize> {
        self.sets.iter().position(|(k, _)| *k == key)
    }

    fn insert(&mut self, key: [usize; 3], wp: [Array2<f32>; 3]) {
        if self.sets.len() == PATCH_CACHE_SETS {
            self.sets.remove(0);
        }
        self.sets.push((key, wp));
    }
}

/// A copy's weights live at other addresses: it starts empty.
impl Clone for PatchCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

const FC: usize = 3;
const POLICY: usize = 4;
const BASELINE: usize = 5;

/// The §2.3 network in mask or plain form.
#[derive(Debug, Clone)]
pub struct NatureCnn {
    config: NatureCnnConfig,
    geom: Geometry,
    store: ParamStore,
    threads: Threads,
    batch: usize,
    /// Forward passes keep nothing for a backward pass ([`Self::set_inference_only`]).
    inference_only: bool,
    /// The weights passed in never change in place ([`Self::set_pinned_weights`]).
    pinned: bool,
    /// Patch-order conv weights of pinned weight sets.
    patch_cache: PatchCache,
    /// Whether the last forward pass kept what `backward` needs.
    kept_for_backward: bool,
    /// u8 frames converted to f32 / 255, stored `[B, H, W, C]`.
    frames: Buffer,
    /// conv1's input rearranged space-to-depth ([`SpaceToDepthConv`]), kept for its backward.
    first_input: Buffer,
    /// One im2col scratch block per thread, shared by the conv layers.
    conv_scratch: Vec<BlockScratch>,
    /// Per conv layer: the weight in patch order (`Conv2d::weight_to_patch_order`) and its
    /// gradient before it is turned back.
    wp: [Buffer; 3],
    d_wp: Buffer,
    /// Per conv layer: output (NHWC) and output gradient.
    y: [Buffer; 3],
    dy: [Buffer; 3],
    flat: Buffer,
    d_flat: Buffer,
    fc: Dense,
    concat: Buffer,
    d_concat: Buffer,
    d_scratch: Buffer,
    policy: Dense,
    baseline: Dense,
    /// Terms added to the pre-activations of the forward passes ([`Self::set_lateral`]).
    lateral: LateralSlot,
}

/// A forward pass's [`Lateral`] terms; a clone starts without them, as a [`Buffer`] does
/// (snapshots clone the network after every learner step).
#[derive(Debug, Default)]
struct LateralSlot(Option<Lateral>);

impl Clone for LateralSlot {
    fn clone(&self) -> Self {
        Self(None)
    }
}

/// Terms added to a [`NatureCnn`]'s pre-activations (Progress & Compress's lateral
/// connections from the knowledge base, SPEC §5.4), one row per output row as the layer
/// stores it: conv outputs as NHWC rows `[B·H'·W', 64]`, fc `[B, 512]`, policy `[B, A]`,
/// baseline `[B]`. The first conv has none.
#[derive(Debug, Clone)]
pub struct Lateral {
    /// conv2 (32→64 k4 s2) and conv3 (64→64 k3 s1).
    pub convs: [Array2<f32>; 2],
    pub fc: Array2<f32>,
    pub policy: Array2<f32>,
    pub baseline: Array1<f32>,
}

/// A [`NatureCnn`]'s activations after its last forward pass: what each layer after the
/// first read as input (NHWC rows for the convs).
#[derive(Debug, Clone, Copy)]
pub struct Activations<'a> {
    /// ReLU(conv1) `[B·15·15, 32]` and ReLU(conv2) `[B·6·6, 64]`: conv2's and conv3's inputs.
    pub convs: [ArrayView2<'a, f32>; 2],
    /// The flattened conv features `[B, 1024]` (PyTorch's `c·16 + h·4 + w` order): fc's input.
    pub flat: ArrayView2<'a, f32>,
    /// `[ReLU(fc), clamp(r), one_hot(a)]` `[B, 528]`: the heads' input.
    pub core: ArrayView2<'a, f32>,
}

/// The loss gradients w.r.t. the pre-activations of the layers a [`Lateral`] feeds, after a
/// [`NatureCnn::backward`] (the heads' are the `d_logits` and `d_value` given to it).
#[derive(Debug, Clone, Copy)]
pub struct PreActivationGrads<'a> {
    /// conv2 and conv3, NHWC rows.
    pub convs: [ArrayView2<'a, f32>; 2],
    pub fc: ArrayView2<'a, f32>,
}

impl NatureCnn {
    /// Mask form.
    pub fn masked(config: NatureCnnConfig) -> Result<Self> {
        let geom = config.geometry()?;
        let store = ParamStore::masked(geom.layers(&config), FC + 1);
        Ok(Self::with_store(store, geom, config))
    }

    /// Plain form (`n_heads` head sets), PyTorch default init.
    pub fn plain(config: NatureCnnConfig, n_heads: usize, rng: &mut impl Rng) -> Result<Self> {
        let geom = config.geometry()?;
        let store = ParamStore::plain(
            geom.layers(&config),
            FC + 1,
            n_heads,
            rng,
            &mut |spec, _, rng| {
                let fan_in = spec.fan_in();
                (
                    kaiming_uniform(&spec.weight_shape, fan_in, rng),
                    default_bias(spec.weight_shape[0], fan_in, rng),
                )
            },
        )?;
        Ok(Self::with_store(store, geom, config))
    }

    fn with_store(store: ParamStore, geom: Geometry, config: NatureCnnConfig) -> Self {
        let z = config.fc + 1 + config.n_actions;
        Self {
            fc: Dense::new(geom.flat(), config.fc, Act::Relu),
            policy: Dense::new(z, config.n_actions, Act::Identity),
            baseline: Dense::new(z, 1, Act::Identity),
            config,
            geom,
            store,
            threads: Threads::all_cores(),
            batch: 0,
            inference_only: false,
            pinned: false,
            patch_cache: PatchCache::default(),
            kept_for_backward: false,
            frames: Buffer::new(),
            first_input: Buffer::new(),
            conv_scratch: Vec::new(),
            wp: Default::default(),
            d_wp: Buffer::new(),
            y: Default::default(),
            dy: Default::default(),
            flat: Buffer::new(),
            d_flat: Buffer::new(),
            concat: Buffer::new(),
            d_concat: Buffer::new(),
            d_scratch: Buffer::new(),
            lateral: LateralSlot(None),
        }
    }

    /// The terms the coming forward passes add to the pre-activations (`None`: nothing),
    /// until replaced. Their shapes are checked against each pass's batch.
    pub fn set_lateral(&mut self, lateral: Option<Lateral>) {
        self.lateral = LateralSlot(lateral);
    }

    /// The activations of the last forward pass.
    pub fn activations(&self) -> Activations<'_> {
        Activations {
            convs: [self.y[0].view2(), self.y[1].view2()],
            flat: self.flat.view2(),
            core: self.concat.view2(),
        }
    }

    /// The pre-activation gradients of the last backward pass.
    pub fn pre_activation_grads(&self) -> PreActivationGrads<'_> {
        PreActivationGrads {
            convs: [self.dy[1].view2(), self.dy[2].view2()],
            fc: self.fc.dy.view2(),
        }
    }

    /// The logits and values of the last forward pass.
    pub fn outputs(&self) -> PolicyValue<'_> {
        PolicyValue {
            logits: self.policy.y.view2(),
            value: self.baseline.y.view2().index_axis_move(Axis(1), 0),
        }
    }

    /// Whether forward passes are for inference only (actors, the evaluator): then the conv
    /// layers' im2col blocks are [`INFERENCE_COLS_BYTES`] (a training pass's are
    /// [`TRAIN_COLS_BYTES`] per thread: its backward makes them again from the kept layer
    /// inputs), and `backward` is an error. Off by default.
    pub fn set_inference_only(&mut self, inference_only: bool) {
        self.inference_only = inference_only;
    }

    /// A promise that the weights forward passes read (the effective weights passed in, or
    /// in plain form the network's own) never change in place while this network lives, as
    /// in a snapshot (`NetSnapshot`): each weight set's conv weights are then put in patch
    /// order once (kept by their addresses, up to [`PATCH_CACHE_SETS`] sets) instead of on
    /// every pass, where the permutation was 30–45% of a batch-1 forward. Off by default;
    /// turning it off forgets the kept copies, and a clone starts without them.
    pub fn set_pinned_weights(&mut self, pinned: bool) {
        self.pinned = pinned;
        if !pinned {
            self.patch_cache = PatchCache::default();
        }
    }

    /// The sizes.
    pub fn config(&self) -> &NatureCnnConfig {
        &self.config
    }

    /// Logits and value from u8 frames (logical `[B, C, H, W]`, any strides, e.g. an HWC
    /// buffer with permuted axes), divided by 255 here.
    pub fn forward_u8(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        frames: ArrayView4<'_, u8>,
        prev_reward: ArrayView1<'_, f32>,
        prev_action: &[usize],
    ) -> Result<PolicyValue<'_>> {
        let (b, c, h, w) = frames.dim();
        self.frames.reshape(&[b, h, w, c]);
        self.frames
            .view4_mut()
            .zip_mut_with(&frames.permuted_axes([0, 2, 3, 1]), |o, &v| {
                *o = f32::from(v) / 255.0
            });
        self.run_forward(effective, None, prev_reward, prev_action)
    }

    /// Logits and value from HWC frames with values 0..255 held as f32, each the first
    /// `H·W·C` entries of a row of `rows` (the layout of `RowNet` observation rows), divided
    /// by 255 here as torchbeast's `x.float() / 255.0`. The frames are copied straight into
    /// the channels-last input buffer, which is reused from call to call.
    pub fn forward_hwc_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        rows: ArrayView2<'_, f32>,
        prev_reward: ArrayView1<'_, f32>,
        prev_action: &[usize],
    ) -> Result<PolicyValue<'_>> {
        let (c, side) = (self.config.in_channels, self.config.image_size);
        let frame = c * side * side;
        if rows.ncols() < frame {
            return Err(Error::shape(
                "nature cnn frame rows",
                rows.shape(),
                &[rows.nrows(), frame],
            ));
        }
        self.frames.reshape(&[rows.nrows(), side, side, c]);
        let dst = self.frames.as_mut_slice().chunks_exact_mut(frame);
        for (dst, row) in dst.zip(rows.rows()) {
            let src = row.slice_move(s![..frame]);
            // From the slice where the row is contiguous, so that the division vectorises.
            match src.as_slice() {
                Some(src) => divide_by_255(dst, src),
                None => divide_by_255(dst, src),
            }
        }
        self.run_forward(effective, None, prev_reward, prev_action)
    }

    /// Logits and value from f32 frames already divided by 255 (logical `[B, C, H, W]`).
    pub fn forward(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        frames: ArrayView4<'_, f32>,
        prev_reward: ArrayView1<'_, f32>,
        prev_action: &[usize],
    ) -> Result<PolicyValue<'_>> {
        self.run_forward(effective, Some(frames), prev_reward, prev_action)
    }

    fn run_forward(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        frames: Option<ArrayView4<'_, f32>>,
        prev_reward: ArrayView1<'_, f32>,
        prev_action: &[usize],
    ) -> Result<PolicyValue<'_>> {
        self.store.check_effective(effective)?;
        let x = match &frames {
            Some(f) => f.view(),
            None => self.frames.view4().permuted_axes([0, 3, 1, 2]),
        };
        let b = x.shape()[0];
        let (c, side) = (self.config.in_channels, self.config.image_size);
        check_shape("nature cnn frames", x.shape(), &[b, c, side, side])?;
        check_shape("nature cnn prev_reward", prev_reward.shape(), &[b])?;
        if prev_action.len() != b {
            return Err(Error::count("nature cnn prev_action", prev_action.len(), b));
        }
        if let Some(&a) = prev_action.iter().find(|&&a| a >= self.config.n_actions) {
            return Err(Error::value(
                "prev_action",
                a,
                format!("must be < {}", self.config.n_actions),
            ));
        }
        self.batch = b;
        self.kept_for_backward = !self.inference_only;
        // Without the space-to-depth form the backward pass makes conv1's im2col rows again
        // from the frames, so a training forward keeps caller-given frames too.
        let x = match frames {
            Some(f) if !self.inference_only && self.geom.first.is_none() => {
                self.frames.reshape(&[b, side, side, c]);
                self.frames
                    .view4_mut()
                    .assign(&f.permuted_axes([0, 2, 3, 1]));
                self.frames.view4().permuted_axes([0, 3, 1, 2])
            }
            _ => x,
        };
        let t = self.threads;
        let block_bytes = if self.inference_only {
            INFERENCE_COLS_BYTES
        } else {
            TRAIN_COLS_BYTES
        };
        let key = self
            .pinned
            .then(|| [0, 1, 2].map(|l| self.store.weight(effective, l).as_ptr() as usize));
        let hit = key.and_then(|k| self.patch_cache.find(k));
        for l in 0..3 {
            let conv = self.geom.convs[l];
            let (oh, ow) = self.geom.hw[l + 1];
            let n = b * oh * ow;
            if !self.inference_only {
                self.dy[l].reshape(&[n, conv.out_channels]);
            }
            self.y[l].reshape(&[n, conv.out_channels]);
            self.wp[l].reshape(&[conv.out_channels, conv.patch_len()]);
            let (done, rest) = self.y.split_at_mut(l);
            let input = match l {
                0 => x.view(),
                _ => {
                    let (ih, iw) = self.geom.hw[l];
                    nhwc_view(done[l - 1].view2(), b, ih, iw)?
                }
            };
            if let (0, Some(first)) = (l, self.geom.first) {
                self.wp[0].reshape(&[conv.patch_len(), conv.out_channels]);
                let wb = match hit {
                    Some(i) => self.patch_cache.sets[i].1[0].view(),
                    None => {
                        let w = conv_weight(self.store.weight(effective, 0))?;
                        first.weight_to_blocks(w, self.wp[0].view2_mut())?;
                        self.wp[0].view2()
                    }
                };
                self.first_input.reshape(&[first.input_len(b)]);
                first.rearrange(x, self.first_input.as_mut_slice(), t)?;
                first.forward(
                    self.first_input.as_slice(),
                    b,
                    wb,
                    self.store.bias(0),
                    rest[0].view2_mut(),
                    block_bytes,
                    &mut self.conv_scratch,
                    t,
                )?;
                relu_inplace(rest[0].view2_mut());
                continue;
            }
            let wp = match hit {
                Some(i) => self.patch_cache.sets[i].1[l].view(),
                None => {
                    let w = conv_weight(self.store.weight(effective, l))?;
                    conv.weight_to_patch_order(w, self.wp[l].view2_mut())?;
                    self.wp[l].view2()
                }
            };
            conv.forward_in_blocks(
                input,
                wp,
                self.store.bias(l),
                rest[0].view2_mut(),
                block_bytes,
                &mut self.conv_scratch,
                t,
            )?;
            if let (Some(lat), 1..) = (&self.lateral.0, l) {
                add_lateral("conv", rest[0].view2_mut(), lat.convs[l - 1].view())?;
            }
            relu_inplace(rest[0].view2_mut());
        }
        if let (Some(key), None) = (key, hit) {
            let wp = [0, 1, 2].map(|l| self.wp[l].view2().to_owned());
            self.patch_cache.insert(key, wp);
        }
        let (h3, w3) = self.geom.hw[3];
        self.flat.reshape(&[b, self.geom.flat()]);
        flatten_nchw(
            nhwc_view(self.y[2].view2(), b, h3, w3)?,
            self.flat.view2_mut(),
        )?;
        self.fc.forward_plus(
            self.flat.view2(),
            self.store.weight(effective, FC),
            self.store.bias(FC),
            self.lateral.0.as_ref().map(|l| l.fc.view()),
            t,
        )?;

        let (fc, n_act) = (self.config.fc, self.config.n_actions);
        self.concat.reshape(&[b, fc + 1 + n_act]);
        let mut z = self.concat.view2_mut();
        z.slice_mut(s![.., ..fc]).assign(&self.fc.y.view2());
        z.slice_mut(s![.., fc + 1..]).fill(0.0);
        for (row, (&r, &a)) in prev_reward.iter().zip(prev_action).enumerate() {
            z[[row, fc]] = r.clamp(-1.0, 1.0);
            z[[row, fc + 1 + a]] = 1.0;
        }
        let z = self.concat.view2();
        self.policy.forward(
            z,
            self.store.weight(effective, POLICY),
            self.store.bias(POLICY),
            t,
        )?;
        self.baseline.forward(
            z,
            self.store.weight(effective, BASELINE),
            self.store.bias(BASELINE),
            t,
        )?;
        if let Some(lat) = &self.lateral.0 {
            add_lateral("policy", self.policy.y.view2_mut(), lat.policy.view())?;
            let value = self.baseline.y.view2_mut().index_axis_move(Axis(1), 0);
            add_lateral(
                "baseline",
                value.insert_axis(Axis(1)),
                lat.baseline.view().insert_axis(Axis(1)),
            )?;
        }
        Ok(self.outputs())
    }

    /// Gradients given `d_logits` (`[B, A]`) and `d_value` (`[B]`). No gradient flows to the
    /// frames, the reward or the action.
    pub fn backward(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        d_logits: ArrayView2<'_, f32>,
        d_value: ArrayView1<'_, f32>,
    ) -> Result<&[ArrayD<f32>]> {
        self.store.check_effective(effective)?;
        if !self.kept_for_backward {
            return Err(Error::value(
                "nature cnn backward",
                "after an inference-only forward",
                "needs a forward with set_inference_only(false)",
            ));
        }
        let b = self.batch;
        check_shape(
            "nature cnn d_logits",
            d_logits.shape(),
            &[b, self.config.n_actions],
        )?;
        check_shape("nature cnn d_value", d_value.shape(), &[b])?;
        self.store.zero_inactive_head_grads();
        let t = self.threads;
        let fc = self.config.fc;

        self.policy.dy.view2_mut().assign(&d_logits);
        self.baseline
            .dy
            .view2_mut()
            .index_axis_mut(Axis(1), 0)
            .assign(&d_value);
        self.d_concat.reshape(self.concat.shape());
        self.d_scratch.reshape(self.concat.shape());
        let (w, dw, db) = self.store.backward_refs(effective, POLICY);
        self.policy.backward(
            self.concat.view2(),
            w,
            Some(self.d_concat.view2_mut()),
            dw,
            db,
            t,
        )?;
        let (w, dw, db) = self.store.backward_refs(effective, BASELINE);
        self.baseline.backward(
            self.concat.view2(),
            w,
            Some(self.d_scratch.view2_mut()),
            dw,
            db,
            t,
        )?;
        let d_h = self.d_concat.view2();
        let d_h2 = self.d_scratch.view2();
        let mut fc_dy = self.fc.dy.view2_mut();
        ndarray::Zip::from(&mut fc_dy)
            .and(&d_h.slice(s![.., ..fc]))
            .and(&d_h2.slice(s![.., ..fc]))
            .for_each(|o, &a, &c| *o = a + c);

        self.d_flat.reshape(self.flat.shape());
        let (w, dw, db) = self.store.backward_refs(effective, FC);
        self.fc.backward(
            self.flat.view2(),
            w,
            Some(self.d_flat.view2_mut()),
            dw,
            db,
            t,
        )?;
        let (h3, w3) = self.geom.hw[3];
        unflatten_nchw(
            self.d_flat.view2(),
            nhwc_view_mut(self.dy[2].view2_mut(), b, h3, w3)?,
        )?;

        for l in (0..3).rev() {
            let conv = self.geom.convs[l];
            relu_backward(self.y[l].view2(), self.dy[l].view2_mut())?;
            let (ih, iw) = self.geom.hw[l];
            let (lower, upper) = self.dy.split_at_mut(l);
            let dx = match lower.last_mut() {
                Some(prev_dy) => Some(nhwc_view_mut(prev_dy.view2_mut(), b, ih, iw)?),
                None => None,
            };
            let (w, dw, db) = self.store.backward_refs(effective, l);
            if let (0, Some(first)) = (l, self.geom.first) {
                self.d_wp.reshape(&[conv.patch_len(), conv.out_channels]);
                first.backward(
                    self.first_input.as_slice(),
                    b,
                    upper[0].view2(),
                    self.d_wp.view2_mut(),
                    db,
                    TRAIN_COLS_BYTES,
                    &mut self.conv_scratch,
                    t,
                )?;
                first.grad_from_blocks(self.d_wp.view2(), conv_grad(dw)?)?;
                continue;
            }
            let x = match l {
                0 => self.frames.view4().permuted_axes([0, 3, 1, 2]),
                _ => nhwc_view(self.y[l - 1].view2(), b, ih, iw)?,
            };
            // Made again rather than trusted from the forward pass: `effective` is this
            // call's argument.
            conv.weight_to_patch_order(conv_weight(w)?, self.wp[l].view2_mut())?;
            self.d_wp.reshape(self.wp[l].shape());
            conv.backward_in_blocks(
                x,
                self.wp[l].view2(),
                upper[0].view2(),
                dx,
                self.d_wp.view2_mut(),
                db,
                TRAIN_COLS_BYTES,
                &mut self.conv_scratch,
                t,
            )?;
            conv.grad_from_patch_order(self.d_wp.view2(), conv_grad(dw)?)?;
        }
        Ok(self.store.grads())
    }
}

impl_network!(NatureCnn);

/// `y += lateral`, the shapes checked.
fn add_lateral(
    what: &str,
    mut y: ArrayViewMut2<'_, f32>,
    lateral: ArrayView2<'_, f32>,
) -> Result<()> {
    check_shape(
        &format!("nature cnn lateral {what}"),
        lateral.shape(),
        y.shape(),
    )?;
    y += &lateral;
    Ok(())
}

/// `dst ← src / 255`, torchbeast's `x.float() / 255.0`.
fn divide_by_255<'a>(dst: &mut [f32], src: impl IntoIterator<Item = &'a f32>) {
    dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v / 255.0);
}

/// `[O, C, k, k]` (standard layout) as `[O, C·k·k]`.
fn conv_weight(w: ArrayViewD<'_, f32>) -> Result<ArrayView2<'_, f32>> {
    let o = w.shape()[0];
    let k = w.len() / o.max(1);
    w.into_shape_with_order((o, k)).map_err(|_| {
        Error::value(
            "conv weight",
            "non-contiguous view",
            "must be in standard layout",
        )
    })
}

fn conv_grad(w: ndarray::ArrayViewMutD<'_, f32>) -> Result<ArrayViewMut2<'_, f32>> {
    let o = w.shape()[0];
    let k = w.len() / o.max(1);
    w.into_shape_with_order((o, k)).map_err(|_| {
        Error::value(
            "conv gradient",
            "non-contiguous view",
            "must be in standard layout",
        )
    })
}
