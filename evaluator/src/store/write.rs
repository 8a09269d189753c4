//! Writes: each public method is one `IMMEDIATE` transaction that validates, compares with what
//! is stored (for the idempotent writes) and inserts, or changes nothing.

use std::path::Path;

use rusqlite::{Connection, OptionalExtension, Transaction, TransactionBehavior, params};

use super::convert::{
    check_eval_point, check_finite, check_run_id, check_train_point, invalid, to_sql_int,
};
use super::read::{ensure_run, find_run, query_eval_points, unknown_run};
use super::types::{
    EvalPoint, EvalRecord, InferenceRecord, Inserted, RunInfo, RunStatus, TaskBoundary, TrainPoint,
    Truncated,
};
use super::{Store, StoreError};
use transport::record::Phase;

impl Store {
    /// Records a new run with status `Running`. Calling it again with identical metadata (a
    /// resume) is a no-op; a different value in any field is [`StoreError::ConflictingRun`].
    pub fn create_run(&mut self, info: &RunInfo) -> Result<Inserted, StoreError> {
        check_run_id(&self.path, &info.run_id)?;
        let seed = to_sql_int(&self.path, "seed", info.seed)?;
        let op = "creating a run";
        let tx = self.begin(op)?;
        if let Some(stored) = find_run(&tx, &info.run_id).map_err(self.err(op))? {
            return match first_run_difference(&stored.info, info) {
                None => Ok(Inserted::AlreadyPresent),
                Some(field) => Err(StoreError::ConflictingRun {
                    path: self.path.clone(),
                    run_id: info.run_id.clone(),
                    field,
                }),
            };
        }
        tx.execute(
            "INSERT INTO runs (run_id, benchmark, method, seed, config_toml, started_at, \
             maskrl_version, status) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, 'running')",
            params![
                info.run_id,
                info.benchmark,
                info.method,
                seed,
                info.config_toml,
                info.started_at,
                info.maskrl_version
            ],
        )
        .map_err(self.err(op))?;
        tx.commit().map_err(self.err(op))?;
        Ok(Inserted::New)
    }

    /// Writes one eval point with the records of all its tasks and their raw episode values, in
    /// one transaction. A point whose `(run, eval_index)` is stored with identical content
    /// (ignoring `wall_time_s`) is a no-op; different content is
    /// [`StoreError::ConflictingEvalPoint`]. Every point of a run must cover the same tasks.
    pub fn insert_eval_point(
        &mut self,
        point: &EvalPoint,
        records: &[EvalRecord],
    ) -> Result<Inserted, StoreError> {
        self.insert_eval_point_inferred(point, records, &[])
    }

    /// [`Self::insert_eval_point`] with the point's task-inference records, in the same
    /// transaction (a crash stores both or neither). Each names a task of the point once; a
    /// replayed point that is already stored keeps the records stored with it.
    pub fn insert_eval_point_inferred(
        &mut self,
        point: &EvalPoint,
        records: &[EvalRecord],
        inferred: &[InferenceRecord],
    ) -> Result<Inserted, StoreError> {
        let records = check_eval_point(&self.path, point, records)?;
        check_inference_records(&self.path, inferred, records.len())?;
        let op = "inserting an eval point";
        let tx = self.begin(op)?;
        ensure_run(&tx, &self.path, &point.run_id)?;
        let stored =
            query_eval_points(&tx, &point.run_id, Some(point.eval_index)).map_err(self.err(op))?;
        if let Some((stored_point, stored_records)) = stored.first() {
            return match first_eval_difference(stored_point, stored_records, point, &records) {
                None => Ok(Inserted::AlreadyPresent),
                Some(field) => Err(StoreError::ConflictingEvalPoint {
                    path: self.path.clone(),
                    run_id: point.run_id.clone(),
                    eval_index: point.eval_index,
                    field,
                }),
            };
        }
        if let Some(n_tasks) = run_task_count(&tx, &point.run_id).map_err(self.err(op))?
            && n_tasks != records.len()
        {
            return Err(StoreError::InvalidInput {
                path: self.path.clone(),
                field: "records".to_string(),
                reason: format!(
                    "eval point {} has {} tasks but run {:?} has {n_tasks} tasks per point",
                    point.eval_index,
                    records.len(),
                    point.run_id
                ),
            });
        }
        write_eval_point(&tx, point, &records).map_err(self.err(op))?;
        write_inference_records(&tx, point, inferred).map_err(self.err(op))?;
        tx.commit().map_err(self.err(op))?;
        Ok(Inserted::New)
    }

