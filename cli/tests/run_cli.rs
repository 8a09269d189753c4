//! `maskrl run`, as a user runs it: a short CT8 run end to end into its results store, and the
//! errors bad input gets.

mod common;

use common::{kill_and_resume, maskrl, text};
use evaluator::store::{BoundaryKind, RunStatus, Store};

#[test]
fn a_short_ct8_run_writes_every_task_and_eval_point() {
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().to_str().unwrap();
    // scale 0.02 → ⌈0.02 · 102400 / 512⌉ = 4 iterations per task, 32 in all, eval every 10.
    let run = maskrl(&["run", "ct8", "--scale", "0.02", "--seed", "3", "--out", out]);
    assert!(run.status.success(), "{}", text(&run));
    assert!(text(&run).contains("TPOT"), "{}", text(&run));

    let dir = out_dir.path().join("ct8-mask-lc-s3");
    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    let stored = store.run("ct8-mask-lc-s3").unwrap();
    assert_eq!(stored.status, RunStatus::Completed);
    assert_eq!(stored.info.method, "mask_lc");
    assert!(stored.info.config_toml.contains("scale = 0.02"));

    let matrix = store.eval_matrix("ct8-mask-lc-s3").unwrap();
    assert_eq!(matrix.eval_indices, vec![0, 1, 2]);
    assert_eq!(matrix.global_steps, vec![5120, 10240, 15360]);
    for row in &matrix.means {
        assert_eq!(row.len(), 8, "every task is evaluated at every point");
        assert!(row.iter().all(|m| (0.0..=1.0).contains(m)), "{row:?}");
    }
    let boundaries = store.task_boundaries("ct8-mask-lc-s3").unwrap();
    assert_eq!(boundaries.len(), 16);
    for (k, pair) in boundaries.chunks(2).enumerate() {
        assert_eq!(
            (pair[0].task_k, pair[0].kind),
            (k as u32, BoundaryKind::Start)
        );
        assert_eq!(
            (pair[1].task_k, pair[1].kind),
            (k as u32, BoundaryKind::End)
        );
        assert_eq!(pair[1].global_step - pair[0].global_step, 4 * 512);
    }
    assert_eq!(store.train_points("ct8-mask-lc-s3").unwrap().len(), 32);

    // The same run again refuses to overwrite it.
    let again = maskrl(&["run", "ct8", "--scale", "0.02", "--seed", "3", "--out", out]);
    assert!(!again.status.success());
    assert!(text(&again).contains("--force"), "{}", text(&again));
}

#[test]
fn the_baseline_and_a_single_task_reference_run() {
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().to_str().unwrap();
    let run = maskrl(&[
        "run",
        "ct8",
        "--method",
        "ppo",
        "--scale",
        "0.1",
        "--single-task",
        "2",
        "--out",
        out,
    ]);
    assert!(run.status.success(), "{}", text(&run));
    let db = out_dir.path().join("ct8-ppo-s86-single2/results.sqlite");
    let store = Store::open_read_only(db).unwrap();
    let boundaries = store.task_boundaries("ct8-ppo-s86-single2").unwrap();
    assert_eq!(boundaries.len(), 2);
    assert!(boundaries.iter().all(|b| b.task_k == 2));
    // 20 iterations, eval every 10: two points, each over all 8 tasks.
    let matrix = store.eval_matrix("ct8-ppo-s86-single2").unwrap();
    assert_eq!(matrix.means.len(), 2);
    assert_eq!(matrix.means[0].len(), 8);
}

#[test]
fn bad_input_names_the_field_and_the_value() {
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (
            &["run", "ct8", "--method", "mask-xx", "--out", out],
            "mask-xx",
        ),
        (&["run", "ct8", "--scale=-1", "--out", out], "scale"),
        (
            &["run", "ct8", "--single-task", "8", "--out", out],
            "--single-task 8",
        ),
        (
            &["run", "no-such-config.toml", "--out", out],
            "no-such-config.toml",
        ),
        (&["run", "ct8", "--set", "ppo.lrr=1", "--out", out], "lrr"),
        (
            &["run", "ct8", "--set", "ppo.gamma=2", "--out", out],
            "ppo.gamma",
        ),
    ];
    for (args, needle) in cases {
        let run = maskrl(args);
        assert!(!run.status.success(), "{args:?} succeeded");
        assert!(text(&run).contains(needle), "{args:?}: {}", text(&run));
    }
    let bad = out_dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        "curriculum = 'ct8'\nmethod = 'mask-lc'\n[ppo]\ngamma = 2.0\n",
    )
    .unwrap();
    let run = maskrl(&["run", bad.to_str().unwrap(), "--out", out]);
    assert!(!run.status.success());
    assert!(
        text(&run).contains("ppo.gamma") && text(&run).contains('2'),
        "{}",
        text(&run)
    );
}

