//! Progress & Compress's two columns (SPEC §5.4; CORA `ProgressAndCompressNet`): a knowledge
//! base (KB) and an active column (AC), both the ProcGen [`NatureCnn`] in plain form, and
//! lateral adaptors that feed the KB's activations into the AC.
//!
//! ```text
//! KB forward (its activations kept):  h1, h2, flat, core = the KB's inputs to conv2, conv3, fc, heads
//! adaptor ℓ:   a_ℓ = U_ℓ(ReLU(V_ℓ(KB input of layer ℓ)))      V: a fresh copy of layer ℓ, U: 1×1 / square linear
//! AC forward:  layer ℓ's pre-activation += a_ℓ              for ℓ = conv2, conv3, fc, policy, baseline
//! ```
//! The AC's first conv has no adaptor (its input is the frame). Nothing flows back into the
//! KB from the AC's loss: the AC's backward fills the AC's and the adaptors' gradients; the
//! KB trains on its own forward and backward ([`NatureCnn`]'s).
//!
//! Parameters, in CORA's `named_parameters()` order: the KB's 12 (`knowledge_base.…`), the
//! AC's 12 (`_active_column.…`), then the 20 adaptor tensors (`_active_column._adaptor_params.i`),
//! per adaptor V.weight, V.bias, U.weight, U.bias, adaptors in the order conv2, conv3, fc,
//! policy, baseline. The adaptor weights keep PyTorch's shapes (U of a conv is `[O, O, 1, 1]`).

use std::sync::{Arc, Mutex};

use ndarray::{Array1, Array2, ArrayD, ArrayView1, ArrayView2, ArrayViewD, ArrayViewMutD, Axis};
use rand::Rng;

use super::dense::{Act, Dense};
use super::nature_cnn::{Activations, INFERENCE_COLS_BYTES, Lateral};
use super::{NatureCnn, NatureCnnConfig, Network};
use crate::buffer::Buffer;
use crate::error::{Error, Result, check_shape};
use crate::infer::{Policy, RowNet};
use crate::init::{default_bias, kaiming_uniform};
use crate::layers::conv::{BlockScratch, nhwc_view};
use crate::layers::{Conv2d, relu_backward, relu_inplace};
use crate::matmul::Threads;

/// Tensors of each column.
pub const COLUMN_TENSORS: usize = 12;
/// Adaptor tensors (5 adaptors × V.w, V.b, U.w, U.b).
pub const ADAPTOR_TENSORS: usize = 20;

/// The two columns and their adaptors.
#[derive(Debug, Clone)]
pub struct ProgressCompressNet {
    config: NatureCnnConfig,
    kb: NatureCnn,
    ac: NatureCnn,
    adaptors: Adaptors,
    /// The KB's logits and values of the last [`Self::forward_rows`].
    kb_out: (Array2<f32>, Array1<f32>),
    threads: Threads,
}

impl ProgressCompressNet {
    /// Both columns and the adaptors at PyTorch's default init (U(±1/√fan_in) for weights
    /// and biases), drawn KB, AC, adaptors.
    pub fn new(config: NatureCnnConfig, rng: &mut impl Rng) -> Result<Self> {
        let kb = NatureCnn::plain(config.clone(), 1, rng)?;
        let ac = NatureCnn::plain(config.clone(), 1, rng)?;
        let adaptors = Adaptors::new(&config, rng);
        Ok(Self {
            config,
            kb,
            ac,
            adaptors,
            kb_out: (Array2::zeros((0, 0)), Array1::zeros(0)),
            threads: Threads::all_cores(),
        })
    }

    pub fn config(&self) -> &NatureCnnConfig {
        &self.config
    }

    pub fn knowledge_base(&self) -> &NatureCnn {
        &self.kb
    }

    pub fn knowledge_base_mut(&mut self) -> &mut NatureCnn {
        &mut self.kb
    }

    pub fn active_column(&self) -> &NatureCnn {
        &self.ac
    }

    pub fn active_column_mut(&mut self) -> &mut NatureCnn {
        &mut self.ac
    }

    /// The 20 adaptor tensors (module documentation's order).
    pub fn adaptor_params(&self) -> &[ArrayD<f32>] {
        &self.adaptors.params
    }

    pub fn adaptor_params_mut(&mut self) -> &mut [ArrayD<f32>] {
        &mut self.adaptors.params
    }

