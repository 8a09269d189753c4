//! Every `metaworld_*.json` golden file replayed through the real Meta-World worker, and the
//! env's recovery from a worker that dies, garbles an answer or hangs.
//!
//! The Python environment comes from `scripts/setup-metaworld.sh` (the test command runs it
//! first). When it is missing the tests fail, unless `MASKRL_SKIP_METAWORLD=1` says to skip.

use std::time::Duration;

use envs::metaworld::{MetaWorld, Worker, WorkerCommand, WorkerError};
use envs::{Action, Env};

fn command() -> Option<WorkerCommand> {
    match WorkerCommand::from_setup() {
        Ok(c) => Some(c),
        Err(e) if std::env::var("MASKRL_SKIP_METAWORLD").as_deref() == Ok("1") => {
            eprintln!("SKIP (MASKRL_SKIP_METAWORLD=1): Meta-World not set up: {e}");
            None
        }
        Err(e) => panic!("{e}\n(set MASKRL_SKIP_METAWORLD=1 to skip the Meta-World tests locally)"),
    }
}

#[test]
fn every_metaworld_vector_file_replays() {
    let files = testkit::family_files("metaworld_");
    let Some(_) = command() else { return };
    for path in files {
        let report = envs::vectors::replay(&path).unwrap_or_else(|e| panic!("{e}"));
        let shown: Vec<String> = report
            .mismatches
            .iter()
            .take(10)
            .map(ToString::to_string)
            .collect();
        assert!(
            report.passed(),
            "{}: {} of {} checks differ:\n{}",
            path.display(),
            report.mismatches.len(),
            report.checks,
            shown.join("\n")
        );
    }
}

/// Reset and `n` steps of task `task` under a fixed action stream: the 49-value observations,
/// rewards and dones.
fn trajectory(env: &mut MetaWorld, task: usize, n: usize) -> Vec<(Vec<f32>, f32, bool)> {
    env.set_task(task).unwrap();
    let mut obs = vec![0.0; 49];
    env.reset(&mut obs);
    let mut out = vec![(obs.clone(), 0.0, false)];
    for t in 0..n {
        let a: Vec<f32> = (0..4)
            .map(|i| (((t * 4 + i) * 37 % 200) as f32 / 100.0) - 1.0)
            .collect();
        let step = env.step(Action::Continuous(&a), &mut obs);
        out.push((obs.clone(), step.reward, step.done));
    }
    out
}

#[test]
fn a_dead_garbling_or_hung_worker_is_replaced_and_the_episode_goes_on_unchanged() {
    let Some(base) = command() else { return };
    let mut clean = MetaWorld::new(base.clone()).unwrap();
    let expected = trajectory(&mut clean, 2, 12);
    assert_eq!(clean.restarts(), 0);
    assert_eq!(expected[0].0[39 + 2], 1.0, "the task label is appended");
    let marker_dir = tempfile::tempdir().unwrap();
    for kind in ["die", "garbage", "hang"] {
        let marker = marker_dir.path().join(kind);
        let command = WorkerCommand {
            // The 9th request is the 7th step (T, R, then steps).
            fault: Some(format!("{kind}:9:{}", marker.display())),
            request_timeout: Duration::from_secs(5),
            ..base.clone()
        };
        let mut env = MetaWorld::new(command).unwrap();
        let got = trajectory(&mut env, 2, 12);
        assert_eq!(env.restarts(), 1, "{kind}");
        assert_eq!(got, expected, "{kind}: the replayed episode differs");
    }
}

#[test]
fn worker_errors_name_the_request_and_say_why() {
    let Some(base) = command() else { return };
    let mut worker = Worker::spawn(&base).unwrap();
    match worker.set_task(200) {
        Err(WorkerError::Reported { message, .. }) => {
            assert!(message.contains("task 200 out of range"), "{message}")
        }
        other => panic!("expected the worker's report, got {other:?}"),
    }
    let missing = WorkerCommand {
        python: "/nonexistent/python3".into(),
        ..base.clone()
    };
    let err = Worker::spawn(&missing).err().unwrap().to_string();
    assert!(err.contains("/nonexistent/python3"), "{err}");
    // The worker's own reports, shorter and longer than the observation they replace.
    for kind in ["raise", "raise-long"] {
        let reporting = WorkerCommand {
            fault: Some(format!("{kind}:2")),
            ..base.clone()
        };
        let mut worker = Worker::spawn(&reporting).unwrap();
        worker.set_task(0).unwrap();
        let mut obs = [0.0; 39];
        match worker.reset(&mut obs) {
            Err(WorkerError::Reported { message, .. }) => {
                assert!(
                    message.starts_with("RuntimeError: injected fault"),
                    "{message}"
                )
            }
            other => panic!("{kind}: expected the worker's report, got {other:?}"),
        }
    }
    // A worker that dies at its first request: it exited, and the request is named.
    let broken = WorkerCommand {
        fault: Some("die:1".into()),
        ..base
    };
    let mut worker = Worker::spawn(&broken).unwrap();
    let mut obs = [0.0; 39];
    let err = worker.reset(&mut obs).unwrap_err().to_string();
    assert!(err.contains("reset") && err.contains("exited"), "{err}");
}

#[test]
fn a_vec_env_steps_its_workers_at_once_and_each_as_alone() {
    let Some(base) = command() else { return };
    let mut alone: Vec<MetaWorld> = (0..2)
        .map(|_| MetaWorld::new(base.clone()).unwrap())
        .collect();
    let mut venv = envs::VecEnv::new(
        (0..2)
            .map(|_| Box::new(MetaWorld::new(base.clone()).unwrap()) as Box<dyn Env>)
            .collect(),
        0,
    );
    venv.set_task(4).unwrap();
    let mut obs = vec![vec![0.0f32; 49]; 2];
    for (env, o) in alone.iter_mut().zip(&mut obs) {
        env.set_task(4).unwrap();
        env.reset(o);
    }
    for t in 0..20 {
        let actions: Vec<f32> = (0..8)
            .map(|i| ((t * 8 + i) % 7) as f32 / 3.0 - 1.0)
            .collect();
        let steps = venv.step_continuous(&actions).to_vec();
        for (k, env) in alone.iter_mut().enumerate() {
            let s = env.step(Action::Continuous(&actions[4 * k..4 * k + 4]), &mut obs[k]);
            assert_eq!(steps[k].reward, s.reward, "step {t} env {k}");
            assert_eq!(&venv.obs()[49 * k..49 * (k + 1)], obs[k].as_slice());
        }
    }
}
