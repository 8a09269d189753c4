//! Helpers shared by the mask-bank integration tests.
#![allow(dead_code)]

use ndarray::{ArrayD, IxDyn};
use nn::maskbank::{MaskBank, MaskBankConfig, MaskGrads, MaskKind, MaskMethod, UnseenTaskPolicy};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Small linear and conv shapes: [out, in] and [out, in, kh, kw].
pub fn small_shapes() -> Vec<Vec<usize>> {
    vec![vec![6, 5], vec![4, 2, 3, 3], vec![3, 6]]
}

pub fn config(method: MaskMethod, kind: MaskKind, seed: u64) -> MaskBankConfig {
    MaskBankConfig {
        method,
        kind,
        seed,
        unseen_task_policy: UnseenTaskPolicy::MaskZero,
        init_beta_on_new_task: true,
        combine: Default::default(),
    }
}

pub fn bank(method: MaskMethod, kind: MaskKind, seed: u64) -> MaskBank {
    MaskBank::new(config(method, kind, seed), &small_shapes()).expect("valid shapes")
}

pub fn rng(seed: u64) -> Pcg64 {
    Pcg64::seed_from_u64(seed)
}

/// A tensor of U(-1, 1) values.
pub fn random_tensor(rng: &mut Pcg64, shape: &[usize]) -> ArrayD<f32> {
    let n = shape.iter().product();
    ArrayD::from_shape_vec(
        IxDyn(shape),
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
    )
    .unwrap()
}

/// Random ∂L/∂W_eff for every layer of `bank`.
pub fn random_grads(bank: &MaskBank, rng: &mut Pcg64) -> Vec<ArrayD<f32>> {
    bank.layer_shapes()
        .iter()
        .map(|s| random_tensor(rng, s))
        .collect()
}

/// Plain SGD on the parameters that have a gradient.
pub fn sgd_step(bank: &mut MaskBank, grads: &MaskGrads, lr: f32) {
    for (key, p) in bank.params_mut() {
        if let Some(g) = grads.get(key) {
            for (pi, gi) in p.iter_mut().zip(g) {
                *pi -= lr * gi;
            }
        }
    }
}

/// Trains `task` for `steps` SGD steps with random effective-weight gradients (scaled large
/// enough to flip masks) and ends the visit.
pub fn train_visit(bank: &mut MaskBank, task: usize, steps: usize, rng: &mut Pcg64) {
    bank.start_task(task).unwrap();
    for _ in 0..steps {
        let g = random_grads(bank, rng);
        let grads = bank.backward(task, &g).unwrap();
        sgd_step(bank, &grads, 0.5);
    }
    bank.task_train_end().unwrap();
}

/// `y = x · Wᵀ` for a linear weight `[out, in]` and a batch `x: [n, in]`, in f64.
pub fn linear_forward(x: &ArrayD<f32>, w: &ArrayD<f32>) -> Vec<f64> {
    let (n, d_in) = (x.shape()[0], x.shape()[1]);
    let d_out = w.shape()[0];
    let mut y = vec![0.0; n * d_out];
    for b in 0..n {
        for o in 0..d_out {
            y[b * d_out + o] = (0..d_in).map(|i| x[[b, i]] as f64 * w[[o, i]] as f64).sum();
        }
    }
    y
}

pub fn bits(t: &[ArrayD<f32>]) -> Vec<Vec<u32>> {
    t.iter()
        .map(|a| a.iter().map(|v| v.to_bits()).collect())
        .collect()
}
