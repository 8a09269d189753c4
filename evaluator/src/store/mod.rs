//! The results store: one SQLite file holding runs, eval points with their raw episode values,
//! the training curve and task boundaries.
//!
//! # Durability
//! The file is in WAL mode with `synchronous=NORMAL`, and every write method is one
//! transaction: `insert_eval_point` writes the point, all its task records and all their
//! episodes, or nothing. A process killed mid-write (crash, SIGKILL, OOM) loses at most the
//! transaction in flight and leaves a database any reader opens; an OS crash or power loss may
//! also roll back the last few commits, never tear one.
//!
//! # Resume protocol
//! A `--resume` continues writing into the same store. Rows written after the checkpoint the run
//! resumes from would otherwise be replayed with different values (ProcGen evaluates with fresh
//! seeds, wall times differ), so the resuming caller first calls
//! [`Store::truncate_after`]`(run_id, checkpoint_global_step)`, which deletes every eval point,
//! train point and task boundary with `global_step` strictly greater than that step. The
//! idempotent writes then make the rest safe: `create_run` with identical metadata, and
//! `insert_eval_point` / `insert_task_boundary` with identical content, are no-ops returning
//! [`Inserted::AlreadyPresent`]; different content is a `Conflicting*` error, never a silent
//! overwrite. Train points are diagnostics and are upserted (the last write wins).
//!
//! # Validation
//! Writes check their input before touching the file: every eval point carries one record per
//! task `0..n_tasks`, the same `n_tasks` for the whole run, at least one episode per record,
//! finite values and a `mean` that is the mean of its episodes. Bad input is an
//! [`StoreError::InvalidInput`] naming the field and the value.

mod convert;
mod csv;
mod error;
mod read;
pub mod schema;
mod types;
mod write;

use std::path::{Path, PathBuf};
use std::time::Duration;

use rusqlite::{Connection, OpenFlags};

pub use error::StoreError;
pub use schema::SCHEMA_VERSION;
pub use types::{
    BoundaryKind, EvalMatrix, EvalPoint, EvalRecord, InferencePoint, InferenceRecord, Inserted,
    Phase, RunInfo, RunStatus, StoredRun, TaskBoundary, TrainPoint, Truncated,
};

/// How long a connection waits for another process's write lock before giving up: long enough
/// for any single store transaction, short enough to surface a stuck writer.
const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// An open results store. Writes take `&mut self`: one `Store` is one writer, and concurrent
/// readers open their own (`open_read_only`).
#[derive(Debug)]
pub struct Store {
    conn: Connection,
    path: PathBuf,
    /// The file's schema version: [`SCHEMA_VERSION`] once opened writable; a read-only open
    /// of an older file reads the tables added since as empty.
    version: i64,
}

impl Store {
    /// Opens the store at `path` for reading and writing, creating the file if it does not
    /// exist and migrating an older schema to [`SCHEMA_VERSION`].
    ///
    /// Fails with [`StoreError::NotADatabase`] for a file that is not SQLite,
    /// [`StoreError::NotAStore`] for another program's database and
    /// [`StoreError::SchemaTooNew`] for a store written by a newer maskrl.
    pub fn open(path: impl AsRef<Path>) -> Result<Store, StoreError> {
        let path = path.as_ref();
        let conn = Connection::open(path).map_err(|source| StoreError::Open {
            path: path.to_path_buf(),
            source,
        })?;
        let mut store = Store {
            conn,
            path: path.to_path_buf(),
            version: SCHEMA_VERSION,
        };
        store
            .configure()
            .map_err(|e| StoreError::sqlite(path, "configuring the connection", e))?;
        schema::ensure_current(&mut store.conn, path)?;
        Ok(store)
    }

    /// Opens an existing store read-only: for `maskrl metrics` and for readers polling a live
    /// run. Never creates, migrates or writes the file; a write method returns an error.
    pub fn open_read_only(path: impl AsRef<Path>) -> Result<Store, StoreError> {
        let path = path.as_ref();
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(path, flags).map_err(|source| StoreError::Open {
            path: path.to_path_buf(),
            source,
        })?;
        conn.busy_timeout(BUSY_TIMEOUT)
            .map_err(|e| StoreError::sqlite(path, "configuring the connection", e))?;
        let version = schema::check_readable(&conn, path)?;
        Ok(Store {
            conn,
            path: path.to_path_buf(),
            version,
        })
    }

    /// The database file this store was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Sets the per-connection pragmas. `journal_mode` is the first statement that reads the
    /// file, so a non-database file fails here.
    fn configure(&self) -> rusqlite::Result<()> {
        self.conn.busy_timeout(BUSY_TIMEOUT)?;
        // WAL: readers never block the writer, and a killed writer leaves committed data intact.
        self.conn.pragma_update(None, "journal_mode", "WAL")?;
        // NORMAL is durable against process crashes in WAL mode; FULL would add an fsync per
        // eval point for power-loss durability we do not need.
        self.conn.pragma_update(None, "synchronous", "NORMAL")?;
        self.conn.pragma_update(None, "foreign_keys", "ON")?;
        Ok(())
    }

    /// Maps a SQLite error hit by `op` on this store.
    fn err(&self, op: &'static str) -> impl Fn(rusqlite::Error) -> StoreError + '_ {
        move |source| StoreError::sqlite(&self.path, op, source)
    }
}
