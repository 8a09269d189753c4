use ndarray::{Array1, Array2, Array4, ArrayD, Axis, Ix2, Ix4};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Picks each layer's (weight, bias) out of a flat parameter list, for the f64 references.
pub type LayerPicker = dyn Fn(&[ArrayD<f64>]) -> Vec<(ArrayD<f64>, Option<ArrayD<f64>>)>;

pub fn random(shape: &[usize], scale: f64, seed: u64) -> ArrayD<f64> {
    let mut rng = Pcg64::seed_from_u64(seed);
    ArrayD::from_shape_fn(shape, |_| scale * rng.random_range(-1.0..1.0))
}

/// Weights scaled by 1.5/√fan_in so activations stay O(1) through the layers.
pub fn random_weights(shapes: &[Vec<usize>], seed: u64) -> Vec<ArrayD<f64>> {
    shapes
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let fan_in: usize = s.iter().skip(1).product();
            random(s, 1.5 / (fan_in as f64).sqrt(), seed + i as u64)
        })
        .collect()
}

pub fn to_f32(a: &ArrayD<f64>) -> ArrayD<f32> {
    a.mapv(|v| v as f32)
}

pub fn to_f64(a: &ArrayD<f32>) -> ArrayD<f64> {
    a.mapv(f64::from)
}

/// Central differences of `f` at `n_probe` seeded positions of `params[t]` (all if larger).
pub fn check_grad(
    name: &str,
    params: &[ArrayD<f64>],
    t: usize,
    analytic: &ArrayD<f32>,
    n_probe: usize,
    f: &dyn Fn(&[ArrayD<f64>]) -> f64,
) {
    const H: f64 = 1e-6;
    let len = params[t].len();
    let mut rng = Pcg64::seed_from_u64(t as u64 + 99);
    let idx: Vec<usize> = if n_probe >= len {
        (0..len).collect()
    } else {
        (0..n_probe).map(|_| rng.random_range(0..len)).collect()
    };
    let mut probe = params.to_vec();
    let scale = analytic
        .iter()
        .fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    for i in idx {
        let orig = params[t].as_slice().unwrap()[i];
        probe[t].as_slice_mut().unwrap()[i] = orig + H;
        let up = f(&probe);
        probe[t].as_slice_mut().unwrap()[i] = orig - H;
        let down = f(&probe);
        probe[t].as_slice_mut().unwrap()[i] = orig;
        let num = (up - down) / (2.0 * H);
        let got = f64::from(analytic.as_slice().unwrap()[i]);
        // f32 forward/backward against an f64 reference: relative to the tensor's scale.
        let tol = 2e-4 * (1.0 + scale);
        assert!(
            (got - num).abs() <= tol,
            "{name}[tensor {t}, flat {i}]: analytic {got}, numeric {num}"
        );
    }
}

pub fn assert_close(name: &str, got: &ArrayD<f64>, want: &ArrayD<f64>, tol: f64) {
    assert_eq!(got.shape(), want.shape(), "{name} shape");
    for (i, (g, w)) in got.iter().zip(want.iter()).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{name}[flat {i}]: got {g}, expected {w}"
        );
    }
}

/// `act(x·Wᵀ + b)`.
pub fn dense(
    x: &Array2<f64>,
    w: &ArrayD<f64>,
    b: Option<&ArrayD<f64>>,
    act: fn(f64) -> f64,
) -> Array2<f64> {
    let w = w.view().into_dimensionality::<Ix2>().unwrap();
    let mut y = x.dot(&w.t());
    if let Some(b) = b {
        y += &b.view().into_dimensionality::<ndarray::Ix1>().unwrap();
    }
    y.mapv(act)
}

pub fn relu(v: f64) -> f64 {
    v.max(0.0)
}

pub fn ident(v: f64) -> f64 {
    v
}

/// Direct convolution (no padding).
pub fn conv(
    x: &Array4<f64>,
    w: &ArrayD<f64>,
    b: Option<&ArrayD<f64>>,
    stride: usize,
) -> Array4<f64> {
    let w = w.view().into_dimensionality::<Ix4>().unwrap();
    let (n, c, h, wd) = x.dim();
    let (o, _, k, _) = w.dim();
    let (oh, ow) = ((h - k) / stride + 1, (wd - k) / stride + 1);
    Array4::from_shape_fn((n, o, oh, ow), |(bn, oc, y, xx)| {
        let mut acc = b.map_or(0.0, |b| b[[oc]]);
        for ci in 0..c {
            for i in 0..k {
                for j in 0..k {
                    acc += w[[oc, ci, i, j]] * x[[bn, ci, y * stride + i, xx * stride + j]];
                }
            }
        }
        acc
    })
}

/// Flattens NCHW rows to `[B, C·H·W]`.
pub fn flatten(x: &Array4<f64>) -> Array2<f64> {
    let b = x.len_of(Axis(0));
    x.as_standard_layout()
        .into_owned()
        .into_shape_with_order((b, x.len() / b))
        .unwrap()
}

pub fn column(a: &Array2<f64>) -> Array1<f64> {
    a.column(0).to_owned()
}
