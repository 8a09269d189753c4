//! The trained networks end to end: PPO updates move the policy the right way, snapshots stay
//! pinned while training goes on, and the task lifecycle is enforced.

use learner::config::{MaskKindConfig, Method, PpoConfig};
use learner::ppo::ppo_update;
use learner::trainer::{TrainablePolicy, for_method};
use ndarray::Array2;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use transport::Unroll;

const OBS: usize = 12;

/// A contextual bandit rollout: action 1 pays 1, every other action 0; every step ends an
/// episode. Observations are fixed random rows; values are what the policy predicted.
fn bandit_unroll(
    policy: &mut dyn TrainablePolicy,
    task: usize,
    steps: usize,
    rng: &mut Pcg64,
) -> Unroll {
    use rand::Rng;
    let n_envs = 4;
    let mut u = Unroll::with_capacity(task, 0, steps, n_envs, OBS);
    let snapshot = policy.snapshot(task + 1, &[task]).unwrap();
    for _ in 0..=steps {
        let obs = Array2::from_shape_fn((n_envs, OBS), |(n, i)| ((n * 7 + i) % 5) as f32 / 5.0);
        let (logits, values) = snapshot.infer(task, obs.view()).unwrap();
        u.obs.extend(obs.iter());
        u.values.extend(values.iter());
        if u.values.len() > steps * n_envs {
            break;
        }
        for row in logits.rows() {
            let max = row.fold(f32::NEG_INFINITY, |m, &l| m.max(l));
            let z: f32 = row.iter().map(|&l| (l - max).exp()).sum();
            let x: f32 = rng.random::<f32>() * z;
            let mut acc = 0.0;
            let mut a = row.len() - 1;
            for (j, &l) in row.iter().enumerate() {
                acc += (l - max).exp();
                if x < acc {
                    a = j;
                    break;
                }
            }
            u.actions.push(a);
            u.log_probs.push(row[a] - max - z.ln());
            u.rewards.push(if a == 1 { 1.0 } else { 0.0 });
            u.dones.push(true);
        }
    }
    u.validate().unwrap();
    u
}

fn prob_of_action_1(policy: &dyn TrainablePolicy, task: usize) -> f32 {
    let snap = policy.snapshot(task + 1, &[task]).unwrap();
    let obs = Array2::from_shape_fn((4, OBS), |(n, i)| ((n * 7 + i) % 5) as f32 / 5.0);
    let (logits, _) = snap.infer(task, obs.view()).unwrap();
    let mut total = 0.0;
    for row in logits.rows() {
        let max = row.fold(f32::NEG_INFINITY, |m, &l| m.max(l));
        let z: f32 = row.iter().map(|&l| (l - max).exp()).sum();
        total += (row[1] - max).exp() / z;
    }
    total / 4.0
}

fn small_ppo() -> PpoConfig {
    PpoConfig {
        lr: 1e-3,
        rollout_len: 16,
        epochs: 2,
        n_minibatches: 8,
        batcher_resets_each_epoch: true,
        ..PpoConfig::default()
    }
}

/// mask-lrl's Batcher is not reset between epochs: by default only the first epoch steps;
/// with the reset every epoch does, as appendix Table 14 reads.
#[test]
fn an_update_takes_the_first_epoch_only_unless_the_batcher_resets() {
    for (reset, steps) in [(false, 8), (true, 16)] {
        let cfg = PpoConfig {
            batcher_resets_each_epoch: reset,
            ..small_ppo()
        };
        let mut policy =
            for_method(Method::MaskLc, MaskKindConfig::Binary, (OBS, 3, 8), 5, &cfg).unwrap();
        policy.start_task(0).unwrap();
        let mut rng = Pcg64::seed_from_u64(3);
        let u = bandit_unroll(policy.as_mut(), 0, cfg.rollout_len, &mut rng);
        let stats = ppo_update(policy.as_mut(), &u, &cfg, &mut rng).unwrap();
        assert_eq!(
            stats.gradient_steps, steps,
            "batcher_resets_each_epoch = {reset}"
        );
        assert_eq!(learner::ppo::epochs_run(&cfg), steps / cfg.n_minibatches);
    }
}

