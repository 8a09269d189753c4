//! `StoreError`: every way opening, writing or reading the results store can fail.
//!
//! Each variant names the database file, so a message read in a log of many runs says which
//! store was at fault.

use std::path::PathBuf;

use rusqlite::ErrorCode;

/// An error of the results store. Every variant carries the database path.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// The file could not be opened or created (missing directory, permissions, missing file in
    /// read-only mode).
    #[error("results store {path}: cannot open: {source}")]
    Open {
        path: PathBuf,
        source: rusqlite::Error,
    },

    /// The file exists but is not an SQLite database, or its pages are corrupt.
    #[error(
        "results store {path}: not a readable SQLite database (corrupt or another kind of file): {source}"
    )]
    NotADatabase {
        path: PathBuf,
        source: rusqlite::Error,
    },

    /// The file is an SQLite database, but not a maskrl results store: it has tables and no
    /// `schema_version`, or (read-only) it has no store schema at all.
    #[error("results store {path}: an SQLite database but not a maskrl results store ({reason})")]
    NotAStore { path: PathBuf, reason: String },

    /// The store was written by a newer maskrl whose schema this build does not know.
    #[error(
        "results store {path}: schema version {found} is newer than the newest this build supports ({supported}); upgrade maskrl"
    )]
    SchemaTooNew {
        path: PathBuf,
        found: i64,
        supported: i64,
    },

    /// A read-only open found an older schema, which only a writable open may migrate.
    #[error(
        "results store {path}: schema version {found} is older than {supported}; open it writable once to migrate"
    )]
    SchemaNeedsMigration {
        path: PathBuf,
        found: i64,
        supported: i64,
    },

    /// A run id that the store has no row for.
    #[error("results store {path}: unknown run id {run_id:?}")]
    UnknownRun { path: PathBuf, run_id: String },

    /// `create_run` with a run id that exists with different metadata.
    #[error("results store {path}: run {run_id:?} already exists with different {field}")]
    ConflictingRun {
        path: PathBuf,
        run_id: String,
        field: &'static str,
    },

    /// An eval point whose `(run, eval_index)` exists with different content (a replay after a
    /// resume must first call `truncate_after`).
    #[error(
        "results store {path}: run {run_id:?} already has eval point {eval_index} with different {field}"
    )]
    ConflictingEvalPoint {
        path: PathBuf,
        run_id: String,
        eval_index: u64,
        field: String,
    },

    /// A task boundary whose `(run, task_k, cycle, kind)` exists at another global step.
    #[error(
        "results store {path}: run {run_id:?} already has the {kind} boundary of task {task_k} cycle {cycle} at global step {stored_step}, not {new_step}"
    )]
    ConflictingTaskBoundary {
        path: PathBuf,
        run_id: String,
        task_k: u32,
        cycle: u32,
        kind: &'static str,
        stored_step: u64,
        new_step: u64,
    },

    /// A value handed to a write that breaks the store's rules; `field` names it, `reason` says
    /// which rule and shows the value.
    #[error("results store {path}: invalid {field}: {reason}")]
    InvalidInput {
        path: PathBuf,
        field: String,
        reason: String,
    },

    /// Rows that break an invariant the writes enforce: the file was edited by hand or by
    /// another program.
    #[error("results store {path}: inconsistent contents: {what}")]
    Inconsistent { path: PathBuf, what: String },

    /// Any other SQLite failure; `op` names the store operation that hit it.
    #[error("results store {path}: {op} failed: {source}")]
    Sqlite {
        path: PathBuf,
        op: &'static str,
        source: rusqlite::Error,
    },

    /// Writing the CSV dump failed.
    #[error("results store {path}: writing CSV {file}: {source}")]
    Csv {
        path: PathBuf,
        file: PathBuf,
        source: std::io::Error,
    },
}

impl StoreError {
    /// Classifies a SQLite error hit while `op` ran on the store at `path`: a "not a database" or
    /// "corrupt" code becomes [`StoreError::NotADatabase`], anything else [`StoreError::Sqlite`].
    pub(crate) fn sqlite(
        path: &std::path::Path,
        op: &'static str,
        source: rusqlite::Error,
    ) -> Self {
        let path = path.to_path_buf();
        match source.sqlite_error_code() {
            Some(ErrorCode::NotADatabase | ErrorCode::DatabaseCorrupt) => {
                StoreError::NotADatabase { path, source }
            }
            _ => StoreError::Sqlite { path, op, source },
        }
    }
}
