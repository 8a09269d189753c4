//! Every vectorised element-wise path gives the same bits: a masked learner's fused steps
//! (all mask methods and kinds, on a team of two), the mask combination and the plain
//! optimisers, run with those paths capped at each level this CPU has (portable, AVX2,
//! AVX-512) and compared with the portable run. A machine with AVX-512 tests its AVX2 paths
//! here too; CI machines differ.
//!
//! The products (forward and backward) run at the widest level throughout: without AVX2 they
//! go to the `gemm` crate, whose order differs; the short-product kernels' AVX-512 and AVX2
//! forms are compared in `nn::matmul`'s tests.
//!
//! Its own test binary: the cap is process-wide.

mod maskbank_common;

use maskbank_common::*;
use ndarray::{Array1, Array2, ArrayD, IxDyn};
use nn::arch::{MlpActorCritic, MlpConfig};
use nn::maskbank::{MaskKind, MaskMethod};
use nn::optim::{Adam, AdamConfig, ParamGrad, Rmsprop, RmspropConfig};
use nn::policy::{MaskedPolicy, ZeroGrad};
use nn::simd::{Isa, set_isa_cap};
use rand::Rng;

/// The bits of everything a short curriculum produces, its element-wise passes at `level`.
fn scenario(level: Isa) -> Vec<Vec<u32>> {
    let widest = Isa::detected();
    let mut out = Vec::new();
    let mut push = |v: &[f32]| out.push(v.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    for (method, kind) in [
        (MaskMethod::Ri, MaskKind::Binary),
        (MaskMethod::Lc, MaskKind::Binary),
        (MaskMethod::Blc, MaskKind::Continuous),
    ] {
        // Layers of several 1024-entry blocks with tails.
        let net = MlpActorCritic::masked(MlpConfig {
            input_dim: 40,
            hidden: vec![64, 48],
            n_actions: 3,
        })
        .unwrap();
        let mut policy = MaskedPolicy::new(net, config(method, kind, 3)).unwrap();
        policy.set_step_threads(nn::Threads::new(2));
        let mut opt = Rmsprop::new(RmspropConfig::ppo()).unwrap();
        let mut r = rng(3);
        for task in [0, 1, 2] {
            policy.bank_mut().start_task(task).unwrap();
            // Batch 8 (the short-product kernels' 8-row blocks), 5 (their edges) and 20.
            for (step, batch) in [8, 5, 20, 8].into_iter().enumerate() {
                let x = Array2::from_shape_fn((batch, 40), |_| r.random_range(-1.0f32..1.0));
                let c = Array2::from_shape_fn((batch, 3), |_| r.random_range(-1.0f32..1.0));
                let d = Array1::from_shape_fn(batch, |_| r.random_range(-1.0f32..1.0));
                set_isa_cap(widest);
                let (effective, net) = policy.split(task).unwrap();
                let y = net.forward(&effective, x.view()).unwrap();
                push(y.logits.as_slice().unwrap());
                push(y.value.as_slice().unwrap());
                net.backward(&effective, c.view(), d.view()).unwrap();
                set_isa_cap(level);
                let max_norm = if step % 2 == 0 { 0.05 } else { 1e4 };
                let norm = policy
                    .rmsprop_step(task, &mut opt, max_norm, ZeroGrad::SetToNone)
                    .unwrap();
                push(&[norm]);
            }
            for key in policy.bank().param_keys() {
                push(policy.bank().param(key).unwrap());
            }
            for w in policy.bank().compute_effective_weights(task).unwrap() {
                push(w.as_slice().unwrap());
            }
            policy.bank_mut().task_train_end().unwrap();
        }
    }
    // The plain optimisers over a tensor with a tail.
    let mut r = rng(4);
    let mut theta = ArrayD::from_shape_fn(IxDyn(&[1000, 3]), |_| r.random_range(-1.0f32..1.0));
    let mut phi = theta.clone();
    let mut rmsprop = Rmsprop::new(RmspropConfig::impala()).unwrap();
    let mut adam = Adam::new(AdamConfig::cw10()).unwrap();
    for _ in 0..3 {
        let g = ArrayD::from_shape_fn(IxDyn(&[1000, 3]), |_| r.random_range(-1.0f32..1.0));
        rmsprop
            .step([ParamGrad::new(0, theta.view_mut(), g.view())])
            .unwrap();
        adam.step([ParamGrad::new(0, phi.view_mut(), g.view())])
            .unwrap();
    }
    push(theta.as_slice().unwrap());
    push(phi.as_slice().unwrap());
    out
}

#[test]
fn every_simd_level_gives_the_portable_bits() {
    let portable = scenario(Isa::Portable);
    let mut tested = vec![Isa::Portable];
    for level in [Isa::Avx2, Isa::Avx512] {
        if level > Isa::detected() {
            eprintln!("{}: this CPU does not have it, skipped", level.name());
            continue;
        }
        let got = scenario(level);
        assert_eq!(got.len(), portable.len());
        for (i, (a, b)) in got.iter().zip(&portable).enumerate() {
            assert_eq!(a, b, "{} differs from portable at output {i}", level.name());
        }
        tested.push(level);
    }
    set_isa_cap(Isa::Avx512);
    eprintln!("levels compared: {tested:?}");
}
