//! Gradient checks of the mask bank's backward pass (SPEC §1.3, §1.6): the straight-through
//! identities exactly, and the LC chain rule against finite differences of an f64 reference.

mod maskbank_common;

use maskbank_common::*;
use ndarray::ArrayD;
use nn::maskbank::{MaskBank, MaskKind, MaskMethod, ParamKey};

/// f64 reference of the STE surrogate `L = Σ_ℓ Σ G_eff ⊙ W ⊙ S~` for combined slot k, where
/// `S~ = Σ_j softmax(β_k)_j S_j`. Its gradient is what the straight-through backward yields.
fn surrogate_loss(
    weights: &[Vec<f64>],
    slots: &[Vec<Vec<f64>>],
    betas: &[Vec<f64>],
    g_eff: &[Vec<f64>],
    relu: bool,
) -> f64 {
    let mut total = 0.0;
    for layer in 0..weights.len() {
        let row = &betas[layer];
        let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let exps: Vec<f64> = row.iter().map(|x| (x - max).exp()).collect();
        let sum: f64 = exps.iter().sum();
        for i in 0..weights[layer].len() {
            let s: f64 = (0..row.len())
                .map(|j| exps[j] / sum * slots[layer][j][i])
                .sum();
            let m = if relu { s.max(0.0) } else { s };
            total += g_eff[layer][i] * weights[layer][i] * m;
        }
    }
    total
}

fn to_f64(a: &ArrayD<f32>) -> Vec<f64> {
    a.iter().map(|&v| v as f64).collect()
}

/// An LC bank trained on tasks 0..k, now on a first visit of task k with a random β row.
fn combined_bank(kind: MaskKind, k: usize, seed: u64) -> MaskBank {
    let mut bank = bank(MaskMethod::Lc, kind, seed);
    let mut r = rng(seed + 1);
    for task in 0..k {
        train_visit(&mut bank, task, 3, &mut r);
    }
    bank.start_task(k).unwrap();
    let noise: Vec<Vec<f32>> = (0..bank.n_layers())
        .map(|_| {
            (0..=k)
                .map(|_| rand::Rng::random_range(&mut r, -1.0f32..1.0))
                .collect()
        })
        .collect();
    let offset = k * (k + 1) / 2;
    for (key, p) in bank.params_mut() {
        if let ParamKey::Beta { layer } = key {
            p[offset..=offset + k].copy_from_slice(&noise[layer]);
        }
    }
    bank
}

fn finite_difference_check(relu: bool, make_positive: bool) {
    let k = 3;
    let mut bank = combined_bank(MaskKind::Continuous, k, 11);
    if make_positive {
        // Keep every S~ well inside S~ > 0, where the continuous mask is the identity and the
        // true derivative of the forward pass equals the straight-through one.
        for (key, p) in bank.params_mut() {
            if let ParamKey::Scores { .. } = key {
                p.iter_mut().for_each(|v| *v = v.abs() + 0.05);
            }
        }
    }
    let mut r = rng(5);
    let g_eff = random_grads(&bank, &mut r);
    let grads = bank.backward(k, &g_eff).unwrap();
    assert_eq!(grads.slot, k);

    let n_layers = bank.n_layers();
    let weights: Vec<Vec<f64>> = (0..n_layers)
        .map(|l| to_f64(bank.backbone(l).unwrap()))
        .collect();
    let slots: Vec<Vec<Vec<f64>>> = (0..n_layers)
        .map(|l| {
            (0..=k)
                .map(|j| to_f64(bank.scores(l, j).unwrap()))
                .collect()
        })
        .collect();
    let betas: Vec<Vec<f64>> = (0..n_layers)
        .map(|l| {
            bank.beta_row(l, k)
                .unwrap()
                .iter()
                .map(|&v| v as f64)
                .collect()
        })
        .collect();
    let g64: Vec<Vec<f64>> = g_eff.iter().map(to_f64).collect();
    let h = 1e-6;
    let tol = |analytic: f64| 2e-4 * (1.0 + analytic.abs());

    for layer in 0..n_layers {
        let grad_s = grads.get(ParamKey::Scores { layer, slot: k }).unwrap();
        for i in 0..weights[layer].len() {
            let mut plus = slots.clone();
            let mut minus = slots.clone();
            plus[layer][k][i] += h;
            minus[layer][k][i] -= h;
            let fd = (surrogate_loss(&weights, &plus, &betas, &g64, relu)
                - surrogate_loss(&weights, &minus, &betas, &g64, relu))
                / (2.0 * h);
            let analytic = grad_s[i] as f64;
            assert!(
                (fd - analytic).abs() < tol(analytic),
                "dS layer {layer} [{i}]: fd {fd} vs {analytic}"
            );
        }
        let grad_beta = grads.get(ParamKey::Beta { layer }).unwrap();
        let offset = k * (k + 1) / 2;
        for (idx, &g) in grad_beta.iter().enumerate() {
            if !(offset..=offset + k).contains(&idx) {
                assert_eq!(g, 0.0, "β grad outside row {k} at flat index {idx}");
            }
        }
        for j in 0..=k {
            let mut plus = betas.clone();
            let mut minus = betas.clone();
            plus[layer][j] += h;
            minus[layer][j] -= h;
            let fd = (surrogate_loss(&weights, &slots, &plus, &g64, relu)
                - surrogate_loss(&weights, &slots, &minus, &g64, relu))
                / (2.0 * h);
            let analytic = grad_beta[offset + j] as f64;
            assert!(
                (fd - analytic).abs() < tol(analytic),
                "dβ layer {layer} [{j}]: fd {fd} vs {analytic}"
            );
        }
    }
}