    /// The adaptors' gradients of the last [`Self::backward`].
    pub fn adaptor_grads(&self) -> &[ArrayD<f32>] {
        &self.adaptors.grads
    }

    pub fn adaptor_grads_mut(&mut self) -> &mut [ArrayD<f32>] {
        &mut self.adaptors.grads
    }

    pub fn adaptor_params_and_grads_mut(&mut self) -> (&mut [ArrayD<f32>], &[ArrayD<f32>]) {
        (&mut self.adaptors.params, &self.adaptors.grads)
    }

    /// Every parameter, KB then AC then adaptors (44 tensors), copied.
    pub fn params(&self) -> Vec<ArrayD<f32>> {
        let mut all = self.kb.params().to_vec();
        all.extend_from_slice(self.ac.params());
        all.extend_from_slice(&self.adaptors.params);
        all
    }

    /// CORA's names of [`Self::params`].
    pub fn param_names(&self) -> Vec<String> {
        let column = self.kb.param_names();
        let mut names: Vec<String> = column
            .iter()
            .map(|n| format!("knowledge_base.{n}"))
            .collect();
        names.extend(column.iter().map(|n| format!("_active_column.{n}")));
        names.extend((0..ADAPTOR_TENSORS).map(|i| format!("_active_column._adaptor_params.{i}")));
        names
    }

    /// Sets every parameter from `params` (the order and shapes of [`Self::params`]).
    pub fn set_params(&mut self, params: &[ArrayD<f32>]) -> Result<()> {
        let own: Vec<Vec<usize>> = (self.kb.params().iter())
            .chain(self.ac.params())
            .chain(&self.adaptors.params)
            .map(|p| p.shape().to_vec())
            .collect();
        let given: Vec<Vec<usize>> = params.iter().map(|p| p.shape().to_vec()).collect();
        if given != own {
            return Err(Error::value(
                "progress & compress params",
                format!("{given:?}"),
                format!("the network's shapes are {own:?}"),
            ));
        }
        let (kb, rest) = params.split_at(COLUMN_TENSORS);
        let (ac, adaptors) = rest.split_at(COLUMN_TENSORS);
        self.kb.params_mut().clone_from_slice(kb);
        self.ac.params_mut().clone_from_slice(ac);
        self.adaptors.params.clone_from_slice(adaptors);
        Ok(())
    }

    /// Re-initialises the AC's 12 tensors at PyTorch's default init. The KB and the adaptors
    /// keep theirs: CORA's `reset` applies `reset_parameters` through `Module.apply`, which
    /// never reaches the adaptors (held in a plain dict).
    pub fn reset_active_column(&mut self, rng: &mut impl Rng) -> Result<()> {
        let fresh = NatureCnn::plain(self.config.clone(), 1, rng)?;
        self.ac.params_mut().clone_from_slice(fresh.params());
        Ok(())
    }

    /// The AC's logits and values for observation rows (the ProcGen rows of
    /// [`RowNet::forward_rows`]): the KB's forward first (kept, with its outputs in
    /// [`Self::knowledge_base_outputs`]), then the adaptors, then the AC with their terms.
    pub fn forward_rows(&mut self, obs: ArrayView2<'_, f32>) -> Result<(Array2<f32>, Array1<f32>)> {
        self.kb_out = self.kb.forward_rows(&[], obs)?;
        let lateral = self.adaptors.forward(self.kb.activations(), self.threads)?;
        self.ac.set_lateral(Some(lateral));
        self.ac.forward_rows(&[], obs)
    }

    /// The KB's logits `[B, A]` and values `[B]` of the last [`Self::forward_rows`], whose
    /// activations the KB still holds: a KB backward may follow.
    pub fn knowledge_base_outputs(&self) -> (&Array2<f32>, &Array1<f32>) {
        (&self.kb_out.0, &self.kb_out.1)
    }

    /// The AC's and the adaptors' gradients of the last [`Self::forward_rows`] given
    /// dL/dlogits `[B, A]` and dL/dV `[B]` of the AC's outputs.
    pub fn backward_rows(
        &mut self,
        d_logits: ArrayView2<'_, f32>,
        d_values: ArrayView1<'_, f32>,
    ) -> Result<()> {
        self.ac.backward_rows(&[], d_logits, d_values)?;
        let g = self.ac.pre_activation_grads();
        self.adaptors.backward(
            self.kb.activations(),
            [g.convs[0], g.convs[1], g.fc, d_logits.view()],
            d_values.view(),
            self.threads,
        )
    }

