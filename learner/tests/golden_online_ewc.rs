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

use ndarray::ArrayD;
use rand::SeedableRng;
use serde_json::Value;

use learner::config::{FisherNorm, ImpalaRunConfig};
use learner::ewc::Consolidated;
use learner::impala::ImpalaConfig;
use learner::lifelong::step_config;
use learner::online_ewc::{fisher, merge_online, normalise, penalty};
use learner::replay::Rings;
use learner::trainer::{Optimiser, Plain};
use nn::arch::{NatureCnn, NatureCnnConfig, Network};
use transport::Unroll;

const N_ACTIONS: usize = 15;
/// Relative tolerance (see the module documentation).
const REL: f64 = 1e-4;

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

fn base64(text: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let bytes: Vec<u8> = text.bytes().filter(|&c| c != b'=').collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            acc |= u32::from(val(c)) << (18 - 6 * i);
        }
        out.extend(&acc.to_be_bytes()[1..chunk.len()]);
    }
    out
}

/// The vectors' parameter formula (`metadata.param_formula`).
fn formula_params(shapes: &[Vec<usize>], fan_in: &[usize], seed: u64) -> Vec<ArrayD<f32>> {
    shapes
        .iter()
        .zip(fan_in)
        .enumerate()
        .map(|(t, (shape, &f))| {
            let n: usize = shape.iter().product();
            let values = (0..n as u64)
                .map(|k| {
                    let h = (k * 2_654_435_761 + (t as u64 + 1) * 40_503 + seed * 2_246_822_519)
                        % (1 << 32);
                    ((h as f64 / 4_294_967_296.0 - 0.5) * 2.0 / (f as f64).sqrt()) as f32
                })
                .collect();
            ArrayD::from_shape_vec(shape.clone(), values).unwrap()
        })
        .collect()
}

fn trainer(params: &[ArrayD<f32>]) -> Plain<NatureCnn> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let mut net = NatureCnn::plain(NatureCnnConfig::procgen(), 1, &mut rng).unwrap();
    for (p, v) in net.params_mut().iter_mut().zip(params) {
        assert_eq!(p.shape(), v.shape());
        *p = v.clone();
    }
    let optimiser = Optimiser::new(&ImpalaRunConfig::default()).unwrap();
    Plain::new(net, optimiser)
}

fn log_softmax_at(logits: &[f32], a: usize) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = logits.iter().map(|&l| (l - max).exp()).sum();
    logits[a] - max - sum.ln()
}

/// CORA's replay entry (actor, entry) as a one-column unroll in our layout: row t is frame t
/// (HWC, 0..255) with the entry's own reward and last action; step t takes index t + 1's
/// action, reward, done and behaviour log-probability (SPEC §4.3).
fn entry_unroll(replay: &Value, frames: &[u8], a: usize, e: usize, t1: usize) -> Unroll {
    let (c, h, w) = (3, 64, 64);
    let frame_len = c * h * w;
    let obs_len = frame_len + 2;
    let mut u = Unroll::with_capacity(0, 0, t1 - 1, 1, obs_len);
    let field = |name: &str| &replay[name][a][e];
    for t in 0..t1 {
        let base = ((a * 3 + e) * t1 + t) * frame_len;
        let chw = &frames[base..base + frame_len];
        for y in 0..h {
            for x in 0..w {
                for ch in 0..c {
                    u.obs.push(f32::from(chw[(ch * h + y) * w + x]));
                }
            }
        }
        u.obs.push(field("reward")[t].as_f64().unwrap() as f32);
        u.obs.push(field("last_action")[t].as_u64().unwrap() as f32);
        u.values.push(field("baseline")[t].as_f64().unwrap() as f32);
        if t > 0 {
            let action = field("action")[t].as_u64().unwrap() as usize;
            let logits = f32s(&field("policy_logits")[t]);
            u.actions.push(action);
            u.log_probs.push(log_softmax_at(&logits, action));
            u.rewards.push(field("reward")[t].as_f64().unwrap() as f32);
            u.dones.push(field("done")[t].as_bool().unwrap());
        }
    }
    u.validate().unwrap();
    u
}

/// `ours` against a tensor summary at its indices and in its sums.
fn check(what: &str, ours: &ArrayD<f32>, reference: &Value, rel: f64) {
    assert_eq!(
        ours.shape(),
        usizes(&reference["shape"]).as_slice(),
        "{what}: shape"
    );
    let flat: Vec<f32> = ours.iter().copied().collect();
    let values = f32s(&reference["values"]);
    let scale = values
        .iter()
        .fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    for (&i, &want) in usizes(&reference["indices"]).iter().zip(&values) {
        let (got, want) = (f64::from(flat[i]), f64::from(want));
        assert!(
            (got - want).abs() <= rel * want.abs() + 1e-5 * scale,
            "{what}[{i}]: ours {got:e}, original {want:e}"
        );
    }
    let sum: f64 = flat.iter().map(|&x| f64::from(x)).sum();
    let sum_sq: f64 = flat.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
    for (name, got) in [("sum", sum), ("sum_sq", sum_sq)] {
        let want = reference[name].as_f64().unwrap();
        assert!(
            (got - want).abs() <= rel * want.abs() + 1e-12,
            "{what}: {name} ours {got:e}, original {want:e}"
        );
    }
}

fn check_dict(what: &str, ours: &[ArrayD<f32>], dict: &Value, names: &[String], rel: f64) {
    for (t, name) in ours.iter().zip(names) {
        check(&format!("{what} {name}"), t, &dict[name.as_str()], rel);
    }
}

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
        let names: Vec<String> = v["network"]["param_order"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_str().unwrap().to_owned())
            .collect();
        let shapes: Vec<Vec<usize>> = names
            .iter()
            .map(|n| usizes(&v["network"]["shapes"][n.as_str()]))
            .collect();
        let fan_in: Vec<usize> = names
            .iter()
            .map(|n| v["network"]["fan_in"][n.as_str()].as_u64().unwrap() as usize)
            .collect();

        // CORA's rings, ring r entry i = actor r entry i: columns go to the rings in turn.
        let replay = &v["replay"];
        let frames = base64(replay["frames_b64"].as_str().unwrap());
        let obs_len = 3 * 64 * 64 + 2;
        let frames_held = (t_len * actors * entries) as u64;
        let mut rings = Rings::new(frames_held, t_len, actors, obs_len, obs_len - 2).unwrap();
        for e in 0..entries {
            for a in 0..actors {
                rings
                    .push(&entry_unroll(replay, &frames, a, e, t_len + 1))
                    .unwrap();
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