#[test]
fn ppo_raises_the_rewarded_action_for_every_method() {
    for method in [Method::Ppo, Method::MaskRi, Method::MaskLc, Method::MaskBlc] {
        let cfg = small_ppo();
        let mut policy = for_method(method, MaskKindConfig::Binary, (OBS, 3, 8), 5, &cfg).unwrap();
        let mut rng = Pcg64::seed_from_u64(3);
        // Task 1 so that LC/BLC train through the β combination of slots 0 and 1.
        policy.start_task(0).unwrap();
        policy.end_task().unwrap();
        policy.start_task(1).unwrap();
        let before = prob_of_action_1(policy.as_ref(), 1);
        for _ in 0..15 {
            let u = bandit_unroll(policy.as_mut(), 1, cfg.rollout_len, &mut rng);
            let stats = ppo_update(policy.as_mut(), &u, &cfg, &mut rng).unwrap();
            assert_eq!(stats.gradient_steps, cfg.epochs * cfg.n_minibatches);
            assert!(stats.grad_norm.is_finite());
        }
        let after = prob_of_action_1(policy.as_ref(), 1);
        assert!(
            after > before + 0.2,
            "{method:?}: P(rewarded action) {before} → {after}"
        );
    }
}

/// A snapshot for some tasks acts exactly as the full one for them, and refuses the others.
#[test]
fn a_snapshot_of_some_tasks_matches_the_full_one_and_refuses_the_rest() {
    let cfg = small_ppo();
    let mut policy =
        for_method(Method::MaskLc, MaskKindConfig::Binary, (OBS, 3, 8), 9, &cfg).unwrap();
    let mut rng = Pcg64::seed_from_u64(5);
    policy.start_task(0).unwrap();
    let u = bandit_unroll(policy.as_mut(), 0, cfg.rollout_len, &mut rng);
    ppo_update(policy.as_mut(), &u, &cfg, &mut rng).unwrap();
    let obs = Array2::from_shape_fn((2, OBS), |(n, i)| (n * 3 + i) as f32 / 11.0);
    let full = policy.snapshot(3, &[0, 1, 2]).unwrap();
    let some = policy.snapshot(3, &[2, 0]).unwrap();
    for k in [0, 2] {
        assert_eq!(
            some.infer(k, obs.view()).unwrap(),
            full.infer(k, obs.view()).unwrap()
        );
    }
    assert!(some.infer(1, obs.view()).is_err());
}

#[test]
fn snapshots_stay_pinned_while_training_goes_on() {
    let cfg = small_ppo();
    let mut policy =
        for_method(Method::MaskLc, MaskKindConfig::Binary, (OBS, 3, 8), 9, &cfg).unwrap();
    let mut rng = Pcg64::seed_from_u64(4);
    policy.start_task(0).unwrap();
    let pinned = policy.snapshot(3, &[0, 1, 2]).unwrap();
    let obs = Array2::from_shape_fn((2, OBS), |(n, i)| (n + i) as f32 / 10.0);
    let before: Vec<_> = (0..3)
        .map(|k| pinned.infer(k, obs.view()).unwrap())
        .collect();
    for _ in 0..5 {
        let u = bandit_unroll(policy.as_mut(), 0, cfg.rollout_len, &mut rng);
        ppo_update(policy.as_mut(), &u, &cfg, &mut rng).unwrap();
    }
    let after: Vec<_> = (0..3)
        .map(|k| pinned.infer(k, obs.view()).unwrap())
        .collect();
    assert_eq!(before, after, "a snapshot changed under training");
    let fresh = policy
        .snapshot(3, &[0, 1, 2])
        .unwrap()
        .infer(0, obs.view())
        .unwrap();
    assert_ne!(fresh, before[0], "training did not change the live policy");
}

