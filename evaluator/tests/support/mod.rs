//! Builders shared by the store tests: deterministic runs, eval points and records whose values
//! have full-precision mantissas, so a lossy round trip would show.

#![allow(dead_code)] // each test binary uses its own subset

use std::collections::BTreeMap;

use evaluator::store::{EvalPoint, EvalRecord, RunInfo, TrainPoint};

/// A run with a multi-line config (exercises CSV quoting).
pub fn run_info(run_id: &str) -> RunInfo {
    RunInfo {
        run_id: run_id.to_string(),
        benchmark: "CT8".to_string(),
        method: "mask_lc".to_string(),
        seed: 7,
        config_toml: "[ppo]\nlr = 0.00025\nname = \"a, \\\"quoted\\\" value\"\n".to_string(),
        started_at: "2026-12-13T05:00:00Z".to_string(),
        maskrl_version: "0.0.0+test".to_string(),
    }
}

/// Eval point `eval_index` at `global_step = 512 * (eval_index + 1)`, training task
/// `eval_index % n_tasks`.
pub fn eval_point(run_id: &str, eval_index: u64, n_tasks: u32) -> EvalPoint {
    EvalPoint {
        run_id: run_id.to_string(),
        eval_index,
        global_step: 512 * (eval_index + 1),
        learner_step: eval_index + 1,
        train_task_k: (eval_index % u64::from(n_tasks)) as u32,
        cycle: 0,
        policy_version: 1000 + eval_index,
        wall_time_s: 0.25 * eval_index as f64,
    }
}

/// The value of episode `episode_idx` of task `task_k` at `eval_index`: irrational-ish, so every
/// mantissa bit matters.
pub fn episode_value(eval_index: u64, task_k: u32, episode_idx: usize) -> f64 {
    (eval_index as f64 * 0.1 + f64::from(task_k)).sin() / 3.0 + episode_idx as f64 * 1e-7
}

/// One record per task `0..n_tasks`, each with `n_episodes` episodes.
pub fn records(eval_index: u64, n_tasks: u32, n_episodes: usize) -> Vec<EvalRecord> {
    (0..n_tasks)
        .map(|k| {
            let values = (0..n_episodes)
                .map(|i| episode_value(eval_index, k, i))
                .collect();
            EvalRecord::new(eval_index, k, values)
        })
        .collect()
}

/// A train point at `global_step` with two losses.
pub fn train_point(run_id: &str, global_step: u64, task_k: u32) -> TrainPoint {
    let losses = BTreeMap::from([
        (
            "losses/pg".to_string(),
            -0.012_345_678_901_234_5 * global_step as f64,
        ),
        ("losses/value".to_string(), 1.0 / 3.0),
    ]);
    TrainPoint {
        run_id: run_id.to_string(),
        global_step,
        task_k,
        episode_return_mean: (!global_step.is_multiple_of(3)).then_some(global_step as f64 / 7.0),
        episodes: global_step / 100,
        fps: 12_345.678,
        losses,
    }
}
