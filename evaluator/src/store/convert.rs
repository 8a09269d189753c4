//! Checked conversions between the domain types and SQLite values, and input validation.

use std::path::Path;

use super::StoreError;
use super::types::{EvalPoint, EvalRecord, TrainPoint, mean_of};

/// Relative tolerance when checking a record's `mean` against its episodes: room for a caller
/// that summed in another order, far below any difference a metric could see.
const MEAN_REL_TOL: f64 = 1e-9;

/// Builds the `InvalidInput` error for `field`.
pub(crate) fn invalid(path: &Path, field: impl Into<String>, reason: String) -> StoreError {
    StoreError::InvalidInput {
        path: path.to_path_buf(),
        field: field.into(),
        reason,
    }
}

/// A counter as an SQLite integer; values above `i64::MAX` are refused, not wrapped.
pub(crate) fn to_sql_int(path: &Path, field: &str, value: u64) -> Result<i64, StoreError> {
    i64::try_from(value).map_err(|_| {
        invalid(
            path,
            field,
            format!("{value} does not fit SQLite's signed 64-bit INTEGER"),
        )
    })
}

/// Refuses NaN and infinities: SQLite stores NaN as NULL, and no metric is defined on them.
pub(crate) fn check_finite(path: &Path, field: &str, value: f64) -> Result<(), StoreError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(invalid(
            path,
            field,
            format!("{value} is not a finite number"),
        ))
    }
}

/// Refuses an empty run id, which would make every later lookup ambiguous in the CLI.
pub(crate) fn check_run_id(path: &Path, run_id: &str) -> Result<(), StoreError> {
    if run_id.is_empty() {
        return Err(invalid(path, "run_id", "must not be empty".to_string()));
    }
    Ok(())
}

/// Checks one eval point and its records before anything is written: one record per task
/// `0..n_tasks` (in any order), matching `eval_index`, finite values, a consistent `mean`, and a
/// `train_task_k` that is one of the evaluated tasks. Returns the records sorted by task.
pub(crate) fn check_eval_point<'r>(
    path: &Path,
    point: &EvalPoint,
    records: &'r [EvalRecord],
) -> Result<Vec<&'r EvalRecord>, StoreError> {
    check_run_id(path, &point.run_id)?;
    for (field, value) in [
        ("eval_index", point.eval_index),
        ("global_step", point.global_step),
        ("learner_step", point.learner_step),
        ("policy_version", point.policy_version),
    ] {
        to_sql_int(path, field, value)?;
    }
    check_finite(path, "wall_time_s", point.wall_time_s)?;
    if records.is_empty() {
        return Err(invalid(
            path,
            "records",
            "an eval point needs at least one task".to_string(),
        ));
    }
    let mut sorted: Vec<&EvalRecord> = records.iter().collect();
    sorted.sort_by_key(|r| r.task_k);
    for (expected_k, record) in sorted.iter().enumerate() {
        if record.task_k as usize != expected_k {
            let tasks: Vec<u32> = sorted.iter().map(|r| r.task_k).collect();
            return Err(invalid(
                path,
                "records.task_k",
                format!(
                    "the tasks must be exactly 0..{} once each, got {tasks:?}",
                    sorted.len()
                ),
            ));
        }
        check_record(path, point.eval_index, record)?;
    }
    if point.train_task_k as usize >= sorted.len() {
        return Err(invalid(
            path,
            "train_task_k",
            format!(
                "{} is not one of the {} evaluated tasks",
                point.train_task_k,
                sorted.len()
            ),
        ));
    }
    Ok(sorted)
}

fn check_record(path: &Path, eval_index: u64, record: &EvalRecord) -> Result<(), StoreError> {
    let k = record.task_k;
    if record.eval_index != eval_index {
        return Err(invalid(
            path,
            format!("records[task {k}].eval_index"),
            format!(
                "{} differs from the point's eval_index {eval_index}",
                record.eval_index
            ),
        ));
    }
    if record.episode_returns.is_empty() {
        return Err(invalid(
            path,
            format!("records[task {k}].episode_returns"),
            "needs at least one episode".to_string(),
        ));
    }
    for (i, &value) in record.episode_returns.iter().enumerate() {
        check_finite(
            path,
            &format!("records[task {k}].episode_returns[{i}]"),
            value,
        )?;
    }
    let field = format!("records[task {k}].mean");
    check_finite(path, &field, record.mean)?;
    let expected = mean_of(&record.episode_returns);
    if !expected.is_finite() {
        return Err(invalid(
            path,
            field,
            format!("the episodes' mean overflows to {expected}"),
        ));
    }
    if (record.mean - expected).abs() > MEAN_REL_TOL * expected.abs().max(1.0) {
        return Err(invalid(
            path,
            format!("records[task {k}].mean"),
            format!(
                "{} is not the mean of its episodes ({expected})",
                record.mean
            ),
        ));
    }
    Ok(())
}

/// Checks one train point; returns its losses as JSON text.
pub(crate) fn check_train_point(path: &Path, point: &TrainPoint) -> Result<String, StoreError> {
    check_run_id(path, &point.run_id)?;
    to_sql_int(path, "global_step", point.global_step)?;
    to_sql_int(path, "episodes", point.episodes)?;
    if let Some(mean) = point.episode_return_mean {
        check_finite(path, "episode_return_mean", mean)?;
    }
    check_finite(path, "fps", point.fps)?;
    for (key, &value) in &point.losses {
        check_finite(path, &format!("losses[{key:?}]"), value)?;
    }
    serde_json::to_string(&point.losses)
        .map_err(|e| invalid(path, "losses", format!("cannot be written as JSON: {e}")))
}
