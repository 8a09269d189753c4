//! Appendix G1's template masks (`Combine::Templates`): a new LC/BLC task combines its own
//! scores with the running averages of at most `max` clusters of the learned tasks, a task
//! joining the cluster whose average mask is nearest to its own. Checked against an f64
//! reference by finite differences, against LC (`max ≥ K`) and the running average
//! (`max = 1`) where they coincide, against a direct computation of the L2 assignment, and
//! through a snapshot (a damaged one: `snapshot_roundtrip.rs`).

mod maskbank_common;

use maskbank_common::*;
use nn::maskbank::{Combine, MaskBank, MaskBankError, MaskKind, MaskMethod, ParamKey};

fn templates_bank(method: MaskMethod, kind: MaskKind, seed: u64, max: usize) -> MaskBank {
    let mut config = config(method, kind, seed);
    config.combine = Combine::Templates { max };
    MaskBank::new(config, &small_shapes()).unwrap()
}

fn f64s(a: &ndarray::ArrayD<f32>) -> Vec<f64> {
    a.iter().map(|&v| f64::from(v)).collect()
}

fn softmax(logits: &[f64]) -> Vec<f64> {
    let m = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = logits.iter().map(|&l| (l - m).exp()).collect();
    let sum: f64 = e.iter().sum();
    e.iter().map(|v| v / sum).collect()
}

fn mask(kind: MaskKind, s: f64) -> f64 {
    match (kind, s >= 0.0) {
        (_, false) => 0.0,
        (MaskKind::Binary, true) => 1.0,
        (MaskKind::Continuous, true) => s,
    }
}

/// Σ_ℓ Σ G ⊙ W ⊙ S~ with S~ = Σ_g b_g · mean_{j∈g} S_j + b_k · S_k, b = softmax(logits), in f64.
fn surrogate(
    weights: &[Vec<f64>],
    slots: &[Vec<Vec<f64>>],
    groups: &[Vec<usize>],
    logits: &[Vec<f64>],
    g: &[Vec<f64>],
) -> f64 {
    let mut total = 0.0;
    for layer in 0..weights.len() {
        let k = slots[layer].len() - 1;
        let b = softmax(&logits[layer]);
        for i in 0..weights[layer].len() {
            let mut s = b[groups.len()] * slots[layer][k][i];
            for (group, b_g) in groups.iter().zip(&b) {
                let mean = group.iter().map(|&j| slots[layer][j][i]).sum::<f64>();
                s += b_g * mean / group.len() as f64;
            }
            total += g[layer][i] * weights[layer][i] * s;
        }
    }
    total
}

/// The cluster a direct computation assigns `slot` to: the nearest average mask in L2.
fn nearest(bank: &MaskBank, templates: &[Vec<usize>], slot: usize) -> usize {
    let kind = bank.config().kind;
    let distance = |members: &[usize]| -> f64 {
        (0..bank.n_layers())
            .map(|l| {
                let own = f64s(bank.scores(l, slot).unwrap());
                let mut sum = 0.0;
                for (i, &s) in own.iter().enumerate() {
                    let mean = members
                        .iter()
                        .map(|&j| f64::from(bank.scores(l, j).unwrap().as_slice().unwrap()[i]))
                        .sum::<f64>()
                        / members.len() as f64;
                    sum += (mask(kind, s) - mask(kind, mean)).powi(2);
                }
                sum
            })
            .sum()
    };
    let d: Vec<f64> = templates.iter().map(|t| distance(t)).collect();
    (0..d.len()).min_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap()
}

