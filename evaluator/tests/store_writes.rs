//! Write rules: idempotent replays, conflicts, and bad input refused with a named field (and
//! nothing written).

mod support;

use evaluator::store::{
    BoundaryKind, EvalRecord, InferenceRecord, Inserted, Store, StoreError, TaskBoundary,
};
use support::{eval_point, records, run_info, train_point};

fn store_with_run() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::open(dir.path().join("s.sqlite")).unwrap();
    store.create_run(&run_info("a")).unwrap();
    (dir, store)
}

/// The field named by an `InvalidInput` error; panics (failing the test) on any other error.
fn invalid_field(err: StoreError) -> String {
    match err {
        StoreError::InvalidInput { field, .. } => field,
        other => panic!("expected InvalidInput, got {other:?}"),
    }
}

#[test]
fn create_run_is_idempotent_and_refuses_different_metadata() {
    let (_dir, mut store) = store_with_run();
    assert_eq!(
        store.create_run(&run_info("a")).unwrap(),
        Inserted::AlreadyPresent
    );
    let mut changed = run_info("a");
    changed.config_toml.push_str("extra = 1\n");
    let err = store.create_run(&changed).unwrap_err();
    assert!(
        matches!(
            err,
            StoreError::ConflictingRun {
                field: "config_toml",
                ..
            }
        ),
        "{err:?}"
    );
    assert_eq!(store.run("a").unwrap().info, run_info("a"));
    let mut empty = run_info("");
    empty.run_id.clear();
    assert_eq!(
        invalid_field(store.create_run(&empty).unwrap_err()),
        "run_id"
    );
}

#[test]
fn an_identical_eval_point_replay_is_a_no_op_even_with_another_wall_time() {
    let (_dir, mut store) = store_with_run();
    let point = eval_point("a", 0, 3);
    assert_eq!(
        store.insert_eval_point(&point, &records(0, 3, 5)).unwrap(),
        Inserted::New
    );
    let mut replay = point.clone();
    replay.wall_time_s += 100.0;
    let again = store.insert_eval_point(&replay, &records(0, 3, 5)).unwrap();
    assert_eq!(again, Inserted::AlreadyPresent);
    let points = store.eval_points("a").unwrap();
    assert_eq!(points.len(), 1);
    assert_eq!(
        points[0].0.wall_time_s, point.wall_time_s,
        "the first write is kept"
    );
}

#[test]
fn a_different_eval_point_at_a_stored_index_is_a_conflict_naming_the_field() {
    let (_dir, mut store) = store_with_run();
    store
        .insert_eval_point(&eval_point("a", 0, 3), &records(0, 3, 5))
        .unwrap();

    let mut version = eval_point("a", 0, 3);
    version.policy_version += 1;
    let mut values = records(0, 3, 5);
    values[2] = EvalRecord::new(0, 2, vec![9.0; 5]);
    let cases = [
        (version, records(0, 3, 5), "policy_version"),
        (
            eval_point("a", 0, 3),
            values,
            "records[task 2].episode_returns",
        ),
    ];
    for (point, recs, expected) in cases {
        match store.insert_eval_point(&point, &recs).unwrap_err() {
            StoreError::ConflictingEvalPoint {
                field,
                eval_index: 0,
                ..
            } => {
                assert_eq!(field, expected)
            }
            other => panic!("expected ConflictingEvalPoint, got {other:?}"),
        }
    }
    assert_eq!(store.eval_points("a").unwrap()[0].1, records(0, 3, 5));
}

