//! `MaskedPolicy`: the mask bank driving a mask-form network end to end.

mod maskbank_common;

use maskbank_common::*;
use ndarray::{Array1, Array2, ArrayD};
use nn::arch::{MlpActorCritic, MlpConfig};
use nn::maskbank::{MaskBank, MaskKind, MaskMethod, ParamKey};
use nn::policy::{MaskedPolicy, PolicyError, ZeroGrad};
use rand::Rng;

fn mlp() -> MlpActorCritic {
    MlpActorCritic::masked(MlpConfig {
        input_dim: 7,
        hidden: vec![6, 5],
        n_actions: 3,
    })
    .unwrap()
}

/// `L = Σ c ⊙ logits + Σ d ⊙ value` of the network for `task`, in f64 from f32 outputs.
fn loss(
    policy: &mut MaskedPolicy<MlpActorCritic>,
    task: usize,
    x: &Array2<f32>,
    c: &Array2<f32>,
    d: &Array1<f32>,
) -> f64 {
    let (effective, net) = policy.split(task).unwrap();
    let out = net.forward(&effective, x.view()).unwrap();
    let a: f64 = out
        .logits
        .iter()
        .zip(c)
        .map(|(&l, &ci)| l as f64 * ci as f64)
        .sum();
    let b: f64 = out
        .value
        .iter()
        .zip(d)
        .map(|(&v, &di)| v as f64 * di as f64)
        .sum();
    a + b
}

/// A continuous LC policy on a first visit of task 2, with positive scores so that the
/// masks are smooth (M = S~) and finite differences of the real forward apply.
fn smooth_policy() -> MaskedPolicy<MlpActorCritic> {
    let mut policy =
        MaskedPolicy::new(mlp(), config(MaskMethod::Lc, MaskKind::Continuous, 31)).unwrap();
    let mut r = rng(31);
    for task in 0..2 {
        let bank = policy.bank_mut();
        bank.start_task(task).unwrap();
        bank.task_train_end().unwrap();
    }
    let bank = policy.bank_mut();
    bank.start_task(2).unwrap();
    for (key, p) in bank.params_mut() {
        match key {
            ParamKey::Scores { .. } => p.iter_mut().for_each(|v| *v = v.abs() * 5.0 + 0.2),
            ParamKey::Beta { .. } => p
                .iter_mut()
                .for_each(|v| *v += r.random_range(-0.5f32..0.5)),
        }
    }
    policy
}

#[test]
fn policy_gradients_match_finite_differences_through_the_network() {
    let mut policy = smooth_policy();
    let mut r = rng(8);
    let x = Array2::from_shape_fn((4, 7), |_| r.random_range(-1.0f32..1.0));
    let c = Array2::from_shape_fn((4, 3), |_| r.random_range(-1.0f32..1.0));
    let d = Array1::from_shape_fn(4, |_| r.random_range(-1.0f32..1.0));
    let task = 2;
    {
        let (effective, net) = policy.split(task).unwrap();
        net.forward(&effective, x.view()).unwrap();
        net.backward(&effective, c.view(), d.view()).unwrap();
    }
    let grads = policy.mask_grads(task).unwrap();
    let keys: Vec<(ParamKey, usize)> = vec![
        (ParamKey::Scores { layer: 0, slot: 2 }, 3),
        (ParamKey::Scores { layer: 1, slot: 2 }, 11),
        (ParamKey::Scores { layer: 2, slot: 2 }, 4),
        (ParamKey::Scores { layer: 3, slot: 2 }, 2),
        (ParamKey::Beta { layer: 0 }, 3),
        (ParamKey::Beta { layer: 1 }, 5),
        (ParamKey::Beta { layer: 3 }, 4),
    ];
    let h = 1e-2f32;
    for (key, index) in keys {
        let analytic = grads.get(key).unwrap()[index] as f64;
        let mut eval = |delta: f32| {
            for (k, p) in policy.bank_mut().params_mut() {
                if k == key {
                    p[index] += delta;
                }
            }
            loss(&mut policy, task, &x, &c, &d)
        };
        let plus = eval(h);
        let minus = eval(-2.0 * h);
        eval(h);
        let fd = (plus - minus) / (2.0 * h as f64);
        assert!(
            (fd - analytic).abs() < 2e-3 + 2e-2 * analytic.abs(),
            "{key:?}[{index}]: fd {fd} vs analytic {analytic}"
        );
    }
}

