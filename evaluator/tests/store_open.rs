//! Opening: new files, reopening, files that are not stores, schema versions, read-only mode.

mod support;

use evaluator::store::{SCHEMA_VERSION, Store, StoreError};
use support::{eval_point, records, run_info};

#[test]
fn open_creates_a_wal_store_at_the_current_version() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("new.sqlite");
    drop(Store::open(&path).unwrap());
    let conn = rusqlite::Connection::open(&path).unwrap();
    let mode: String = conn
        .query_row("PRAGMA journal_mode", [], |r| r.get(0))
        .unwrap();
    assert_eq!(mode, "wal");
    let version: i64 = conn
        .query_row("SELECT version FROM schema_version", [], |r| r.get(0))
        .unwrap();
    assert_eq!(version, SCHEMA_VERSION);
}

#[test]
fn reopening_keeps_the_data_and_the_version_row() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.sqlite");
    Store::open(&path)
        .unwrap()
        .create_run(&run_info("a"))
        .unwrap();
    let store = Store::open(&path).unwrap();
    assert_eq!(store.run("a").unwrap().info, run_info("a"));
    let conn = rusqlite::Connection::open(&path).unwrap();
    let n_rows: i64 = conn
        .query_row("SELECT count(*) FROM schema_version", [], |r| r.get(0))
        .unwrap();
    assert_eq!(n_rows, 1);
}

#[test]
fn a_garbage_file_is_not_a_database_and_the_error_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("garbage.sqlite");
    std::fs::write(
        &path,
        b"this is not an SQLite file, just some text padded out ".repeat(40),
    )
    .unwrap();
    for result in [Store::open(&path), Store::open_read_only(&path)] {
        let err = result.unwrap_err();
        assert!(matches!(err, StoreError::NotADatabase { .. }), "{err:?}");
        let message = err.to_string();
        assert!(message.contains("garbage.sqlite"), "{message}");
        assert!(
            message.contains("not a readable SQLite database"),
            "{message}"
        );
    }
    // Opening must not have damaged or replaced the file.
    assert!(std::fs::read(&path).unwrap().starts_with(b"this is not"));
}

#[test]
fn another_programs_database_is_not_a_store() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.sqlite");
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch("CREATE TABLE things (x INTEGER)")
        .unwrap();
    drop(conn);
    for result in [Store::open(&path), Store::open_read_only(&path)] {
        let err = result.unwrap_err();
        assert!(matches!(err, StoreError::NotAStore { .. }), "{err:?}");
        assert!(err.to_string().contains("other.sqlite"), "{err}");
    }
}

#[test]
fn a_newer_schema_version_is_refused_by_both_opens() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("future.sqlite");
    drop(Store::open(&path).unwrap());
    let future = SCHEMA_VERSION + 1;
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute("UPDATE schema_version SET version = ?1", [future])
        .unwrap();
    drop(conn);
    for result in [Store::open(&path), Store::open_read_only(&path)] {
        let err = result.unwrap_err();
        match &err {
            StoreError::SchemaTooNew {
                found, supported, ..
            } => {
                assert_eq!((*found, *supported), (future, SCHEMA_VERSION));
            }
            other => panic!("expected SchemaTooNew, got {other:?}"),
        }
        assert!(err.to_string().contains("future.sqlite"), "{err}");
    }
}

#[test]
fn an_empty_file_becomes_a_store_but_is_not_one_read_only() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.sqlite");
    std::fs::write(&path, b"").unwrap();
    let err = Store::open_read_only(&path).unwrap_err();
    assert!(matches!(err, StoreError::NotAStore { .. }), "{err:?}");
    Store::open(&path)
        .unwrap()
        .create_run(&run_info("a"))
        .unwrap();
    assert_eq!(
        Store::open_read_only(&path).unwrap().runs().unwrap().len(),
        1
    );
}

#[test]
fn read_only_open_of_a_missing_file_fails_without_creating_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("missing.sqlite");
    let err = Store::open_read_only(&path).unwrap_err();
    assert!(matches!(err, StoreError::Open { .. }), "{err:?}");
    assert!(err.to_string().contains("missing.sqlite"), "{err}");
    assert!(!path.exists());
}

