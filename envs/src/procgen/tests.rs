//! Tests against the real library. Without it they fail, unless `MASKRL_SKIP_PROCGEN=1` is set
//! (then they skip loudly): CI fetches the library first, so a missing one there is a failure.

use super::*;

fn library() -> Option<Arc<ProcgenLib>> {
    match ProcgenLib::locate() {
        Ok(lib) => Some(lib),
        Err(e) if std::env::var("MASKRL_SKIP_PROCGEN").as_deref() == Ok("1") => {
            eprintln!("SKIP (MASKRL_SKIP_PROCGEN=1): procgen tests not run: {e}");
            None
        }
        Err(e) => panic!("{e}\n(set MASKRL_SKIP_PROCGEN=1 to skip the procgen tests locally)"),
    }
}

fn seeded(game: &str, seed: i32) -> ProcgenOptions {
    ProcgenOptions {
        rand_seed: Some(seed),
        ..ProcgenOptions::train(game)
    }
}

/// Frames, rewards, firsts and level seeds of every game after one step.
type Snapshot = (Vec<u8>, Vec<f32>, Vec<u8>, Vec<i32>);

/// Snapshots over `steps` steps of a fixed action rule.
fn stream(vec: &mut ProcgenVec, steps: usize) -> Vec<Snapshot> {
    let n = vec.num_envs();
    (0..steps)
        .map(|t| {
            let actions: Vec<i32> = (0..n).map(|i| ((5 * t + 3 * i + 1) % 15) as i32).collect();
            vec.act(&actions).unwrap();
            let o = vec.observe();
            let seeds = (0..n).map(|i| vec.level_info(i).level_seed).collect();
            (o.rgb.to_vec(), o.reward.to_vec(), o.first.to_vec(), seeds)
        })
        .collect()
}

#[test]
fn a_fresh_vector_starts_every_game() {
    let Some(lib) = library() else { return };
    let vec = ProcgenVec::new(&lib, &seeded("starpilot", 3), 4).unwrap();
    let o = vec.observe();
    assert_eq!(o.rgb.len(), 4 * OBS_BYTES);
    assert_eq!(o.first, [1, 1, 1, 1]);
    assert_eq!(vec.spaces().observation[0].shape, [64, 64, 3]);
    assert_eq!(vec.num_actions(), 15);
    assert!(
        o.rgb.iter().any(|&b| b != 0),
        "the first frames are rendered"
    );
}

#[test]
fn equal_seeds_give_equal_streams_and_game_0_matches_a_single_env() {
    let Some(lib) = library() else { return };
    let opts = seeded("bigfish", 99);
    let a = stream(&mut ProcgenVec::new(&lib, &opts, 3).unwrap(), 200);
    let b = stream(&mut ProcgenVec::new(&lib, &opts, 3).unwrap(), 200);
    assert!(a == b, "same options, different streams");
    // Game i takes the i-th level seed drawn from rand_seed, so game 0 of any vector is the
    // single env: this checks that each game writes into its own slot of the buffers.
    let mut single = ProcgenVec::new(&lib, &opts, 1).unwrap();
    let mut frames_differ = false;
    for (t, (frames, rewards, firsts, seeds)) in a.iter().enumerate() {
        let actions = [((5 * t + 1) % 15) as i32];
        single.act(&actions).unwrap();
        assert_eq!(&frames[..OBS_BYTES], single.frame(0), "step {t}");
        assert_eq!(
            (rewards[0], firsts[0], seeds[0]),
            (
                single.observe().reward[0],
                single.observe().first[0],
                single.level_info(0).level_seed
            )
        );
        frames_differ |= frames[..OBS_BYTES] != frames[OBS_BYTES..2 * OBS_BYTES];
    }
    assert!(frames_differ, "games 0 and 1 play different levels");
    let c = stream(
        &mut ProcgenVec::new(&lib, &seeded("bigfish", 100), 3).unwrap(),
        1,
    );
    assert_ne!(a[0].3, c[0].3, "another rand_seed draws other levels");
}

#[test]
fn episode_stats_add_up_to_the_reward_stream() {
    let Some(lib) = library() else { return };
    for game in ["bigfish", "dodgeball", "fruitbot"] {
        let mut vec = ProcgenVec::new(&lib, &seeded(game, 5), 4).unwrap();
        let (mut reward_sum, mut finished_sum, mut finished_len, mut episodes) =
            ([0f64; 4], [0f64; 4], [0u32; 4], 0);
        for t in 0..1500 {
            let actions: Vec<i32> = (0..4).map(|i| (7 * t + i) % 15).collect();
            vec.act(&actions).unwrap();
            let firsts = vec.observe().first.to_vec();
            for i in 0..4 {
                reward_sum[i] += f64::from(vec.observe().reward[i]);
                match vec.finished_episodes()[i] {
                    Some(ep) => {
                        assert_eq!(firsts[i], 1);
                        finished_sum[i] += f64::from(ep.episode_return);
                        finished_len[i] += ep.episode_len;
                        episodes += 1;
                    }
                    None => assert_eq!(firsts[i], 0),
                }
            }
        }
        assert!(episodes > 0, "{game}: no episode ended in 1500 steps");
        for i in 0..4 {
            let running = vec.running_episodes()[i];
            assert_eq!(
                finished_len[i] + running.episode_len,
                1500,
                "{game} env {i}"
            );
            let total = finished_sum[i] + f64::from(running.episode_return);
            assert!(
                (total - reward_sum[i]).abs() < 1e-3,
                "{game} env {i}: {total} vs {}",
                reward_sum[i]
            );
        }
    }
}

