//! Golden test: online EWC for IMPALA against the original (CORA `EWCMonobeast` of
//! dlpbc/mask-lrl-procgen), every `online_ewc_*.json` (format: `vectors/README.md`). On the
//! original's parameters (a formula both sides compute), replay entries and draws, with our
//! ProcGen network, replay rings and V-trace losses:
//! - each Fisher sample's policy-gradient and baseline losses, within 1e-4 relative;
//! - F_new = (1/S)Σg² at two boundaries, the online merge γ·F + F_new and the "row"
//!   normalisation along CORA's dimension 0, at the recorded indices and in sum and sum of
//!   squares, within 1e-4 relative (+1e-5 of the tensor's largest sampled value): the
//!   gradients of a conv net sum in another order, and squaring doubles the error;
//! - the penalty λ·½·ΣF⊙(θ−θ*)² and its gradient λ·F⊙(θ−θ*), within the same bounds.

mod cora;

use ndarray::ArrayD;
use serde_json::Value;

use cora::{CoraEntry, FRAME, base64, check_dict, formula_params, network, trainer};
use learner::config::{FisherNorm, ImpalaRunConfig};
use learner::ewc::Consolidated;
use learner::impala::ImpalaConfig;
use learner::lifelong::step_config;
use learner::online_ewc::{fisher, merge_online, normalise, penalty};
use learner::replay::Rings;

const N_ACTIONS: usize = 15;
/// Relative tolerance (see the module documentation).
const REL: f64 = 1e-4;

#[test]
fn online_ewc_matches_the_original() {
    for path in testkit::family_files("online_ewc_") {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let what = path.display();
        let hp = &v["hyperparameters"];
        assert_eq!(hp["normalize_fisher_method"], "row", "{what}");
        let (lambda, gamma) = (
            hp["ewc_lambda"].as_f64().unwrap() as f32,
            hp["online_gamma"].as_f64().unwrap() as f32,
        );
        let row_dim = hp["row_dim_used"].as_u64().unwrap() as usize;
        let (t_len, actors, entries) = (
            hp["unroll_length"].as_u64().unwrap() as usize,
            hp["num_actors"].as_u64().unwrap() as usize,
            hp["entries_per_buffer"].as_u64().unwrap() as usize,
        );
        assert_eq!(hp["num_actions"].as_u64().unwrap() as usize, N_ACTIONS);
        let (names, shapes, fan_in) = network(&v);

        // CORA's rings, ring r entry i = actor r entry i: columns go to the rings in turn.
        let replay = &v["replay"];
        let frames = base64(replay["frames_b64"].as_str().unwrap());
        let obs_len = 3 * 64 * 64 + 2;
        let frames_held = (t_len * actors * entries) as u64;
        let mut rings = Rings::new(frames_held, t_len, actors, obs_len, obs_len - 2).unwrap();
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
        assert_eq!(rings.unpacked, 0, "{what}: frames are bytes");
        let step: ImpalaConfig = ImpalaConfig {
            discount: hp["discounting"].as_f64().unwrap() as f32,
            baseline_cost: hp["baseline_cost"].as_f64().unwrap() as f32,
            entropy_cost: hp["entropy_cost"].as_f64().unwrap() as f32,
            ..step_config(&ImpalaRunConfig::default())
        };

        let mut stored: Option<Vec<ArrayD<f32>>> = None;
        let mut anchor = Vec::new();
        for b in v["boundaries"].as_array().unwrap() {
            let seed = b["params_seed"].as_u64().unwrap();
            let params = formula_params(&shapes, &fan_in, seed);
            let mut net = trainer(&params);
            let samples: Vec<Vec<(usize, usize)>> = b["samples"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| {
                    s.as_array()
                        .unwrap()
                        .iter()
                        .map(|p| {
                            (
                                p[0].as_u64().unwrap() as usize,
                                p[1].as_u64().unwrap() as usize,
                            )
                        })
                        .collect()
                })
                .collect();
            let (raw, losses) = fisher(&mut net, &rings, &samples, &step).unwrap();
            for (i, (ours, want)) in losses
                .iter()
                .zip(b["losses"].as_array().unwrap())
                .enumerate()
            {
                for (name, got) in [("pg_loss", ours.pg), ("baseline_loss", ours.baseline)] {
                    let want = want[name].as_f64().unwrap();
                    assert!(
                        (f64::from(got) - want).abs() <= 1e-4 * want.abs() + 1e-5,
                        "{what}: seed {seed} sample {i} {name}: ours {got}, original {want}"
                    );
                }
            }
            check_dict(
                &format!("seed {seed} fisher_raw"),
                &raw,
                &b["fisher_raw"],
                &names,
                REL,
            );
            let mut merged = merge_online(stored.as_deref(), raw, gamma);
            check_dict(
                &format!("seed {seed} fisher_merged"),
                &merged,
                &b["fisher_merged"],
                &names,
                REL,
            );
            normalise(&mut merged, FisherNorm::Row, row_dim).unwrap();
            check_dict(
                &format!("seed {seed} fisher"),
                &merged,
                &b["fisher"],
                &names,
                REL,
            );
            stored = Some(merged);
            anchor = params;
        }

        let p = &v["penalty"];
        let params = formula_params(&shapes, &fan_in, p["params_seed"].as_u64().unwrap());
        let c = Consolidated {
            fisher: stored.expect("two boundaries"),
            anchor,
        };
        let mut grads: Vec<ArrayD<f32>> =
            params.iter().map(|p| ArrayD::zeros(p.raw_dim())).collect();
        let value = penalty(&c, &params, &mut grads, lambda).unwrap();
        let want = p["value"].as_f64().unwrap();
        assert!(
            (value - want).abs() <= REL * want.abs(),
            "{what}: penalty ours {value}, original {want}"
        );
        check_dict("penalty grad", &grads, &p["grad"], &names, REL);
    }
}