    /// Threads for every product.
    pub fn set_threads(&mut self, threads: Threads) {
        self.threads = threads;
        self.kb.set_threads(threads);
        self.ac.set_threads(threads);
    }

    /// Forward passes for acting only (see [`NatureCnn::set_inference_only`]).
    pub fn set_inference_only(&mut self, inference_only: bool) {
        self.set_trained(false, !inference_only);
    }

    /// Which column the coming forward passes keep a backward pass for: the KB's
    /// (distillation), the AC's with its adaptors (progress), both or neither (acting). A
    /// column kept for nothing runs its convs through the cache-sized blocks of inference.
    pub fn set_trained(&mut self, knowledge_base: bool, active_column: bool) {
        self.kb.set_inference_only(!knowledge_base);
        self.ac.set_inference_only(!active_column);
        self.adaptors.kept = active_column;
    }
}

/// The five adaptors' parameters, gradients and buffers.
#[derive(Debug, Clone)]
struct Adaptors {
    params: Vec<ArrayD<f32>>,
    grads: Vec<ArrayD<f32>>,
    /// conv2's and conv3's.
    convs: [ConvAdaptor; 2],
    /// fc's, policy's and baseline's.
    linears: [LinearAdaptor; 3],
    /// Whether the forward keeps what the backward needs (the convs' im2col matrices).
    kept: bool,
}

/// `U(ReLU(V(x)))` for a conv layer: V a conv of the layer's geometry on the KB's NHWC
/// input, U a 1×1 conv (a product over channels on NHWC rows).
#[derive(Debug, Clone)]
struct ConvAdaptor {
    conv: Conv2d,
    /// The input's height and width.
    in_hw: (usize, usize),
    wp: Buffer,
    d_wp: Buffer,
    /// V's im2col matrix, kept for the backward pass.
    cols: Buffer,
    /// V's im2col scratch when nothing is kept.
    blocks: Vec<BlockScratch>,
    /// ReLU(V(x)) `[B·H'·W', O]` and its gradient.
    v: Buffer,
    dv: Buffer,
    u: Dense,
}

/// `U(ReLU(V(x)))` for a linear layer.
#[derive(Debug, Clone)]
struct LinearAdaptor {
    v: Dense,
    u: Dense,
}

impl Adaptors {
    fn new(config: &NatureCnnConfig, rng: &mut impl Rng) -> Self {
        let side = config.image_size;
        let convs = [
            Conv2d::new(config.in_channels, 32, 8, 4, 0),
            Conv2d::new(32, 64, 4, 2, 0),
            Conv2d::new(64, 64, 3, 1, 0),
        ];
        let h1 = (side - 8) / 4 + 1;
        let h2 = (h1 - 4) / 2 + 1;
        let h3 = h2 - 2;
        let z = config.fc + 1 + config.n_actions;
        let flat = 64 * h3 * h3;
        let mut params = Vec::with_capacity(ADAPTOR_TENSORS);
        let mut v_shapes: Vec<Vec<usize>> = convs[1..]
            .iter()
            .map(|c| c.weight_shape().to_vec())
            .collect();
        v_shapes.extend([vec![config.fc, flat], vec![config.n_actions, z], vec![1, z]]);
        for v_shape in v_shapes {
            let (out, v_fan) = (v_shape[0], v_shape[1..].iter().product());
            params.push(kaiming_uniform(&v_shape, v_fan, rng));
            params.push(default_bias(out, v_fan, rng).into_dyn());
            let u_shape = if v_shape.len() == 4 {
                vec![out, out, 1, 1]
            } else {
                vec![out, out]
            };
            params.push(kaiming_uniform(&u_shape, out, rng));
            params.push(default_bias(out, out, rng).into_dyn());
        }
        let grads = params.iter().map(|p| ArrayD::zeros(p.raw_dim())).collect();
        let conv_adaptor = |conv: Conv2d, in_hw| ConvAdaptor {
            conv,
            in_hw,
            wp: Buffer::new(),
            d_wp: Buffer::new(),
            cols: Buffer::new(),
            blocks: Vec::new(),
            v: Buffer::new(),
            dv: Buffer::new(),
            u: Dense::new(conv.out_channels, conv.out_channels, Act::Identity),
        };
        let linear = |inp: usize, out: usize| LinearAdaptor {
            v: Dense::new(inp, out, Act::Relu),
            u: Dense::new(out, out, Act::Identity),
        };
        Self {
            params,
            grads,
            convs: [
                conv_adaptor(convs[1], (h1, h1)),
                conv_adaptor(convs[2], (h2, h2)),
            ],
            linears: [
                linear(flat, config.fc),
                linear(z, config.n_actions),
                linear(z, 1),
            ],
            kept: true,
        }
    }

