use proptest::prelude::*;

use super::*;

fn task(id: &str, seed: u64) -> CrossingTask {
    CrossingTask::from_gym_id(id, seed).unwrap()
}

fn env(id: &str, seed: u64) -> Crossing {
    Crossing::new(vec![task(id, seed)]).unwrap()
}

fn obs_buf() -> Vec<f32> {
    vec![0.0; 147]
}

#[test]
fn specs_are_minigrid_image_and_three_actions() {
    let e = env("MiniGrid-SimpleCrossingS9N1-v0", 860);
    assert_eq!(e.obs_spec().shape, [7, 7, 3]);
    assert_eq!(e.obs_spec().len(), 147);
    assert_eq!(*e.action_spec(), ActionSpec::Discrete(3));
    assert_eq!(e.task_name(0), "MiniGrid-SimpleCrossingS9N1-v0@860");
}

#[test]
fn new_rejects_empty_and_invalid_tasks() {
    assert!(Crossing::new(vec![]).is_err());
    let mut bad = task("MiniGrid-SimpleCrossingS9N1-v0", 0);
    bad.size = 10;
    let good = task("MiniGrid-SimpleCrossingS9N1-v0", 0);
    let e = Crossing::new(vec![good, bad]).unwrap_err().to_string();
    assert!(e.contains("tasks[1].size") && e.contains("10"), "{e}");
}

#[test]
fn optimal_actions_reach_the_goal_with_the_spec_return() {
    let mut e = env("MiniGrid-LavaCrossingS9N2-v0", 860);
    let mut obs = obs_buf();
    e.reset(&mut obs);
    let path = e.optimal_actions(0).unwrap();
    assert_eq!(path.len(), 15);
    for (t, &a) in path.iter().enumerate() {
        let s = e.step(Action::Discrete(a as usize), &mut obs);
        let last = t + 1 == path.len();
        assert_eq!(s.done, last, "step {t}");
        assert!(!s.truncated);
        if last {
            // SPEC §6.2: 1 − 0.9 · 15/324 = 0.958333.
            assert!((s.reward - 0.958_333_3).abs() < 1e-6, "{}", s.reward);
            assert_eq!(e.agent_pos(), [7, 7]);
        } else {
            assert_eq!(s.reward, 0.0);
        }
    }
}

#[test]
fn vec_env_keeps_the_final_observation_before_the_reset() {
    let id = "MiniGrid-LavaCrossingS9N2-v0";
    let mut single = env(id, 860);
    let mut obs = obs_buf();
    single.reset(&mut obs);
    let start = obs.clone();
    let path = single.optimal_actions(0).unwrap();
    let make = || Box::new(env(id, 860)) as Box<dyn crate::Env>;
    let mut vec = crate::VecEnv::new(vec![make(), make()], 86).keep_final_obs();
    for (t, &a) in path.iter().enumerate() {
        let s = single.step(Action::Discrete(a as usize), &mut obs);
        let steps = vec.step_discrete(&[a as usize, 0]).to_vec();
        assert_eq!(steps[0].done, s.done, "step {t}");
        if s.done {
            let finals = vec.final_obs().unwrap();
            assert_eq!(&finals[..147], &obs[..], "the episode's last observation");
            assert_ne!(obs, start, "the goal's view is not the start's");
            assert_eq!(
                &vec.obs()[..147],
                &start[..],
                "the buffer holds the next episode"
            );
        }
    }
    assert!(crate::VecEnv::new(vec![make()], 0).final_obs().is_none());
}

#[test]
fn lava_terminates_without_reward() {
    // LN1/860: the lava column is x = 2, right in front of the start.
    let mut e = env("MiniGrid-LavaCrossingS9N1-v0", 860);
    let mut obs = obs_buf();
    e.reset(&mut obs);
    let s = e.step(Action::Discrete(actions::FORWARD), &mut obs);
    assert_eq!(
        s,
        Step {
            reward: 0.0,
            done: true,
            truncated: false,
            success: false,
        }
    );
    assert_eq!(e.agent_pos(), [2, 1]);
    // The agent's own cell is drawn as empty even on lava.
    assert_eq!(&obs[(3 * 7 + 6) * 3..(3 * 7 + 6) * 3 + 3], [1.0, 0.0, 0.0]);
}

#[test]
fn walls_block_and_turns_wrap() {
    // SN1/860: the wall column x = 2 is right in front of the start.
    let mut e = env("MiniGrid-SimpleCrossingS9N1-v0", 860);
    let mut obs = obs_buf();
    e.reset(&mut obs);
    let s = e.step(Action::Discrete(actions::FORWARD), &mut obs);
    assert!(!s.done);
    assert_eq!(e.agent_pos(), [1, 1]);
    e.step(Action::Discrete(actions::LEFT), &mut obs);
    assert_eq!(e.agent_dir(), 3);
    e.step(Action::Discrete(actions::RIGHT), &mut obs);
    e.step(Action::Discrete(actions::RIGHT), &mut obs);
    assert_eq!(e.agent_dir(), 1);
    assert_eq!(e.step_count(), 4);
}

#[test]
fn time_out_is_done_and_truncated_at_four_size_squared() {
    let mut e = env("MiniGrid-SimpleCrossingS9N3-v0", 861);
    let mut obs = obs_buf();
    e.reset(&mut obs);
    for t in 1..=324 {
        let s = e.step(Action::Discrete(actions::LEFT), &mut obs);
        assert_eq!(s.done, t == 324, "step {t}");
        assert_eq!(s.truncated, t == 324, "step {t}");
        assert_eq!(s.reward, 0.0);
    }
}

