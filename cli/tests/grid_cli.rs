//! `maskrl grid`: a small grid runs every lifelong run and reference to completion, prints
//! the tables, and a second call finds nothing to do; a run left unfinished is resumed.

mod common;

use evaluator::store::{Phase, RunStatus, Store};

#[test]
fn a_grid_runs_once_resumes_what_is_unfinished_and_prints_its_tables() {
    let out = tempfile::tempdir().unwrap();
    let runs = out.path().join("runs");
    let grid = out.path().join("tiny.toml");
    std::fs::write(
        &grid,
        format!(
            "out_dir = {:?}\nconfigs = [\"ct8\"]\nmethods = [\"ppo\", \"mask-lc\"]\nseeds = [3, 4]\n\
             scale = 0.01\nset = [\"train_tasks=[0, 1]\", \"eval.interval_iterations=1\"]\n",
            runs.display().to_string()
        ),
    )
    .unwrap();
    let grid = grid.to_str().unwrap();
    let first = common::maskrl(&["grid", grid, "--jobs", "2"]);
    let log = common::text(&first);
    assert!(first.status.success(), "{log}");
    // Two lifelong runs and a reference per trained task, per seed.
    let names = [
        "ct8-ppo-s3",
        "ct8-mask-lc-s3",
        "ct8-ppo-s3-single0",
        "ct8-ppo-s3-single1",
        "ct8-ppo-s4",
        "ct8-mask-lc-s4",
        "ct8-ppo-s4-single0",
        "ct8-ppo-s4-single1",
    ];
    for name in names {
        let store = Store::open_read_only(runs.join(name).join("results.sqlite")).unwrap();
        assert_eq!(
            store.run(name).unwrap().status,
            RunStatus::Completed,
            "{name}"
        );
    }
    assert!(log.contains("TPOT"), "no tables printed:\n{log}");
    assert!(log.contains("Wall time per run"), "no cost split:\n{log}");
    assert!(
        log.contains("ours beside the paper's"),
        "no paper tables:\n{log}"
    );
    // Where each run's time went, learner and evaluator.
    let store = Store::open_read_only(runs.join("ct8-mask-lc-s3").join("results.sqlite")).unwrap();
    let phases = store.phase_seconds("ct8-mask-lc-s3").unwrap();
    for p in [
        Phase::Rollout,
        Phase::Update,
        Phase::Bookkeeping,
        Phase::Eval,
    ] {
        assert!(
            phases.iter().any(|(q, s)| *q == p && *s > 0.0),
            "{p:?}: {phases:?}"
        );
    }
    assert!(log.contains("8 runs (0 done)"), "{log}");
    // Two seeds a method: the significance tests run, and the paper report sets them beside
    // the appendix's values.
    // The grid's out_dir stands for its run folders (its logs/ is passed over).
    let paper = common::maskrl(&["report", "paper", runs.to_str().unwrap()]);
    let report = common::text(&paper);
    assert!(paper.status.success(), "{report}");
    assert!(report.contains("| CT8 | ppo | 2, 2 |"), "{report}");
    assert!(report.contains("[544.80, 563.00]"), "{report}");
    assert!(report.contains("tested comparisons agree"), "{report}");
    assert!(
        report.contains("CT8: forward transfer per task"),
        "{report}"
    );
    assert!(report.contains("| mask-lc |"), "{report}");

    // Mark one run unfinished, as a kill leaves it: the grid resumes it and only it.
    let name = "ct8-mask-lc-s3";
    let mut store = Store::open(runs.join(name).join("results.sqlite")).unwrap();
    store.finish_run(name, RunStatus::Running).unwrap();
    drop(store);
    let dry = common::maskrl(&["grid", grid, "--dry-run"]);
    let dry_log = common::text(&dry);
    assert!(dry_log.contains("8 runs (7 done)"), "{dry_log}");
    assert!(dry_log.contains("Resume"), "{dry_log}");
    let second = common::maskrl(&["grid", grid]);
    let log = common::text(&second);
    assert!(second.status.success(), "{log}");
    assert!(log.contains(&format!("done   {name}")), "{log}");
    // Not a terminal: each line carries the progress the bar would show, counted over the
    // one run this invocation trains (its two tasks; the seven runs done before, ten visits,
    // are not its work).
    assert!(log.contains("[2 of 2 task visits this time"), "{log}");
    assert!(log.contains(", eta 0s]"), "{log}");
    assert!(!log.contains("done   ct8-ppo-s3 "), "{log}");
    let store = Store::open_read_only(runs.join(name).join("results.sqlite")).unwrap();
    assert_eq!(store.run(name).unwrap().status, RunStatus::Completed);
}