#[test]
fn bad_eval_points_are_refused_naming_the_field_and_nothing_is_written() {
    let (_dir, mut store) = store_with_run();
    let point = eval_point("a", 0, 3);
    let good = records(0, 3, 5);
    let with = |edit: fn(&mut Vec<EvalRecord>)| {
        let mut recs = good.clone();
        edit(&mut recs);
        recs
    };
    let cases: Vec<(Vec<EvalRecord>, &str)> = vec![
        (vec![], "records"),
        (with(|r| drop(r.remove(1))), "records.task_k"),
        (with(|r| r[2].task_k = 0), "records.task_k"),
        (with(|r| r[1].eval_index = 9), "records[task 1].eval_index"),
        (
            with(|r| r[0] = EvalRecord::new(0, 0, vec![])),
            "records[task 0].episode_returns",
        ),
        (
            with(|r| r[2].episode_returns[3] = f64::NAN),
            "records[task 2].episode_returns[3]",
        ),
        (
            with(|r| r[1].episode_returns[0] = f64::INFINITY),
            "records[task 1].episode_returns[0]",
        ),
        (with(|r| r[0].mean += 0.5), "records[task 0].mean"),
    ];
    for (recs, expected) in cases {
        let err = store.insert_eval_point(&point, &recs).unwrap_err();
        assert_eq!(invalid_field(err), expected);
    }

    let mut bad_train_task = point.clone();
    bad_train_task.train_task_k = 3;
    let err = store.insert_eval_point(&bad_train_task, &good).unwrap_err();
    assert_eq!(invalid_field(err), "train_task_k");
    let mut huge = point.clone();
    huge.policy_version = u64::MAX;
    let err = store.insert_eval_point(&huge, &good).unwrap_err();
    assert!(err.to_string().contains(&u64::MAX.to_string()), "{err}");
    assert_eq!(invalid_field(err), "policy_version");
    let mut nan_time = point.clone();
    nan_time.wall_time_s = f64::NAN;
    assert_eq!(
        invalid_field(store.insert_eval_point(&nan_time, &good).unwrap_err()),
        "wall_time_s"
    );

    assert!(store.eval_points("a").unwrap().is_empty());
}

#[test]
fn every_eval_point_of_a_run_covers_the_same_tasks() {
    let (_dir, mut store) = store_with_run();
    store
        .insert_eval_point(&eval_point("a", 0, 3), &records(0, 3, 2))
        .unwrap();
    let err = store
        .insert_eval_point(&eval_point("a", 1, 3), &records(1, 4, 2))
        .unwrap_err();
    let message = err.to_string();
    assert_eq!(invalid_field(err), "records");
    assert!(message.contains("has 3 tasks per point"), "{message}");
    assert_eq!(store.eval_matrix("a").unwrap().eval_indices, [0]);
}

#[test]
fn writes_for_an_unknown_run_are_refused() {
    let (_dir, mut store) = store_with_run();
    let boundary = TaskBoundary {
        run_id: "ghost".to_string(),
        task_k: 0,
        cycle: 0,
        kind: BoundaryKind::Start,
        global_step: 0,
    };
    let errors = [
        store
            .insert_eval_point(&eval_point("ghost", 0, 2), &records(0, 2, 2))
            .unwrap_err(),
        store
            .insert_train_points(&[train_point("ghost", 10, 0)])
            .unwrap_err(),
        store.insert_task_boundary(&boundary).unwrap_err(),
        store.truncate_after("ghost", 0).unwrap_err(),
        store
            .finish_run("ghost", evaluator::store::RunStatus::Completed)
            .unwrap_err(),
    ];
    for err in errors {
        assert!(
            matches!(&err, StoreError::UnknownRun { run_id, .. } if run_id == "ghost"),
            "{err:?}"
        );
    }
}

#[test]
fn a_train_batch_with_one_bad_point_writes_none_of_it() {
    let (_dir, mut store) = store_with_run();
    let mut bad = train_point("a", 300, 0);
    bad.losses.insert("losses/entropy".to_string(), f64::NAN);
    let batch = [train_point("a", 100, 0), train_point("a", 200, 0), bad];
    let err = store.insert_train_points(&batch).unwrap_err();
    assert_eq!(invalid_field(err), "losses[\"losses/entropy\"]");
    // An unknown run in the middle of a batch rolls the whole batch back, too.
    let batch = [train_point("a", 100, 0), train_point("ghost", 200, 0)];
    assert!(matches!(
        store.insert_train_points(&batch),
        Err(StoreError::UnknownRun { .. })
    ));
    assert!(store.train_points("a").unwrap().is_empty());
}

#[test]
fn a_train_point_replay_replaces_the_stored_one() {
    let (_dir, mut store) = store_with_run();
    store
        .insert_train_points(&[train_point("a", 100, 0)])
        .unwrap();
    let mut replay = train_point("a", 100, 0);
    replay.fps = 1.0;
    store.insert_train_points(&[replay.clone()]).unwrap();
    assert_eq!(store.train_points("a").unwrap(), [replay]);
}

