//! Replay of `metaworld_*.json` (made with the real metaworld 3.1.1 + mujoco 3.3.0): per task,
//! the reset observation and a few steps under the file's recorded actions — observation,
//! reward and success — through a worker, as the env sends them.

use serde_json::Value;

use super::TASKS;
use super::worker::{ACT_DIM, OBS_DIM, Worker, WorkerCommand};
use crate::vectors::{Mismatch, ReplayReport};

/// Observations and rewards agree to `ABS + REL·|expected|`. The same wheels on another CPU
/// differ in the last digits (faucet-close's reward by 2.6e-9 of 2.44 between the file's
/// machine and a Zen 3), while a physics or reward difference is far larger.
pub const ABS: f64 = 1e-9;
pub const REL: f64 = 1e-8;

/// Replays every task of `file` with the set-up's worker.
pub fn replay(file: &Value) -> Result<ReplayReport, String> {
    let command = WorkerCommand::from_setup().map_err(|e| e.to_string())?;
    replay_with(&command, file)
}

/// Replays every task of `file` with a worker started by `command`.
pub fn replay_with(command: &WorkerCommand, file: &Value) -> Result<ReplayReport, String> {
    let tasks = file
        .get("tasks")
        .and_then(Value::as_array)
        .ok_or("missing array `tasks`")?;
    let mut worker = Worker::spawn(command).map_err(|e| e.to_string())?;
    let mut report = ReplayReport::new("metaworld_");
    for (i, task) in tasks.iter().enumerate() {
        let at = format!("tasks[{i}]");
        let name = task
            .get("env")
            .and_then(Value::as_str)
            .ok_or_else(|| format!("{at}: missing string `env`"))?;
        let k = TASKS
            .iter()
            .position(|t| *t == name)
            .ok_or_else(|| format!("{at}: `{name}` is not a CW10 task ({TASKS:?})"))?;
        worker.set_task(k as u8).map_err(|e| e.to_string())?;
        let mut obs = [0.0; OBS_DIM];
        worker.reset(&mut obs).map_err(|e| e.to_string())?;
        compare(
            &mut report,
            &format!("{at} ({name}) reset"),
            "obs",
            &floats(task, "reset_obs", &at)?,
            &obs,
        );
        let steps = task
            .get("first_steps_uniform_actions_seed0")
            .and_then(Value::as_array)
            .ok_or_else(|| format!("{at}: missing array `first_steps_uniform_actions_seed0`"))?;
        for (t, step) in steps.iter().enumerate() {
            let loc = format!("{at} ({name}) steps[{t}]");
            let a = floats(step, "a", &loc)?;
            let action: [f64; ACT_DIM] = a.try_into().map_err(|a: Vec<f64>| {
                format!("{loc}.a: {} values, expected {ACT_DIM}", a.len())
            })?;
            let reply = worker.step(&action, &mut obs).map_err(|e| e.to_string())?;
            compare(&mut report, &loc, "obs", &floats(step, "obs", &loc)?, &obs);
            compare(
                &mut report,
                &loc,
                "r",
                &[number(step, "r", &loc)?],
                &[reply.reward],
            );
            report.check(
                || loc.clone(),
                "success",
                number(step, "success", &loc)?,
                reply.success,
            );
        }
    }
    Ok(report)
}

fn compare(
    report: &mut ReplayReport,
    location: &str,
    field: &str,
    expected: &[f64],
    actual: &[f64],
) {
    report.checks += 1;
    let worst = expected
        .iter()
        .zip(actual)
        .map(|(e, a)| (e - a).abs())
        .fold(0.0f64, f64::max);
    let within = expected
        .iter()
        .zip(actual)
        .all(|(e, a)| (e - a).abs() <= ABS + REL * e.abs());
    if expected.len() != actual.len() || !within {
        report.mismatches.push(Mismatch {
            location: location.to_owned(),
            field: format!("{field} (largest difference {worst:e})"),
            expected: format!("{expected:?}"),
            actual: format!("{actual:?}"),
        });
    }
}

fn floats(v: &Value, key: &str, at: &str) -> Result<Vec<f64>, String> {
    v.get(key)
        .and_then(Value::as_array)
        .ok_or_else(|| format!("{at}: missing array `{key}`"))?
        .iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| format!("{at}.{key}: {x} is not a number"))
        })
        .collect()
}

fn number(v: &Value, key: &str, at: &str) -> Result<f64, String> {
    v.get(key)
        .and_then(Value::as_f64)
        .ok_or_else(|| format!("{at}: missing number `{key}`"))
}
