//! Golden test: EWC for PPO against the original (dlpbc/mask-lrl `ewc`, `LLAgentEWC`), every
//! `ewc_fisher_*.json` (format: `vectors/README.md`). On the original's own parameters,
//! stored rollouts and minibatch permutations:
//! - the Fisher pass (full PPO loss per minibatch at θ_end, Σ g²/|mb|) replayed with our
//!   network and losses, within 1e-4 relative (+1e-6 of the tensor's largest): the matrix
//!   products sum in another order; the heads a multi-head pass never touches exactly 0;
//! - the merge α·F_old + (1−α)·F_new, bit for bit;
//! - θ* = θ at consolidation, bit for bit;
//! - the penalty λ·ΣF⊙(θ−θ*)² within 1e-9 of the f64 reference, and its gradient
//!   (2λF)⊙(θ−θ*) bit for bit.

use ndarray::{Array1, Array2, ArrayD, IxDyn};
use rand::SeedableRng;
use serde_json::Value;

use learner::ewc::{Consolidated, accumulate_fisher, merge};
use learner::gae::{MASK_LRL_ADVANTAGE_STD_EPS, normalize_advantages};
use learner::losses::{PpoCoefficients, ppo_categorical};
use nn::arch::{MlpActorCritic, MlpConfig, Network};