/// `--set` overrides reach the run and its recorded config, and a resume keeps them.
#[test]
fn set_overrides_are_applied_and_recorded() {
    let out = tempfile::tempdir().unwrap();
    let sets = [
        "--set",
        "ppo.lr=3e-4",
        "--set",
        "eval.episodes=2",
        "--set",
        "eval.interval_iterations=2",
        "--set",
        "train_tasks=[0]",
    ];
    let args = [&short_args("ct8", out.path())[..], &sets[..]].concat();
    let run = maskrl(&args);
    assert!(run.status.success(), "{}", text(&run));
    let dir = out.path().join("ct8-mask-lc-s5");
    let stored = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let cfg = learner::config::RunConfig::from_toml(&stored).unwrap();
    assert_eq!((cfg.ppo.lr, cfg.eval.episodes), (3e-4, 2));
    assert_eq!(cfg.train_tasks, Some(vec![0]));
    let store = evaluator::store::Store::open_read_only(dir.join("results.sqlite")).unwrap();
    let matrix = store.eval_matrix("ct8-mask-lc-s5").unwrap();
    // One task trained for 4 iterations, an eval point every 2.
    assert_eq!(matrix.means.len(), 2);
    assert_eq!(store.train_points("ct8-mask-lc-s5").unwrap().len(), 4);
    let resume = maskrl(&[
        "run",
        "--resume",
        dir.to_str().unwrap(),
        "--set",
        "ppo.lr=1e-3",
    ]);
    assert!(!resume.status.success());
    assert!(text(&resume).contains("--set"), "{}", text(&resume));
}

/// `maskrl run` of a short CT8 `config` (4 iterations per task) into `out`.
fn short_args<'a>(config: &'a str, out: &'a std::path::Path) -> [&'a str; 8] {
    let out = out.to_str().unwrap();
    [
        "run", config, "--scale", "0.02", "--seed", "5", "--out", out,
    ]
}

/// Runs the short CT8 config into `out` and returns its run folder.
fn short_run(out: &std::path::Path) -> std::path::PathBuf {
    let run = maskrl(&short_args("ct8", out));
    assert!(run.status.success(), "{}", text(&run));
    out.join("ct8-mask-lc-s5")
}

fn eval_rows(dir: &std::path::Path) -> Vec<(u64, Vec<f64>)> {
    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    let m = store.eval_matrix("ct8-mask-lc-s5").unwrap();
    m.global_steps.into_iter().zip(m.means).collect()
}

#[test]
fn a_run_killed_at_a_task_end_or_within_a_task_resumes_to_the_uninterrupted_result() {
    // Checkpoints within tasks (the default, every iteration at this scale) do not change
    // the numbers: the reference has them, the first killed run not.
    let reference = tempfile::tempdir().unwrap();
    let whole = short_run(reference.path());
    let task_ends_only = reference.path().join("ct8-task-ends.toml");
    let shipped =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/ct8.toml"))
            .unwrap();
    assert!(shipped.contains("[ppo]\n"));
    std::fs::write(
        &task_ends_only,
        shipped.replace("[ppo]\n", "[ppo]\ncheckpoint_interval_iterations = 0\n"),
    )
    .unwrap();

    let (at_task_end, within_task) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let dirs = [at_task_end.path(), within_task.path()].map(|p| p.join("ct8-mask-lc-s5"));
    let config = task_ends_only.to_str().unwrap();
    kill_and_resume(&short_args(config, at_task_end.path()), &dirs[0], |v| {
        v["next_task"].as_u64() >= Some(3)
    });
    let (at, log) = kill_and_resume(&short_args("ct8", within_task.path()), &dirs[1], |v| {
        v["next_task"].as_u64() >= Some(2) && v["task_frames"].as_u64() > Some(0)
    });
    assert!(log.contains("resumed within the task"), "{at}: {log}");
    for dir in dirs {
        assert_eq!(eval_rows(&dir), eval_rows(&whole));
        for file in ["bank.safetensors", "trainer.safetensors", "run_state.json"] {
            let a = std::fs::read(whole.join("checkpoint").join(file)).unwrap();
            let b = std::fs::read(dir.join("checkpoint").join(file)).unwrap();
            assert!(a == b, "{file} differs after the resume");
        }
        let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
        assert_eq!(
            store.run("ct8-mask-lc-s5").unwrap().status,
            RunStatus::Completed
        );
        let steps: Vec<u64> = store
            .train_points("ct8-mask-lc-s5")
            .unwrap()
            .iter()
            .map(|p| p.global_step)
            .collect();
        assert_eq!(steps, (1..=32).map(|i| i * 512).collect::<Vec<u64>>());
        assert_eq!(store.task_boundaries("ct8-mask-lc-s5").unwrap().len(), 16);
    }
}