    /// The adaptors' terms for the AC from the KB's activations.
    fn forward(&mut self, kb: Activations<'_>, t: Threads) -> Result<Lateral> {
        let p = &self.params;
        let mut out: Vec<Array2<f32>> = Vec::with_capacity(5);
        for (i, a) in self.convs.iter_mut().enumerate() {
            let b = kb.core.nrows();
            let (ih, iw) = a.in_hw;
            let x = nhwc_view(kb.convs[i], b, ih, iw)?;
            let (oh, ow) = a.conv.output_hw(ih, iw)?;
            let (n, o) = (b * oh * ow, a.conv.out_channels);
            a.wp.reshape(&[o, a.conv.patch_len()]);
            a.conv
                .weight_to_patch_order(as_matrix(p[4 * i].view())?, a.wp.view2_mut())?;
            a.v.reshape(&[n, o]);
            let bias = p[4 * i + 1].view().into_dimensionality().expect("1-D bias");
            if self.kept {
                a.cols.reshape(&[n, a.conv.patch_len()]);
                a.conv.forward(
                    x,
                    a.wp.view2(),
                    Some(bias),
                    a.cols.view2_mut(),
                    a.v.view2_mut(),
                    t,
                )?;
            } else {
                // Without a backward pass, a few images at a time through a cache-sized block.
                a.conv.forward_in_blocks(
                    x,
                    a.wp.view2(),
                    Some(bias),
                    a.v.view2_mut(),
                    INFERENCE_COLS_BYTES,
                    &mut a.blocks,
                    t,
                )?;
            }
            relu_inplace(a.v.view2_mut());
            let u_bias = p[4 * i + 3].view().into_dimensionality().expect("1-D bias");
            a.u.forward(
                a.v.view2(),
                as_matrix(p[4 * i + 2].view())?.into_dyn(),
                Some(u_bias),
                t,
            )?;
            out.push(a.u.y.view2().to_owned());
        }
        for (j, a) in self.linears.iter_mut().enumerate() {
            let k = 8 + 4 * j;
            let x = if j == 0 { kb.flat } else { kb.core };
            let bias = |t: usize| p[t].view().into_dimensionality().expect("1-D bias");
            a.v.forward(x, p[k].view(), Some(bias(k + 1)), t)?;
            a.u.forward(a.v.y.view2(), p[k + 2].view(), Some(bias(k + 3)), t)?;
            out.push(a.u.y.view2().to_owned());
        }
        let baseline = out.pop().expect("five terms").index_axis_move(Axis(1), 0);
        let policy = out.pop().expect("five terms");
        let fc = out.pop().expect("five terms");
        let conv3 = out.pop().expect("five terms");
        let conv2 = out.pop().expect("five terms");
        Ok(Lateral {
            convs: [conv2, conv3],
            fc,
            policy,
            baseline,
        })
    }

