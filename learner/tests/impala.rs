//! The IMPALA learner step end to end on a bandit: on-policy and off-policy (V-trace
//! corrected) data raise the rewarded action; bad unrolls are rejected.

use learner::config::{MaskKindConfig, Method, PpoConfig};
use learner::impala::{ImpalaConfig, impala_step, linear_decay_lr};
use learner::trainer::{TrainablePolicy, for_method};
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use transport::Unroll;

const OBS: usize = 10;
const T: usize = 20;
const N: usize = 4;

fn obs_row(n: usize) -> Vec<f32> {
    (0..OBS).map(|i| ((n * 3 + i) % 4) as f32 / 4.0).collect()
}

/// Action 2 pays 1, the others 0; episodes last one step. `uniform` acts uniformly at random
/// (off-policy data), else with the policy itself.
fn unroll(policy: &dyn TrainablePolicy, uniform: bool, rng: &mut Pcg64) -> Unroll {
    let snap = policy.snapshot(1, &[0]).unwrap();
    let mut u = Unroll::with_capacity(0, 0, T, N, OBS);
    let obs = Array2::from_shape_fn((N, OBS), |(n, i)| obs_row(n)[i]);
    for t in 0..=T {
        u.obs.extend(obs.iter());
        let (logits, values) = snap.infer(0, obs.view()).unwrap();
        u.values.extend(values.iter());
        if t == T {
            break;
        }
        for row in logits.rows() {
            let max = row.fold(f32::NEG_INFINITY, |m, &l| m.max(l));
            let z: f32 = row.iter().map(|&l| (l - max).exp()).sum();
            let (a, log_mu) = if uniform {
                (rng.random_range(0..3), (1.0f32 / 3.0).ln())
            } else {
                let x = rng.random::<f32>() * z;
                let mut acc = 0.0;
                let mut a = 2;
                for (j, &l) in row.iter().enumerate() {
                    acc += (l - max).exp();
                    if x < acc {
                        a = j;
                        break;
                    }
                }
                (a, row[a] - max - z.ln())
            };
            u.actions.push(a);
            u.log_probs.push(log_mu);
            u.rewards.push(if a == 2 { 1.0 } else { 0.0 });
            u.dones.push(true);
        }
    }
    u
}

fn p_rewarded(policy: &dyn TrainablePolicy) -> f32 {
    let obs = Array2::from_shape_fn((N, OBS), |(n, i)| obs_row(n)[i]);
    let (logits, _) = policy
        .snapshot(1, &[0])
        .unwrap()
        .infer(0, obs.view())
        .unwrap();
    logits
        .rows()
        .into_iter()
        .map(|row| {
            let max = row.fold(f32::NEG_INFINITY, |m, &l| m.max(l));
            let z: f32 = row.iter().map(|&l| (l - max).exp()).sum();
            (row[2] - max).exp() / z
        })
        .sum::<f32>()
        / N as f32
}

fn learner(method: Method) -> Box<dyn TrainablePolicy + Send> {
    let ppo = PpoConfig {
        lr: 1e-3,
        eps: 0.01,
        ..PpoConfig::default()
    };
    let mut p = for_method(method, MaskKindConfig::Binary, (OBS, 3, 8), 11, &ppo).unwrap();
    p.start_task(0).unwrap();
    p
}

#[test]
fn impala_raises_the_rewarded_action_on_and_off_policy() {
    for method in [Method::MaskLc, Method::Ppo] {
        for uniform in [false, true] {
            let mut policy = learner(method);
            let mut rng = Pcg64::seed_from_u64(2);
            let before = p_rewarded(policy.as_ref());
            let mut last_rho = 0.0;
            for _ in 0..40 {
                let u = unroll(policy.as_ref(), uniform, &mut rng);
                let stats = impala_step(policy.as_mut(), &u, &ImpalaConfig::default()).unwrap();
                assert!(stats.loss.total.is_finite() && stats.grad_norm.is_finite());
                last_rho = stats.mean_rho;
            }
            let after = p_rewarded(policy.as_ref());
            assert!(
                after > before + 0.2,
                "{method:?}, uniform behaviour {uniform}: {before} → {after}"
            );
            if !uniform {
                // On-policy data: the learner's π equals μ before the step, so ρ = 1.
                assert!((last_rho - 1.0).abs() < 1e-4, "ρ = {last_rho}");
            }
        }
    }
}

#[test]
fn bad_unrolls_are_rejected() {
    let mut policy = learner(Method::MaskRi);
    let mut rng = Pcg64::seed_from_u64(3);
    let mut u = unroll(policy.as_ref(), false, &mut rng);
    u.actions[5] = 7;
    let e = impala_step(policy.as_mut(), &u, &ImpalaConfig::default()).unwrap_err();
    assert!(e.to_string().contains("actions[1][1] = 7"), "{e}");
    let mut u = unroll(policy.as_ref(), false, &mut rng);
    u.rewards.pop();
    let e = impala_step(policy.as_mut(), &u, &ImpalaConfig::default()).unwrap_err();
    assert!(e.to_string().contains("rewards"), "{e}");
}

#[test]
fn the_learning_rate_decays_linearly_within_a_task() {
    assert_eq!(linear_decay_lr(4e-4, 0, 1000), 4e-4);
    assert!((linear_decay_lr(4e-4, 250, 1000) - 3e-4).abs() < 1e-10);
    assert_eq!(linear_decay_lr(4e-4, 5000, 1000), 0.0);
}
