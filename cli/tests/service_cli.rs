//! The multi-process run as a user launches it (`maskrl launch`): learner, evaluator and
//! actors as separate processes on loopback, queried and scaled up while it runs, with an
//! actor, the evaluator and the learner each SIGKILLed at a different moment of the run; and
//! a run fed over gRPC and shared memory at once learning what the in-process run learns; and
//! PPO runs that give the embedded run's numbers exactly, one of them on a crowded host
//! with its learner killed within a task.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use evaluator::store::{RunStatus, Store};

const RUN: &str = "ct8-mask-ri-s86";

fn write_config(dir: &Path) -> std::path::PathBuf {
    let config = dir.join("ct8-impala.toml");
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'mask-ri'\nalgorithm = 'impala'\nsteps_per_task = 102400\n\
         [impala]\nn_actors = 2\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 10240\n\
         checkpoint_interval_steps = 20480\n\
         [eval.task_inference]\nenabled = true\n",
    )
    .unwrap();
    config
}

/// The pid of `name` in `run.json`, once it is running.
fn pid_of(run_dir: &Path, name: &str) -> Option<u32> {
    let text = std::fs::read_to_string(run_dir.join("run.json")).ok()?;
    let manifest: serde_json::Value = serde_json::from_str(&text).ok()?;
    manifest["children"]
        .as_array()?
        .iter()
        .find(|c| c["name"] == name)?["pid"]
        .as_u64()
        .map(|p| p as u32)
}

fn eval_points(run_dir: &Path) -> usize {
    eval_points_of(run_dir, RUN)
}

fn sigkill(pid: u32) {
    let ok = Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -KILL {pid}");
}

/// The tests here take turns: each launches a learner, an evaluator and up to 7 actors,
/// and three such runs at once on CI's 2 cores left asynchronous IMPALA's policy lag at
/// 100+ learner steps (2 on a quiet machine), too stale for the learning criterion below.
fn one_run_at_a_time() -> MutexGuard<'static, ()> {
    static RUNS: Mutex<()> = Mutex::new(());
    RUNS.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn a_launched_run_finishes_with_every_eval_point_once_despite_kills() {
    let _turn = one_run_at_a_time();
    let out = tempfile::tempdir().unwrap();
    let config = write_config(out.path());
    let log_path = out.path().join("launch.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let mut launch = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args([
            "launch",
            config.to_str().unwrap(),
            "--scale",
            "0.05",
            "--actors",
            "2",
            "--out",
            out.path().to_str().unwrap(),
        ])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let run_dir = out.path().join(RUN);
    // 8 tasks × 8 learner steps, an eval point after every step (the scaled interval, 512
    // frames, is shorter than a step's 640): 64 points. Kill at different depths of the run.
    let mut plan = vec![(8, "actor-0"), (20, "evaluator"), (36, "learner")];
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut queried = false;
    let status = loop {
        if let Some(status) = launch.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "the launched run did not finish");
        // Query the running services once, before the kills.
        if !queried && eval_points(&run_dir) >= 2 && run_dir.join("evaluator.addr").exists() {
            let dir = run_dir.to_str().unwrap();
            let tasks = common::maskrl(&["query", dir, "tasks"]);
            assert!(tasks.status.success(), "{}", common::text(&tasks));
            assert!(
                common::text(&tasks).contains("d3t7"),
                "{}",
                common::text(&tasks)
            );
            let status = common::maskrl(&["status", dir]);
            assert!(
                common::text(&status).contains("state Training"),
                "{}",
                common::text(&status)
            );
            // Scale up while it runs: the launcher starts actor-2.
            let scale = common::maskrl(&["scale", dir, "--actors", "3"]);
            assert!(scale.status.success(), "{}", common::text(&scale));
            queried = true;
        }
        if let Some(&(at, name)) = plan.first()
            && eval_points(&run_dir) >= at
            && let Some(pid) = pid_of(&run_dir, name)
        {
            sigkill(pid);
            plan.remove(0);
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(status.success(), "launch failed:\n{log}");
    assert!(plan.is_empty(), "not every kill happened: {plan:?}\n{log}");
    assert!(queried, "the run ended before it could be queried");
    assert!(!log.contains("panicked"), "a process panicked:\n{log}");

    let store = Store::open_read_only(run_dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(RUN).unwrap().status, RunStatus::Completed);
    let matrix = store.eval_matrix(RUN).unwrap();
    assert_eq!(
        matrix.eval_indices,
        (0..64).collect::<Vec<u64>>(),
        "every eval point exactly once"
    );
    assert!(matrix.means.iter().all(|row| row.len() == 8));
    // Task inference (on in the config) at every point exactly once too, killed evaluator
    // and all: point e, taken while task e / 8 trained, infers each seen task among them.
    let inferred = store.inference_records(RUN).unwrap();
    let expected: Vec<(u64, u32, u32)> = (0..64u64)
        .flat_map(|e| {
            let seen = (e / 8 + 1) as u32;
            (0..seen).map(move |k| (e, k, seen))
        })
        .collect();
    let got: Vec<(u64, u32, u32)> = inferred
        .iter()
        .map(|(e, r)| (*e, r.task_k, r.candidates))
        .collect();
    assert_eq!(got, expected);
    let boundaries = store.task_boundaries(RUN).unwrap();
    assert_eq!(boundaries.len(), 16, "{boundaries:?}");
    assert_eq!(store.train_points(RUN).unwrap().len(), 64);

    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("run.json")).unwrap()).unwrap();
    let names: Vec<&str> = manifest["children"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"actor-2"),
        "scaling did not add an actor: {names:?}"
    );
    for name in ["actor-0", "evaluator", "learner"] {
        let child = manifest["children"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["name"] == name)
            .unwrap();
        assert!(child["restarts"].as_u64().unwrap() >= 1, "{name}: {child}");
    }
    // The same folder works with the single-process tools.
    let metrics = common::maskrl(&["metrics", run_dir.to_str().unwrap()]);
    assert!(metrics.status.success(), "{}", common::text(&metrics));
}

