//! Element-wise activations, applied in place; the backward passes read the forward *output*.
//!
//! ```text
//! relu:  y = max(x, 0)     dx = dy · 1[y > 0]      (PyTorch: no gradient at x = 0)
//! tanh:  y = tanh(x)       dx = dy · (1 − y²)
//! ```

use ndarray::{ArrayView, ArrayViewMut, Dimension, Zip};

use crate::error::{Result, check_shape};

/// `x ← max(x, 0)`.
pub fn relu_inplace<D: Dimension>(mut x: ArrayViewMut<'_, f32, D>) {
    x.mapv_inplace(|v| v.max(0.0));
}

/// `dy ← dy · 1[y > 0]`, turning the output gradient into the input gradient.
pub fn relu_backward<D: Dimension>(
    y: ArrayView<'_, f32, D>,
    dy: ArrayViewMut<'_, f32, D>,
) -> Result<()> {
    check_shape("relu d_output", dy.shape(), y.shape())?;
    // A select, not a conditional store, so that it vectorises (the conv activations have
    // millions of elements, about half of them zero).
    Zip::from(dy)
        .and(y)
        .for_each(|d, &v| *d = if v <= 0.0 { 0.0 } else { *d });
    Ok(())
}

/// `x ← tanh(x)`.
pub fn tanh_inplace<D: Dimension>(mut x: ArrayViewMut<'_, f32, D>) {
    x.mapv_inplace(f32::tanh);
}

/// `dy ← dy · (1 − y²)`.
pub fn tanh_backward<D: Dimension>(
    y: ArrayView<'_, f32, D>,
    dy: ArrayViewMut<'_, f32, D>,
) -> Result<()> {
    check_shape("tanh d_output", dy.shape(), y.shape())?;
    Zip::from(dy).and(y).for_each(|d, &v| *d *= 1.0 - v * v);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{assert_close, numeric_grad, random_array};
    use ndarray::ArrayD;

    fn check(
        fwd: impl Fn(ArrayViewMut<'_, f32, ndarray::IxDyn>),
        bwd: impl Fn(
            ArrayView<'_, f32, ndarray::IxDyn>,
            ArrayViewMut<'_, f32, ndarray::IxDyn>,
        ) -> Result<()>,
        reference: impl Fn(f64) -> f64,
    ) {
        // Keep inputs away from the ReLU kink so central differences are valid.
        let x = random_array(&[3, 11], 5).mapv(|v| if v.abs() < 0.05 { v + 0.1 } else { v });
        let g = random_array(&[3, 11], 6);
        let mut y = x.mapv(|v| v as f32);
        fwd(y.view_mut());
        assert_close("y", &y.mapv(f64::from), &x.mapv(&reference), 1e-6);
        let mut d = g.mapv(|v| v as f32);
        bwd(y.view(), d.view_mut()).unwrap();
        let num = numeric_grad(&x, |xp: &ArrayD<f64>| (xp.mapv(&reference) * &g).sum());
        assert_close("dx", &d.mapv(f64::from), &num, 1e-5);
    }

    #[test]
    fn relu_gradient() {
        check(relu_inplace, relu_backward, |v| v.max(0.0));
    }

    #[test]
    fn tanh_gradient() {
        check(tanh_inplace, tanh_backward, f64::tanh);
    }

    #[test]
    fn relu_has_no_gradient_at_zero() {
        let y = ndarray::arr1(&[0.0f32, 1.0]);
        let mut d = ndarray::arr1(&[5.0f32, 5.0]);
        relu_backward(y.view(), d.view_mut()).unwrap();
        assert_eq!(d.to_vec(), vec![0.0, 5.0]);
    }
}