#[test]
fn open_in_a_missing_directory_is_an_open_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no/such/dir/s.sqlite");
    let err = Store::open(&path).unwrap_err();
    assert!(matches!(err, StoreError::Open { .. }), "{err:?}");
}

#[test]
fn a_read_only_store_refuses_writes_and_keeps_reading() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.sqlite");
    Store::open(&path)
        .unwrap()
        .create_run(&run_info("a"))
        .unwrap();
    let mut store = Store::open_read_only(&path).unwrap();
    let err = store
        .insert_eval_point(&eval_point("a", 0, 2), &records(0, 2, 3))
        .unwrap_err();
    assert!(matches!(err, StoreError::Sqlite { .. }), "{err:?}");
    assert!(err.to_string().contains("readonly"), "{err}");
    assert!(store.eval_points("a").unwrap().is_empty());
}

#[test]
fn reads_of_an_unknown_run_name_it() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path().join("s.sqlite")).unwrap();
    let errors = [
        store.run("nope").unwrap_err(),
        store.eval_points("nope").unwrap_err(),
        store.eval_matrix("nope").unwrap_err(),
        store.train_points("nope").unwrap_err(),
        store.task_boundaries("nope").unwrap_err(),
    ];
    for err in errors {
        assert!(
            matches!(&err, StoreError::UnknownRun { run_id, .. } if run_id == "nope"),
            "{err:?}"
        );
        assert!(err.to_string().contains("\"nope\""), "{err}");
    }
}

#[test]
fn a_version_1_store_reads_read_only_and_gains_the_phase_times_when_opened() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v1.sqlite");
    Store::open(&path)
        .unwrap()
        .create_run(&run_info("a"))
        .unwrap();
    // What the version-1 build wrote: no phase_times (nor inference_records) table, version 1.
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch(
        "DROP TABLE phase_times; DROP TABLE inference_records; \
         UPDATE schema_version SET version = 1;",
    )
    .unwrap();
    drop(conn);
    // Read-only, it reads as it is, with no phase times.
    let old = Store::open_read_only(&path).unwrap();
    assert_eq!(old.run("a").unwrap().info, run_info("a"));
    assert_eq!(old.phase_seconds("a").unwrap(), []);
    let csv = old.dump_csv(dir.path().join("csv")).unwrap();
    assert!(
        csv.iter().all(|f| !f.ends_with("phase_times.csv")),
        "{csv:?}"
    );
    drop(old);
    let mut store = Store::open(&path).unwrap();
    assert_eq!(store.run("a").unwrap().info, run_info("a"));
    store
        .add_phase_seconds("a", &[(evaluator::store::Phase::Update, 1.5)])
        .unwrap();
    assert_eq!(
        store.phase_seconds("a").unwrap(),
        [(evaluator::store::Phase::Update, 1.5)]
    );
}

#[test]
fn a_version_2_store_gains_the_inference_records_when_opened() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v2.sqlite");
    let mut store = Store::open(&path).unwrap();
    store.create_run(&run_info("a")).unwrap();
    store
        .insert_eval_point(&support::eval_point("a", 0, 2), &support::records(0, 2, 3))
        .unwrap();
    drop(store);
    // What the version-2 build wrote: no inference_records table, version 2.
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch("DROP TABLE inference_records; UPDATE schema_version SET version = 2;")
        .unwrap();
    drop(conn);
    let old = Store::open_read_only(&path).unwrap();
    assert_eq!(old.inference_records("a").unwrap(), []);
    drop(old);
    let mut store = Store::open(&path).unwrap();
    let inferred = evaluator::store::InferenceRecord {
        task_k: 0,
        candidates: 1,
        inferred_mean: 0.5,
        accuracy: 1.0,
        decided_at: 0.0,
    };
    store
        .insert_eval_point_inferred(
            &support::eval_point("a", 1, 2),
            &support::records(1, 2, 3),
            std::slice::from_ref(&inferred),
        )
        .unwrap();
    assert_eq!(store.inference_records("a").unwrap(), [(1, inferred)]);
    assert_eq!(store.eval_points("a").unwrap().len(), 2);
}