#[test]
fn a_task_boundary_replay_is_a_no_op_and_another_step_a_conflict() {
    let (_dir, mut store) = store_with_run();
    let start = TaskBoundary {
        run_id: "a".to_string(),
        task_k: 1,
        cycle: 2,
        kind: BoundaryKind::Start,
        global_step: 4096,
    };
    assert_eq!(store.insert_task_boundary(&start).unwrap(), Inserted::New);
    assert_eq!(
        store.insert_task_boundary(&start).unwrap(),
        Inserted::AlreadyPresent
    );
    let moved = TaskBoundary {
        global_step: 5000,
        ..start.clone()
    };
    let err = store.insert_task_boundary(&moved).unwrap_err();
    assert!(
        matches!(
            err,
            StoreError::ConflictingTaskBoundary {
                stored_step: 4096,
                new_step: 5000,
                ..
            }
        ),
        "{err:?}"
    );
    let end = TaskBoundary {
        kind: BoundaryKind::End,
        global_step: 5000,
        ..start.clone()
    };
    assert_eq!(store.insert_task_boundary(&end).unwrap(), Inserted::New);
    assert_eq!(store.task_boundaries("a").unwrap(), [start, end]);
}

#[test]
fn phase_seconds_add_up_over_writes_and_bad_values_are_refused_by_name() {
    use evaluator::store::Phase;
    let (_dir, mut store) = store_with_run();
    store
        .add_phase_seconds("a", &[(Phase::Rollout, 1.0), (Phase::Update, 2.0)])
        .unwrap();
    store
        .add_phase_seconds("a", &[(Phase::Update, 0.5), (Phase::Eval, 3.0)])
        .unwrap();
    assert_eq!(
        store.phase_seconds("a").unwrap(),
        [
            (Phase::Rollout, 1.0),
            (Phase::Update, 2.5),
            (Phase::Eval, 3.0)
        ]
    );
    for bad in [-1.0, f64::NAN, f64::INFINITY] {
        let err = store
            .add_phase_seconds("a", &[(Phase::Rollout, 1.0), (Phase::EvalWait, bad)])
            .unwrap_err();
        assert_eq!(invalid_field(err), "phase_times[eval_wait].seconds");
    }
    assert_eq!(store.phase_seconds("a").unwrap()[0], (Phase::Rollout, 1.0));
    assert!(matches!(
        store.add_phase_seconds("nobody", &[(Phase::Rollout, 1.0)]),
        Err(StoreError::UnknownRun { .. })
    ));
}

fn inferred(task_k: u32, accuracy: f64) -> InferenceRecord {
    InferenceRecord {
        task_k,
        candidates: 2,
        inferred_mean: 0.25 * f64::from(task_k),
        accuracy,
        decided_at: 1.5,
    }
}

#[test]
fn inference_records_go_with_their_point_and_bad_ones_write_nothing() {
    let (_dir, mut store) = store_with_run();
    let rows = [inferred(0, 1.0), inferred(1, 0.5)];
    store
        .insert_eval_point_inferred(&eval_point("a", 0, 3), &records(0, 3, 2), &rows)
        .unwrap();
    assert_eq!(
        store.inference_records("a").unwrap(),
        rows.iter().map(|r| (0, r.clone())).collect::<Vec<_>>()
    );
    // Each bad record names its field, and neither the point nor its records are written.
    let bad = [
        (
            vec![inferred(0, 1.0), inferred(0, 1.0)],
            "inferred[1].task_k",
        ),
        (vec![inferred(3, 1.0)], "inferred[0].task_k"),
        (vec![inferred(1, 1.5)], "inferred[0].accuracy"),
        (
            vec![InferenceRecord {
                inferred_mean: f64::NAN,
                ..inferred(1, 1.0)
            }],
            "inferred[0].inferred_mean",
        ),
        (
            vec![InferenceRecord {
                candidates: 0,
                ..inferred(1, 1.0)
            }],
            "inferred[0].candidates",
        ),
        (
            vec![InferenceRecord {
                decided_at: -1.0,
                ..inferred(1, 1.0)
            }],
            "inferred[0].decided_at",
        ),
    ];
    for (rows, field) in bad {
        let err = store
            .insert_eval_point_inferred(&eval_point("a", 1, 3), &records(1, 3, 2), &rows)
            .unwrap_err();
        assert_eq!(invalid_field(err), field);
    }
    assert_eq!(store.eval_points("a").unwrap().len(), 1);
    assert_eq!(store.inference_records("a").unwrap().len(), 2);
    // A truncation takes the records with their point.
    store
        .insert_eval_point_inferred(
            &eval_point("a", 1, 3),
            &records(1, 3, 2),
            &[inferred(2, 0.0)],
        )
        .unwrap();
    let step = eval_point("a", 0, 3).global_step;
    store.truncate_after("a", step).unwrap();
    assert_eq!(store.inference_records("a").unwrap().len(), 2);
}