#[test]
fn lc_chain_rule_matches_finite_differences_of_the_straight_through_surrogate() {
    finite_difference_check(false, false);
}

#[test]
fn continuous_lc_gradient_matches_finite_differences_of_the_true_forward_where_it_is_smooth() {
    finite_difference_check(true, true);
}

#[test]
fn binary_straight_through_is_exactly_grad_times_weight() {
    for method in [MaskMethod::Ri, MaskMethod::Lc, MaskMethod::Blc] {
        let mut bank = bank(method, MaskKind::Binary, 3);
        bank.start_task(0).unwrap();
        let mut r = rng(9);
        let g_eff = random_grads(&bank, &mut r);
        let grads = bank.backward(0, &g_eff).unwrap();
        assert!(grads.beta.is_none(), "{method:?}: slot 0 is never combined");
        for (layer, g_eff_l) in g_eff.iter().enumerate() {
            let w = bank.backbone(layer).unwrap();
            let expected: Vec<u32> = g_eff_l
                .iter()
                .zip(w)
                .map(|(g, w)| (g * w).to_bits())
                .collect();
            let got: Vec<u32> = grads.scores[layer].iter().map(|v| v.to_bits()).collect();
            assert_eq!(got, expected, "{method:?} layer {layer}");
        }
    }
}

#[test]
fn binary_combined_scores_grad_is_exactly_b_k_times_straight_through() {
    let k = 2;
    let bank = combined_bank(MaskKind::Binary, k, 21);
    let mut r = rng(2);
    let g_eff = random_grads(&bank, &mut r);
    let grads = bank.backward(k, &g_eff).unwrap();
    for (layer, g_eff_l) in g_eff.iter().enumerate() {
        let b = bank
            .combination_weights(layer, k)
            .unwrap()
            .expect("slot k is combined");
        let w = bank.backbone(layer).unwrap();
        let expected: Vec<u32> = g_eff_l
            .iter()
            .zip(w)
            .map(|(g, w)| (b[k] * (g * w)).to_bits())
            .collect();
        let got: Vec<u32> = grads.scores[layer].iter().map(|v| v.to_bits()).collect();
        assert_eq!(got, expected, "layer {layer}");
    }
}

#[test]
fn learned_slots_and_ri_get_no_beta_grad_and_old_scores_stay_detached() {
    let mut bank = bank(MaskMethod::Lc, MaskKind::Binary, 4);
    let mut r = rng(4);
    train_visit(&mut bank, 0, 2, &mut r);
    train_visit(&mut bank, 1, 2, &mut r);
    // Revisit of learned slot 1: straight into S_1, no β.
    bank.start_task(1).unwrap();
    let g_eff = random_grads(&bank, &mut r);
    let grads = bank.backward(1, &g_eff).unwrap();
    assert!(grads.beta.is_none());
    for key in bank.param_keys() {
        let on_path = matches!(key, ParamKey::Scores { slot: 1, .. });
        assert_eq!(grads.get(key).is_some(), on_path, "{key:?}");
    }
    for (layer, g_eff_l) in g_eff.iter().enumerate() {
        let w = bank.backbone(layer).unwrap();
        let expected: Vec<u32> = g_eff_l
            .iter()
            .zip(w)
            .map(|(g, w)| (g * w).to_bits())
            .collect();
        assert_eq!(
            grads.scores[layer]
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            expected
        );
    }
    bank.task_train_end().unwrap();

    // First visit of slot 2: its scores and β only.
    bank.start_task(2).unwrap();
    let grads = bank.backward(2, &random_grads(&bank, &mut r)).unwrap();
    for key in bank.param_keys() {
        let on_path = matches!(
            key,
            ParamKey::Scores { slot: 2, .. } | ParamKey::Beta { .. }
        );
        assert_eq!(grads.get(key).is_some(), on_path, "{key:?}");
    }
}

#[test]
fn backward_rejects_wrong_shapes_and_counts() {
    let mut bank = bank(MaskMethod::Ri, MaskKind::Binary, 1);
    bank.start_task(0).unwrap();
    let mut r = rng(1);
    let mut g = random_grads(&bank, &mut r);
    g.pop();
    assert!(
        bank.backward(0, &g)
            .unwrap_err()
            .to_string()
            .contains("one tensor per masked layer")
    );
    let mut g = random_grads(&bank, &mut r);
    g[1] = random_tensor(&mut r, &[4, 2, 3, 2]);
    let err = bank.backward(0, &g).unwrap_err().to_string();
    assert!(
        err.contains("layer 1") && err.contains("[4, 2, 3, 2]"),
        "{err}"
    );
}
