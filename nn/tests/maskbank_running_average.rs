//! Appendix G1, the running-average combination (`Combine::RunningAverage`): a new LC/BLC task
//! combines its own scores with the mean of the earlier tasks' consolidated scores through two
//! coefficients per layer. Checked against an f64 reference of its straight-through surrogate
//! by finite differences, against LC where the two coincide (one earlier task), and through a
//! snapshot.

mod maskbank_common;

use maskbank_common::*;
use nn::maskbank::{Combine, MaskBank, MaskKind, MaskMethod, ParamKey};

fn ravg_bank(method: MaskMethod, kind: MaskKind, seed: u64) -> MaskBank {
    let mut config = config(method, kind, seed);
    config.combine = Combine::RunningAverage;
    MaskBank::new(config, &small_shapes()).unwrap()
}

fn softmax2(a: f64, b: f64) -> (f64, f64) {
    let m = a.max(b);
    let (ea, eb) = ((a - m).exp(), (b - m).exp());
    (ea / (ea + eb), eb / (ea + eb))
}

/// Σ_ℓ Σ G ⊙ W ⊙ S~ with S~ = b_avg · mean_{j<k} S_j + b_k · S_k, in f64.
fn surrogate(
    weights: &[Vec<f64>],
    slots: &[Vec<Vec<f64>>],
    betas: &[(f64, f64)],
    g: &[Vec<f64>],
) -> f64 {
    let mut total = 0.0;
    for layer in 0..weights.len() {
        let k = slots[layer].len() - 1;
        let (b_avg, b_k) = softmax2(betas[layer].0, betas[layer].1);
        for i in 0..weights[layer].len() {
            let mean = (0..k).map(|j| slots[layer][j][i]).sum::<f64>() / k as f64;
            let s = b_avg * mean + b_k * slots[layer][k][i];
            total += g[layer][i] * weights[layer][i] * s;
        }
    }
    total
}

#[test]
fn beta_and_score_gradients_match_finite_differences() {
    let k = 3;
    let mut bank = ravg_bank(MaskMethod::Lc, MaskKind::Binary, 21);
    let mut r = rng(22);
    for task in 0..k {
        train_visit(&mut bank, task, 3, &mut r);
    }
    bank.start_task(k).unwrap();
    let offset = k * (k + 1) / 2;
    for (key, p) in bank.params_mut() {
        if let ParamKey::Beta { .. } = key {
            p[offset] = rand::Rng::random_range(&mut r, -1.0f32..1.0);
            p[offset + k] = rand::Rng::random_range(&mut r, -1.0f32..1.0);
        }
    }
    let g_eff = random_grads(&bank, &mut r);
    let grads = bank.backward(k, &g_eff).unwrap();
    let n_layers = bank.n_layers();
    let f64s = |a: &ndarray::ArrayD<f32>| a.iter().map(|&v| f64::from(v)).collect::<Vec<_>>();
    let weights: Vec<Vec<f64>> = (0..n_layers)
        .map(|l| f64s(bank.backbone(l).unwrap()))
        .collect();
    let slots: Vec<Vec<Vec<f64>>> = (0..n_layers)
        .map(|l| (0..=k).map(|j| f64s(bank.scores(l, j).unwrap())).collect())
        .collect();
    let betas: Vec<(f64, f64)> = (0..n_layers)
        .map(|l| {
            let row = bank.beta_row(l, k).unwrap();
            (f64::from(row[0]), f64::from(row[k]))
        })
        .collect();
    let g64: Vec<Vec<f64>> = g_eff.iter().map(f64s).collect();
    let h = 1e-6;
    let tol = |a: f64| 2e-4 * (1.0 + a.abs());
    for layer in 0..n_layers {
        let grad_beta = grads.get(ParamKey::Beta { layer }).unwrap();
        for (idx, &g) in grad_beta.iter().enumerate() {
            if idx != offset && idx != offset + k {
                assert_eq!(g, 0.0, "layer {layer}: β grad at flat index {idx}");
            }
        }
        for (which, at) in [(0, offset), (1, offset + k)] {
            let shift = |d: f64| {
                let mut b = betas.clone();
                if which == 0 {
                    b[layer].0 += d;
                } else {
                    b[layer].1 += d;
                }
                b
            };
            let fd = (surrogate(&weights, &slots, &shift(h), &g64)
                - surrogate(&weights, &slots, &shift(-h), &g64))
                / (2.0 * h);
            let analytic = f64::from(grad_beta[at]);
            assert!(
                (fd - analytic).abs() < tol(analytic),
                "dβ layer {layer} [{which}]: fd {fd} vs {analytic}"
            );
        }
        // ∂L/∂S_k = b_k · G ⊙ W (straight through), and nothing for the earlier slots.
        let (_, b_k) = softmax2(betas[layer].0, betas[layer].1);
        let grad_s = grads.get(ParamKey::Scores { layer, slot: k }).unwrap();
        for i in 0..weights[layer].len() {
            let want = b_k * g64[layer][i] * weights[layer][i];
            assert!((f64::from(grad_s[i]) - want).abs() < 1e-5 * (1.0 + want.abs()));
        }
        assert!(grads.get(ParamKey::Scores { layer, slot: 0 }).is_none());
    }
    // The weights of the slots: b_avg / k each for the earlier ones, b_k for its own.
    let w = bank.slot_weights(0, k).unwrap();
    let (b_avg, b_k) = softmax2(betas[0].0, betas[0].1);
    for &wj in &w[..k] {
        assert!((f64::from(wj) - b_avg / k as f64).abs() < 1e-6);
    }
    assert!((f64::from(w[k]) - b_k).abs() < 1e-6);
}

