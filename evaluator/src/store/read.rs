//! Reads: runs, eval points with their records, the eval matrix, train points, task boundaries.
//!
//! Each read of a table is a single SQL statement, hence one consistent snapshot even while a
//! writer in another process commits (WAL readers see the last commit before they started).

use std::path::Path;

use rusqlite::types::Type;
use rusqlite::{Connection, OptionalExtension, Row, params};

use super::types::{
    BoundaryKind, EvalMatrix, EvalPoint, EvalRecord, InferencePoint, InferenceRecord, RunInfo,
    RunStatus, StoredRun, TaskBoundary, TrainPoint,
};
use super::{Store, StoreError};
use transport::record::Phase;

impl Store {
    /// Every run, in the order they were created.
    pub fn runs(&self) -> Result<Vec<StoredRun>, StoreError> {
        let sql = format!("SELECT {RUN_COLUMNS} FROM runs ORDER BY rowid");
        let mut stmt = self
            .conn
            .prepare_cached(&sql)
            .map_err(self.err("reading runs"))?;
        let rows = stmt
            .query_map([], stored_run)
            .map_err(self.err("reading runs"))?;
        rows.collect::<rusqlite::Result<_>>()
            .map_err(self.err("reading runs"))
    }

    /// One run; [`StoreError::UnknownRun`] if the store has no such run.
    pub fn run(&self, run_id: &str) -> Result<StoredRun, StoreError> {
        find_run(&self.conn, run_id)
            .map_err(self.err("reading a run"))?
            .ok_or_else(|| unknown_run(&self.path, run_id))
    }

    /// Every eval point of the run with its records (sorted by task) and raw episode values,
    /// ordered by `eval_index`.
    pub fn eval_points(
        &self,
        run_id: &str,
    ) -> Result<Vec<(EvalPoint, Vec<EvalRecord>)>, StoreError> {
        ensure_run(&self.conn, &self.path, run_id)?;
        query_eval_points(&self.conn, run_id, None).map_err(self.err("reading eval points"))
    }

    /// The highest stored eval index of the run (`None` before the first point): where an
    /// evaluator process that restarts picks up.
    pub fn last_eval_index(&self, run_id: &str) -> Result<Option<u64>, StoreError> {
        ensure_run(&self.conn, &self.path, run_id)?;
        self.conn
            .query_row(
                "SELECT MAX(eval_index) FROM eval_points WHERE run_id = ?1",
                [run_id],
                |row| row.get::<_, Option<i64>>(0),
            )
            .map(|i| i.map(|i| i as u64))
            .map_err(self.err("reading the last eval index"))
    }

    /// The run's eval means as a dense `[point][task]` matrix, for the metrics.
    pub fn eval_matrix(&self, run_id: &str) -> Result<EvalMatrix, StoreError> {
        ensure_run(&self.conn, &self.path, run_id)?;
        let op = "reading the eval matrix";
        let mut stmt = self
            .conn
            .prepare_cached(MATRIX_SELECT)
            .map_err(self.err(op))?;
        let rows = stmt
            .query_map([run_id], |r| {
                Ok((
                    r.get::<_, u64>(0)?,
                    r.get::<_, u64>(1)?,
                    r.get::<_, u32>(2)?,
                    r.get(3)?,
                ))
            })
            .map_err(self.err(op))?;
        let mut matrix = EvalMatrix {
            eval_indices: Vec::new(),
            global_steps: Vec::new(),
            means: Vec::new(),
        };
        for row in rows {
            let (eval_index, global_step, task_k, mean) = row.map_err(self.err(op))?;
            if matrix.eval_indices.last() != Some(&eval_index) {
                matrix.eval_indices.push(eval_index);
                matrix.global_steps.push(global_step);
                matrix.means.push(Vec::new());
            }
            let tasks = matrix
                .means
                .last_mut()
                .expect("a row was pushed for this eval index");
            if task_k as usize != tasks.len() {
                return Err(self.inconsistent(format!(
                    "run {run_id:?} eval point {eval_index}: task {task_k} where task {} belongs",
                    tasks.len()
                )));
            }
            tasks.push(mean);
        }
        let n_tasks = matrix.n_tasks();
        if let Some(e) = matrix.means.iter().position(|row| row.len() != n_tasks) {
            return Err(self.inconsistent(format!(
                "run {run_id:?} eval point {} has {} tasks, the first point has {n_tasks}",
                matrix.eval_indices[e],
                matrix.means[e].len()
            )));
        }
        Ok(matrix)
    }