#[test]
fn clusters_form_by_mask_distance_and_gradients_match_finite_differences() {
    for kind in [MaskKind::Binary, MaskKind::Continuous] {
        let mut bank = templates_bank(MaskMethod::Lc, kind, 51, 2);
        let mut r = rng(52);
        let mut want: Vec<Vec<usize>> = Vec::new();
        for task in 0..5 {
            train_visit(&mut bank, task, 3, &mut r);
            // The first two tasks start the clusters, the others join the nearest.
            match want.len() < 2 {
                true => want.push(vec![task]),
                false => {
                    let t = nearest(&bank, &want, task);
                    want[t].push(task);
                }
            }
            assert_eq!(bank.templates(), &want[..], "{kind:?} after task {task}");
        }
        let k = 5;
        bank.start_task(k).unwrap();
        let groups = bank.slot_groups(k);
        assert_eq!(groups, want);
        let offset = k * (k + 1) / 2;
        let used: Vec<usize> = groups.iter().map(|g| g[0]).chain([k]).collect();
        for (key, p) in bank.params_mut() {
            if let ParamKey::Beta { .. } = key {
                for &j in &used {
                    p[offset + j] = rand::Rng::random_range(&mut r, -1.0f32..1.0);
                }
            }
        }
        let g_eff = random_grads(&bank, &mut r);
        let grads = bank.backward(k, &g_eff).unwrap();
        let n_layers = bank.n_layers();
        let weights: Vec<Vec<f64>> = (0..n_layers)
            .map(|l| f64s(bank.backbone(l).unwrap()))
            .collect();
        let slots: Vec<Vec<Vec<f64>>> = (0..n_layers)
            .map(|l| (0..=k).map(|j| f64s(bank.scores(l, j).unwrap())).collect())
            .collect();
        let logits: Vec<Vec<f64>> = (0..n_layers)
            .map(|l| {
                let row = bank.beta_row(l, k).unwrap();
                used.iter().map(|&j| f64::from(row[j])).collect()
            })
            .collect();
        let g64: Vec<Vec<f64>> = g_eff.iter().map(f64s).collect();
        let h = 1e-6;
        for layer in 0..n_layers {
            let grad_beta = grads.get(ParamKey::Beta { layer }).unwrap();
            for j in 0..=k {
                let at = offset + j;
                let Some(which) = used.iter().position(|&u| u == j) else {
                    assert_eq!(
                        grad_beta[at], 0.0,
                        "{kind:?} layer {layer}: unused β[{k}, {j}]"
                    );
                    continue;
                };
                let shift = |d: f64| {
                    let mut l = logits.clone();
                    l[layer][which] += d;
                    l
                };
                let fd = (surrogate(&weights, &slots, &groups, &shift(h), &g64)
                    - surrogate(&weights, &slots, &groups, &shift(-h), &g64))
                    / (2.0 * h);
                let analytic = f64::from(grad_beta[at]);
                assert!(
                    (fd - analytic).abs() < 2e-4 * (1.0 + analytic.abs()),
                    "{kind:?} dβ layer {layer} [{k}, {j}]: fd {fd} vs {analytic}"
                );
            }
            // Straight through to the own scores, scaled by b_k; nothing for earlier slots.
            let b_k = softmax(&logits[layer])[groups.len()];
            let grad_s = grads.get(ParamKey::Scores { layer, slot: k }).unwrap();
            for i in 0..weights[layer].len() {
                let want = b_k * g64[layer][i] * weights[layer][i];
                assert!((f64::from(grad_s[i]) - want).abs() < 1e-5 * (1.0 + want.abs()));
            }
        }
        // Each earlier slot weighs its cluster's coefficient over the cluster's size.
        let w = bank.slot_weights(0, k).unwrap();
        let b = softmax(&logits[0]);
        for (g, b_g) in groups.iter().zip(&b) {
            for &j in g {
                assert!((f64::from(w[j]) - b_g / g.len() as f64).abs() < 1e-6);
            }
        }
        assert!((f64::from(w[k]) - b[groups.len()]).abs() < 1e-6);
    }
}

