//! [`ParamStore`]: where each layer's weight, bias and gradients live in either form, and the
//! layout of the flat parameter and gradient lists.
//!
//! ```text
//! mask form:   grads = [dW_0 … dW_{L−1}]              (layer order: body, then heads)
//! plain form:  params = [W_0, b_0, …, W_{nb−1}, b_{nb−1},             body layers
//!                        (W_h0, b_h0, W_h1, b_h1, …) for head set 0,  then head set 1, …]
//!              grads aligned with params
//! ```

use std::ops::Range;

use ndarray::{Array1, ArrayD, ArrayView1, ArrayViewD, ArrayViewMut1, ArrayViewMutD, Ix1};
use rand::Rng;

use crate::error::{Error, Result, check_shape};

/// Which parameters a network uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Form {
    /// Every layer is masked: the caller supplies the effective weights `W ⊙ M`, and there are
    /// no biases (SPEC §1.1, §1.4).
    Masked,
    /// The network owns its weights and biases, with `n_heads` sets of output heads
    /// (1 = single head; K = EWC_MH's per-task heads, SPEC §2.1).
    Plain {
        /// Number of head sets.
        n_heads: usize,
    },
}

/// One linear or conv layer as the store sees it.
#[derive(Debug, Clone)]
pub(crate) struct LayerSpec {
    pub name: &'static str,
    pub weight_shape: Vec<usize>,
}

impl LayerSpec {
    pub fn new(name: &'static str, weight_shape: &[usize]) -> Self {
        Self {
            name,
            weight_shape: weight_shape.to_vec(),
        }
    }

    pub fn fan_in(&self) -> usize {
        self.weight_shape.iter().skip(1).product()
    }
}

/// How a plain network initialises one layer: `(layer, is_head, rng) → (weight, bias)`.
pub(crate) type LayerInit<'r, R> =
    &'r mut dyn FnMut(&LayerSpec, bool, &mut R) -> (ArrayD<f32>, Array1<f32>);

#[derive(Debug, Clone)]
pub(crate) struct ParamStore {
    form: Form,
    layers: Vec<LayerSpec>,
    n_body: usize,
    head: usize,
    params: Vec<ArrayD<f32>>,
    grads: Vec<ArrayD<f32>>,
}

impl ParamStore {
    /// Mask form: gradients for every layer's effective weight, no parameters.
    pub fn masked(layers: Vec<LayerSpec>, n_body: usize) -> Self {
        let grads = layers
            .iter()
            .map(|l| ArrayD::zeros(l.weight_shape.clone()))
            .collect();
        Self {
            form: Form::Masked,
            layers,
            n_body,
            head: 0,
            params: Vec::new(),
            grads,
        }
    }

    /// Plain form with `n_heads` head sets, initialised layer by layer in parameter order.
    pub fn plain<R: Rng>(
        layers: Vec<LayerSpec>,
        n_body: usize,
        n_heads: usize,
        rng: &mut R,
        init: LayerInit<'_, R>,
    ) -> Result<Self> {
        if n_heads == 0 {
            return Err(Error::value(
                "n_heads",
                0,
                "a plain network needs at least one head set",
            ));
        }
        let mut params = Vec::new();
        let mut push = |spec: &LayerSpec, is_head: bool, rng: &mut R| {
            let (w, b) = init(spec, is_head, rng);
            params.push(w);
            params.push(b.into_dyn());
        };
        for spec in &layers[..n_body] {
            push(spec, false, rng);
        }
        for _ in 0..n_heads {
            for spec in &layers[n_body..] {
                push(spec, true, rng);
            }
        }
        let grads = params.iter().map(|p| ArrayD::zeros(p.raw_dim())).collect();
        Ok(Self {
            form: Form::Plain { n_heads },
            layers,
            n_body,
            head: 0,
            params,
            grads,
        })
    }

    pub fn form(&self) -> Form {
        self.form
    }

    pub fn masked_shapes(&self) -> Vec<Vec<usize>> {
        match self.form {
            Form::Masked => self.layers.iter().map(|l| l.weight_shape.clone()).collect(),
            Form::Plain { .. } => Vec::new(),
        }
    }

    pub fn masked_names(&self) -> Vec<String> {
        match self.form {
            Form::Masked => self.layers.iter().map(|l| l.name.to_string()).collect(),
            Form::Plain { .. } => Vec::new(),
        }
    }

    pub fn param_shapes(&self) -> Vec<Vec<usize>> {
        self.params.iter().map(|p| p.shape().to_vec()).collect()
    }

    pub fn param_names(&self) -> Vec<String> {
        let Form::Plain { n_heads } = self.form else {
            return Vec::new();
        };
        let mut names = Vec::new();
        for l in &self.layers[..self.n_body] {
            names.push(format!("{}.weight", l.name));
            names.push(format!("{}.bias", l.name));
        }
        for h in 0..n_heads {
            for l in &self.layers[self.n_body..] {
                names.push(format!("{}.{h}.weight", l.name));
                names.push(format!("{}.{h}.bias", l.name));
            }
        }
        names
    }

    pub fn params(&self) -> &[ArrayD<f32>] {
        &self.params
    }

    pub fn params_mut(&mut self) -> &mut [ArrayD<f32>] {
        &mut self.params
    }

