//! Golden test: Progress & Compress for IMPALA against the original (CORA
//! `ProgressAndCompressMonobeast` and `ProgressAndCompressNet` of dlpbc/mask-lrl-procgen),
//! every `pnc_*.json` (format: `vectors/README.md`). On the original's parameters (a formula
//! both sides compute for all 44 tensors), replay entries, batch and draws, with our
//! two-column network, replay rings and losses:
//! - the active column's and the knowledge base's outputs (logits and values), and the
//!   evaluated action (the KB's argmax, through the evaluation snapshot);
//! - the progress loss (IMPALA on the AC) and its gradients on the AC and the adaptors, none
//!   on the KB;
//! - the compress phase: the KL distillation and its KB gradients (none on the KB's baseline
//!   head), the KB's Fisher with "full" normalisation, the penalty at other KB parameters and
//!   the whole compress loss with its gradient;
//! - what a boundary re-initialises: the AC's 12 tensors, not the KB's nor the adaptors'.
//!
//! Values within 1e-4 relative (+1e-5 of the tensor's largest sampled value), as the other
//! CORA tests: the conv net's gradients sum in another order.

mod cora;

use ndarray::{ArrayD, ArrayView2};
use rand::SeedableRng;
use serde_json::Value;

use cora::{CoraEntry, FRAME, base64, check, formula_params, network};
use learner::config::{FisherNorm, ImpalaRunConfig, PncConfig};
use learner::ewc::Consolidated;
use learner::impala::{ImpalaConfig, impala_backward};
use learner::lifelong::step_config;
use learner::online_ewc::{fisher, merge_online, normalise, penalty};
use learner::pnc::{Column, PncTrainer, distil};
use learner::replay::Rings;
use learner::trainer::TrainablePolicy;
use nn::arch::Network;
use transport::Unroll;

const REL: f64 = 1e-4;

fn close(what: &str, got: f64, want: &Value) {
    let want = want.as_f64().unwrap();
    assert!(
        (got - want).abs() <= REL * want.abs() + 1e-6,
        "{what}: ours {got}, original {want}"
    );
}

fn picks(v: &Value) -> Vec<(usize, usize)> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p[0].as_u64().unwrap() as usize,
                p[1].as_u64().unwrap() as usize,
            )
        })
        .collect()
}

/// Every tensor of `names` (the 44, in order) against `dict`; those in `none` must have
/// zero gradients here (`None` in torch).
fn check_grads(what: &str, ours: &[ArrayD<f32>], names: &[String], case: &Value) {
    let none: Vec<&str> = case["grad_none"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap())
        .collect();
    for (t, name) in ours.iter().zip(names) {
        if none.contains(&name.as_str()) {
            assert!(
                t.iter().all(|&g| g == 0.0),
                "{what} {name}: the original has no gradient, ours is not zero"
            );
        } else {
            check(
                &format!("{what} {name}"),
                t,
                &case["grad"][name.as_str()],
                REL,
            );
        }
    }
}

/// All 44 gradients of the trainer, in CORA's order.
fn all_grads(trainer: &PncTrainer) -> Vec<ArrayD<f32>> {
    let net = trainer.net();
    let mut g = net.knowledge_base().grads().to_vec();
    g.extend_from_slice(net.active_column().grads());
    g.extend_from_slice(net.adaptor_grads());
    g
}

/// A trainer at the formula's parameters: the KB at `kb_seed`, the rest at `seed`.
fn trainer(shapes: &[Vec<usize>], fan_in: &[usize], seed: u64, kb_seed: u64) -> PncTrainer {
    let mut t = PncTrainer::new(&ImpalaRunConfig::default(), &PncConfig::default(), 0).unwrap();
    let mut params = formula_params(shapes, fan_in, seed);
    params[..12].clone_from_slice(&formula_params(&shapes[..12], &fan_in[..12], kb_seed));
    t.net_mut().set_params(&params).unwrap();
    t
}

fn zero_grads(t: &mut PncTrainer) {
    let net = t.net_mut();
    for g in net.knowledge_base_mut().grads_mut() {
        g.fill(0.0);
    }
    for g in net.active_column_mut().grads_mut() {
        g.fill(0.0);
    }
    for g in net.adaptor_grads_mut() {
        g.fill(0.0);
    }
}

