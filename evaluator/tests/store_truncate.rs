//! `truncate_after`: the resume protocol's delete of everything past the checkpoint step.

mod support;

use evaluator::store::{BoundaryKind, Inserted, Store, TaskBoundary, Truncated};
use support::{eval_point, records, run_info, train_point};

const N_TASKS: u32 = 2;

/// Eval points 0..8 at steps 512..4096, train points every 256 steps, a boundary pair per 2048
/// steps; run "b" gets the same rows.
fn populated_store(dir: &tempfile::TempDir) -> Store {
    let mut store = Store::open(dir.path().join("s.sqlite")).unwrap();
    for run in ["a", "b"] {
        store.create_run(&run_info(run)).unwrap();
        for e in 0..8 {
            store
                .insert_eval_point(&eval_point(run, e, N_TASKS), &records(e, N_TASKS, 3))
                .unwrap();
        }
        let train: Vec<_> = (1..=16).map(|i| train_point(run, 256 * i, 0)).collect();
        store.insert_train_points(&train).unwrap();
        for (task_k, start, end) in [(0, 0, 2048), (1, 2048, 4096)] {
            for (kind, global_step) in [(BoundaryKind::Start, start), (BoundaryKind::End, end)] {
                let boundary = TaskBoundary {
                    run_id: run.to_string(),
                    task_k,
                    cycle: 0,
                    kind,
                    global_step,
                };
                store.insert_task_boundary(&boundary).unwrap();
            }
        }
    }
    store
}

fn count(dir: &tempfile::TempDir, table: &str, run_id: &str) -> i64 {
    let conn = rusqlite::Connection::open(dir.path().join("s.sqlite")).unwrap();
    let sql = format!("SELECT count(*) FROM {table} WHERE run_id = ?1");
    conn.query_row(&sql, [run_id], |r| r.get(0)).unwrap()
}

#[test]
fn rows_strictly_after_the_step_go_and_rows_at_it_stay() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = populated_store(&dir);
    // Step 2048 is eval point 3, train point 8 and the task-0 End / task-1 Start boundaries.
    let truncated = store.truncate_after("a", 2048).unwrap();
    assert_eq!(
        truncated,
        Truncated {
            eval_points: 4,
            train_points: 8,
            task_boundaries: 1
        }
    );

    let points = store.eval_points("a").unwrap();
    let kept: Vec<u64> = points.iter().map(|(p, _)| p.eval_index).collect();
    assert_eq!(kept, [0, 1, 2, 3]);
    assert!(points.iter().all(|(p, _)| p.global_step <= 2048));
    let steps: Vec<u64> = store
        .train_points("a")
        .unwrap()
        .iter()
        .map(|p| p.global_step)
        .collect();
    assert_eq!(steps, (1..=8).map(|i| 256 * i).collect::<Vec<_>>());
    let boundaries = store.task_boundaries("a").unwrap();
    assert_eq!(boundaries.len(), 3);
    assert_eq!(boundaries.last().unwrap().kind, BoundaryKind::Start);

    // The records and episodes of the deleted points went with them (ON DELETE CASCADE).
    assert_eq!(count(&dir, "eval_records", "a"), 4 * i64::from(N_TASKS));
    assert_eq!(
        count(&dir, "eval_episodes", "a"),
        4 * i64::from(N_TASKS) * 3
    );

    // The other run is untouched.
    assert_eq!(store.eval_points("b").unwrap().len(), 8);
    assert_eq!(store.train_points("b").unwrap().len(), 16);
    assert_eq!(
        count(&dir, "eval_episodes", "b"),
        8 * i64::from(N_TASKS) * 3
    );
}

#[test]
fn after_truncation_the_replay_writes_new_values_at_the_old_indices() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = populated_store(&dir);
    store.truncate_after("a", 2048).unwrap();
    // A resumed ProcGen-style eval gives other values at the same index: accepted now.
    let fresh = records(40, N_TASKS, 3).into_iter().map(|mut r| {
        r.eval_index = 4;
        r
    });
    let fresh: Vec<_> = fresh.collect();
    let inserted = store
        .insert_eval_point(&eval_point("a", 4, N_TASKS), &fresh)
        .unwrap();
    assert_eq!(inserted, Inserted::New);
    assert_eq!(store.eval_points("a").unwrap()[4].1, fresh);
    // Points at or before the checkpoint are still there and replay as no-ops.
    let replay = store.insert_eval_point(&eval_point("a", 3, N_TASKS), &records(3, N_TASKS, 3));
    assert_eq!(replay.unwrap(), Inserted::AlreadyPresent);
}

#[test]
fn truncating_past_the_last_row_or_twice_deletes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = populated_store(&dir);
    assert_eq!(
        store.truncate_after("a", 1 << 40).unwrap(),
        Truncated::default()
    );
    store.truncate_after("a", 1000).unwrap();
    assert_eq!(
        store.truncate_after("a", 1000).unwrap(),
        Truncated::default()
    );
    assert_eq!(store.eval_matrix("a").unwrap().global_steps, [512]);
}

#[test]
fn truncating_to_zero_empties_the_run_but_keeps_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = populated_store(&dir);
    let truncated = store.truncate_after("a", 0).unwrap();
    // The task-0 Start boundary sits at step 0 and stays.
    assert_eq!(
        truncated,
        Truncated {
            eval_points: 8,
            train_points: 16,
            task_boundaries: 3
        }
    );
    assert!(store.eval_points("a").unwrap().is_empty());
    assert_eq!(store.eval_matrix("a").unwrap().n_tasks(), 0);
    assert_eq!(store.run("a").unwrap().info, run_info("a"));
}