#[test]
fn earlier_tasks_are_untouched_by_later_training() {
    let cfg = small_ppo();
    for method in [Method::MaskRi, Method::MaskLc, Method::MaskBlc] {
        let mut policy =
            for_method(method, MaskKindConfig::Continuous, (OBS, 3, 8), 2, &cfg).unwrap();
        let mut rng = Pcg64::seed_from_u64(5);
        let obs = Array2::from_shape_fn((3, OBS), |(n, i)| (n * i) as f32 / 20.0);
        policy.start_task(0).unwrap();
        let u = bandit_unroll(policy.as_mut(), 0, cfg.rollout_len, &mut rng);
        ppo_update(policy.as_mut(), &u, &cfg, &mut rng).unwrap();
        policy.end_task().unwrap();
        let task0 = policy
            .snapshot(2, &[0, 1])
            .unwrap()
            .infer(0, obs.view())
            .unwrap();
        policy.start_task(1).unwrap();
        for _ in 0..3 {
            let u = bandit_unroll(policy.as_mut(), 1, cfg.rollout_len, &mut rng);
            ppo_update(policy.as_mut(), &u, &cfg, &mut rng).unwrap();
        }
        let later = policy
            .snapshot(2, &[0, 1])
            .unwrap()
            .infer(0, obs.view())
            .unwrap();
        assert_eq!(
            task0, later,
            "{method:?}: task 0 changed while task 1 trained"
        );
    }
}

#[test]
fn training_a_task_that_was_not_started_is_an_error() {
    let cfg = small_ppo();
    let mut policy =
        for_method(Method::MaskLc, MaskKindConfig::Binary, (OBS, 3, 8), 1, &cfg).unwrap();
    let obs = Array2::<f32>::zeros((2, OBS));
    let e = policy.forward_train(0, obs.view()).unwrap_err();
    assert!(e.to_string().contains("start_task"), "{e}");
    policy.start_task(0).unwrap();
    let e = policy.forward_train(1, obs.view()).unwrap_err();
    assert!(e.to_string().contains("task"), "{e}");
    let e = policy.step(5.0).unwrap_err();
    assert!(e.to_string().contains("backward"), "{e}");
    let wrong = Array2::<f32>::zeros((2, OBS + 1));
    assert!(policy.forward_train(0, wrong.view()).is_err());
}

#[test]
fn published_weights_rebuild_the_learners_snapshot_bit_for_bit() {
    use nn::wire::PolicyWeights;
    let cfg = small_ppo();
    for (method, kind) in [
        (Method::Ppo, MaskKindConfig::Binary),
        (Method::EwcMh, MaskKindConfig::Binary),
        (Method::MaskRi, MaskKindConfig::Binary),
        (Method::MaskLc, MaskKindConfig::Binary),
        (Method::MaskLc, MaskKindConfig::Continuous),
    ] {
        let mut learner = for_method(method, kind, (OBS, 3, 8), 7, &cfg).unwrap();
        // The remote side builds its template from the same config and seed.
        let remote = for_method(method, kind, (OBS, 3, 8), 7, &cfg).unwrap();
        let mut rng = Pcg64::seed_from_u64(8);
        learner.start_task(0).unwrap();
        let u = bandit_unroll(learner.as_mut(), 0, cfg.rollout_len, &mut rng);
        ppo_update(learner.as_mut(), &u, &cfg, &mut rng).unwrap();
        learner.end_task().unwrap();
        learner.start_task(1).unwrap();
        let u = bandit_unroll(learner.as_mut(), 1, cfg.rollout_len, &mut rng);
        ppo_update(learner.as_mut(), &u, &cfg, &mut rng).unwrap();

        let n_tasks = 3;
        let bytes = learner.publish(&[0, 1, 2]).unwrap().to_bytes().unwrap();
        let weights = PolicyWeights::from_bytes(&bytes).unwrap();
        let rebuilt = remote.snapshot_from(weights, n_tasks).unwrap();
        let local = learner.snapshot(n_tasks, &[0, 1, 2]).unwrap();
        let obs = Array2::from_shape_fn((3, OBS), |(n, i)| ((n + 2 * i) % 7) as f32 / 7.0);
        for k in 0..n_tasks {
            assert_eq!(
                rebuilt.infer(k, obs.view()).unwrap(),
                local.infer(k, obs.view()).unwrap(),
                "{method:?} {kind:?} task {k}"
            );
        }
        // An actor gets only its task's weights; others are refused, not guessed (a plain
        // network's weights are all of it: every task's heads travel).
        if !matches!(method, Method::Ppo | Method::EwcMh) {
            let only = learner.publish(&[1]).unwrap();
            let actor = remote.snapshot_from(only, n_tasks).unwrap();
            assert_eq!(
                actor.infer(1, obs.view()).unwrap(),
                local.infer(1, obs.view()).unwrap()
            );
            let err = actor.infer(0, obs.view()).unwrap_err().to_string();
            assert!(err.contains("without that task"), "{err}");
        }
        // Garbage is refused with the field named.
        let err = PolicyWeights::from_bytes(&bytes[..bytes.len() / 2])
            .unwrap_err()
            .to_string();
        assert!(err.contains("policy weights"), "{err}");
    }
}

