//! The on-disk schema, its version and the migrations that bring an older store up to date.
//!
//! Layout (version 1):
//! - `schema_version(version)`: one row, the schema version of the file.
//! - `runs`: one row per run, keyed by `run_id`.
//! - `eval_points`: one row per eval point, keyed `(run_id, eval_index)`; together with the run's
//!   `benchmark` this is SPEC §8.2's key (benchmark, run, eval_index, global_step, learner step,
//!   train_task_k, cycle, policy_version), and `policy_version` is `NOT NULL`.
//! - `eval_records`: one row per (eval point, task), with the mean, keyed
//!   `(run_id, eval_index, task_k)`.
//! - `eval_episodes`: the raw values, one row per episode, keyed
//!   `(run_id, eval_index, task_k, episode_idx)`. A child table rather than a BLOB so that any
//!   SQLite client, and the CSV dump, can read the raw values; SQLite `REAL` is an IEEE double,
//!   so values round-trip bit for bit.
//! - `train_points`: the training curve, keyed `(run_id, global_step)`; losses as JSON text.
//! - `task_boundaries`: keyed `(run_id, task_k, cycle, kind)`.
//!
//! Version 2 adds `phase_times`: seconds of wall time per (run, phase) — rollout, update,
//! eval wait, bookkeeping on the learner, eval on the evaluator — summed over resumes.
//!
//! Version 3 adds `inference_records`: per (eval point, task) the task evaluated with its
//! identity hidden (the evaluator's task-inference mode): the candidates it was inferred
//! among, the mean episode value, the fraction of episodes that chose its own mask and the
//! mean step the choice settled at; keyed `(run_id, eval_index, task_k)`, a child of
//! `eval_records`.
//!
//! Children reference their parents with `ON DELETE CASCADE`, so deleting an eval point deletes
//! its records and episodes in the same statement.

use std::path::Path;

use rusqlite::{Connection, OptionalExtension, TransactionBehavior};

use super::StoreError;

/// The newest schema version this build reads and writes.
pub const SCHEMA_VERSION: i64 = 3;

/// `MIGRATIONS[v]` takes a store from version `v` to `v + 1`; version 0 is an empty file.
const MIGRATIONS: &[&str] = &[V1, V2, V3];
const _: () = assert!(
    MIGRATIONS.len() as i64 == SCHEMA_VERSION,
    "one migration per version"
);

const V1: &str = "
CREATE TABLE schema_version (
    version INTEGER NOT NULL
);
CREATE TABLE runs (
    run_id         TEXT PRIMARY KEY NOT NULL,
    benchmark      TEXT NOT NULL,
    method         TEXT NOT NULL,
    seed           INTEGER NOT NULL,
    config_toml    TEXT NOT NULL,
    started_at     TEXT NOT NULL,
    maskrl_version TEXT NOT NULL,
    status         TEXT NOT NULL CHECK (status IN ('running', 'completed', 'failed')),
    finished_at    TEXT
);
CREATE TABLE eval_points (
    run_id         TEXT NOT NULL REFERENCES runs (run_id),
    eval_index     INTEGER NOT NULL,
    global_step    INTEGER NOT NULL,
    learner_step   INTEGER NOT NULL,
    train_task_k   INTEGER NOT NULL,
    cycle          INTEGER NOT NULL,
    policy_version INTEGER NOT NULL,
    wall_time_s    REAL NOT NULL,
    PRIMARY KEY (run_id, eval_index)
);
CREATE TABLE eval_records (
    run_id     TEXT NOT NULL,
    eval_index INTEGER NOT NULL,
    task_k     INTEGER NOT NULL,
    mean       REAL NOT NULL,
    PRIMARY KEY (run_id, eval_index, task_k),
    FOREIGN KEY (run_id, eval_index) REFERENCES eval_points (run_id, eval_index) ON DELETE CASCADE
);
CREATE TABLE eval_episodes (
    run_id         TEXT NOT NULL,
    eval_index     INTEGER NOT NULL,
    task_k         INTEGER NOT NULL,
    episode_idx    INTEGER NOT NULL,
    episode_return REAL NOT NULL,
    PRIMARY KEY (run_id, eval_index, task_k, episode_idx),
    FOREIGN KEY (run_id, eval_index, task_k)
        REFERENCES eval_records (run_id, eval_index, task_k) ON DELETE CASCADE
);
CREATE TABLE train_points (
    run_id              TEXT NOT NULL REFERENCES runs (run_id),
    global_step         INTEGER NOT NULL,
    task_k              INTEGER NOT NULL,
    episode_return_mean REAL,
    episodes            INTEGER NOT NULL,
    fps                 REAL NOT NULL,
    losses_json         TEXT NOT NULL,
    PRIMARY KEY (run_id, global_step)
);
CREATE TABLE task_boundaries (
    run_id      TEXT NOT NULL REFERENCES runs (run_id),
    task_k      INTEGER NOT NULL,
    cycle       INTEGER NOT NULL,
    kind        TEXT NOT NULL CHECK (kind IN ('start', 'end')),
    global_step INTEGER NOT NULL,
    PRIMARY KEY (run_id, task_k, cycle, kind)
);
INSERT INTO schema_version (version) VALUES (0);
";

const V2: &str = "
CREATE TABLE phase_times (
    run_id  TEXT NOT NULL REFERENCES runs (run_id),
    phase   TEXT NOT NULL
            CHECK (phase IN ('rollout', 'update', 'eval_wait', 'bookkeeping', 'eval')),
    seconds REAL NOT NULL CHECK (seconds >= 0),
    PRIMARY KEY (run_id, phase)
);
";

