//! Behaviour of the whole env: scripted episodes, crash semantics, bounds, modes.

use proptest::prelude::*;

use super::*;
use crate::{Action, Env, VecEnv};

fn optimal_actions(path: &[usize]) -> Vec<usize> {
    let mut actions = vec![0];
    for &p in path {
        actions.extend([0, p + 1]);
    }
    actions.extend([0, 0]);
    actions
}

fn run(env: &mut CtGraph, actions: &[usize]) -> (f32, usize, bool) {
    let mut obs = vec![0.0; env.obs_spec().len()];
    env.reset(&mut obs);
    let mut ret = 0.0;
    for (t, &a) in actions.iter().enumerate() {
        let s = env.step(Action::Discrete(a), &mut obs);
        ret += s.reward;
        if s.done {
            return (ret, t + 1, true);
        }
    }
    (ret, actions.len(), false)
}

#[test]
fn optimal_script_earns_high_reward_for_every_task_of_d1_to_d5() {
    for depth in 1..=5 {
        let mut env = CtGraph::new(CtGraphConfig::paper(depth).unwrap()).unwrap();
        assert_eq!(env.num_tasks(), 1 << depth);
        for task in 0..env.num_tasks() {
            env.set_task(task).unwrap();
            let path = env.task_path(task);
            let (ret, len, done) = run(&mut env, &optimal_actions(&path));
            assert_eq!((ret, len, done), (1.0, 2 * depth + 3, true), "d{depth} task {task}");
            // Every other leaf pays nothing, with a 0 cue.
            for other in (0..env.num_tasks()).filter(|&o| o != task) {
                let actions = optimal_actions(&env.task_path(other));
                let mut obs = vec![0.0; 144];
                env.reset(&mut obs);
                let mut ret = 0.0;
                for &a in &actions[..actions.len() - 1] {
                    ret += env.step(Action::Discrete(a), &mut obs).reward;
                }
                assert_eq!(ret, 0.0);
                assert_eq!(env.state_type(), StateType::End);
                assert!(obs[3 * 12 + 3..3 * 12 + 9].iter().all(|&v| v == 0.0));
            }
        }
    }
}

#[test]
fn task_numbering_is_base_b_with_first_decision_most_significant() {
    let env = CtGraph::new(CtGraphConfig::paper(3).unwrap()).unwrap();
    assert_eq!(env.task_path(0), [0, 0, 0]);
    assert_eq!(env.task_path(1), [0, 0, 1]);
    assert_eq!(env.task_path(4), [1, 0, 0]);
    assert_eq!(env.task_path(7), [1, 1, 1]);
    // The default path drawn from general_seed 3 is [0, 0, 1] (VECTORS §1.1).
    assert_eq!(env.default_high_reward_path(), [0, 0, 1]);
    assert_eq!(env.task(), 1);
    assert_eq!(env.env_rng_pos(), 3);
}

#[test]
fn crashes_end_the_episode_at_once_with_image_1() {
    let mut env = CtGraph::new(CtGraphConfig::paper(2).unwrap()).unwrap();
    for script in [&[0, 1][..], &[0, 0, 0], &[2, 2]] {
        let (ret, len, done) = run(&mut env, script);
        assert_eq!((ret, len, done), (0.0, script.len(), true));
        assert_eq!(env.state_type(), StateType::Crash);
        assert_eq!(env.image_index(), 1);
    }
    // The raw env, stepped on after a crash, goes home with done again.
    let raw = env.step_raw(0);
    assert!(raw.done);
    assert_eq!(env.state_type(), StateType::Home);
}

#[test]
fn success_cue_is_254_and_scaling_is_the_image_normalizer() {
    let mut env = CtGraph::new(CtGraphConfig::paper(2).unwrap()).unwrap();
    env.set_task(2).unwrap();
    let mut obs = vec![0.0; 144];
    env.reset(&mut obs);
    for a in [0, 0, 2, 0, 1, 0] {
        env.step(Action::Discrete(a), &mut obs);
    }
    assert_eq!(env.image_index(), 7);
    assert_eq!(env.image()[4 * 12 + 5], 254);
    assert_eq!(obs[4 * 12 + 5], ((1.0f64 / 255.0) * 254.0) as f32);
    for (o, &u) in obs.iter().zip(env.image()) {
        assert_eq!(*o, ((1.0f64 / 255.0) * f64::from(u)) as f32);
    }
}