#[test]
fn procgen_weights_with_shared_mask_slots_travel_once_per_slot() {
    use learner::config::ImpalaRunConfig;
    use learner::trainer::for_procgen;
    use nn::wire::PolicyWeights;
    let im = ImpalaRunConfig::default();
    // Curriculum tasks 0, 1 share slot 0 and tasks 2, 3 slot 1 (a game's train and test).
    let slots = vec![0, 0, 1, 1];
    let make = || {
        for_procgen(
            Method::MaskLc,
            MaskKindConfig::Binary,
            3,
            &im,
            slots.clone(),
        )
        .unwrap()
    };
    let mut learner = make();
    learner.start_task(0).unwrap();
    learner.end_task().unwrap();
    learner.start_task(2).unwrap();
    let bytes = learner.publish(&[0, 1, 2, 3]).unwrap().to_bytes().unwrap();
    let rebuilt = make()
        .snapshot_from(PolicyWeights::from_bytes(&bytes).unwrap(), 4)
        .unwrap();
    let local = learner.snapshot(4, &[0, 1, 2, 3]).unwrap();
    let obs = Array2::from_shape_fn((1, local.obs_dim()), |(_, i)| (i % 256) as f32);
    for k in 0..4 {
        assert_eq!(
            rebuilt.infer(k, obs.view()).unwrap(),
            local.infer(k, obs.view()).unwrap(),
            "task {k}"
        );
    }
}

/// EWC_MH: each task trains and acts with its own heads, over one shared body.
#[test]
fn a_multi_head_network_acts_with_each_tasks_own_heads() {
    let cfg = small_ppo();
    let mut mh = for_method(Method::EwcMh, MaskKindConfig::Binary, (OBS, 3, 3), 7, &cfg).unwrap();
    let obs = Array2::from_shape_fn((2, OBS), |(n, i)| ((n + i) % 5) as f32 / 5.0);
    let snapshot = mh.snapshot(3, &[0, 1, 2]).unwrap();
    let (l0, v0) = snapshot.infer(0, obs.view()).unwrap();
    let (l1, _) = snapshot.infer(1, obs.view()).unwrap();
    assert_ne!(l0, l1, "tasks 0 and 1 share heads");
    // Training task 1 leaves task 0's heads (and so its outputs, but for the body) alone.
    let (train0, train_v0) = mh.forward_train(0, obs.view()).unwrap();
    assert_eq!((train0, train_v0), (l0.clone(), v0.clone()));
    let mut rng = Pcg64::seed_from_u64(3);
    let u = bandit_unroll(mh.as_mut(), 1, cfg.rollout_len, &mut rng);
    ppo_update(mh.as_mut(), &u, &cfg, &mut rng).unwrap();
    let (params, grads) = mh.plain_params().unwrap();
    assert_eq!(params.len(), grads.len());
    assert!(params.len() > 8, "a body and three head sets");
}