const V3: &str = "
CREATE TABLE inference_records (
    run_id        TEXT NOT NULL,
    eval_index    INTEGER NOT NULL,
    task_k        INTEGER NOT NULL,
    candidates    INTEGER NOT NULL CHECK (candidates >= 1),
    inferred_mean REAL NOT NULL,
    accuracy      REAL NOT NULL CHECK (accuracy >= 0 AND accuracy <= 1),
    decided_at    REAL NOT NULL CHECK (decided_at >= 0),
    PRIMARY KEY (run_id, eval_index, task_k),
    FOREIGN KEY (run_id, eval_index, task_k)
        REFERENCES eval_records (run_id, eval_index, task_k) ON DELETE CASCADE
);
";

/// Every table with the `ORDER BY` that lists it in key order and the schema version that
/// added it (used by the CSV dump).
pub(crate) const TABLES: &[(&str, &str, i64)] = &[
    ("schema_version", "version", 1),
    ("runs", "run_id", 1),
    ("eval_points", "run_id, eval_index", 1),
    ("eval_records", "run_id, eval_index, task_k", 1),
    (
        "eval_episodes",
        "run_id, eval_index, task_k, episode_idx",
        1,
    ),
    ("train_points", "run_id, global_step", 1),
    (
        "task_boundaries",
        "run_id, global_step, task_k, cycle, kind",
        1,
    ),
    ("phase_times", "run_id, phase", 2),
    ("inference_records", "run_id, eval_index, task_k", 3),
];

/// What `read_version` found in a file.
#[derive(Debug, PartialEq, Eq)]
enum FoundSchema {
    /// No tables at all: a new (or zero-length) file.
    Empty,
    /// Tables, but no `schema_version`: some other program's database.
    Foreign,
    /// A store at this version.
    Version(i64),
}

/// Reads the schema version without changing anything.
fn read_version(conn: &Connection) -> rusqlite::Result<FoundSchema> {
    let n_tables: i64 = conn.query_row(
        "SELECT count(*) FROM sqlite_master WHERE type = 'table'",
        [],
        |r| r.get(0),
    )?;
    if n_tables == 0 {
        return Ok(FoundSchema::Empty);
    }
    let has_version: bool = conn.query_row(
        "SELECT count(*) > 0 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'",
        [],
        |r| r.get(0),
    )?;
    if !has_version {
        return Ok(FoundSchema::Foreign);
    }
    let version: Option<i64> = conn
        .query_row("SELECT max(version) FROM schema_version", [], |r| r.get(0))
        .optional()?
        .flatten();
    Ok(FoundSchema::Version(version.unwrap_or(0)))
}

/// Brings the store at `path` to [`SCHEMA_VERSION`]: creates the schema in an empty file, applies
/// the missing migrations to an older store, and refuses a foreign database or a newer schema.
/// The version is read inside the same `IMMEDIATE` transaction that migrates, so two processes
/// opening a new file at once cannot both create it, and a crash mid-migration leaves the old
/// version intact.
pub(crate) fn ensure_current(conn: &mut Connection, path: &Path) -> Result<(), StoreError> {
    let sqlite = |source| StoreError::sqlite(path, "migrating the schema", source);
    let tx = conn
        .transaction_with_behavior(TransactionBehavior::Immediate)
        .map_err(sqlite)?;
    let from = match read_version(&tx).map_err(sqlite)? {
        FoundSchema::Empty => 0,
        FoundSchema::Foreign => return Err(foreign(path)),
        FoundSchema::Version(v) if v > SCHEMA_VERSION => {
            return Err(StoreError::SchemaTooNew {
                path: path.to_path_buf(),
                found: v,
                supported: SCHEMA_VERSION,
            });
        }
        FoundSchema::Version(v) if v == SCHEMA_VERSION => return Ok(()),
        FoundSchema::Version(v) => v,
    };
    let from = usize::try_from(from).map_err(|_| StoreError::Inconsistent {
        path: path.to_path_buf(),
        what: format!("negative schema version {from}"),
    })?;
    for sql in &MIGRATIONS[from..] {
        tx.execute_batch(sql).map_err(sqlite)?;
    }
    tx.execute("UPDATE schema_version SET version = ?1", [SCHEMA_VERSION])
        .map_err(sqlite)?;
    tx.commit().map_err(sqlite)
}

/// The oldest version a read-only open reads: every migration since only adds tables, which
/// read as empty in an older file.
pub(crate) const OLDEST_READABLE: i64 = 1;

/// Checks, without writing, that the store at `path` is one this build reads, and returns
/// its version.
pub(crate) fn check_readable(conn: &Connection, path: &Path) -> Result<i64, StoreError> {
    let found =
        read_version(conn).map_err(|e| StoreError::sqlite(path, "reading the schema", e))?;
    match found {
        FoundSchema::Empty => Err(StoreError::NotAStore {
            path: path.to_path_buf(),
            reason: "the database has no tables".to_string(),
        }),
        FoundSchema::Foreign => Err(foreign(path)),
        FoundSchema::Version(v) if v > SCHEMA_VERSION => Err(StoreError::SchemaTooNew {
            path: path.to_path_buf(),
            found: v,
            supported: SCHEMA_VERSION,
        }),
        FoundSchema::Version(v) if v < OLDEST_READABLE => Err(StoreError::SchemaNeedsMigration {
            path: path.to_path_buf(),
            found: v,
            supported: SCHEMA_VERSION,
        }),
        FoundSchema::Version(v) => Ok(v),
    }
}

fn foreign(path: &Path) -> StoreError {
    StoreError::NotAStore {
        path: path.to_path_buf(),
        reason: "it has tables but no schema_version table".to_string(),
    }
}
