//! Global gradient-norm clipping as `torch.nn.utils.clip_grad_norm_` (PyTorch 1.12).
//!
//! ```text
//! g = ‖(‖∇_1‖₂, …, ‖∇_n‖₂)‖₂                (total L2 norm over all gradients)
//! c = max_norm / (g + 1e-6);  if c < 1: every ∇_i ← c·∇_i
//! ```
//! The squares are summed in f32 lanes per block of 1024 and the blocks in f64 (torch reduces
//! in f32); the difference is far below any threshold that matters.

use ndarray::{ArrayViewD, ArrayViewMutD};

use crate::error::{Error, Result};

/// The total L2 norm of all gradients.
pub fn total_norm(grads: &[ArrayViewD<'_, f32>]) -> f32 {
    grads.iter().map(sum_sq).sum::<f64>().sqrt() as f32
}

/// Scales all gradients so that their total norm is at most `max_norm`; returns the norm
/// before clipping (what torch returns).
pub fn clip_grad_norm(grads: &mut [ArrayViewMutD<'_, f32>], max_norm: f32) -> Result<f32> {
    let squares: Vec<f64> = grads.iter().map(|g| sum_sq(&g.view())).collect();
    let (norm, coef) = clip_coefficient(&squares, max_norm)?;
    if let Some(coef) = coef {
        for g in grads.iter_mut() {
            match g.as_slice_mut() {
                Some(values) => crate::simd::with_avx2!(values.iter_mut().for_each(|v| *v *= coef)),
                None => g.mapv_inplace(|v| v * coef),
            }
        }
    }
    Ok(norm)
}

/// The total norm from each gradient's `Σ v²` (in order), and the factor every gradient is
/// multiplied by, if the norm is above `max_norm`.
pub(crate) fn clip_coefficient(squares: &[f64], max_norm: f32) -> Result<(f32, Option<f32>)> {
    if max_norm.is_nan() || max_norm < 0.0 {
        return Err(Error::value("max_norm", max_norm, "must be ≥ 0"));
    }
    let norm = squares.iter().sum::<f64>().sqrt() as f32;
    let coef = max_norm / (norm + 1e-6);
    Ok((norm, (coef < 1.0).then_some(coef)))
}

/// `Σ v²`: on contiguous data the blocked f32-lane sum of [`crate::simd::sum_sq`].
fn sum_sq(g: &ArrayViewD<'_, f32>) -> f64 {
    match g.as_slice_memory_order() {
        Some(values) => crate::simd::sum_sq(values),
        None => g.fold(0.0f64, |s, &v| s + f64::from(v) * f64::from(v)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{ArrayD, arr1, arr2};

    #[test]
    fn clips_to_max_norm_and_returns_the_old_norm() {
        let mut a = arr1(&[3.0f32, 0.0]).into_dyn();
        let mut b = arr2(&[[0.0f32, 4.0]]).into_dyn();
        let mut views = vec![a.view_mut(), b.view_mut()];
        let norm = clip_grad_norm(&mut views, 1.0).unwrap();
        assert_eq!(norm, 5.0);
        let coef = 1.0 / (5.0 + 1e-6);
        assert!((a[[0]] - 3.0 * coef).abs() < 1e-7);
        assert!((b[[0, 1]] - 4.0 * coef).abs() < 1e-7);
        assert!((total_norm(&[a.view(), b.view()]) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn blocked_sum_matches_sequential_f64_sum() {
        for n in [0, 1, 15, 16, 17, 1000, 30_401] {
            let values: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0)
                .collect();
            let want: f64 = values.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            let a = ndarray::Array1::from(values.clone()).into_dyn();
            let got = sum_sq(&a.view());
            assert!(
                (got - want).abs() <= 1e-6 * want.max(1.0),
                "n={n}: {got} vs {want}"
            );
            // A strided view takes the sequential path and agrees as well.
            let strided = a.slice_each_axis(|_| ndarray::Slice::new(0, None, 2));
            let want: f64 = strided.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            assert!((sum_sq(&strided) - want).abs() <= 1e-6 * want.max(1.0));
        }
    }

    #[test]
    fn leaves_small_gradients_alone() {
        let mut a: ArrayD<f32> = arr1(&[0.3f32, 0.4]).into_dyn();
        let norm = clip_grad_norm(&mut [a.view_mut()], 5.0).unwrap();
        assert!((norm - 0.5).abs() < 1e-7);
        assert_eq!(a.as_slice().unwrap(), &[0.3, 0.4]);
        assert!(clip_grad_norm(&mut [a.view_mut()], f32::NAN).is_err());
    }
}