/// A continuous bandit for the CW10 Gaussian actor-critic: reward −Σ(a − 0.5)², every step
/// an episode; actions are sampled from the snapshot as the actors sample them.
fn gaussian_bandit_unroll(
    policy: &mut dyn TrainablePolicy,
    task: usize,
    steps: usize,
    rng: &mut Pcg64,
) -> Unroll {
    use nn::heads::gaussian::DiagGaussian;
    let (n_envs, obs_dim, dim) = (2, 49, 4);
    let mut u = Unroll::with_capacity(task, 0, steps, n_envs, obs_dim).with_action_dim(dim);
    let snapshot = policy.snapshot(10, &[task]).unwrap();
    let obs = Array2::from_shape_fn((n_envs, obs_dim), |(n, i)| {
        if i >= 39 {
            f32::from(u8::from(i - 39 == task))
        } else {
            ((n * 5 + i) % 7) as f32 / 7.0 - 0.4
        }
    });
    for t in 0..=steps {
        let (rows, values) = snapshot.infer(task, obs.view()).unwrap();
        u.obs.extend(obs.iter());
        u.values.extend(values.iter());
        if t == steps {
            break;
        }
        let (mean, log_std) = rows.view().split_at(ndarray::Axis(1), dim);
        let dist = DiagGaussian::new(mean, log_std).unwrap();
        let a = dist.sample(rng);
        u.log_probs.extend(dist.log_prob(a.view()).unwrap().iter());
        for row in a.rows() {
            u.rewards.push(
                -row.iter()
                    .map(|&x| (x.clamp(-1.0, 1.0) - 0.5).powi(2))
                    .sum::<f32>(),
            );
            u.dones.push(true);
        }
        u.continuous_actions.extend(a.iter());
    }
    u.validate().unwrap();
    u
}

fn mean_action(policy: &dyn TrainablePolicy, task: usize) -> f32 {
    let snap = policy.snapshot(10, &[task]).unwrap();
    let obs = Array2::from_shape_fn((1, 49), |(_, i)| {
        if i >= 39 {
            f32::from(u8::from(i - 39 == task))
        } else {
            (i % 7) as f32 / 7.0 - 0.4
        }
    });
    let (rows, _) = snap.infer(task, obs.view()).unwrap();
    rows.row(0).iter().take(4).sum::<f32>() / 4.0
}

/// Gaussian PPO (SPEC §3.3, CW10's Adam) moves the mean action towards the reward for the
/// plain network, EWC_MH's task heads and the continuous masks.
#[test]
fn gaussian_ppo_moves_the_mean_action_towards_the_reward() {
    use learner::config::OptimizerKind;
    use learner::trainer::for_cw;
    for (method, kind) in [
        (Method::Ppo, MaskKindConfig::Binary),
        (Method::EwcMh, MaskKindConfig::Binary),
        (Method::MaskRi, MaskKindConfig::Binary),
        (Method::MaskLc, MaskKindConfig::Continuous),
    ] {
        let cfg = PpoConfig {
            lr: 1e-3,
            optimizer: OptimizerKind::Adam,
            gae_tau: 0.97,
            entropy_weight: 0.005,
            ratio_clip: 0.2,
            rollout_len: 32,
            n_workers: 2,
            epochs: 4,
            n_minibatches: 4,
            batcher_resets_each_epoch: true,
            ..PpoConfig::default()
        };
        let mut policy = for_cw(method, kind, (49, 4, 10), 7, &cfg).unwrap();
        let mut rng = Pcg64::seed_from_u64(11);
        policy.start_task(0).unwrap();
        policy.end_task().unwrap();
        policy.start_task(1).unwrap();
        let before = mean_action(policy.as_ref(), 1);
        for _ in 0..30 {
            let u = gaussian_bandit_unroll(policy.as_mut(), 1, cfg.rollout_len, &mut rng);
            let stats = ppo_update(policy.as_mut(), &u, &cfg, &mut rng).unwrap();
            assert!(stats.grad_norm.is_finite() && stats.loss.total.is_finite());
        }
        let after = mean_action(policy.as_ref(), 1);
        assert!(
            (after - 0.5).abs() < (before - 0.5).abs() - 0.1,
            "{method:?} {kind:?}: mean action {before} → {after} (target 0.5)"
        );
    }
}