#[test]
fn as_many_templates_as_tasks_is_lc_and_blc_bit_for_bit() {
    for method in [MaskMethod::Lc, MaskMethod::Blc] {
        let mut paper = bank(method, MaskKind::Binary, 61);
        let mut tpl = templates_bank(method, MaskKind::Binary, 61, 8);
        let (mut r1, mut r2) = (rng(62), rng(62));
        for task in 0..5 {
            train_visit(&mut paper, task, 3, &mut r1);
            train_visit(&mut tpl, task, 3, &mut r2);
        }
        assert_eq!(
            tpl.templates(),
            &[vec![0], vec![1], vec![2], vec![3], vec![4]]
        );
        for slot in 0..5 {
            assert_eq!(
                bits(&paper.compute_effective_weights(slot).unwrap()),
                bits(&tpl.compute_effective_weights(slot).unwrap()),
                "{method:?} slot {slot}"
            );
        }
        paper.start_task(5).unwrap();
        tpl.start_task(5).unwrap();
        for layer in 0..paper.n_layers() {
            assert_eq!(
                paper.beta_row(layer, 5).unwrap(),
                tpl.beta_row(layer, 5).unwrap()
            );
        }
    }
}

#[test]
fn one_template_is_the_running_average() {
    for method in [MaskMethod::Lc, MaskMethod::Blc] {
        let mut config = config(method, MaskKind::Continuous, 71);
        config.combine = Combine::RunningAverage;
        let mut ravg = MaskBank::new(config, &small_shapes()).unwrap();
        let mut tpl = templates_bank(method, MaskKind::Continuous, 71, 1);
        let (mut r1, mut r2) = (rng(72), rng(72));
        for task in 0..4 {
            train_visit(&mut ravg, task, 3, &mut r1);
            train_visit(&mut tpl, task, 3, &mut r2);
        }
        assert_eq!(tpl.templates(), &[vec![0, 1, 2, 3]]);
        // Equal up to rounding: the β rows start at different but uniform logits.
        for slot in 0..4 {
            let (a, b) = (
                ravg.compute_effective_weights(slot).unwrap(),
                tpl.compute_effective_weights(slot).unwrap(),
            );
            for (x, y) in a.iter().zip(&b) {
                for (&x, &y) in x.iter().zip(y) {
                    assert!(
                        (x - y).abs() <= 1e-5 * (1.0 + x.abs()),
                        "{method:?}: {x} vs {y}"
                    );
                }
            }
        }
    }
}

#[test]
fn blc_splits_half_over_the_clusters_and_a_snapshot_keeps_them() {
    let mut bank = templates_bank(MaskMethod::Blc, MaskKind::Binary, 81, 2);
    let mut r = rng(82);
    for task in 0..4 {
        train_visit(&mut bank, task, 2, &mut r);
    }
    let clusters = bank.templates().to_vec();
    assert_eq!(clusters.len(), 2);
    bank.start_task(4).unwrap();
    let w = bank.slot_weights(1, 4).unwrap();
    for g in &clusters {
        for &j in g {
            assert!(
                (w[j] - 0.25 / g.len() as f32).abs() < 1e-6,
                "{w:?} {clusters:?}"
            );
        }
    }
    assert!((w[4] - 0.5).abs() < 1e-6);

    let bytes = nn::snapshot::to_bytes(&bank, &Default::default(), &Default::default()).unwrap();
    let back = nn::snapshot::from_bytes(&bytes).unwrap().bank;
    assert_eq!(back, bank);
    assert_eq!(back.config().combine, Combine::Templates { max: 2 });
    assert_eq!(
        bits(&back.compute_effective_weights(4).unwrap()),
        bits(&bank.compute_effective_weights(4).unwrap())
    );
}

#[test]
fn zero_templates_are_refused() {
    let mut config = config(MaskMethod::Lc, MaskKind::Binary, 91);
    config.combine = Combine::Templates { max: 0 };
    assert_eq!(
        MaskBank::new(config, &small_shapes()).unwrap_err(),
        MaskBankError::NoTemplates
    );
}