    /// The run's training curve, ordered by `global_step`.
    pub fn train_points(&self, run_id: &str) -> Result<Vec<TrainPoint>, StoreError> {
        ensure_run(&self.conn, &self.path, run_id)?;
        let op = "reading train points";
        let mut stmt = self
            .conn
            .prepare_cached(TRAIN_SELECT)
            .map_err(self.err(op))?;
        let rows = stmt
            .query_map([run_id], |r| {
                let point = TrainPoint {
                    run_id: run_id.to_string(),
                    global_step: r.get(0)?,
                    task_k: r.get(1)?,
                    episode_return_mean: r.get(2)?,
                    episodes: r.get(3)?,
                    fps: r.get(4)?,
                    losses: Default::default(),
                };
                Ok((point, r.get::<_, String>(5)?))
            })
            .map_err(self.err(op))?;
        let mut points = Vec::new();
        for row in rows {
            let (mut point, losses_json) = row.map_err(self.err(op))?;
            point.losses = serde_json::from_str(&losses_json).map_err(|e| {
                self.inconsistent(format!(
                    "run {run_id:?} train point at step {}: losses_json {losses_json:?}: {e}",
                    point.global_step
                ))
            })?;
            points.push(point);
        }
        Ok(points)
    }

    /// The run's task boundaries, ordered by `global_step`; at one step an `End` comes before
    /// the next task's `Start`.
    pub fn task_boundaries(&self, run_id: &str) -> Result<Vec<TaskBoundary>, StoreError> {
        ensure_run(&self.conn, &self.path, run_id)?;
        let op = "reading task boundaries";
        let mut stmt = self
            .conn
            .prepare_cached(BOUNDARY_SELECT)
            .map_err(self.err(op))?;
        let rows = stmt
            .query_map([run_id], |r| {
                Ok(TaskBoundary {
                    run_id: run_id.to_string(),
                    task_k: r.get(0)?,
                    cycle: r.get(1)?,
                    kind: parse_column(r, 2, BoundaryKind::parse)?,
                    global_step: r.get(3)?,
                })
            })
            .map_err(self.err(op))?;
        rows.collect::<rusqlite::Result<_>>().map_err(self.err(op))
    }

    /// The run's seconds per phase, in [`Phase::ALL`] order; phases never recorded are absent.
    pub fn phase_seconds(&self, run_id: &str) -> Result<Vec<(Phase, f64)>, StoreError> {
        ensure_run(&self.conn, &self.path, run_id)?;
        if self.version < 2 {
            return Ok(Vec::new());
        }
        let op = "reading phase times";
        let mut stmt = self
            .conn
            .prepare_cached("SELECT phase, seconds FROM phase_times WHERE run_id = ?1")
            .map_err(self.err(op))?;
        let rows = stmt
            .query_map([run_id], |r| {
                Ok((parse_column(r, 0, Phase::parse)?, r.get::<_, f64>(1)?))
            })
            .map_err(self.err(op))?;
        let mut out: Vec<(Phase, f64)> = rows
            .collect::<rusqlite::Result<_>>()
            .map_err(self.err(op))?;
        out.sort_by_key(|(p, _)| *p);
        Ok(out)
    }

