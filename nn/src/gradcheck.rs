//! Test helpers: seeded random arrays, central finite differences in f64, and tolerant
//! comparison that names the first bad element.

use ndarray::ArrayD;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Uniform(−1, 1) entries, seeded.
pub(crate) fn random_array(shape: &[usize], seed: u64) -> ArrayD<f64> {
    let mut rng = Pcg64::seed_from_u64(seed);
    ArrayD::from_shape_fn(shape, |_| rng.random_range(-1.0..1.0))
}

/// Central differences `(f(x+h) − f(x−h)) / 2h` for every element of `x`, h = 1e-6.
pub(crate) fn numeric_grad(x: &ArrayD<f64>, f: impl Fn(&ArrayD<f64>) -> f64) -> ArrayD<f64> {
    const H: f64 = 1e-6;
    let mut probe = x.clone();
    let mut grad = ArrayD::zeros(x.raw_dim());
    for i in 0..x.len() {
        let orig = probe.as_slice().expect("standard layout")[i];
        probe.as_slice_mut().expect("standard layout")[i] = orig + H;
        let up = f(&probe);
        probe.as_slice_mut().expect("standard layout")[i] = orig - H;
        let down = f(&probe);
        probe.as_slice_mut().expect("standard layout")[i] = orig;
        grad.as_slice_mut().expect("standard layout")[i] = (up - down) / (2.0 * H);
    }
    grad
}

/// Asserts `|got − want| ≤ tol·(1 + |want|)` everywhere, naming the first offending index.
pub(crate) fn assert_close(name: &str, got: &ArrayD<f64>, want: &ArrayD<f64>, tol: f64) {
    assert_eq!(got.shape(), want.shape(), "{name}: shape");
    use ndarray::Dimension;
    for ((idx, &g), &w) in got.indexed_iter().zip(want.iter()) {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{name}{:?}: got {g}, expected {w}",
            idx.slice()
        );
    }
}