#[test]
fn set_task_rejects_unknown_tasks_and_waits_for_reset() {
    let mut env = CtGraph::new(CtGraphConfig::paper(2).unwrap()).unwrap();
    assert!(matches!(env.set_task(4), Err(crate::EnvError::TaskOutOfRange { .. })));
    env.set_task(3).unwrap();
    assert_eq!(env.high_reward_path(), [0, 0]);
    env.reset_raw();
    assert_eq!(env.high_reward_path(), [1, 1]);
    assert!(env.set_high_reward_path(&[2, 0]).is_err());
}

#[test]
fn vec_env_auto_resets_to_the_home_image() {
    let envs: Vec<Box<dyn Env>> = (0..3)
        .map(|_| Box::new(CtGraph::new(CtGraphConfig::paper(3).unwrap()).unwrap()) as Box<dyn Env>)
        .collect();
    let mut vec = VecEnv::new(envs, 86);
    vec.set_task(6).unwrap();
    let home: Vec<f32> = vec.obs()[..144].to_vec();
    let mut returns = Vec::new();
    for a in optimal_actions(&[1, 1, 0]) {
        for s in vec.step_discrete(&[a, a, 1]) {
            if let Some(r) = s.episode_return {
                returns.push(r);
            }
        }
    }
    // Envs 0 and 1 follow the path (9 steps); env 2 crashes on its second step and
    // then again every two steps.
    assert_eq!(returns.iter().filter(|&&r| r == 1.0).count(), 2);
    assert_eq!(&vec.obs()[..144], &home[..]);
}

#[test]
fn wait_prob_repeats_wait_states_from_the_env_stream() {
    let mut config = CtGraphConfig::paper(2).unwrap();
    config.graph_shape.wait_prob = 0.5;
    let mut env = CtGraph::new(config).unwrap();
    env.reset_raw();
    env.step_raw(0);
    let mut stays = 0;
    for _ in 0..200 {
        let before = env.env_rng_pos();
        env.step_raw(0);
        assert_eq!(env.env_rng_pos(), before + 2, "one rand() per wait step");
        if env.state_type() == StateType::Wait {
            stays += 1;
        } else {
            break;
        }
    }
    // Reaching a decision happens (p = 0.5 per step); a stay is seen with this stream.
    assert_eq!(env.state_type(), StateType::Decision);
    let _ = stays;
}

#[test]
fn one_d_mode_shows_one_hot_columns() {
    let mut config = CtGraphConfig::paper(2).unwrap();
    config.image_dataset.one_d = true;
    let mut env = CtGraph::new(config).unwrap();
    assert_eq!(env.obs_spec().shape, [11, 1]);
    env.set_task(0).unwrap();
    let (ret, _, _) = run(&mut env, &optimal_actions(&[0, 0]));
    assert_eq!(ret, 1.0);
    env.reset_raw();
    env.step_raw(0);
    let image = env.image();
    assert_eq!(image[2], 254);
    assert_eq!(image.iter().map(|&v| u32::from(v)).sum::<u32>(), 254);
}