#[test]
fn goal_on_the_last_step_is_terminal_not_truncated() {
    let mut e = env("MiniGrid-SimpleCrossingS9N1-v0", 861);
    let path = e.optimal_actions(0).unwrap();
    let mut obs = obs_buf();
    e.reset(&mut obs);
    // Spin in place until exactly the path fits before the limit.
    for _ in 0..(324 - path.len()) / 4 * 4 {
        e.step(Action::Discrete(actions::RIGHT), &mut obs);
    }
    let spare = 324 - path.len() - e.step_count() as usize;
    for _ in 0..spare {
        e.step(Action::Discrete(3), &mut obs); // a no-op action that still counts
    }
    let mut last = Step::default();
    for &a in &path {
        last = e.step(Action::Discrete(a as usize), &mut obs);
    }
    assert_eq!(e.step_count(), 324);
    assert!(last.done && !last.truncated);
    assert!((last.reward - 0.1).abs() < 1e-6);
}

#[test]
fn set_task_takes_effect_at_reset_and_seed_changes_nothing() {
    let tasks = vec![
        task("MiniGrid-SimpleCrossingS9N1-v0", 860),
        task("MiniGrid-LavaCrossingS9N2-v0", 861),
    ];
    let mut e = Crossing::new(tasks).unwrap();
    let mut a = obs_buf();
    let mut b = obs_buf();
    e.reset(&mut a);
    e.set_task(1).unwrap();
    assert_eq!(e.task(), 1);
    // Still task 0's layout until the next reset.
    assert!(e.ascii_rows()[1].starts_with("#>#"));
    e.seed(12345);
    e.reset(&mut b);
    assert!(e.ascii_rows()[1].contains('~'));
    assert!(matches!(
        e.set_task(2),
        Err(EnvError::TaskOutOfRange { task: 2, .. })
    ));
    // Reseeding and re-entering task 1 gives the same observation.
    e.seed(7);
    let mut c = obs_buf();
    e.reset(&mut c);
    assert_eq!(b, c);
}

#[test]
fn renders_the_full_grid() {
    let e = env("MiniGrid-LavaCrossingS9N2-v0", 861);
    let text = e.render_ascii();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 10);
    assert_eq!(lines[2], "#>..~...#");
    assert_eq!(lines[7], "#~.~~~~~#");
    let img = e.render_rgb();
    assert_eq!((img.width, img.height), (72, 72));
    // Goal tile (7, 7) is green inside; the agent tile holds red.
    let px = |r: usize, c: usize| {
        let i = (r * img.width + c) * 3;
        [img.rgb[i], img.rgb[i + 1], img.rgb[i + 2]]
    };
    assert_eq!(px(7 * 8 + 4, 7 * 8 + 4), [0, 255, 0]);
    assert_eq!(px(8 + 4, 8 + 4), [255, 0, 0]);
}

/// Any odd size and crossing count within a small range, any seed.
fn any_task() -> impl Strategy<Value = CrossingTask> {
    (any::<bool>(), 2usize..=10, 0usize..=8, any::<u64>()).prop_map(|(lava, half, n, seed)| {
        CrossingTask {
            kind: if lava {
                CrossingKind::Lava
            } else {
                CrossingKind::Simple
            },
            size: 2 * half + 1,
            num_crossings: n,
            seed,
        }
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// Every generated layout has its border, its goal, and a path to the goal.
    #[test]
    fn layouts_are_solvable(t in any_task()) {
        let g = t.generate();
        let s = t.size;
        prop_assert_eq!(g.get(s - 2, s - 2), Some(Cell::Goal));
        prop_assert_eq!(g.get(1, 1), Some(Cell::Empty));
        for i in 0..s {
            for border in [g.get(i, 0), g.get(i, s - 1), g.get(0, i), g.get(s - 1, i)] {
                prop_assert_eq!(border, Some(Cell::Wall));
            }
        }
        prop_assert!(shortest_solution(&g, [1, 1], 0).is_some(), "{} unsolvable", t);
    }

    /// Random walks keep the agent inside, off walls, and the observation valid.
    #[test]
    fn observations_stay_in_bounds(t in any_task(), walk in prop::collection::vec(0usize..3, 1..200)) {
        let mut e = Crossing::new(vec![t]).unwrap();
        let mut obs = obs_buf();
        e.reset(&mut obs);
        let allowed = [[0, 0, 0], [1, 0, 0], [2, 5, 0], [8, 1, 0], [9, 0, 0]];
        for a in walk {
            let s = e.step(Action::Discrete(a), &mut obs);
            let [x, y] = e.agent_pos();
            prop_assert!(e.layout(0).unwrap().get(x, y).is_some_and(|c| c != Cell::Wall));
            for cell in obs.chunks_exact(3) {
                let c = [cell[0] as u8, cell[1] as u8, cell[2] as u8];
                prop_assert!(allowed.contains(&c), "{:?}", cell);
            }
            prop_assert_eq!(&obs[(3 * 7 + 6) * 3..(3 * 7 + 6) * 3 + 3], &[1.0, 0.0, 0.0]);
            prop_assert!((0.0..=1.0).contains(&s.reward));
            if s.done {
                break;
            }
        }
    }
}