    /// The adaptors' gradients from the AC's pre-activation gradients (conv2, conv3, fc,
    /// policy; then the baseline's `[B]`), on the KB activations of the same forward.
    fn backward<'d>(
        &mut self,
        kb: Activations<'_>,
        d_pre: [ArrayView2<'d, f32>; 4],
        d_baseline: ArrayView1<'d, f32>,
        t: Threads,
    ) -> Result<()> {
        if !self.kept {
            return Err(Error::value(
                "adaptor backward",
                "after a forward that kept nothing",
                "needs set_trained(_, true)",
            ));
        }
        let (p, g) = (&self.params, &mut self.grads);
        for (i, a) in self.convs.iter_mut().enumerate() {
            let b = kb.core.nrows();
            let (ih, iw) = a.in_hw;
            check_shape("adaptor d_pre", d_pre[i].shape(), a.u.dy.shape())?;
            a.u.dy.view2_mut().assign(&d_pre[i]);
            a.dv.reshape(a.v.shape());
            let [gv_w, gv_b, gu_w, gu_b] = four_mut(&mut g[4 * i..4 * i + 4]);
            a.u.backward(
                a.v.view2(),
                as_matrix(p[4 * i + 2].view())?.into_dyn(),
                Some(a.dv.view2_mut()),
                as_matrix_mut(gu_w.view_mut())?.into_dyn(),
                Some(vector_mut(gu_b)),
                t,
            )?;
            relu_backward(a.v.view2(), a.dv.view2_mut())?;
            a.d_wp.reshape(a.wp.shape());
            a.conv.backward(
                [b, a.conv.in_channels, ih, iw],
                a.cols.view2(),
                a.wp.view2(),
                a.dv.view2(),
                None,
                a.d_wp.view2_mut(),
                Some(vector_mut(gv_b)),
                t,
            )?;
            a.conv
                .grad_from_patch_order(a.d_wp.view2(), as_matrix_mut(gv_w.view_mut())?)?;
        }
        let d_baseline = d_baseline.insert_axis(Axis(1));
        for (j, a) in self.linears.iter_mut().enumerate() {
            let k = 8 + 4 * j;
            let x = if j == 0 { kb.flat } else { kb.core };
            let d = if j == 2 { d_baseline } else { d_pre[2 + j] };
            check_shape("adaptor d_pre", d.shape(), a.u.dy.shape())?;
            a.u.dy.view2_mut().assign(&d);
            let [gv_w, gv_b, gu_w, gu_b] = four_mut(&mut g[k..k + 4]);
            a.u.backward(
                a.v.y.view2(),
                p[k + 2].view(),
                Some(a.v.dy.view2_mut()),
                gu_w.view_mut(),
                Some(vector_mut(gu_b)),
                t,
            )?;
            a.v.backward(
                x,
                p[k].view(),
                None,
                gv_w.view_mut(),
                Some(vector_mut(gv_b)),
                t,
            )?;
        }
        Ok(())
    }
}

fn four_mut(g: &mut [ArrayD<f32>]) -> [&mut ArrayD<f32>; 4] {
    let [a, b, c, d] = g else {
        unreachable!("an adaptor has four tensors")
    };
    [a, b, c, d]
}

fn vector_mut(t: &mut ArrayD<f32>) -> ndarray::ArrayViewMut1<'_, f32> {
    t.view_mut().into_dimensionality().expect("1-D bias")
}

/// A weight `[O, …]` in standard layout as `[O, rest]`.
fn as_matrix(w: ArrayViewD<'_, f32>) -> Result<ArrayView2<'_, f32>> {
    let o = w.shape()[0];
    let k = w.len() / o.max(1);
    w.into_shape_with_order((o, k))
        .map_err(|_| Error::value("adaptor weight", "non-contiguous view", "standard layout"))
}

fn as_matrix_mut(w: ArrayViewMutD<'_, f32>) -> Result<ndarray::ArrayViewMut2<'_, f32>> {
    let o = w.shape()[0];
    let k = w.len() / o.max(1);
    w.into_shape_with_order((o, k))
        .map_err(|_| Error::value("adaptor gradient", "non-contiguous view", "standard layout"))
}

/// An acting copy of the two columns: the AC's outputs (what CORA's actors act with while
/// training), behind a lock as [`crate::NetSnapshot`].
#[derive(Debug)]
pub struct ProgressCompressSnapshot {
    n_tasks: usize,
    obs_dim: usize,
    n_actions: usize,
    net: Mutex<ProgressCompressNet>,
}

impl ProgressCompressSnapshot {
    pub fn new(net: &ProgressCompressNet, n_tasks: usize) -> Arc<Self> {
        let mut net = net.clone();
        net.set_threads(Threads::single());
        net.set_inference_only(true);
        Arc::new(Self {
            n_tasks,
            obs_dim: RowNet::obs_dim(&net.kb),
            n_actions: net.config.n_actions,
            net: Mutex::new(net),
        })
    }
}

impl Policy for ProgressCompressSnapshot {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn n_actions(&self) -> usize {
        self.n_actions
    }

    fn infer(&self, task: usize, obs: ArrayView2<'_, f32>) -> Result<(Array2<f32>, Array1<f32>)> {
        if task >= self.n_tasks {
            return Err(Error::value(
                "task",
                task,
                format!("must be < {}", self.n_tasks),
            ));
        }
        let mut net = self.net.lock().unwrap_or_else(|e| e.into_inner());
        net.forward_rows(obs)
    }
}