#[test]
fn split_gives_the_banks_effective_weights_and_sgd_through_the_policy_changes_only_the_task() {
    let mut policy =
        MaskedPolicy::new(mlp(), config(MaskMethod::Blc, MaskKind::Binary, 2)).unwrap();
    policy.bank_mut().start_task(0).unwrap();
    let expected = policy.bank().compute_effective_weights(0).unwrap();
    let (effective, _) = policy.split(0).unwrap();
    let got: Vec<ArrayD<f32>> = effective.iter().map(|v| v.to_owned()).collect();
    assert_eq!(bits(&got), bits(&expected));

    let mut r = rng(4);
    let x = Array2::from_shape_fn((5, 7), |_| r.random_range(-1.0f32..1.0));
    let before: MaskBank = policy.bank().clone();
    {
        let (effective, net) = policy.split(0).unwrap();
        net.forward(&effective, x.view()).unwrap();
        net.backward(
            &effective,
            Array2::ones((5, 3)).view(),
            Array1::ones(5).view(),
        )
        .unwrap();
    }
    let grads = policy.mask_grads(0).unwrap();
    sgd_step(policy.bank_mut(), &grads, 0.1);
    for key in policy.bank().param_keys() {
        let changed = policy.bank().param(key).unwrap() != before.param(key).unwrap();
        assert_eq!(
            changed,
            matches!(key, ParamKey::Scores { slot: 0, .. }),
            "{key:?}"
        );
    }
}

#[test]
fn plain_networks_and_mismatched_banks_are_rejected() {
    let plain = MlpActorCritic::plain(
        MlpConfig {
            input_dim: 7,
            hidden: vec![6, 5],
            n_actions: 3,
        },
        1,
        &mut rng(1),
    )
    .unwrap();
    let err = MaskedPolicy::new(plain, config(MaskMethod::Lc, MaskKind::Binary, 1)).unwrap_err();
    assert!(matches!(err, PolicyError::NotMasked { .. }), "{err}");
    let bank = bank(MaskMethod::Lc, MaskKind::Binary, 1);
    let err = MaskedPolicy::from_parts(bank, mlp()).unwrap_err();
    assert!(matches!(err, PolicyError::ShapeMismatch { .. }), "{err}");
}

#[test]
fn optimiser_inputs_follow_pytorch_zero_grad_semantics() {
    let mut policy = MaskedPolicy::new(mlp(), config(MaskMethod::Lc, MaskKind::Binary, 6)).unwrap();
    let mut r = rng(6);
    let x = Array2::from_shape_fn((2, 7), |_| r.random_range(-1.0f32..1.0));
    let step = |policy: &mut MaskedPolicy<MlpActorCritic>, task: usize, mode: ZeroGrad| {
        {
            let (effective, net) = policy.split(task).unwrap();
            net.forward(&effective, x.view()).unwrap();
            net.backward(
                &effective,
                Array2::ones((2, 3)).view(),
                Array1::ones(2).view(),
            )
            .unwrap();
        }
        let grads = policy.mask_grads(task).unwrap();
        let steps = policy.optimiser_inputs(&grads, mode).unwrap();
        let n_layers = 4;
        for s in &steps {
            assert_eq!(s.id, s.key.id(n_layers));
            assert_eq!(s.param.shape(), s.grad.shape());
            let has_grad = grads.get(s.key).is_some();
            assert_eq!(has_grad, s.grad.iter().any(|&g| g != 0.0), "{:?}", s.key);
        }
        steps.iter().map(|s| s.key).collect::<Vec<_>>()
    };
    policy.bank_mut().start_task(0).unwrap();
    let keys = step(&mut policy, 0, ZeroGrad::Retain);
    assert_eq!(
        keys.len(),
        4,
        "task 0: the four score tensors of slot 0, no β"
    );
    policy.bank_mut().task_train_end().unwrap();
    policy.bank_mut().start_task(1).unwrap();
    let retained = step(&mut policy, 1, ZeroGrad::Retain);
    assert_eq!(
        retained.len(),
        4 + 4 + 4,
        "slot 0 kept with zero grads, slot 1 and β with grads"
    );
    let only_new = step(&mut policy, 1, ZeroGrad::SetToNone);
    assert_eq!(only_new.len(), 8);
    assert!(
        only_new
            .iter()
            .all(|k| !matches!(k, ParamKey::Scores { slot: 0, .. }))
    );
    // Ids stay put as the bank grows.
    let ids: std::collections::BTreeSet<usize> = retained.iter().map(|k| k.id(4)).collect();
    assert_eq!(ids.len(), retained.len());
}