#[test]
fn progress_and_compress_matches_the_original() {
    for path in testkit::family_files("pnc_") {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let what = path.display().to_string();
        let hp = &v["hyperparameters"];
        assert_eq!(hp["normalize_fisher_method"], "full", "{what}");
        let (t_len, actors, entries, b) = (
            hp["unroll_length"].as_u64().unwrap() as usize,
            hp["num_actors"].as_u64().unwrap() as usize,
            hp["entries_per_buffer"].as_u64().unwrap() as usize,
            hp["batch_size"].as_u64().unwrap() as usize,
        );
        let (lambda, kl_scale) = (
            hp["ewc_lambda"].as_f64().unwrap() as f32,
            hp["kl_div_scale"].as_f64().unwrap() as f32,
        );
        let defaults = PncConfig::default();
        assert_eq!(defaults.lambda, lambda, "{what}: λ default");
        assert_eq!(
            defaults.progress_steps,
            hp["num_train_steps_of_progress"].as_u64().unwrap(),
            "{what}: progress default"
        );
        let (names, shapes, fan_in) = network(&v);
        assert_eq!(names.len(), 44);
        let kb_names = &names[..12];
        let obs_len = FRAME + 2;
        let step = ImpalaConfig {
            discount: hp["discounting"].as_f64().unwrap() as f32,
            baseline_cost: hp["baseline_cost"].as_f64().unwrap() as f32,
            entropy_cost: hp["entropy_cost"].as_f64().unwrap() as f32,
            ..step_config(&ImpalaRunConfig::default())
        };

        // The replay (ring r entry i = actor r entry i) and the learner batch.
        let replay = &v["replay"];
        let frames = base64(replay["frames_b64"].as_str().unwrap());
        let mut rings = Rings::new(
            (t_len * actors * entries) as u64,
            t_len,
            actors,
            obs_len,
            FRAME,
        )
        .unwrap();
        for e in 0..entries {
            for a in 0..actors {
                let at = |i: usize| (((a * entries + e) * (t_len + 1)) + i) * FRAME;
                let frames = (0..=t_len).map(|i| &frames[at(i)..at(i) + FRAME]).collect();
                let entry = CoraEntry::from_json(frames, |name| {
                    replay[name][a][e].as_array().unwrap().clone()
                });
                rings.push(&entry.unroll()).unwrap();
            }
        }
        let nb = &v["batch"];
        let bytes = base64(nb["frames_b64"].as_str().unwrap());
        let columns: Vec<Unroll> = (0..b)
            .map(|col| {
                let frames = (0..=t_len)
                    .map(|t| &bytes[(t * b + col) * FRAME..(t * b + col + 1) * FRAME])
                    .collect();
                CoraEntry::from_json(frames, |name| {
                    nb[name]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|row| row[col].clone())
                        .collect()
                })
                .unroll()
            })
            .collect();
        let batch = Unroll::concat_envs(&columns).unwrap();
        let rows = (t_len + 1) * b;
        let obs = ArrayView2::from_shape((rows, obs_len), &batch.obs).unwrap();

        // Forward: the AC, the KB on its way, and the evaluated action.
        let mut t = trainer(&shapes, &fan_in, 1, 1);
        let (logits, values) = t.forward_train(0, obs).unwrap();
        let f = &v["forward"];
        let flat = |x: &Value| -> ArrayD<f32> {
            let vals: Vec<f32> = x
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|r| r.as_array().unwrap().iter())
                .flat_map(|x| match x.as_array() {
                    Some(a) => a.iter().map(|y| y.as_f64().unwrap() as f32).collect(),
                    None => vec![x.as_f64().unwrap() as f32],
                })
                .collect();
            ArrayD::from_shape_vec(vec![vals.len()], vals).unwrap()
        };
        let near = |what: &str, ours: &[f32], want: &ArrayD<f32>| {
            assert_eq!(ours.len(), want.len(), "{what}");
            for (i, (&o, &w)) in ours.iter().zip(want.iter()).enumerate() {
                assert!(
                    (o - w).abs() <= 1e-5 + 1e-4 * w.abs(),
                    "{what}[{i}]: {o} vs {w}"
                );
            }
        };
        near(
            "AC logits",
            logits.as_slice().unwrap(),
            &flat(&f["active_column"]["policy_logits"]),
        );
        near(
            "AC values",
            values.as_slice().unwrap(),
            &flat(&f["active_column"]["baseline"]),
        );
        let (kb_logits, kb_values) = t.net().knowledge_base_outputs();
        near(
            "KB logits",
            kb_logits.as_slice().unwrap(),
            &flat(&f["knowledge_base"]["policy_logits"]),
        );
        near(
            "KB values",
            kb_values.as_slice().unwrap(),
            &flat(&f["knowledge_base"]["baseline"]),
        );
        let eval = t
            .eval_snapshot(6, &[0])
            .unwrap()
            .expect("P&C evaluates its KB");
        let (eval_logits, _) = eval.infer(0, obs).unwrap();
        let actions: Vec<usize> = eval_logits
            .rows()
            .into_iter()
            .map(|r| (0..r.len()).fold(0, |best, k| if r[k] > r[best] { k } else { best }))
            .collect();
        let want: Vec<usize> = flat(&f["eval_action"])
            .iter()
            .map(|&a| a as usize)
            .collect();
        assert_eq!(actions, want, "{what}: eval actions");

        // Progress: the IMPALA loss on the AC.
        let p = &v["progress"];
        let mut t = trainer(&shapes, &fan_in, 1, 1);
        t.select(Column::Active);
        let (loss, _) = impala_backward(&mut t, &batch, &step).unwrap();
        close(
            "progress pg_loss",
            f64::from(loss.pg),
            &p["losses"]["pg_loss"],
        );
        close(
            "progress baseline_loss",
            f64::from(loss.baseline),
            &p["losses"]["baseline_loss"],
        );
        close(
            "progress entropy_loss",
            f64::from(loss.entropy),
            &p["losses"]["entropy_loss"],
        );
        close(
            "progress total_loss",
            f64::from(loss.total),
            &p["losses"]["total_loss"],
        );
        check_grads("progress grad", &all_grads(&t), &names, p);

        // Compress on the first task: the KL alone.
        let c = &v["compress"];
        let kl_case = &c["kl"];
        let mut t = trainer(&shapes, &fan_in, 1, 1);
        let replayed = rings.batch(&picks(&kl_case["sample"])).unwrap();
        let kl = distil(&mut t, &replayed, kl_scale).unwrap();
        close(
            "compress kl_div_loss",
            f64::from(kl),
            &kl_case["losses"]["kl_div_loss"],
        );
        check_grads("compress kl grad", &all_grads(&t), &names, kl_case);

        // The boundary's consolidation of the KB, then its KL.
        let bd = &c["boundary"];
        let mut t = trainer(&shapes, &fan_in, 1, 1);
        t.select(Column::KnowledgeBase);
        let samples: Vec<Vec<(usize, usize)>> = bd["fisher_samples"]
            .as_array()
            .unwrap()
            .iter()
            .map(picks)
            .collect();
        let (raw, losses) = fisher(&mut t, &rings, &samples, &step).unwrap();
        for (i, (ours, want)) in losses
            .iter()
            .zip(bd["fisher_losses"].as_array().unwrap())
            .enumerate()
        {
            close(
                &format!("fisher sample {i} pg"),
                f64::from(ours.pg),
                &want["pg_loss"],
            );
            close(
                &format!("fisher sample {i} baseline"),
                f64::from(ours.baseline),
                &want["baseline_loss"],
            );
        }
        cora::check_dict("fisher_raw", &raw, &bd["fisher_raw"], kb_names, REL);
        let mut merged = merge_online(None, raw, PncConfig::default().gamma);
        cora::check_dict(
            "fisher_merged",
            &merged,
            &bd["fisher_merged"],
            kb_names,
            REL,
        );
        normalise(&mut merged, FisherNorm::Full, 0).unwrap();
        cora::check_dict("fisher", &merged, &bd["fisher"], kb_names, REL);
        let anchor = t.net().knowledge_base().params().to_vec();
        zero_grads(&mut t);
        let replayed = rings.batch(&picks(&bd["kl_sample"])).unwrap();
        let kl = distil(&mut t, &replayed, kl_scale).unwrap();
        close(
            "boundary kl_div_loss",
            f64::from(kl),
            &bd["losses"]["kl_div_loss"],
        );
        check_grads("boundary grad", &all_grads(&t), &names, bd);
        let consolidated = Consolidated {
            fisher: merged,
            anchor,
        };

        // The penalty at KB parameters of another seed, and the whole compress loss there.
        let pen = &c["penalty"];
        let kb_seed = pen["kb_params_seed"].as_u64().unwrap();
        let mut t = trainer(&shapes, &fan_in, 1, kb_seed);
        let (params, grads) = t.net_mut().knowledge_base_mut().params_with_grads_mut();
        let value = penalty(&consolidated, params, grads, lambda).unwrap();
        close("penalty", value, &pen["value"]);
        check_grads("penalty grad", &all_grads(&t), &names, pen);

        let total = &c["total"];
        let mut t = trainer(&shapes, &fan_in, 1, kb_seed);
        let replayed = rings.batch(&picks(&total["kl_sample"])).unwrap();
        let kl = distil(&mut t, &replayed, kl_scale).unwrap();
        let (params, grads) = t.net_mut().knowledge_base_mut().params_with_grads_mut();
        let ewc = penalty(&consolidated, params, grads, lambda).unwrap() as f32;
        close(
            "total kl_div_loss",
            f64::from(kl),
            &total["losses"]["kl_div_loss"],
        );
        close(
            "total ewc_loss",
            f64::from(ewc),
            &total["losses"]["ewc_loss"],
        );
        close(
            "total_loss",
            f64::from(ewc + kl_scale * kl),
            &total["losses"]["total_loss"],
        );
        check_grads("total grad", &all_grads(&t), &names, total);

        // A boundary re-initialises exactly the AC's 12 tensors.
        let mut t = trainer(&shapes, &fan_in, 1, 1);
        let before = t.net().params();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        t.reset_active_column(&mut rng, false).unwrap();
        let after = t.net().params();
        let changed: Vec<&str> = names
            .iter()
            .zip(before.iter().zip(&after))
            .filter(|(_, (b, a))| b != a)
            .map(|(n, _)| n.as_str())
            .collect();
        let want: Vec<&str> = v["reset"]["reinitialised"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_str().unwrap())
            .collect();
        assert_eq!(changed, want, "{what}: re-initialised tensors");
    }
}