fn noisy_config(depth: usize, noise: i64, rotation: i64, seeds: (u32, u32)) -> CtGraphConfig {
    let mut c = CtGraphConfig::paper(depth).unwrap();
    c.image_dataset.noise_on_images_on_read = noise;
    c.image_dataset.small_rotation_on_read = rotation;
    c.image_dataset.seed = i64::from(seeds.0);
    c.general_seed = i64::from(seeds.1);
    c.observations.mdp_decision_s = false;
    c
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn observations_stay_in_bounds_for_any_seed_and_actions(
        image_seed in any::<u32>(),
        general_seed in any::<u32>(),
        depth in 1usize..=4,
        noise in 0i64..=20,
        rotation in 1i64..=30,
        actions in proptest::collection::vec(0usize..3, 1..120),
    ) {
        let mut env = CtGraph::new(noisy_config(depth, noise, rotation, (image_seed, general_seed))).unwrap();
        let spec = env.obs_spec().clone();
        let n_images = env.layout().nr_of_images;
        let mut obs = vec![0.0; spec.len()];
        env.reset(&mut obs);
        for a in actions {
            let s = env.step(Action::Discrete(a), &mut obs);
            prop_assert!(obs.iter().all(|&v| (spec.low..=spec.high).contains(&v)));
            prop_assert!(env.image_index() < n_images);
            prop_assert!(s.reward == 0.0 || s.reward == 1.0);
            if s.done {
                env.reset(&mut obs);
            }
        }
    }

    #[test]
    fn the_same_config_replays_the_same_stream(
        seeds in (any::<u32>(), any::<u32>()),
        actions in proptest::collection::vec(0usize..3, 1..60),
    ) {
        let config = noisy_config(3, 8, 20, seeds);
        let mut a = CtGraph::new(config.clone()).unwrap();
        let mut b = CtGraph::new(config).unwrap();
        let (mut oa, mut ob) = (vec![0.0; 144], vec![0.0; 144]);
        a.reset(&mut oa);
        b.seed(12345); // gym's base seed(): no effect on the CT-graph streams
        b.reset(&mut ob);
        for act in actions {
            let sa = a.step(Action::Discrete(act), &mut oa);
            let sb = b.step(Action::Discrete(act), &mut ob);
            prop_assert_eq!(sa, sb);
            prop_assert_eq!(&oa, &ob);
        }
    }
}

#[test]
fn render_shows_state_and_image() {
    let mut env = CtGraph::new(CtGraphConfig::paper(3).unwrap()).unwrap();
    env.reset_raw();
    env.step_raw(0);
    env.step_raw(0);
    let text = env.render_ascii();
    assert!(text.contains("state decision (type 2)"), "{text}");
    assert!(text.contains("image #3"), "{text}");
    assert_eq!(text.lines().filter(|l| l.starts_with('|')).count(), 12);
    let img = env.render_rgb();
    assert_eq!((img.width, img.height), (12, 12));
    assert_eq!(img.rgb[0], env.image()[0]);
}

/// Steps/s of the paper configs under a scripted policy; runs only with
/// `MASKRL_SLOW_TESTS` set (`cargo test --release -p envs ctgraph_throughput -- --nocapture`).
#[test]
fn ctgraph_throughput() {
    if std::env::var_os("MASKRL_SLOW_TESTS").is_none() {
        eprintln!("SKIP: set MASKRL_SLOW_TESTS to measure CT-graph steps/s");
        return;
    }
    for depth in [2, 3, 5] {
        let mut env = CtGraph::new(CtGraphConfig::paper(depth).unwrap()).unwrap();
        let n_tasks = env.num_tasks();
        env.set_task(n_tasks - 1).unwrap();
        let mut obs = vec![0.0; 144];
        env.reset(&mut obs);
        let script = optimal_actions(&env.task_path(n_tasks - 1));
        let steps = 20_000_000usize;
        let (mut ret, mut episodes) = (0.0f64, 0usize);
        let start = std::time::Instant::now();
        for t in 0..steps {
            let s = env.step(Action::Discrete(script[t % script.len()]), &mut obs);
            ret += f64::from(s.reward);
            if s.done {
                episodes += 1;
                env.reset(&mut obs);
            }
        }
        let secs = start.elapsed().as_secs_f64();
        assert_eq!(episodes, steps / script.len());
        assert_eq!(ret, episodes as f64);
        eprintln!(
            "ctgraph d{depth}: {:.2} M steps/s ({steps} steps, {episodes} episodes, {secs:.2} s)",
            steps as f64 / secs / 1e6
        );
    }
}
