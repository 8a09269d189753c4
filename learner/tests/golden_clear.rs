//! Golden test: CLEAR for IMPALA against the original (CORA `ClearMonobeast` of
//! dlpbc/mask-lrl-procgen), every `clear_*.json` (format: `vectors/README.md`). On the
//! original's parameters (a formula both sides compute), unrolls and draws, with our ProcGen
//! network, reservoir and losses:
//! - the reservoir: each insert's slot (or its rejection) and the final keys, exactly;
//! - the 2B-column batch's V-trace losses and the replayed half's policy- and value-cloning
//!   losses (CORA's index pairing: each observation towards the outputs stored beside it),
//!   within 1e-4 relative;
//! - the gradient of the cloning losses alone (a pass of their own, as CORA) and of the whole
//!   loss (the cloning terms on the step's own pass, as CLEAR's step takes them), within 1e-4
//!   relative (+1e-5 of the tensor's largest sampled value), as the online-EWC test.

mod cora;

use ndarray::ArrayD;
use serde_json::Value;

use cora::{CoraEntry, FRAME, base64, check_dict, formula_params, network, trainer};
use learner::clear::{cloning_backward, cloning_loss};
use learner::config::{ClearConfig, ImpalaRunConfig};
use learner::impala::{ImpalaConfig, impala_backward_with};
use learner::lifelong::step_config;
use learner::method::{Method, Outputs};
use learner::replay::{Rings, Stored};
use learner::trainer::TrainablePolicy;
use transport::Unroll;

const REL: f64 = 1e-4;

/// The cloning terms of `replay`, columns `columns.0..` of `columns.1`, on the step's pass.
struct Cloned<'a> {
    replay: &'a Unroll,
    cfg: &'a ClearConfig,
    columns: (usize, usize),
}

impl Method for Cloned<'_> {
    fn start_task(&mut self, _: &mut dyn TrainablePolicy, _: usize) -> Result<(), learner::Error> {
        Ok(())
    }

    fn output_loss(&mut self, outputs: Outputs<'_>) -> Result<f32, learner::Error> {
        let l = cloning_loss(self.replay, self.cfg, outputs, self.columns)?;
        Ok(l.policy + l.value)
    }

    fn end_task(&mut self, _: &mut dyn TrainablePolicy) -> Result<(), learner::Error> {
        Ok(())
    }
}

fn close(what: &str, got: f32, want: &Value) {
    let want = want.as_f64().unwrap();
    assert!(
        (f64::from(got) - want).abs() <= REL * want.abs() + 1e-6,
        "{what}: ours {got}, original {want}"
    );
}

fn grads(net: &mut dyn TrainablePolicy) -> Vec<ArrayD<f32>> {
    net.plain_params().unwrap().1.to_vec()
}

#[test]
fn clear_matches_the_original() {
    for path in testkit::family_files("clear_") {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let what = path.display().to_string();
        let hp = &v["hyperparameters"];
        let (t_len, actors, entries, b) = (
            hp["unroll_length"].as_u64().unwrap() as usize,
            hp["num_actors"].as_u64().unwrap() as usize,
            hp["entries_per_buffer"].as_u64().unwrap() as usize,
            hp["batch_size"].as_u64().unwrap() as usize,
        );
        let (names, shapes, fan_in) = network(&v);
        let obs_len = FRAME + 2;

        // The reservoir, insert by insert.
        let frames_held = (t_len * actors * entries) as u64;
        let mut rings = Rings::new(frames_held, t_len, actors, obs_len, FRAME).unwrap();
        for (k, ins) in v["reservoir"]["inserts"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            let u = &ins["unroll"];
            let bytes = base64(u["frames_b64"].as_str().unwrap());
            let frames = bytes.chunks(FRAME).collect();
            let entry = CoraEntry::from_json(frames, |name| u[name].as_array().unwrap().clone());
            let stored = Stored::column(&entry.unroll(), 0, FRAME);
            let actor = ins["actor"].as_u64().unwrap() as usize;
            let slot = rings.insert_reservoir(actor, stored, ins["u"].as_f64().unwrap());
            assert_eq!(
                slot,
                ins["slot"].as_u64().map(|s| s as usize),
                "{what}: insert {k} into actor {actor}'s ring"
            );
        }
        for (a, want) in v["reservoir"]["final_reservoir_val"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            let want: Vec<f32> = cora::f32s(want);
            assert_eq!(rings.keys(a), want.as_slice(), "{what}: actor {a}'s keys");
        }

        // The new batch's columns and the replayed ones.
        let nb = &v["new_batch"];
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
        let new = Unroll::concat_envs(&columns).unwrap();
        let picks: Vec<(usize, usize)> = v["replay_picks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                (
                    p[0].as_u64().unwrap() as usize,
                    p[1].as_u64().unwrap() as usize,
                )
            })
            .collect();
        let replay = rings.batch(&picks).unwrap();
        let combined = Unroll::concat_envs(&[new, replay.clone()]).unwrap();

        let params = formula_params(
            &shapes,
            &fan_in,
            v["metadata"]["params_seed"].as_u64().unwrap_or(1),
        );
        let step = ImpalaConfig {
            discount: hp["discounting"].as_f64().unwrap() as f32,
            baseline_cost: hp["baseline_cost"].as_f64().unwrap() as f32,
            entropy_cost: hp["entropy_cost"].as_f64().unwrap() as f32,
            ..step_config(&ImpalaRunConfig::default())
        };
        let clear = ClearConfig {
            policy_cloning_cost: hp["policy_cloning_cost"].as_f64().unwrap() as f32,
            value_cloning_cost: hp["value_cloning_cost"].as_f64().unwrap() as f32,
            ..ClearConfig::default()
        };
        let losses = &v["losses"];

        // The cloning losses alone.
        let mut net = trainer(&params);
        let cloning = cloning_backward(&mut net, &replay, &clear).unwrap();
        close(
            "policy_cloning_loss",
            cloning.policy,
            &losses["policy_cloning_loss"],
        );
        close(
            "value_cloning_loss",
            cloning.value,
            &losses["value_cloning_loss"],
        );
        let cloning_grads = grads(&mut net);
        check_dict(
            "cloning grad",
            &cloning_grads,
            &v["cloning_grad"],
            &names,
            REL,
        );

        // V-trace over the 2B columns with the cloning terms on the same pass's outputs of
        // the replayed half, as CLEAR's step takes them: the whole loss's gradient.
        let mut net = trainer(&params);
        let mut cloned = Cloned {
            replay: &replay,
            cfg: &clear,
            columns: (b, 2 * b),
        };
        let (loss, _, cloning) =
            impala_backward_with(&mut net, &mut cloned, &combined, &step).unwrap();
        close("pg_loss", loss.pg, &losses["pg_loss"]);
        close("baseline_loss", loss.baseline, &losses["baseline_loss"]);
        close("entropy_loss", loss.entropy, &losses["entropy_loss"]);
        close("cloning_loss (one pass)", cloning, &losses["cloning_loss"]);
        check_dict("grad", &grads(&mut net), &v["grad"], &names, REL);
    }
}
