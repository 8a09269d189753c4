//! Weight initialisers of the baseline (non-mask) networks, from a caller's seeded RNG
//! (SPEC §2.4). The mask networks' backbone and scores are initialised by the mask bank.

use ndarray::{Array1, Array2, ArrayD, IxDyn};
use rand::Rng;

use crate::heads::gaussian::standard_normal;

/// `torch.nn.init.orthogonal_(W, gain)` for a weight of shape `[rows, rest…]`.
///
/// ```text
/// A ~ N(0,1)^{rows × cols}, cols = Π rest;  transpose if rows < cols
/// A = Q R  (reduced QR);  Q ← Q · sign(diag R);  transpose back;  W = gain · Q
/// ```
/// The QR is modified Gram–Schmidt with re-orthogonalisation in f64; it yields the
/// positive-diagonal R directly, which is what torch's sign correction produces.
pub fn orthogonal(shape: &[usize], gain: f32, rng: &mut impl Rng) -> ArrayD<f32> {
    let rows = shape.first().copied().unwrap_or(1);
    let cols: usize = shape.iter().skip(1).product();
    let (m, n) = if rows < cols {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let mut a = Array2::<f64>::from_shape_fn((rows, cols), |_| f64::from(standard_normal(rng)));
    if rows < cols {
        a = a.t().to_owned();
    }
    let q = gram_schmidt(a, m, n);
    let q = if rows < cols { q.t().to_owned() } else { q };
    let q = q
        .as_standard_layout()
        .mapv(|v| (v * f64::from(gain)) as f32);
    q.into_shape_with_order(IxDyn(shape))
        .expect("rows × cols = numel")
}

/// PyTorch's default `kaiming_uniform_(a = √5)`: U(−1/√fan_in, +1/√fan_in).
pub fn kaiming_uniform(shape: &[usize], fan_in: usize, rng: &mut impl Rng) -> ArrayD<f32> {
    let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
    ArrayD::from_shape_fn(IxDyn(shape), |_| rng.random_range(-bound..=bound))
}

/// PyTorch's default bias init for linear and conv layers: U(−1/√fan_in, +1/√fan_in).
pub fn default_bias(len: usize, fan_in: usize, rng: &mut impl Rng) -> Array1<f32> {
    let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
    Array1::from_shape_fn(len, |_| rng.random_range(-bound..=bound))
}

/// Orthonormalises the columns of `a` (`[m, n]`, m ≥ n).
fn gram_schmidt(mut a: Array2<f64>, m: usize, n: usize) -> Array2<f64> {
    debug_assert!(m >= n);
    for j in 0..n {
        // Two passes ("twice is enough") keep Q orthogonal to f64 precision.
        for _ in 0..2 {
            for i in 0..j {
                let dot = a.column(i).dot(&a.column(j));
                let qi = a.column(i).to_owned();
                a.column_mut(j).scaled_add(-dot, &qi);
            }
        }
        let norm = a.column(j).dot(&a.column(j)).sqrt();
        a.column_mut(j).mapv_inplace(|v| v / norm);
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Ix2;
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    fn assert_orthonormal_rows_or_cols(w: &Array2<f32>, gain: f32) {
        let (r, c) = w.dim();
        let w = w.mapv(f64::from) / f64::from(gain);
        let gram = if r >= c { w.t().dot(&w) } else { w.dot(&w.t()) };
        for ((i, j), &v) in gram.indexed_iter() {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((v - want).abs() < 1e-5, "gram[{i},{j}] = {v}");
        }
    }

    #[test]
    fn orthogonal_tall_wide_and_square() {
        let mut rng = Pcg64::seed_from_u64(1);
        for shape in [[200usize, 152], [3, 200], [128, 128]] {
            let w = orthogonal(&shape, 1.0, &mut rng)
                .into_dimensionality::<Ix2>()
                .unwrap();
            assert_eq!(w.shape(), &shape);
            assert_orthonormal_rows_or_cols(&w, 1.0);
        }
        let w = orthogonal(&[4, 128], 1e-3, &mut rng)
            .into_dimensionality::<Ix2>()
            .unwrap();
        assert_orthonormal_rows_or_cols(&w, 1e-3);
    }

    #[test]
    fn orthogonal_is_seeded() {
        let a = orthogonal(&[5, 7], 1.0, &mut Pcg64::seed_from_u64(3));
        let b = orthogonal(&[5, 7], 1.0, &mut Pcg64::seed_from_u64(3));
        assert_eq!(a, b);
    }

    #[test]
    fn kaiming_uniform_bound() {
        let mut rng = Pcg64::seed_from_u64(2);
        let w = kaiming_uniform(&[32, 3, 8, 8], 192, &mut rng);
        let bound = 1.0 / 192f32.sqrt();
        assert!(w.iter().all(|v| v.abs() <= bound));
        assert!(w.iter().any(|v| v.abs() > 0.9 * bound));
        let b = default_bias(32, 192, &mut rng);
        assert!(b.iter().all(|v| v.abs() <= bound));
    }
}