    pub fn grads(&self) -> &[ArrayD<f32>] {
        &self.grads
    }

    pub fn grads_mut(&mut self) -> &mut [ArrayD<f32>] {
        &mut self.grads
    }

    pub fn params_and_grads_mut(&mut self) -> (&mut [ArrayD<f32>], &[ArrayD<f32>]) {
        (&mut self.params, &self.grads)
    }

    pub fn params_with_grads_mut(&mut self) -> (&[ArrayD<f32>], &mut [ArrayD<f32>]) {
        (&self.params, &mut self.grads)
    }

    /// Head sets of the plain form (1 in mask form).
    pub fn n_heads(&self) -> usize {
        match self.form {
            Form::Masked => 1,
            Form::Plain { n_heads } => n_heads,
        }
    }

    pub fn head(&self) -> usize {
        self.head
    }

    pub fn select_head(&mut self, task_idx: usize) -> Result<()> {
        let n_heads = match self.form {
            Form::Masked => 1,
            Form::Plain { n_heads } => n_heads,
        };
        if task_idx >= n_heads {
            return Err(Error::value(
                "head",
                task_idx,
                format!("this network has {n_heads} head set(s)"),
            ));
        }
        self.head = task_idx;
        Ok(())
    }

    pub fn head_params(&self, task_idx: usize) -> Range<usize> {
        let per_head = 2 * (self.layers.len() - self.n_body);
        let start = 2 * self.n_body + task_idx * per_head;
        match self.form {
            Form::Masked => 0..0,
            Form::Plain { .. } => start..start + per_head,
        }
    }

    pub fn active_params(&self) -> Vec<usize> {
        match self.form {
            Form::Masked => Vec::new(),
            Form::Plain { .. } => (0..2 * self.n_body)
                .chain(self.head_params(self.head))
                .collect(),
        }
    }

    /// Checks the effective-weight list against the form.
    pub fn check_effective(&self, effective: &[ArrayViewD<'_, f32>]) -> Result<()> {
        match self.form {
            Form::Masked => {
                if effective.len() != self.layers.len() {
                    return Err(Error::count(
                        "effective weights",
                        effective.len(),
                        self.layers.len(),
                    ));
                }
                for (e, l) in effective.iter().zip(&self.layers) {
                    check_shape(
                        &format!("effective weight of {}", l.name),
                        e.shape(),
                        &l.weight_shape,
                    )?;
                    if !e.is_standard_layout() {
                        return Err(Error::value(
                            format!("effective weight of {}", l.name),
                            "non-contiguous view",
                            "must be in standard layout",
                        ));
                    }
                }
                Ok(())
            }
            Form::Plain { .. } if effective.is_empty() => Ok(()),
            Form::Plain { .. } => Err(Error::count(
                "effective weights (plain network)",
                effective.len(),
                0,
            )),
        }
    }

    /// Layer `l`'s weight (call [`ParamStore::check_effective`] first).
    pub fn weight<'a>(
        &'a self,
        effective: &'a [ArrayViewD<'_, f32>],
        l: usize,
    ) -> ArrayViewD<'a, f32> {
        match self.form {
            Form::Masked => effective[l].view(),
            Form::Plain { .. } => self.params[self.param_index(l)].view(),
        }
    }

    /// Layer `l`'s bias (plain form only).
    pub fn bias(&self, l: usize) -> Option<ArrayView1<'_, f32>> {
        match self.form {
            Form::Masked => None,
            Form::Plain { .. } => Some(
                self.params[self.param_index(l) + 1]
                    .view()
                    .into_dimensionality::<Ix1>()
                    .expect("biases are 1-D"),
            ),
        }
    }

    /// Layer `l`'s weight, weight gradient and (plain form) bias gradient, borrowed together.
    #[allow(clippy::type_complexity)]
    pub fn backward_refs<'s>(
        &'s mut self,
        effective: &'s [ArrayViewD<'_, f32>],
        l: usize,
    ) -> (
        ArrayViewD<'s, f32>,
        ArrayViewMutD<'s, f32>,
        Option<ArrayViewMut1<'s, f32>>,
    ) {
        match self.form {
            Form::Masked => (effective[l].view(), self.grads[l].view_mut(), None),
            Form::Plain { .. } => {
                let i = self.param_index(l);
                let [w, b] = self
                    .grads
                    .get_disjoint_mut([i, i + 1])
                    .expect("distinct in-bounds indices");
                (
                    self.params[i].view(),
                    w.view_mut(),
                    Some(
                        b.view_mut()
                            .into_dimensionality::<Ix1>()
                            .expect("biases are 1-D"),
                    ),
                )
            }
        }
    }

    /// Before a backward pass: zero the gradients of the heads that are not selected, so that
    /// the whole gradient list describes this pass.
    pub fn zero_inactive_head_grads(&mut self) {
        if let Form::Plain { n_heads } = self.form {
            for h in (0..n_heads).filter(|&h| h != self.head) {
                for i in self.head_params(h) {
                    self.grads[i].fill(0.0);
                }
            }
        }
    }

    fn param_index(&self, l: usize) -> usize {
        if l < self.n_body {
            2 * l
        } else {
            self.head_params(self.head).start + 2 * (l - self.n_body)
        }
    }
}