#[test]
fn with_one_earlier_task_it_is_lc() {
    for kind in [MaskKind::Binary, MaskKind::Continuous] {
        let mut lc = bank(MaskMethod::Lc, kind, 31);
        let mut ravg = ravg_bank(MaskMethod::Lc, kind, 31);
        let (mut r1, mut r2) = (rng(32), rng(32));
        for task in 0..2 {
            train_visit(&mut lc, task, 4, &mut r1);
            train_visit(&mut ravg, task, 4, &mut r2);
        }
        // The same numbers up to rounding: LC's β row starts at 1/2, the average's at 0 (both
        // uniform), so their softmax rounds alike only while the rows are equal.
        let (a, b) = (
            lc.effective_weights(1).unwrap().to_vec(),
            ravg.effective_weights(1).unwrap().to_vec(),
        );
        for (x, y) in a.iter().zip(&b) {
            for (&x, &y) in x.iter().zip(y) {
                assert!(
                    (x - y).abs() <= 1e-6 * (1.0 + x.abs()),
                    "{kind:?}: {x} vs {y}"
                );
            }
        }
        // A third task differs: the average of two, not two coefficients.
        lc.start_task(2).unwrap();
        ravg.start_task(2).unwrap();
        assert_eq!(ravg.slot_weights(0, 2).unwrap(), vec![0.25, 0.25, 0.5]);
        let third = lc.combination_weights(0, 2).unwrap().unwrap();
        assert!(
            third.iter().all(|&b| (b - 1.0 / 3.0).abs() < 1e-6),
            "{third:?}"
        );
    }
}

#[test]
fn blc_starts_at_half_and_half_and_the_choice_survives_a_snapshot() {
    let mut bank = ravg_bank(MaskMethod::Blc, MaskKind::Binary, 41);
    let mut r = rng(42);
    for task in 0..3 {
        train_visit(&mut bank, task, 2, &mut r);
    }
    bank.start_task(3).unwrap();
    assert_eq!(
        bank.slot_weights(1, 3).unwrap(),
        vec![0.5 / 3.0, 0.5 / 3.0, 0.5 / 3.0, 0.5]
    );
    let bytes = nn::snapshot::to_bytes(&bank, &Default::default(), &Default::default()).unwrap();
    let back = nn::snapshot::from_bytes(&bytes).unwrap().bank;
    assert_eq!(back.config().combine, Combine::RunningAverage);
    assert_eq!(
        bits(&back.compute_effective_weights(3).unwrap()),
        bits(&bank.compute_effective_weights(3).unwrap())
    );
}