#[test]
fn an_impala_run_killed_within_a_task_resumes_from_its_mid_task_checkpoint() {
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("ct8-impala.toml");
    // 20,480 frames (32 learner steps) per task, a checkpoint every 4,096 frames within it.
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'mask-ri'\nalgorithm = 'impala'\nsteps_per_task = 102400\n\
         [impala]\nn_actors = 2\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 10240\n\
         checkpoint_interval_steps = 20480\n",
    )
    .unwrap();
    let run = "ct8-mask-ri-s86";
    let dir = out.path().join(run);
    let (mid_task, log) = kill_and_resume(
        &[
            "run",
            config.to_str().unwrap(),
            "--scale",
            "0.2",
            "--out",
            out.path().to_str().unwrap(),
        ],
        &dir,
        |v| v["next_task"].as_u64() >= Some(2) && v["task_frames"].as_u64() > Some(0),
    );
    assert!(log.contains("task_frames="), "{log}");
    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(run).unwrap().status, RunStatus::Completed);
    // The resumed task keeps its one start boundary; every learner step and eval point is
    // there once.
    let boundaries = store.task_boundaries(run).unwrap();
    assert_eq!(boundaries.len(), 16, "{mid_task}: {boundaries:?}");
    let steps: Vec<u64> = store
        .train_points(run)
        .unwrap()
        .iter()
        .map(|p| p.global_step)
        .collect();
    assert_eq!(steps, (1..=8 * 32).map(|i| i * 640).collect::<Vec<u64>>());
    let matrix = store.eval_matrix(run).unwrap();
    let n = matrix.eval_indices.len() as u64;
    assert_eq!(matrix.eval_indices, (0..n).collect::<Vec<u64>>());
    assert!(matrix.global_steps.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn resume_rejects_another_config_and_a_corrupt_checkpoint() {
    let out = tempfile::tempdir().unwrap();
    let dir = short_run(out.path());
    let d = dir.to_str().unwrap();

    let other = maskrl(&["run", "ct8", "--scale", "0.5", "--resume", d]);
    assert!(!other.status.success());
    assert!(text(&other).contains("another config"), "{}", text(&other));
    let override_seed = maskrl(&["run", "--resume", d, "--seed", "9"]);
    assert!(!override_seed.status.success());
    assert!(
        text(&override_seed).contains("--seed"),
        "{}",
        text(&override_seed)
    );

    let before = eval_rows(&dir);
    let trainer = dir.join("checkpoint/trainer.safetensors");
    let bytes = std::fs::read(&trainer).unwrap();
    std::fs::write(&trainer, &bytes[..bytes.len() / 2]).unwrap();
    let corrupt = maskrl(&["run", "--resume", d]);
    assert!(!corrupt.status.success());
    assert!(
        text(&corrupt).contains("trainer.safetensors"),
        "{}",
        text(&corrupt)
    );
    assert_eq!(eval_rows(&dir), before, "a failed resume changed the store");
}

/// A CT8 run on the IMPALA learner with two actor threads at `--scale 0.05` (5,120 frames a
/// task), `impala_extra` appended to its `[impala]` table; returns its results store.
fn short_ct8_impala_run(out: &std::path::Path, method: &str, impala_extra: &str) -> Store {
    let config = out.join("ct8-impala.toml");
    std::fs::write(
        &config,
        format!(
            "curriculum = 'ct8'\nmethod = '{method}'\nalgorithm = 'impala'\n\
             steps_per_task = 102400\n[impala]\nn_actors = 2\nenvs_per_actor = 8\n\
             batch_size = 32\neval_interval_steps = 10240\n{impala_extra}"
        ),
    )
    .unwrap();
    let run = maskrl(&[
        "run",
        config.to_str().unwrap(),
        "--scale",
        "0.05",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run));
    Store::open_read_only(out.join(format!("ct8-{method}-s86/results.sqlite"))).unwrap()
}

#[test]
fn an_impala_run_trains_every_task_with_async_actors() {
    let out = tempfile::tempdir().unwrap();
    let store = short_ct8_impala_run(out.path(), "mask-ri", "");
    // 0.05 · 102,400 = 5,120 frames per task = 8 learner steps of 20 × 32 frames.
    let train = store.train_points("ct8-mask-ri-s86").unwrap();
    assert_eq!(train.len(), 8 * 8);
    assert!(train.iter().all(|p| p.losses.contains_key("mean_rho")
        && p.losses.contains_key("policy_lag")
        && p.losses["total"].is_finite()));
    // One eval point at the first learner step of each task (the interval, 512 frames
    // after scaling, is crossed again within the task as well).
    let matrix = store.eval_matrix("ct8-mask-ri-s86").unwrap();
    let boundaries = store.task_boundaries("ct8-mask-ri-s86").unwrap();
    assert_eq!(boundaries.len(), 16);
    for k in 0..8u64 {
        let start = 5120 * k;
        assert!(
            matrix.global_steps.contains(&(start + 640)),
            "no eval point at the first learner step of task {k}: {:?}",
            matrix.global_steps
        );
    }
    assert!(matrix.means.iter().all(|row| row.len() == 8));
    // Every task, and so the run, ends on an eval point.
    for k in 1..=8u64 {
        assert!(
            matrix.global_steps.contains(&(5120 * k)),
            "{:?}",
            matrix.global_steps
        );
    }
}

#[test]
fn an_impala_run_with_a_lag_cap_learns_only_from_fresh_enough_unrolls() {
    let out = tempfile::tempdir().unwrap();
    // No lag allowed: every unroll acted with an older policy than the learner's is dropped,
    // and the run still makes all its steps from fresh ones.
    let store = short_ct8_impala_run(out.path(), "ppo", "max_policy_lag = 0\n");
    let train = store.train_points("ct8-ppo-s86").unwrap();
    assert_eq!(train.len(), 8 * 8);
    let lags: Vec<f64> = train.iter().map(|p| p.losses["policy_lag"]).collect();
    assert!(lags.iter().all(|&l| l == 0.0), "{lags:?}");
}

#[test]
fn a_procgen_smoke_run_evaluates_all_twelve_tasks() {
    if envs::procgen::library_path().is_err()
        && std::env::var("MASKRL_SKIP_PROCGEN").as_deref() == Ok("1")
    {
        eprintln!("SKIP (MASKRL_SKIP_PROCGEN=1): no libenv.so");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("procgen-smoke.toml");
    // The shipped curriculum, cut down: two train tasks, tiny batches, short eval episodes.
    std::fs::write(
        &config,
        "curriculum = 'procgen'\nmethod = 'mask-lc'\nalgorithm = 'impala'\n\
         steps_per_task = 5000000\ntrain_tasks = [0, 2]\n\
         mask_slots = [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]\n\
         [impala]\nn_actors = 1\nenvs_per_actor = 2\nunroll_len = 5\nbatch_size = 2\n\
         eval_interval_steps = 5000000\n[eval]\nepisodes = 1\nmax_episode_steps = 20\n",
    )
    .unwrap();
    // 4e-6 · 5M = 20 frames per task: two learner steps of 5 × 2 frames.
    let run = maskrl(&[
        "run",
        config.to_str().unwrap(),
        "--scale",
        "0.000004",
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run));
    let store =
        Store::open_read_only(out.path().join("procgen-mask-lc-s86/results.sqlite")).unwrap();
    let matrix = store.eval_matrix("procgen-mask-lc-s86").unwrap();
    // An eval point at the first and the last learner step of each visit, over all 12 tasks.
    assert_eq!(matrix.global_steps, vec![10, 20, 30, 40]);
    assert!(matrix.means.iter().all(|row| row.len() == 12));
    let boundaries = store.task_boundaries("procgen-mask-lc-s86").unwrap();
    let trained: Vec<u32> = boundaries.iter().map(|b| b.task_k).collect();
    assert_eq!(trained, vec![0, 0, 2, 2]);
    assert_eq!(store.train_points("procgen-mask-lc-s86").unwrap().len(), 4);
    // ProcGen has no expert: the metrics leave time-to-X% out instead of failing.
    let dir = out.path().join("procgen-mask-lc-s86");
    let metrics = maskrl(&["metrics", dir.to_str().unwrap()]);
    assert!(metrics.status.success(), "{}", text(&metrics));
    assert!(
        text(&metrics).contains("fruitbot (0 levels from 0, easy)"),
        "{}",
        text(&metrics)
    );
    assert!(
        text(&metrics).contains("CORA isolated forgetting, cycle 1"),
        "{}",
        text(&metrics)
    );
    // CORA's cells on the test tasks: stints (0, 20) and (20, 40), eval points 10 to 40; the
    // regions' bounds are strict, so the task-end points at 20 and 40 fall in neither stint.
    // Z(dodgeball ← climber) reads the point at 10 both during climber and as the first
    // point: exactly 0. F(climber ← dodgeball) = point 10 − point 30: a number.
    let json = maskrl(&["metrics", dir.to_str().unwrap(), "--json"]);
    assert!(json.status.success(), "{}", text(&json));
    let m: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    let cora = &m["cora"];
    assert_eq!(cora["rows"], serde_json::json!(["climber", "dodgeball"]));
    assert_eq!(
        cora["zero_shot_transfer"],
        serde_json::json!([[null, null], [0.0, null]])
    );
    let f = &cora["forgetting"];
    assert!(f[0][1].is_f64() && f[0][0].is_null() && f[1] == serde_json::json!([null, null]));
    let tables = maskrl(&["report", "tables", dir.to_str().unwrap()]);
    assert!(tables.status.success(), "{}", text(&tables));
    assert!(
        !text(&tables).contains("Training steps to reach"),
        "{}",
        text(&tables)
    );
    assert!(
        text(&tables).contains("CORA isolated zero-shot forward transfer"),
        "{}",
        text(&tables)
    );
}

#[test]
fn a_second_cycle_revisits_every_task() {
    let out = tempfile::tempdir().unwrap();
    let run = maskrl(&[
        "run",
        "ct8",
        "--scale",
        "0.01",
        "--cycles",
        "2",
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run));
    let store = Store::open_read_only(out.path().join("ct8-mask-lc-s86/results.sqlite")).unwrap();
    let boundaries = store.task_boundaries("ct8-mask-lc-s86").unwrap();
    assert_eq!(boundaries.len(), 2 * 2 * 8);
    for (i, pair) in boundaries.chunks(2).enumerate() {
        assert_eq!(pair[0].task_k as usize, i % 8);
        assert_eq!(pair[0].cycle as usize, i / 8);
        assert_eq!(
            (pair[0].kind, pair[1].kind),
            (BoundaryKind::Start, BoundaryKind::End)
        );
    }
    // ⌈0.01 · 102400 / 512⌉ = 2 iterations per visit.
    assert_eq!(store.train_points("ct8-mask-lc-s86").unwrap().len(), 32);
}

#[test]
fn tensorboard_events_are_written_while_the_run_goes_on() {
    let out = tempfile::tempdir().unwrap();
    let run = maskrl(&[
        "run",
        "ct8",
        "--scale",
        "0.02",
        "--tensorboard",
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run));
    let dir = out.path().join("ct8-mask-lc-s86");
    let files: Vec<_> = std::fs::read_dir(dir.join("tensorboard"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let events = stats::tensorboard::read_events(&std::fs::read(&files[0]).unwrap()).unwrap();
    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    let matrix = store.eval_matrix("ct8-mask-lc-s86").unwrap();
    let eval: Vec<(u64, f32)> = events
        .iter()
        .flat_map(|e| {
            e.scalars
                .iter()
                .map(move |(tag, v)| (e.step as u64, tag, *v))
        })
        .filter(|(_, tag, _)| tag.as_str() == "eval/d3t0")
        .map(|(step, _, v)| (step, v))
        .collect();
    let want: Vec<(u64, f32)> = matrix
        .global_steps
        .iter()
        .zip(&matrix.means)
        .map(|(&s, row)| (s, row[0] as f32))
        .collect();
    assert_eq!(eval, want, "every eval point of task 0, once, in order");
    let train = events
        .iter()
        .filter(|e| e.scalars.iter().any(|(t, _)| t == "train/fps"))
        .count();
    assert_eq!(train, store.train_points("ct8-mask-lc-s86").unwrap().len());
}
