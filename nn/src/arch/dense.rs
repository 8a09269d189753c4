//! [`Dense`]: a linear layer plus activation with its own output and output-gradient buffers,
//! the building block of the MLP networks.

use ndarray::{
    ArrayView1, ArrayView2, ArrayViewD, ArrayViewMut1, ArrayViewMut2, ArrayViewMutD, Ix2,
};

use std::sync::Arc;

use crate::buffer::Buffer;
use crate::error::Result;
use crate::layers::{Linear, relu_backward, relu_inplace, tanh_backward, tanh_inplace};
use crate::matmul::Threads;
use crate::team::Team;

/// The activation after a [`Dense`] layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Act {
    Identity,
    Relu,
    Tanh,
}

#[derive(Debug, Clone)]
pub(crate) struct Dense {
    pub lin: Linear,
    pub act: Act,
    /// Post-activation output `[B, out]`.
    pub y: Buffer,
    /// Gradient w.r.t. `y`, turned in place into the gradient w.r.t. the pre-activation.
    pub dy: Buffer,
    /// Threads sharing out the products' columns (the same bits), if any.
    pub team: Option<Arc<Team>>,
}

impl Dense {
    pub fn new(in_features: usize, out_features: usize, act: Act) -> Self {
        Self {
            lin: Linear::new(in_features, out_features),
            act,
            y: Buffer::new(),
            dy: Buffer::new(),
            team: None,
        }
    }

    /// `y ← act(x·Wᵀ + b)`; also sizes `dy` for the coming backward pass.
    pub fn forward(
        &mut self,
        x: ArrayView2<'_, f32>,
        weight: ArrayViewD<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        threads: Threads,
    ) -> Result<()> {
        self.forward_plus(x, weight, bias, None, threads)
    }

    /// `y ← act(x·Wᵀ + b + plus)`: [`Self::forward`] with a term added before the activation.
    pub fn forward_plus(
        &mut self,
        x: ArrayView2<'_, f32>,
        weight: ArrayViewD<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        plus: Option<ArrayView2<'_, f32>>,
        threads: Threads,
    ) -> Result<()> {
        let shape = [x.nrows(), self.lin.out_features];
        self.y.reshape(&shape);
        self.dy.reshape(&shape);
        let w = weight
            .into_dimensionality::<Ix2>()
            .expect("shape checked by the store");
        self.lin.forward_on(
            self.team.as_deref(),
            x,
            w,
            bias,
            self.y.view2_mut(),
            threads,
        )?;
        if let Some(plus) = plus {
            crate::error::check_shape("dense added term", plus.shape(), &shape)?;
            let mut y = self.y.view2_mut();
            y += &plus;
        }
        match self.act {
            Act::Identity => {}
            Act::Relu => relu_inplace(self.y.view2_mut()),
            Act::Tanh => tanh_inplace(self.y.view2_mut()),
        }
        Ok(())
    }

    /// From `dy` (w.r.t. the output): the weight/bias gradients and, if asked, `dx`.
    pub fn backward(
        &mut self,
        x: ArrayView2<'_, f32>,
        weight: ArrayViewD<'_, f32>,
        dx: Option<ArrayViewMut2<'_, f32>>,
        d_weight: ArrayViewMutD<'_, f32>,
        d_bias: Option<ArrayViewMut1<'_, f32>>,
        threads: Threads,
    ) -> Result<()> {
        match self.act {
            Act::Identity => {}
            Act::Relu => relu_backward(self.y.view2(), self.dy.view2_mut())?,
            Act::Tanh => tanh_backward(self.y.view2(), self.dy.view2_mut())?,
        }
        let w = weight
            .into_dimensionality::<Ix2>()
            .expect("shape checked by the store");
        let dw = d_weight
            .into_dimensionality::<Ix2>()
            .expect("gradient has the weight's shape");
        self.lin.backward_on(
            self.team.as_deref(),
            x,
            w,
            self.dy.view2(),
            dx,
            dw,
            d_bias,
            threads,
        )
    }
}
