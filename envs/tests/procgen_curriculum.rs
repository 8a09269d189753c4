//! The paper's ProcGen curriculum through the real `libenv.so` (fetched by
//! `scripts/fetch-procgen.sh`; `MASKRL_SKIP_PROCGEN=1` skips when it is absent).

use envs::{Action, registry};

#[test]
fn the_procgen_curriculum_has_twelve_tasks_and_previous_reward_action() {
    let mut env = match registry::make("procgen") {
        Ok(env) => env,
        Err(e) if std::env::var("MASKRL_SKIP_PROCGEN").as_deref() == Ok("1") => {
            eprintln!("SKIP (MASKRL_SKIP_PROCGEN=1): {e}");
            return;
        }
        Err(e) => panic!("{e}\n(set MASKRL_SKIP_PROCGEN=1 to skip the procgen tests locally)"),
    };
    assert_eq!(env.num_tasks(), 12);
    assert_eq!(env.obs_spec().len(), 64 * 64 * 3 + 2);
    assert!(env.task_name(0).starts_with("climber (200 levels from 0"));
    assert!(env.task_name(11).starts_with("fruitbot (0 levels from 0"));
    let n = env.obs_spec().len();
    let mut obs = vec![0.0f32; n];
    for task in [0, 7] {
        env.set_task(task).unwrap();
        env.reset(&mut obs);
        assert!(obs[..n - 2].iter().all(|&v| (0.0..=255.0).contains(&v)));
        for i in 0..50 {
            let a = (i * 7) % 15;
            let s = env.step(Action::Discrete(a), &mut obs);
            assert_eq!(obs[n - 1], a as f32);
            assert_eq!(obs[n - 2], s.reward);
        }
    }
    assert!(env.set_task(12).is_err());
}