#[test]
fn fused_rmsprop_step_is_the_unfused_sequence_bit_for_bit() {
    use nn::arch::Network;
    use nn::optim::{ParamGrad, Rmsprop, RmspropConfig, clip_grad_norm};
    // Layers of several 1024-entry blocks with tails, so the blocked sums are exercised.
    let net = || {
        MlpActorCritic::masked(MlpConfig {
            input_dim: 40,
            hidden: vec![64, 48],
            n_actions: 3,
        })
        .unwrap()
    };
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    // One, two and three threads for the fused passes: the same bits. Under
    // `ZeroGrad::Retain` (revisits, as ProcGen's cycles) the curriculum comes back to task 1.
    for (method, threads, zero_grad) in [
        (MaskMethod::Ri, 1, ZeroGrad::SetToNone),
        (MaskMethod::Lc, 1, ZeroGrad::SetToNone),
        (MaskMethod::Blc, 1, ZeroGrad::SetToNone),
        (MaskMethod::Ri, 2, ZeroGrad::SetToNone),
        (MaskMethod::Lc, 2, ZeroGrad::SetToNone),
        (MaskMethod::Lc, 3, ZeroGrad::SetToNone),
        (MaskMethod::Ri, 1, ZeroGrad::Retain),
        (MaskMethod::Lc, 2, ZeroGrad::Retain),
    ] {
        let tasks: &[usize] = match zero_grad {
            ZeroGrad::SetToNone => &[0, 1, 2],
            ZeroGrad::Retain => &[0, 1, 2, 1],
        };
        for kind in [MaskKind::Binary, MaskKind::Continuous] {
            let mut reference = MaskedPolicy::new(net(), config(method, kind, 12)).unwrap();
            let mut fused = reference.clone();
            fused.set_step_threads(nn::Threads::new(threads));
            let mut opt_ref = Rmsprop::new(RmspropConfig::ppo()).unwrap();
            let mut opt_fused = opt_ref.clone();
            let mut r = rng(12);
            for &task in tasks {
                reference.bank_mut().start_task(task).unwrap();
                fused.bank_mut().start_task(task).unwrap();
                for step in 0..4 {
                    let x = Array2::from_shape_fn((8, 40), |_| r.random_range(-1.0f32..1.0));
                    let c = Array2::from_shape_fn((8, 3), |_| r.random_range(-1.0f32..1.0));
                    let d = Array1::from_shape_fn(8, |_| r.random_range(-1.0f32..1.0));
                    // Alternately clipped and not.
                    let max_norm = if step % 2 == 0 { 0.05 } else { 1e4 };
                    for policy in [&mut reference, &mut fused] {
                        let (effective, net) = policy.split(task).unwrap();
                        net.forward(&effective, x.view()).unwrap();
                        net.backward(&effective, c.view(), d.view()).unwrap();
                    }
                    let mut grads = reference.mask_grads(task).unwrap();
                    let norm_ref = {
                        let mut views: Vec<_> = grads
                            .iter_mut()
                            .map(|(_, g)| ndarray::ArrayViewMut1::from(g).into_dyn())
                            .collect();
                        clip_grad_norm(&mut views, max_norm).unwrap()
                    };
                    let mut steps = reference.optimiser_inputs(&grads, zero_grad).unwrap();
                    opt_ref
                        .step(
                            steps
                                .iter_mut()
                                .map(|s| ParamGrad::new(s.id, s.param.view_mut(), s.grad.view())),
                        )
                        .unwrap();
                    let norm_fused = fused
                        .rmsprop_step(task, &mut opt_fused, max_norm, zero_grad)
                        .unwrap();
                    let at = format!(
                        "{method:?} {kind:?} {threads} threads {zero_grad:?} task {task} step {step}"
                    );
                    assert_eq!(norm_fused.to_bits(), norm_ref.to_bits(), "norm, {at}");
                    for key in reference.bank().param_keys() {
                        let (a, b) = (
                            reference.bank().param(key).unwrap(),
                            fused.bank().param(key).unwrap(),
                        );
                        assert_eq!(bits(a), bits(b), "{key:?}, {at}");
                    }
                    for (a, b) in opt_ref.state().iter().zip(opt_fused.state()) {
                        let flat = |s: &Option<ArrayD<f32>>| {
                            s.as_ref().map(|s| bits(s.as_slice().unwrap()))
                        };
                        assert_eq!(flat(a), flat(b), "optimiser state, {at}");
                    }
                    assert_eq!(opt_ref.state().len(), opt_fused.state().len());
                    let effective = |p: &mut MaskedPolicy<MlpActorCritic>| -> Vec<ArrayD<f32>> {
                        p.split(task)
                            .unwrap()
                            .0
                            .iter()
                            .map(|v| v.to_owned())
                            .collect()
                    };
                    let (eff_ref, eff_fused) = (effective(&mut reference), effective(&mut fused));
                    for (a, b) in eff_ref.iter().zip(&eff_fused) {
                        assert_eq!(
                            bits(a.as_slice().unwrap()),
                            bits(b.as_slice().unwrap()),
                            "W ⊙ M, {at}"
                        );
                    }
                    assert_eq!(reference.ever_had_grad(), fused.ever_had_grad());
                    assert!(
                        fused
                            .net()
                            .grads()
                            .iter()
                            .all(|g| g.iter().all(|v| v.is_finite()))
                    );
                }
                reference.bank_mut().task_train_end().unwrap();
                fused.bank_mut().task_train_end().unwrap();
            }
        }
    }
}