#[test]
fn bad_actions_are_rejected_with_their_index() {
    let Some(lib) = library() else { return };
    let mut vec = ProcgenVec::new(&lib, &seeded("ninja", 1), 2).unwrap();
    let err = vec.act(&[0]).unwrap_err().to_string();
    assert!(
        err.contains("actions") && err.contains("one per env (2)"),
        "{err}"
    );
    let err = vec.act(&[3, 15]).unwrap_err().to_string();
    assert!(
        err.contains("actions[1]") && err.contains("15") && err.contains("0..15"),
        "{err}"
    );
    let err = vec.act(&[-1, 0]).unwrap_err().to_string();
    assert!(err.contains("actions[0]") && err.contains("-1"), "{err}");
    vec.act(&[3, 14]).unwrap();
}

#[test]
fn bad_options_fail_before_reaching_libenv() {
    let Some(lib) = library() else { return };
    let err = ProcgenVec::new(&lib, &seeded("pong", 1), 1)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("env_name") && err.contains("pong"), "{err}");
    let err = ProcgenVec::new(&lib, &seeded("ninja", 1), 0)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("num_envs"), "{err}");
}

#[test]
fn the_env_trait_follows_gym3_to_gym() {
    let Some(lib) = library() else { return };
    let tasks = vec![seeded("climber", 7), seeded("fruitbot", 7)];
    let mut env = Procgen::new(Arc::clone(&lib), tasks).unwrap();
    assert_eq!(env.obs_spec().shape, [64, 64, 3]);
    assert_eq!(env.action_spec(), &ActionSpec::Discrete(15));
    let mut obs = vec![0.0; env.obs_spec().len()];
    env.reset(&mut obs);
    let frame = env.vec().unwrap().frame(0).to_vec();
    assert!(obs.iter().zip(&frame).all(|(&o, &b)| o == f32::from(b)));

    // The env is the single-game vector: same seed, same stream, `done` = `first`.
    let mut reference = ProcgenVec::new(&lib, &seeded("climber", 7), 1).unwrap();
    let mut dones = 0;
    for t in 0..1200 {
        let a = (3 * t + 2) % 15;
        let step = env.step(Action::Discrete(a), &mut obs);
        reference.act(&[a as i32]).unwrap();
        assert_eq!(step.reward, reference.observe().reward[0]);
        assert_eq!(step.done, reference.observe().first[0] == 1);
        assert!(
            obs.iter()
                .zip(reference.frame(0))
                .all(|(&o, &b)| o == f32::from(b)),
            "step {t}"
        );
        if step.done {
            dones += 1;
            // The frame is already the next episode's first; reset hands it out unchanged.
            let before = obs.clone();
            env.reset(&mut obs);
            assert_eq!(before, obs);
        }
    }
    assert!(dones > 0, "climber's 1000-step time limit ends an episode");

    env.set_task(1).unwrap();
    env.reset(&mut obs);
    assert_eq!(env.vec().unwrap().options().env_name, "fruitbot");
    assert!(env.set_task(2).is_err());
    assert_eq!(env.task(), 1);

    let run = |env: &mut Procgen, seed: u64| {
        let mut obs = vec![0.0; OBS_BYTES];
        env.seed(seed);
        env.reset(&mut obs);
        (0..50)
            .map(|t| env.step(Action::Discrete(t % 15), &mut obs).reward)
            .sum::<f32>()
            .to_bits()
            ^ obs.iter().map(|&o| o as u32).sum::<u32>()
    };
    assert_eq!(run(&mut env, 11), run(&mut env, 11));
    assert!(env.render_ascii().contains("procgen fruitbot level"));
    assert_eq!(env.render_rgb().rgb.len(), OBS_BYTES);
}

#[test]
fn procgen_vec_is_send() {
    fn assert_send<T: Send>() {}
    assert_send::<ProcgenVec>();
    assert_send::<Procgen>();
}

#[test]
fn registry_names_build_the_train_task() {
    let Some(_) = library() else { return };
    let env = Procgen::from_name("climber").unwrap();
    assert_eq!(env.num_tasks(), 1);
    assert!(
        env.task_name(0)
            .starts_with("climber (200 levels from 0, easy"),
        "{}",
        env.task_name(0)
    );
    let err = Procgen::from_name("pong").err().unwrap().to_string();
    assert!(err.contains("env_name") && err.contains("pong"), "{err}");
}