fn tensor(v: &Value) -> ArrayD<f32> {
    let shape: Vec<usize> = v["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    let values: Vec<f32> = v["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    ArrayD::from_shape_vec(IxDyn(&shape), values).unwrap()
}

/// A parameter dict in `names` order.
fn params(dict: &Value, names: &[String]) -> Vec<ArrayD<f32>> {
    names.iter().map(|n| tensor(&dict[n.as_str()])).collect()
}

/// The original's names of our network's parameters, in our order (body, then per head the
/// actor and the critic).
fn our_names(net: &MlpActorCritic, n_heads: usize, multi_head: bool) -> Vec<String> {
    let mut names: Vec<String> = (0..3)
        .flat_map(|i| ["weight", "bias"].map(|p| format!("network.phi_body.layers.{i}.{p}")))
        .collect();
    for k in 0..n_heads {
        for layer in ["action", "critic"] {
            for p in ["weight", "bias"] {
                names.push(if multi_head {
                    format!("network.fc_{layer}_head_{k}.{p}")
                } else {
                    format!("network.fc_{layer}.{p}")
                });
            }
        }
    }
    assert_eq!(names.len(), net.params().len());
    names
}

fn bits(a: &[ArrayD<f32>]) -> Vec<Vec<u32>> {
    a.iter()
        .map(|t| t.iter().map(|x| x.to_bits()).collect())
        .collect()
}

#[test]
fn ewc_matches_mask_lrl_ewc() {
    let files = testkit::family_files("ewc_fisher_");
    for path in &files {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let name = path.display();
        check_exact_terms(&v, &name.to_string());
        check_fisher_pass(&v, &name.to_string());
    }
}

/// Merge, anchor, penalty and its gradient over every parameter of the file.
fn check_exact_terms(v: &Value, name: &str) {
    let order: Vec<String> = v["network"]["param_order"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap().to_owned())
        .collect();
    let hp = &v["hyperparameters"];
    let (alpha, lambda) = (
        hp["cl_alpha"].as_f64().unwrap() as f32,
        hp["cl_loss_coeff_lambda"].as_f64().unwrap() as f32,
    );
    let out = &v["outputs"];
    let merged = merge(
        &params(&v["inputs"]["prev_fisher"], &order),
        &params(&out["fisher_new"], &order),
        alpha,
    )
    .unwrap();
    assert_eq!(
        bits(&merged),
        bits(&params(&out["fisher_merged"], &order)),
        "{name}: merge"
    );
    let theta = params(&v["fisher_pass"]["theta"], &order);
    let mut c = Consolidated {
        fisher: params(&v["inputs"]["prev_fisher"], &order),
        anchor: params(&v["inputs"]["prev_theta_star"], &order),
    };
    c.consolidate(&params(&out["fisher_new"], &order), &theta, alpha)
        .unwrap();
    assert_eq!(
        bits(&c.anchor),
        bits(&params(&out["theta_star"], &order)),
        "{name}: θ*"
    );
    assert_eq!(bits(&c.fisher), bits(&merged), "{name}: consolidate");
    let perturbed = params(&out["penalty"]["theta_perturbed"], &order);
    let value = c.penalty(&perturbed, lambda).unwrap();
    let reference = v["self_checks"]["penalty_value_f64_reference"]
        .as_f64()
        .unwrap();
    assert!(
        ((value - reference) / reference).abs() < 1e-9,
        "{name}: penalty {value} vs {reference}"
    );
    let torch = out["penalty"]["value"].as_f64().unwrap();
    assert!(
        ((value - torch) / torch).abs() < 1e-6,
        "{name}: {value} vs torch {torch}"
    );
    let mut grad: Vec<ArrayD<f32>> = perturbed
        .iter()
        .map(|p| ArrayD::zeros(p.raw_dim()))
        .collect();
    c.add_penalty_grad(&perturbed, &mut grad, lambda).unwrap();
    assert_eq!(
        bits(&grad),
        bits(&params(&out["penalty"]["grad"], &order)),
        "{name}: ∇penalty"
    );
}

/// F_new replayed from the stored rollouts with our network and PPO loss.
fn check_fisher_pass(v: &Value, name: &str) {
    let net_spec = &v["network"];
    let n_heads_file = net_spec["num_heads"].as_u64().unwrap() as usize;
    let multi_head = n_heads_file > 0;
    let n_heads = n_heads_file.max(1);
    let hidden: Vec<usize> = net_spec["hidden_units"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h.as_u64().unwrap() as usize)
        .collect();
    let input_dim = net_spec["input_dim"].as_u64().unwrap() as usize;
    let config = MlpConfig {
        input_dim,
        hidden,
        n_actions: net_spec["action_dim"].as_u64().unwrap() as usize,
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let mut net = MlpActorCritic::plain(config, n_heads, &mut rng).unwrap();
    let names = our_names(&net, n_heads, multi_head);
    let theta = params(&v["fisher_pass"]["theta"], &names);
    for (p, t) in net.params_mut().iter_mut().zip(&theta) {
        assert_eq!(p.shape(), t.shape(), "{name}: parameter shapes");
        p.assign(t);
    }
    let task = &v["task"];
    if multi_head {
        net.select_head(task["head_index"].as_u64().unwrap() as usize)
            .unwrap();
    }
    let label: Vec<f32> = task["task_label"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    let hp = &v["hyperparameters"];
    let coef = PpoCoefficients {
        ratio_clip: hp["ppo_ratio_clip"].as_f64().unwrap() as f32,
        entropy_weight: hp["entropy_weight"].as_f64().unwrap() as f32,
    };
    let mut fisher: Vec<ArrayD<f32>> = theta.iter().map(|p| ArrayD::zeros(p.raw_dim())).collect();
    for r in v["fisher_pass"]["stored_rollouts"].as_array().unwrap() {
        let states = tensor(&r["states_normalised"]);
        let rows = states.shape()[0];
        let obs_dim = states.shape()[1];
        let column = |key: &str| -> Vec<f32> { tensor(&r[key]).iter().copied().collect() };
        let (old_logp, returns) = (column("log_probs_old"), column("returns"));
        let mut adv = Array2::from_shape_vec((rows, 1), column("advantages_raw")).unwrap();
        normalize_advantages(&mut adv, MASK_LRL_ADVANTAGE_STD_EPS as f32).unwrap();
        let actions: Vec<usize> = r["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_u64().unwrap() as usize)
            .collect();
        for mb in r["minibatches"].as_array().unwrap() {
            let idx: Vec<usize> = mb
                .as_array()
                .unwrap()
                .iter()
                .map(|i| i.as_u64().unwrap() as usize)
                .collect();
            let mut x = Array2::<f32>::zeros((idx.len(), input_dim));
            for (row, &i) in idx.iter().enumerate() {
                for j in 0..obs_dim {
                    x[[row, j]] = states[[i, j]];
                }
                for (j, &l) in label.iter().enumerate() {
                    x[[row, obs_dim + j]] = l;
                }
            }
            let pick = |src: &[f32]| Array1::from_iter(idx.iter().map(|&i| src[i]));
            let picked_adv: Vec<f32> = idx.iter().map(|&i| adv[[i, 0]]).collect();
            let out = net.forward(&[], x.view()).unwrap();
            let (logits, values) = (out.logits.to_owned(), out.value.to_owned());
            let mb_actions: Vec<usize> = idx.iter().map(|&i| actions[i]).collect();
            let (_, grads) = ppo_categorical(
                logits.view(),
                values.view(),
                &mb_actions,
                pick(&old_logp).view(),
                Array1::from(picked_adv).view(),
                pick(&returns).view(),
                coef,
            );
            let g = net
                .backward(&[], grads.d_logits.view(), grads.d_values.view())
                .unwrap()
                .to_vec();
            accumulate_fisher(&mut fisher, &g, idx.len()).unwrap();
        }
    }
    let want = params(&v["outputs"]["fisher_new"], &names);
    for ((ours, theirs), n) in fisher.iter().zip(&want).zip(&names) {
        let scale = theirs.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        for (a, b) in ours.iter().zip(theirs) {
            if *b == 0.0 && scale == 0.0 {
                assert_eq!(*a, 0.0, "{name}: {n} must be exactly 0");
                continue;
            }
            assert!(
                (a - b).abs() <= 1e-4 * b.abs() + 1e-6 * scale,
                "{name}: F_new {n}: {a} vs {b} (scale {scale})"
            );
        }
    }
}