    /// The run's task-inference records with the eval index of each, in key order; none for
    /// a run evaluated without task inference (or a store older than them).
    pub fn inference_records(
        &self,
        run_id: &str,
    ) -> Result<Vec<(u64, InferenceRecord)>, StoreError> {
        ensure_run(&self.conn, &self.path, run_id)?;
        if self.version < 3 {
            return Ok(Vec::new());
        }
        let op = "reading inference records";
        let mut stmt = self
            .conn
            .prepare_cached(
                "SELECT eval_index, task_k, candidates, inferred_mean, accuracy, decided_at \
                 FROM inference_records WHERE run_id = ?1 ORDER BY eval_index, task_k",
            )
            .map_err(self.err(op))?;
        let rows = stmt
            .query_map([run_id], |r| {
                Ok((
                    r.get::<_, u64>(0)?,
                    InferenceRecord {
                        task_k: r.get(1)?,
                        candidates: r.get(2)?,
                        inferred_mean: r.get(3)?,
                        accuracy: r.get(4)?,
                        decided_at: r.get(5)?,
                    },
                ))
            })
            .map_err(self.err(op))?;
        rows.collect::<rusqlite::Result<_>>().map_err(self.err(op))
    }

    /// [`Self::inference_records`] grouped by eval point, each beside the oracle's mean of
    /// its task at that point, in key order.
    pub fn inference_points(&self, run_id: &str) -> Result<Vec<InferencePoint>, StoreError> {
        let matrix = self.eval_matrix(run_id)?;
        let mut points: Vec<InferencePoint> = Vec::new();
        let mut row = 0;
        for (eval_index, record) in self.inference_records(run_id)? {
            if points.last().is_none_or(|p| p.eval_index != eval_index) {
                row = matrix
                    .eval_indices
                    .iter()
                    .position(|&e| e == eval_index)
                    .ok_or_else(|| {
                        self.inconsistent(format!(
                            "inference records of eval point {eval_index}, which is not stored"
                        ))
                    })?;
                points.push(InferencePoint {
                    eval_index,
                    global_step: matrix.global_steps[row],
                    tasks: Vec::new(),
                });
            }
            let oracle = matrix.means[row][record.task_k as usize];
            points
                .last_mut()
                .expect("pushed above")
                .tasks
                .push((record, oracle));
        }
        Ok(points)
    }

    fn inconsistent(&self, what: String) -> StoreError {
        StoreError::Inconsistent {
            path: self.path.clone(),
            what,
        }
    }
}

const RUN_COLUMNS: &str = "run_id, benchmark, method, seed, config_toml, started_at, \
                           maskrl_version, status, finished_at";
const MATRIX_SELECT: &str = "SELECT p.eval_index, p.global_step, r.task_k, r.mean \
     FROM eval_points p JOIN eval_records r USING (run_id, eval_index) \
     WHERE p.run_id = ?1 ORDER BY p.eval_index, r.task_k";
const TRAIN_SELECT: &str = "SELECT global_step, task_k, episode_return_mean, episodes, fps, \
     losses_json FROM train_points WHERE run_id = ?1 ORDER BY global_step";
const BOUNDARY_SELECT: &str = "SELECT task_k, cycle, kind, global_step FROM task_boundaries \
     WHERE run_id = ?1 \
     ORDER BY global_step, CASE kind WHEN 'end' THEN 0 ELSE 1 END, task_k, cycle";
const EVAL_SELECT: &str = "SELECT p.eval_index, p.global_step, p.learner_step, p.train_task_k, \
     p.cycle, p.policy_version, p.wall_time_s, r.task_k, r.mean, e.episode_return \
     FROM eval_points p \
     JOIN eval_records r USING (run_id, eval_index) \
     JOIN eval_episodes e USING (run_id, eval_index, task_k) \
     WHERE p.run_id = ?1 AND p.eval_index BETWEEN ?2 AND ?3 \
     ORDER BY p.eval_index, r.task_k, e.episode_idx";