    /// Writes a batch of training-curve points in one transaction. A point at a stored
    /// `(run, global_step)` replaces it: these are diagnostics, and a replay after a resume
    /// rewrites them. Returns the number of points written.
    pub fn insert_train_points(&mut self, points: &[TrainPoint]) -> Result<usize, StoreError> {
        let losses: Vec<String> = points
            .iter()
            .map(|p| check_train_point(&self.path, p))
            .collect::<Result<_, _>>()?;
        let op = "inserting train points";
        let tx = self.begin(op)?;
        {
            let mut stmt = tx
                .prepare_cached(
                    "INSERT OR REPLACE INTO train_points (run_id, global_step, task_k, \
                     episode_return_mean, episodes, fps, losses_json) \
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                )
                .map_err(self.err(op))?;
            for (point, losses_json) in points.iter().zip(&losses) {
                ensure_run(&tx, &self.path, &point.run_id)?;
                stmt.execute(params![
                    point.run_id,
                    point.global_step,
                    point.task_k,
                    point.episode_return_mean,
                    point.episodes,
                    point.fps,
                    losses_json
                ])
                .map_err(self.err(op))?;
            }
        }
        tx.commit().map_err(self.err(op))?;
        Ok(points.len())
    }

    /// Records the start or end of a task visit. The same boundary at the same step again is a
    /// no-op; at another step it is [`StoreError::ConflictingTaskBoundary`].
    pub fn insert_task_boundary(
        &mut self,
        boundary: &TaskBoundary,
    ) -> Result<Inserted, StoreError> {
        check_run_id(&self.path, &boundary.run_id)?;
        to_sql_int(&self.path, "global_step", boundary.global_step)?;
        let op = "inserting a task boundary";
        let kind = boundary.kind.as_str();
        let tx = self.begin(op)?;
        ensure_run(&tx, &self.path, &boundary.run_id)?;
        let key = params![boundary.run_id, boundary.task_k, boundary.cycle, kind];
        let stored: Option<u64> = tx
            .query_row(
                "SELECT global_step FROM task_boundaries \
                 WHERE run_id = ?1 AND task_k = ?2 AND cycle = ?3 AND kind = ?4",
                key,
                |r| r.get(0),
            )
            .optional()
            .map_err(self.err(op))?;
        match stored {
            Some(step) if step == boundary.global_step => return Ok(Inserted::AlreadyPresent),
            Some(stored_step) => {
                return Err(StoreError::ConflictingTaskBoundary {
                    path: self.path.clone(),
                    run_id: boundary.run_id.clone(),
                    task_k: boundary.task_k,
                    cycle: boundary.cycle,
                    kind,
                    stored_step,
                    new_step: boundary.global_step,
                });
            }
            None => {}
        }
        tx.execute(
            "INSERT INTO task_boundaries (run_id, task_k, cycle, kind, global_step) \
             VALUES (?1, ?2, ?3, ?4, ?5)",
            params![
                boundary.run_id,
                boundary.task_k,
                boundary.cycle,
                kind,
                boundary.global_step
            ],
        )
        .map_err(self.err(op))?;
        tx.commit().map_err(self.err(op))?;
        Ok(Inserted::New)
    }

    /// Deletes every eval point (with its records and episodes), train point and task boundary
    /// of the run whose `global_step` is strictly greater than `global_step`, in one
    /// transaction. The resume entry point: call it with the step of the checkpoint the run
    /// resumes from, before writing anything else.
    pub fn truncate_after(
        &mut self,
        run_id: &str,
        global_step: u64,
    ) -> Result<Truncated, StoreError> {
        let step = to_sql_int(&self.path, "global_step", global_step)?;
        let op = "truncating a run";
        let tx = self.begin(op)?;
        ensure_run(&tx, &self.path, run_id)?;
        let delete = |table: &str| {
            let sql = format!("DELETE FROM {table} WHERE run_id = ?1 AND global_step > ?2");
            tx.execute(&sql, params![run_id, step])
                .map_err(self.err(op))
        };
        // Records and episodes go with their points (ON DELETE CASCADE).
        let truncated = Truncated {
            eval_points: delete("eval_points")?,
            train_points: delete("train_points")?,
            task_boundaries: delete("task_boundaries")?,
        };
        tx.commit().map_err(self.err(op))?;
        Ok(truncated)
    }

    /// Sets the run's status; a final status also stamps `finished_at`, `Running` (a resume)
    /// clears it.
    pub fn finish_run(&mut self, run_id: &str, status: RunStatus) -> Result<(), StoreError> {
        let op = "finishing a run";
        let changed = self
            .conn
            .execute(
                "UPDATE runs SET status = ?2, finished_at = CASE ?2 WHEN 'running' THEN NULL \
                 ELSE strftime('%Y-%m-%dT%H:%M:%fZ', 'now') END WHERE run_id = ?1",
                params![run_id, status.as_str()],
            )
            .map_err(self.err(op))?;
        if changed == 0 {
            return Err(unknown_run(&self.path, run_id));
        }
        Ok(())
    }

    /// Adds each phase's seconds to the run's totals (where the wall time went). A negative
    /// or non-finite value is refused, naming the phase.
    pub fn add_phase_seconds(
        &mut self,
        run_id: &str,
        seconds: &[(Phase, f64)],
    ) -> Result<(), StoreError> {
        check_run_id(&self.path, run_id)?;
        if let Some((phase, s)) = seconds.iter().find(|(_, s)| !(s.is_finite() && *s >= 0.0)) {
            return Err(invalid(
                &self.path,
                format!("phase_times[{}].seconds", phase.as_str()),
                format!("{s} is not a finite non-negative number of seconds"),
            ));
        }
        let op = "adding phase times";
        let tx = self.begin(op)?;
        ensure_run(&tx, &self.path, run_id)?;
        for (phase, s) in seconds {
            tx.execute(
                "INSERT INTO phase_times (run_id, phase, seconds) VALUES (?1, ?2, ?3) \
                 ON CONFLICT (run_id, phase) DO UPDATE SET seconds = seconds + excluded.seconds",
                params![run_id, phase.as_str(), s],
            )
            .map_err(self.err(op))?;
        }
        tx.commit().map_err(self.err(op))
    }

    /// Starts a write transaction. `IMMEDIATE` takes the write lock up front, so the checks
    /// made inside still hold at commit. The public writes take `&mut self`, so no other
    /// transaction of this connection can be open (hence "unchecked" is sound).
    fn begin(&self, op: &'static str) -> Result<Transaction<'_>, StoreError> {
        Transaction::new_unchecked(&self.conn, TransactionBehavior::Immediate).map_err(self.err(op))
    }
}

/// Inserts the point, its records and their episodes (already validated).
fn write_inference_records(
    conn: &Connection,
    point: &EvalPoint,
    inferred: &[InferenceRecord],
) -> rusqlite::Result<()> {
    let mut stmt = conn.prepare_cached(
        "INSERT INTO inference_records (run_id, eval_index, task_k, candidates, inferred_mean, \
         accuracy, decided_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
    )?;
    for r in inferred {
        stmt.execute(params![
            point.run_id,
            point.eval_index,
            r.task_k,
            r.candidates,
            r.inferred_mean,
            r.accuracy,
            r.decided_at
        ])?;
    }
    Ok(())
}

/// Task-inference records name distinct tasks of the point, with finite values in range.
fn check_inference_records(
    path: &Path,
    inferred: &[InferenceRecord],
    n_tasks: usize,
) -> Result<(), StoreError> {
    let mut seen = vec![false; n_tasks];
    for (i, r) in inferred.iter().enumerate() {
        let field = |name: &str| format!("inferred[{i}].{name}");
        match seen.get_mut(r.task_k as usize) {
            Some(s) if !*s => *s = true,
            Some(_) => {
                return Err(invalid(
                    path,
                    field("task_k"),
                    format!("task {} twice", r.task_k),
                ));
            }
            None => {
                return Err(invalid(
                    path,
                    field("task_k"),
                    format!("{} is not one of the point's {n_tasks} tasks", r.task_k),
                ));
            }
        }
        if r.candidates == 0 {
            return Err(invalid(
                path,
                field("candidates"),
                "must be at least 1".into(),
            ));
        }
        check_finite(path, &field("inferred_mean"), r.inferred_mean)?;
        if !(0.0..=1.0).contains(&r.accuracy) {
            return Err(invalid(
                path,
                field("accuracy"),
                format!("{} is not in [0, 1]", r.accuracy),
            ));
        }
        if !(r.decided_at.is_finite() && r.decided_at >= 0.0) {
            return Err(invalid(
                path,
                field("decided_at"),
                format!("{} is not a finite step >= 0", r.decided_at),
            ));
        }
    }
    Ok(())
}

fn write_eval_point(
    conn: &Connection,
    point: &EvalPoint,
    records: &[&EvalRecord],
) -> rusqlite::Result<()> {
    conn.prepare_cached(
        "INSERT INTO eval_points (run_id, eval_index, global_step, learner_step, train_task_k, \
         cycle, policy_version, wall_time_s) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
    )?
    .execute(params![
        point.run_id,
        point.eval_index,
        point.global_step,
        point.learner_step,
        point.train_task_k,
        point.cycle,
        point.policy_version,
        point.wall_time_s
    ])?;
    let mut record_stmt = conn.prepare_cached(
        "INSERT INTO eval_records (run_id, eval_index, task_k, mean) VALUES (?1, ?2, ?3, ?4)",
    )?;
    let mut episode_stmt = conn.prepare_cached(
        "INSERT INTO eval_episodes (run_id, eval_index, task_k, episode_idx, episode_return) \
         VALUES (?1, ?2, ?3, ?4, ?5)",
    )?;
    for record in records {
        record_stmt.execute(params![
            point.run_id,
            point.eval_index,
            record.task_k,
            record.mean
        ])?;
        for (episode_idx, value) in record.episode_returns.iter().enumerate() {
            episode_stmt.execute(params![
                point.run_id,
                point.eval_index,
                record.task_k,
                episode_idx,
                value
            ])?;
        }
    }
    Ok(())
}

/// Number of tasks per eval point of the run, from its first point; `None` before any point.
fn run_task_count(conn: &Connection, run_id: &str) -> rusqlite::Result<Option<usize>> {
    let n: usize = conn.query_row(
        "SELECT count(*) FROM eval_records WHERE run_id = ?1 AND eval_index = \
         (SELECT min(eval_index) FROM eval_points WHERE run_id = ?1)",
        [run_id],
        |r| r.get(0),
    )?;
    Ok((n > 0).then_some(n))
}

/// The first field in which `new` differs from `stored`.
fn first_run_difference(stored: &RunInfo, new: &RunInfo) -> Option<&'static str> {
    [
        ("benchmark", stored.benchmark == new.benchmark),
        ("method", stored.method == new.method),
        ("seed", stored.seed == new.seed),
        ("config_toml", stored.config_toml == new.config_toml),
        ("started_at", stored.started_at == new.started_at),
        (
            "maskrl_version",
            stored.maskrl_version == new.maskrl_version,
        ),
    ]
    .into_iter()
    .find_map(|(field, same)| (!same).then_some(field))
}

/// The first field (named for the error message) in which a new eval point differs from the
/// stored one. Floats compare with `==`, exact for the finite values the store holds; not bit
/// for bit, because SQLite reads a stored -0.0 back as 0.0. `wall_time_s` is not compared.
fn first_eval_difference(
    stored: &EvalPoint,
    stored_records: &[EvalRecord],
    new: &EvalPoint,
    new_records: &[&EvalRecord],
) -> Option<String> {
    let point_fields = [
        ("global_step", stored.global_step == new.global_step),
        ("learner_step", stored.learner_step == new.learner_step),
        ("train_task_k", stored.train_task_k == new.train_task_k),
        ("cycle", stored.cycle == new.cycle),
        (
            "policy_version",
            stored.policy_version == new.policy_version,
        ),
        ("number of tasks", stored_records.len() == new_records.len()),
    ];
    if let Some((field, _)) = point_fields.iter().find(|(_, same)| !same) {
        return Some(field.to_string());
    }
    stored_records.iter().zip(new_records).find_map(|(s, n)| {
        if s.episode_returns != n.episode_returns {
            Some(format!("records[task {}].episode_returns", s.task_k))
        } else if s.mean != n.mean {
            Some(format!("records[task {}].mean", s.task_k))
        } else {
            None
        }
    })
}

/// The learner records its training curve and task boundaries here.
impl transport::record::RunRecorder for Store {
    fn train_points(
        &mut self,
        points: &[TrainPoint],
    ) -> Result<(), transport::record::RecordError> {
        self.insert_train_points(points)?;
        Ok(())
    }

    fn task_boundary(
        &mut self,
        boundary: &TaskBoundary,
    ) -> Result<(), transport::record::RecordError> {
        self.insert_task_boundary(boundary)?;
        Ok(())
    }

    fn phase_seconds(
        &mut self,
        run_id: &str,
        seconds: &[(Phase, f64)],
    ) -> Result<(), transport::record::RecordError> {
        self.add_phase_seconds(run_id, seconds)?;
        Ok(())
    }
}
