//! Fully connected layer `y = x·Wᵀ (+ b)`; the weight is passed in, never owned.

use ndarray::{ArrayView1, ArrayView2, ArrayViewMut1, ArrayViewMut2, Axis};

use crate::error::{Result, check_shape};
use crate::matmul::{Product, Threads, gemm_team};
use crate::team::Team;

/// A linear layer's geometry (PyTorch `nn.Linear` layout: weight `[out, in]`).
///
/// ```text
/// forward:   y  = x·Wᵀ + b                      x: [B, in], W: [out, in], b: [out], y: [B, out]
/// backward:  dx = dy·W,  dW = dyᵀ·x,  db = Σ_B dy
/// ```
/// A masked layer passes the effective weight `W ⊙ M` and no bias; a plain layer passes its own
/// weight and bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Linear {
    /// Input width.
    pub in_features: usize,
    /// Output width.
    pub out_features: usize,
}

impl Linear {
    /// A layer mapping `in_features` to `out_features`.
    pub const fn new(in_features: usize, out_features: usize) -> Self {
        Self {
            in_features,
            out_features,
        }
    }

    /// The weight's shape, `[out, in]`.
    pub fn weight_shape(&self) -> [usize; 2] {
        [self.out_features, self.in_features]
    }

    /// `y ← x·Wᵀ + b`.
    pub fn forward(
        &self,
        x: ArrayView2<'_, f32>,
        weight: ArrayView2<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        y: ArrayViewMut2<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        self.forward_on(None, x, weight, bias, y, threads)
    }

    /// [`Linear::forward`] with the product's columns shared out to `team` ([`gemm_team`]).
    pub fn forward_on(
        &self,
        team: Option<&Team>,
        x: ArrayView2<'_, f32>,
        weight: ArrayView2<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        mut y: ArrayViewMut2<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        let batch = x.nrows();
        check_shape("linear input", x.shape(), &[batch, self.in_features])?;
        check_shape("linear weight", weight.shape(), &self.weight_shape())?;
        check_shape("linear output", y.shape(), &[batch, self.out_features])?;
        let alpha = match bias {
            Some(b) => {
                check_shape("linear bias", b.shape(), &[self.out_features])?;
                y.assign(
                    &b.broadcast((batch, self.out_features))
                        .expect("bias is [out]"),
                );
                1.0
            }
            None => 0.0,
        };
        let product = Product {
            alpha,
            c: &mut y,
            beta: 1.0,
            a: x,
            b: weight.reversed_axes(),
        };
        gemm_team(team, &mut [product], threads)
    }