/// The run's row, if any.
pub(crate) fn find_run(conn: &Connection, run_id: &str) -> rusqlite::Result<Option<StoredRun>> {
    let sql = format!("SELECT {RUN_COLUMNS} FROM runs WHERE run_id = ?1");
    conn.prepare_cached(&sql)?
        .query_row([run_id], stored_run)
        .optional()
}

/// [`StoreError::UnknownRun`] unless the run exists.
pub(crate) fn ensure_run(conn: &Connection, path: &Path, run_id: &str) -> Result<(), StoreError> {
    let found: Option<i64> = conn
        .prepare_cached("SELECT 1 FROM runs WHERE run_id = ?1")
        .and_then(|mut stmt| stmt.query_row([run_id], |r| r.get(0)).optional())
        .map_err(|e| StoreError::sqlite(path, "looking up a run", e))?;
    match found {
        Some(_) => Ok(()),
        None => Err(unknown_run(path, run_id)),
    }
}

pub(crate) fn unknown_run(path: &Path, run_id: &str) -> StoreError {
    StoreError::UnknownRun {
        path: path.to_path_buf(),
        run_id: run_id.to_string(),
    }
}

/// The eval points of a run (or only `eval_index == only`), grouped from one joined query.
pub(crate) fn query_eval_points(
    conn: &Connection,
    run_id: &str,
    only: Option<u64>,
) -> rusqlite::Result<Vec<(EvalPoint, Vec<EvalRecord>)>> {
    // A range rather than `?2 IS NULL OR ...`, so that SQLite can use the primary key for the
    // single-point lookup every insert makes.
    let (first, last) = match only {
        Some(eval_index) => (eval_index, eval_index),
        None => (0, i64::MAX as u64),
    };
    let mut stmt = conn.prepare_cached(EVAL_SELECT)?;
    let mut rows = stmt.query(params![run_id, first, last])?;
    let mut points: Vec<(EvalPoint, Vec<EvalRecord>)> = Vec::new();
    while let Some(r) = rows.next()? {
        let eval_index: u64 = r.get(0)?;
        if points.last().map(|(p, _)| p.eval_index) != Some(eval_index) {
            let point = EvalPoint {
                run_id: run_id.to_string(),
                eval_index,
                global_step: r.get(1)?,
                learner_step: r.get(2)?,
                train_task_k: r.get(3)?,
                cycle: r.get(4)?,
                policy_version: r.get(5)?,
                wall_time_s: r.get(6)?,
            };
            points.push((point, Vec::new()));
        }
        let records = &mut points
            .last_mut()
            .expect("a point was pushed for this row")
            .1;
        let task_k: u32 = r.get(7)?;
        if records.last().map(|rec| rec.task_k) != Some(task_k) {
            records.push(EvalRecord {
                eval_index,
                task_k,
                episode_returns: Vec::new(),
                mean: r.get(8)?,
            });
        }
        let record = records
            .last_mut()
            .expect("a record was pushed for this row");
        record.episode_returns.push(r.get(9)?);
    }
    Ok(points)
}

fn stored_run(r: &Row<'_>) -> rusqlite::Result<StoredRun> {
    Ok(StoredRun {
        info: RunInfo {
            run_id: r.get(0)?,
            benchmark: r.get(1)?,
            method: r.get(2)?,
            seed: r.get(3)?,
            config_toml: r.get(4)?,
            started_at: r.get(5)?,
            maskrl_version: r.get(6)?,
        },
        status: parse_column(r, 7, RunStatus::parse)?,
        finished_at: r.get(8)?,
    })
}

/// Reads a text column through `parse`, turning an unknown spelling into a conversion error.
fn parse_column<T>(r: &Row<'_>, idx: usize, parse: fn(&str) -> Option<T>) -> rusqlite::Result<T> {
    let text: String = r.get(idx)?;
    parse(&text).ok_or_else(|| {
        rusqlite::Error::FromSqlConversionFailure(
            idx,
            Type::Text,
            format!("unknown value {text:?}").into(),
        )
    })
}