/// Two CT8 tasks long enough for IMPALA to solve them (204,800 frames each: six of six
/// quiet in-process runs, 3 seeds × mask-ri/mask-lc, ended at 1.0 on both; under CI's load
/// a launched run once solved only one, as asynchronous IMPALA's lag varies).
///
/// The criterion both runs must meet: at least one of the two tasks solved (1.0) at the
/// final eval point. An unlearned greedy policy scores 0 on every CT8 task.
const LEARNABLE: &str = "curriculum = 'ct8'\nmethod = 'mask-ri'\nalgorithm = 'impala'\n\
     steps_per_task = 204800\ntrain_tasks = [0, 1]\n\
     [impala]\nn_actors = 2\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 20480\n";

/// The final eval point's means of the two trained tasks.
fn final_means(run_dir: &Path, run: &str) -> Vec<f64> {
    let store = Store::open_read_only(run_dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(run).unwrap().status, RunStatus::Completed);
    let matrix = store.eval_matrix(run).unwrap();
    matrix.means.last().unwrap()[..2].to_vec()
}

#[test]
fn grpc_and_shared_memory_actors_reach_the_in_process_runs_criterion() {
    let _turn = one_run_at_a_time();
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("ct8-learnable.toml");
    std::fs::write(&config, LEARNABLE).unwrap();
    let (config, base) = (config.to_str().unwrap(), out.path());
    let run = "ct8-mask-ri-s1";

    let inproc = base.join("in-process");
    let done = common::maskrl(&[
        "run",
        config,
        "--seed",
        "1",
        "--out",
        inproc.to_str().unwrap(),
    ]);
    assert!(done.status.success(), "{}", common::text(&done));
    let solved = |means: &[f64]| means.iter().filter(|&&m| m == 1.0).count();
    let embedded = final_means(&inproc.join(run), run);
    assert!(
        solved(&embedded) >= 1,
        "the in-process run learned nothing: {embedded:?}"
    );

    let launched = base.join("launched");
    let log_path = base.join("launch.log");
    let mut launch = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args([
            "launch",
            config,
            "--seed",
            "1",
            "--actors",
            "4",
            "--shm-actors",
            "2",
            "--out",
            launched.to_str().unwrap(),
        ])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let run_dir = launched.join(run);
    let deadline = Instant::now() + Duration::from_secs(600);
    let (mut scaled, mut killed) = (false, false);
    let status = loop {
        if let Some(status) = launch.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "the launched run did not finish");
        // One more same-host actor while it runs.
        if !scaled && eval_points_of(&run_dir, run) >= 2 {
            let scale = common::maskrl(&["scale", run_dir.to_str().unwrap(), "--shm-actors", "3"]);
            assert!(scale.status.success(), "{}", common::text(&scale));
            scaled = true;
        }
        // A same-host actor dies mid-run: its shared-memory files are a dead node's.
        if !killed
            && eval_points_of(&run_dir, run) >= 4
            && let Some(pid) = pid_of(&run_dir, "shm-actor-4")
        {
            sigkill(pid);
            killed = true;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(status.success(), "launch failed:\n{log}");
    assert!(killed, "the run ended before shm-actor-4 could be killed");
    assert!(!log.contains("panicked"), "a process panicked:\n{log}");
    assert!(
        !log.contains("unroll rejected"),
        "unrolls were refused:\n{log}"
    );
    let launched = final_means(&run_dir, run);
    assert!(
        solved(&launched) >= 1,
        "the launched run learned nothing: {launched:?}\n{log}"
    );

    // Every same-host actor streamed over shared memory, the added one included.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("run.json")).unwrap()).unwrap();
    let shm: Vec<&str> = manifest["children"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["transport"] == "shm")
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(shm.len(), 3, "{manifest}\n{log}");
    let restarted = manifest["children"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "shm-actor-4")
        .unwrap();
    assert!(restarted["restarts"].as_u64() >= Some(1), "{restarted}");
    for name in shm {
        let done = log
            .lines()
            .find(|l| l.starts_with(&format!("[{name}]")) && l.contains("actor done"))
            .unwrap_or_else(|| panic!("{name} did not finish:\n{log}"));
        assert!(!done.contains("unrolls=0 "), "{name} sent nothing: {done}");
    }
}

fn eval_points_of(run_dir: &Path, run: &str) -> usize {
    Store::open_read_only(run_dir.join("results.sqlite"))
        .and_then(|s| s.eval_matrix(run))
        .map_or(0, |m| m.eval_indices.len())
}

/// A training point without its timing: step, task, return, losses.
type TrainRow = (u64, u32, Option<f64>, String);

/// What a PPO run computed: its training points and its eval matrix.
fn ppo_numbers(run_dir: &Path, run: &str) -> (Vec<TrainRow>, Vec<Vec<f64>>) {
    let store = Store::open_read_only(run_dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(run).unwrap().status, RunStatus::Completed);
    let train = store
        .train_points(run)
        .unwrap()
        .into_iter()
        .map(|p| {
            let losses = format!("{:?}", p.losses);
            (p.global_step, p.task_k, p.episode_return_mean, losses)
        })
        .collect();
    (train, store.eval_matrix(run).unwrap().means)
}

#[test]
fn ppo_over_the_service_is_the_embedded_run_number_for_number() {
    let _turn = one_run_at_a_time();
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("ct8-two.toml");
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'mask-lc'\nsteps_per_task = 102400\ntrain_tasks = [0, 1]\n\
         [eval]\ninterval_iterations = 2\n",
    )
    .unwrap();
    let config = config.to_str().unwrap();
    let run = "ct8-mask-lc-s86";
    let dir = |name: &str| out.path().join(name).to_str().unwrap().to_owned();
    let common_args = ["--scale", "0.02"];

    let embedded = common::maskrl(
        &[
            &["run", config, "--out", &dir("embedded")],
            &common_args[..],
        ]
        .concat(),
    );
    assert!(embedded.status.success(), "{}", common::text(&embedded));
    // One actor over gRPC: the learner waits for its rollout of each version.
    let one =
        common::maskrl(&[&["launch", config, "--out", &dir("one")], &common_args[..]].concat());
    assert!(one.status.success(), "{}", common::text(&one));
    let (want_train, want_evals) = ppo_numbers(&out.path().join("embedded").join(run), run);
    let (train, evals) = ppo_numbers(&out.path().join("one").join(run), run);
    // 2 tasks × 4 iterations; an eval point every 2 iterations.
    assert_eq!(want_train.len(), 8);
    assert_eq!(want_evals.len(), 4);
    assert_eq!(train, want_train, "training diverged from the embedded run");
    assert_eq!(
        evals, want_evals,
        "evaluation diverged from the embedded run"
    );

    // Two shards, one per transport: same structure, its own numbers.
    let two = common::maskrl(
        &[
            &[
                "launch",
                config,
                "--out",
                &dir("two"),
                "--actors",
                "1",
                "--shm-actors",
                "1",
            ],
            &common_args[..],
        ]
        .concat(),
    );
    let log = common::text(&two);
    assert!(two.status.success(), "{log}");
    let (train, evals) = ppo_numbers(&out.path().join("two").join(run), run);
    assert_eq!(train.len(), 8, "{log}");
    assert_eq!(evals.len(), 4, "{log}");
    // Its own streams: the comparison above would have seen a difference.
    assert_ne!(train, want_train);
}