    /// `dx ← dy·W` (when asked for), `dW ← dyᵀ·x`, `db ← Σ_B dy` (when asked for).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        x: ArrayView2<'_, f32>,
        weight: ArrayView2<'_, f32>,
        dy: ArrayView2<'_, f32>,
        dx: Option<ArrayViewMut2<'_, f32>>,
        d_weight: ArrayViewMut2<'_, f32>,
        d_bias: Option<ArrayViewMut1<'_, f32>>,
        threads: Threads,
    ) -> Result<()> {
        self.backward_on(None, x, weight, dy, dx, d_weight, d_bias, threads)
    }

    /// [`Linear::backward`] with both products' columns shared out to `team` in one pass
    /// ([`gemm_team`]).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_on(
        &self,
        team: Option<&Team>,
        x: ArrayView2<'_, f32>,
        weight: ArrayView2<'_, f32>,
        dy: ArrayView2<'_, f32>,
        dx: Option<ArrayViewMut2<'_, f32>>,
        mut d_weight: ArrayViewMut2<'_, f32>,
        d_bias: Option<ArrayViewMut1<'_, f32>>,
        threads: Threads,
    ) -> Result<()> {
        let batch = x.nrows();
        check_shape("linear input", x.shape(), &[batch, self.in_features])?;
        check_shape("linear weight", weight.shape(), &self.weight_shape())?;
        check_shape("linear d_output", dy.shape(), &[batch, self.out_features])?;
        check_shape("linear d_weight", d_weight.shape(), &self.weight_shape())?;
        if let Some(dx) = &dx {
            check_shape("linear d_input", dx.shape(), &[batch, self.in_features])?;
        }
        // Reborrowed views, so both products have one type.
        let mut dw = d_weight.view_mut();
        let d_weight_product = Product {
            alpha: 0.0,
            c: &mut dw,
            beta: 1.0,
            a: dy.view().reversed_axes(),
            b: x.view(),
        };
        match dx {
            Some(mut dx) => {
                let mut dx = dx.view_mut();
                let dx_product = Product {
                    alpha: 0.0,
                    c: &mut dx,
                    beta: 1.0,
                    a: dy.view(),
                    b: weight.view(),
                };
                gemm_team(team, &mut [dx_product, d_weight_product], threads)?;
            }
            None => gemm_team(team, &mut [d_weight_product], threads)?,
        }
        if let Some(mut db) = d_bias {
            check_shape("linear d_bias", db.shape(), &[self.out_features])?;
            db.fill(0.0);
            for row in dy.axis_iter(Axis(0)) {
                db += &row;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{assert_close, numeric_grad, random_array};
    use ndarray::{Array1, Array2};

    /// Loss = Σ y ⊙ G for a fixed random G, so dL/dy = G.
    fn loss(x: &Array2<f64>, w: &Array2<f64>, b: &Array1<f64>, g: &Array2<f64>) -> f64 {
        let y = x.dot(&w.t()) + b;
        (&y * g).sum()
    }

    #[test]
    fn gradients_match_finite_differences() {
        let layer = Linear::new(7, 5);
        let x = random_array(&[4, 7], 1).into_dimensionality().unwrap();
        let w = random_array(&[5, 7], 2).into_dimensionality().unwrap();
        let b = random_array(&[5], 3).into_dimensionality().unwrap();
        let g: Array2<f64> = random_array(&[4, 5], 4).into_dimensionality().unwrap();
        let (x32, w32, b32, g32) = (
            x.mapv(|v| v as f32),
            w.mapv(|v| v as f32),
            b.mapv(|v| v as f32),
            g.mapv(|v| v as f32),
        );

        let mut y = Array2::<f32>::zeros((4, 5));
        layer
            .forward(
                x32.view(),
                w32.view(),
                Some(b32.view()),
                y.view_mut(),
                Threads::single(),
            )
            .unwrap();
        let y_ref = x.dot(&w.t()) + &b;
        assert_close("y", &y.mapv(f64::from).into_dyn(), &y_ref.into_dyn(), 1e-5);

        let mut dx = Array2::<f32>::zeros((4, 7));
        let mut dw = Array2::<f32>::zeros((5, 7));
        let mut db = Array1::<f32>::zeros(5);
        layer
            .backward(
                x32.view(),
                w32.view(),
                g32.view(),
                Some(dx.view_mut()),
                dw.view_mut(),
                Some(db.view_mut()),
                Threads::single(),
            )
            .unwrap();

        let num_dx = numeric_grad(&x.clone().into_dyn(), |xp| {
            loss(&xp.clone().into_dimensionality().unwrap(), &w, &b, &g)
        });
        let num_dw = numeric_grad(&w.clone().into_dyn(), |wp| {
            loss(&x, &wp.clone().into_dimensionality().unwrap(), &b, &g)
        });
        let num_db = numeric_grad(&b.clone().into_dyn(), |bp| {
            loss(&x, &w, &bp.clone().into_dimensionality().unwrap(), &g)
        });
        assert_close("dx", &dx.mapv(f64::from).into_dyn(), &num_dx, 1e-4);
        assert_close("dW", &dw.mapv(f64::from).into_dyn(), &num_dw, 1e-4);
        assert_close("db", &db.mapv(f64::from).into_dyn(), &num_db, 1e-4);
    }

    #[test]
    fn no_bias_forward_ignores_stale_output() {
        let layer = Linear::new(2, 2);
        let x = Array2::from_shape_vec((1, 2), vec![1.0f32, 2.0]).unwrap();
        let w = Array2::from_shape_vec((2, 2), vec![1.0f32, 0.0, 0.0, 1.0]).unwrap();
        let mut y = Array2::from_elem((1, 2), f32::NAN);
        layer
            .forward(x.view(), w.view(), None, y.view_mut(), Threads::single())
            .unwrap();
        assert_eq!(y.as_slice().unwrap(), &[1.0, 2.0]);
    }

    #[test]
    fn wrong_weight_shape_is_an_error() {
        let layer = Linear::new(3, 2);
        let x = Array2::<f32>::zeros((1, 3));
        let w = Array2::<f32>::zeros((3, 2));
        let mut y = Array2::<f32>::zeros((1, 2));
        let err = layer
            .forward(x.view(), w.view(), None, y.view_mut(), Threads::single())
            .unwrap_err();
        assert!(err.to_string().contains("linear weight"), "{err}");
    }
}
