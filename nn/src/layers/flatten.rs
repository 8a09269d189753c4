//! Flatten of a logical NCHW tensor to `[B, C·H·W]` with PyTorch's index `c·H·W + h·W + w`,
//! whatever the storage order of the source (conv outputs are stored NHWC).

use ndarray::{ArrayView2, ArrayView4, ArrayViewMut2, ArrayViewMut4};

use crate::error::{Error, Result, check_shape};

/// `out[b, c·H·W + h·W + w] ← x[b, c, h, w]`; `out` must be in standard layout.
pub fn flatten_nchw(x: ArrayView4<'_, f32>, out: ArrayViewMut2<'_, f32>) -> Result<()> {
    let (b, c, h, w) = x.dim();
    check_shape("flatten output", out.shape(), &[b, c * h * w])?;
    let mut out4 = out.into_shape_with_order((b, c, h, w)).map_err(|_| {
        Error::value(
            "flatten output",
            "non-contiguous view",
            "must be in standard layout",
        )
    })?;
    out4.assign(&x);
    Ok(())
}

/// The backward of [`flatten_nchw`]: `dx[b, c, h, w] ← d[b, c·H·W + h·W + w]`.
pub fn unflatten_nchw(d: ArrayView2<'_, f32>, mut dx: ArrayViewMut4<'_, f32>) -> Result<()> {
    let (b, c, h, w) = dx.dim();
    check_shape("flatten d_output", d.shape(), &[b, c * h * w])?;
    let d4 = d.into_shape_with_order((b, c, h, w)).map_err(|_| {
        Error::value(
            "flatten d_output",
            "non-contiguous view",
            "must be in standard layout",
        )
    })?;
    dx.assign(&d4);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array4};

    #[test]
    fn torch_index_order_from_nhwc_storage() {
        // Storage [B, H, W, C]; logical NCHW view.
        let store = Array4::from_shape_fn((2, 2, 2, 3), |(b, h, w, c)| {
            (1000 * b + 100 * c + 10 * h + w) as f32
        });
        let x = store.view().permuted_axes([0, 3, 1, 2]);
        let mut out = Array2::<f32>::zeros((2, 12));
        flatten_nchw(x, out.view_mut()).unwrap();
        for b in 0..2 {
            for c in 0..3 {
                for h in 0..2 {
                    for w in 0..2 {
                        assert_eq!(
                            out[[b, c * 4 + h * 2 + w]],
                            (1000 * b + 100 * c + 10 * h + w) as f32
                        );
                    }
                }
            }
        }
        let mut back = Array4::<f32>::zeros((2, 2, 2, 3));
        unflatten_nchw(out.view(), back.view_mut().permuted_axes([0, 3, 1, 2])).unwrap();
        assert_eq!(back, store);
    }
}