/// A launcher killed by SIGKILL takes its children with it: none outlives it.
#[test]
fn the_children_of_a_killed_launcher_do_not_outlive_it() {
    let _turn = one_run_at_a_time();
    let out = tempfile::tempdir().unwrap();
    // The full CT8 run: far longer than this test waits.
    let mut launch = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args(["launch", "ct8", "--actors", "1", "--out"])
        .arg(out.path())
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let manifest = out.path().join("ct8-mask-lc-s86/run.json");
    let deadline = Instant::now() + Duration::from_secs(120);
    let pids: Vec<u32> = loop {
        let pids: Vec<u32> = std::fs::read_to_string(&manifest)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| {
                v["children"].as_array().map(|c| {
                    c.iter()
                        .filter_map(|c| c["pid"].as_u64().map(|p| p as u32))
                        .collect()
                })
            })
            .unwrap_or_default();
        if pids.len() >= 3 {
            break pids;
        }
        assert!(
            Instant::now() < deadline,
            "no learner, evaluator and actor started"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    sigkill(launch.id());
    launch.wait().unwrap();
    let alive = |pid: u32| Path::new(&format!("/proc/{pid}")).exists() && !is_zombie(pid);
    let deadline = Instant::now() + Duration::from_secs(30);
    while pids.iter().any(|&p| alive(p)) {
        assert!(
            Instant::now() < deadline,
            "children {:?} outlived their launcher",
            pids.iter().filter(|&&p| alive(p)).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A child that has exited but not been reaped (its parent is gone: init reaps it soon).
fn is_zombie(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| s.rsplit_once(") ").map(|(_, rest)| rest.starts_with('Z')))
        .unwrap_or(false)
}

/// A launched PPO run on a crowded host (a CPU-bound process beside it) whose learner is
/// SIGKILLed right after a checkpoint within a task: the launcher resumes the learner from
/// it, the surviving actor re-joins and replays its shard's tape (`GetTape`), and the run
/// ends with exactly the embedded run's training points and eval matrix.
#[test]
fn a_killed_ppo_learner_resumes_within_its_task_number_for_number() {
    let _turn = one_run_at_a_time();
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("ct8-ckpt.toml");
    // 2 tasks × 10 iterations at --scale 0.05; a checkpoint every 3 iterations.
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'mask-lc'\nsteps_per_task = 102400\ntrain_tasks = [0, 1]\n\
         [ppo]\ncheckpoint_interval_iterations = 60\n[eval]\ninterval_iterations = 2\n",
    )
    .unwrap();
    let config = config.to_str().unwrap();
    let run = "ct8-mask-lc-s86";
    let dir = |name: &str| out.path().join(name);
    let embedded = common::maskrl(&[
        "run",
        config,
        "--scale",
        "0.05",
        "--out",
        dir("embedded").to_str().unwrap(),
    ]);
    assert!(embedded.status.success(), "{}", common::text(&embedded));

    let mut hog = Command::new("sh")
        .args(["-c", "while :; do :; done"])
        .spawn()
        .unwrap();
    let log_path = out.path().join("launch.log");
    let mut launch = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args(["launch", config, "--scale", "0.05", "--out"])
        .arg(dir("launched"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let run_dir = dir("launched").join(run);
    let state = run_dir.join("checkpoint").join("run_state.json");
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut killed = false;
    let status = loop {
        if let Some(status) = launch.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "the launched run did not finish");
        let within_task_1 = std::fs::read_to_string(&state)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .is_some_and(|s| s["next_task"] == 1 && s["task_frames"].as_u64() > Some(0));
        if !killed
            && within_task_1
            && let Some(pid) = pid_of(&run_dir, "learner")
        {
            sigkill(pid);
            killed = true;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let _ = hog.kill();
    let _ = hog.wait();
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(status.success(), "launch failed:\n{log}");
    assert!(
        killed,
        "the run ended before a checkpoint within task 1:\n{log}"
    );
    assert!(log.contains("replayed from its tape"), "{log}");
    let (want_train, want_evals) = ppo_numbers(&dir("embedded").join(run), run);
    let (train, evals) = ppo_numbers(&run_dir, run);
    assert_eq!(want_train.len(), 20);
    assert_eq!(train, want_train, "training diverged from the embedded run");
    assert_eq!(
        evals, want_evals,
        "evaluation diverged from the embedded run"
    );
}
