//! Replay of `minigrid_*.json` golden files (VECTORS.md §3).
//!
//! For every layout: the generated grid (cell by cell, goal, lava and inner
//! walls as sets, the ASCII picture), the reset observation, and both
//! trajectories step by step (reward within 1e-9 because the file rounds it to
//! 10 decimals; flags, observations and agent state exactly). The flattened
//! `Env` observation is checked too, so the buffer the network reads is covered.

use std::collections::BTreeSet;
use std::fmt;

use serde_json::Value;

use super::crossing::{START_DIR, START_POS};
use super::view::{VIEW, View};
use super::{Cell, Crossing, CrossingTask};
use crate::Env;
use crate::vectors::ReplayReport;

/// Rewards in the file are rounded to 10 decimal places.
const REWARD_TOLERANCE: f64 = 1e-9;

/// A float compared within [`REWARD_TOLERANCE`].
struct Approx(f64);

impl PartialEq for Approx {
    fn eq(&self, other: &Self) -> bool {
        (self.0 - other.0).abs() <= REWARD_TOLERANCE
    }
}

impl fmt::Debug for Approx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (±{REWARD_TOLERANCE:e})", self.0)
    }
}

/// Replays one parsed `minigrid_*.json` file. `Err` only when the file does not
/// have the documented structure.
pub fn replay(file: &Value) -> Result<ReplayReport, String> {
    let mut report = ReplayReport::new("minigrid");
    let layouts = field(file, "layouts", "")?
        .as_array()
        .ok_or("`layouts` is not an array")?;
    if layouts.is_empty() {
        return Err("`layouts` is empty".to_owned());
    }
    for (k, layout) in layouts.iter().enumerate() {
        replay_layout(&mut report, layout, &format!("layouts[{k}]"))?;
    }
    Ok(report)
}

fn replay_layout(report: &mut ReplayReport, layout: &Value, at: &str) -> Result<(), String> {
    let gym_id = str_field(layout, "env", at)?;
    let seed = u64_field(layout, "seed", at)?;
    let task = CrossingTask::from_gym_id(gym_id, seed).map_err(|e| format!("{at}.env: {e}"))?;
    let mut env = Crossing::new(vec![task.clone()]).map_err(|e| format!("{at}: {e}"))?;
    let grid = env.layout(0).expect("one task").clone();

    let here = || at.to_owned();
    report.check(here, "width", u64_field(layout, "width", at)?, task.size as u64);
    report.check(here, "height", u64_field(layout, "height", at)?, task.size as u64);
    report.check(
        here,
        "max_steps",
        u64_field(layout, "max_steps", at)?,
        u64::from(task.max_steps()),
    );
    report.check(
        here,
        "agent_view_size",
        u64_field(layout, "agent_view_size", at)?,
        VIEW as u64,
    );
    report.check(
        here,
        "see_through_walls",
        bool_field(layout, "see_through_walls", at)?,
        false,
    );
    report.check(
        here,
        "agent_start_pos",
        pos_field(layout, "agent_start_pos", at)?,
        START_POS,
    );
    report.check(
        here,
        "agent_start_dir",
        u64_field(layout, "agent_start_dir", at)?,
        u64::from(START_DIR),
    );
    let goals = grid.cells_of(Cell::Goal);
    report.check(
        here,
        "goal_pos",
        vec![pos_field(layout, "goal_pos", at)?],
        goals,
    );
    for (name, kind) in [("lava_cells", Cell::Lava), ("inner_wall_cells", Cell::Wall)] {
        let expected: BTreeSet<[usize; 2]> = array_field(layout, name, at)?
            .iter()
            .enumerate()
            .map(|(n, p)| as_pos(p, &format!("{at}.{name}[{n}]")))
            .collect::<Result<_, _>>()?;
        let actual: BTreeSet<[usize; 2]> = grid
            .cells_of(kind)
            .into_iter()
            .filter(|&[x, y]| x > 0 && y > 0 && x + 1 < grid.width() && y + 1 < grid.height())
            .collect();
        report.check(here, &format!("{name} (as a set)"), expected, actual);
    }

    let encoding = array_field(layout, "grid_encoding", at)?;
    let actual_encoding = grid.encode();
    report.check(
        here,
        "grid_encoding width",
        encoding.len(),
        actual_encoding.len(),
    );
    for (x, (column, actual_column)) in encoding.iter().zip(&actual_encoding).enumerate() {
        let column = column
            .as_array()
            .ok_or_else(|| format!("{at}.grid_encoding[{x}] is not an array"))?;
        report.check(
            || format!("{at}.grid_encoding[{x}]"),
            "height",
            column.len(),
            actual_column.len(),
        );
        for (y, (cell, actual)) in column.iter().zip(actual_column).enumerate() {
            let loc = format!("{at}.grid_encoding[{x}][{y}]");
            let expected = as_triple(cell, &loc)?;
            report.check(|| loc, "cell", expected, *actual);
        }
    }

    let mut obs = vec![0.0f32; env.obs_spec().len()];
    env.reset(&mut obs);
    let ascii: Vec<String> = array_field(layout, "ascii", at)?
        .iter()
        .enumerate()
        .map(|(y, row)| {
            row.as_str()
                .map(|s| s.replace('L', "~"))
                .ok_or_else(|| format!("{at}.ascii[{y}] is not a string"))
        })
        .collect::<Result<_, _>>()?;
    report.check(
        here,
        "ascii (lava `L` drawn as `~`)",
        ascii,
        env.ascii_rows(),
    );
    check_obs(
        report,
        field(layout, "reset_obs", at)?,
        &env.view(),
        &obs,
        &format!("{at}.reset_obs"),
    )?;

    let optimal: Vec<usize> = array_field(layout, "optimal_actions", at)?
        .iter()
        .enumerate()
        .map(|(t, a)| {
            a.as_u64()
                .map(|a| a as usize)
                .ok_or_else(|| format!("{at}.optimal_actions[{t}] is not an action index"))
        })
        .collect::<Result<_, _>>()?;
    report.check(
        || format!("{at}.optimal_actions"),
        "length (BFS-shortest)",
        optimal.len(),
        env.optimal_actions(0).map_or(0, |p| p.len()),
    );
    let trajectory = array_field(layout, "optimal_trajectory", at)?;
    report.check(
        || format!("{at}.optimal_trajectory"),
        "length",
        optimal.len(),
        trajectory.len(),
    );
    replay_trajectory(report, &mut env, trajectory, &format!("{at}.optimal_trajectory"))?;
    replay_trajectory(
        report,
        &mut env,
        array_field(layout, "random_trajectory", at)?,
        &format!("{at}.random_trajectory"),
    )?;
    Ok(())
}

/// Resets `env` and applies the entries' actions, comparing each step.
fn replay_trajectory(
    report: &mut ReplayReport,
    env: &mut Crossing,
    steps: &[Value],
    at: &str,
) -> Result<(), String> {
    let mut obs = vec![0.0f32; env.obs_spec().len()];
    env.reset(&mut obs);
    for (t, entry) in steps.iter().enumerate() {
        let loc = format!("{at}[{t}]");
        let here = || loc.clone();
        let action = u64_field(entry, "a", &loc)? as usize;
        let step = env.step_action(action, &mut obs);
        report.check(
            here,
            "r",
            Approx(f64_field(entry, "r", &loc)?),
            Approx(step.reward),
        );
        report.check(
            here,
            "terminated",
            bool_field(entry, "terminated", &loc)?,
            step.terminated,
        );
        report.check(
            here,
            "truncated",
            bool_field(entry, "truncated", &loc)?,
            step.time_out,
        );
        if entry.get("agent_pos").is_some() {
            report.check(
                here,
                "agent_pos",
                pos_field(entry, "agent_pos", &loc)?,
                env.agent_pos(),
            );
        }
        if entry.get("agent_dir").is_some() {
            report.check(
                here,
                "agent_dir",
                u64_field(entry, "agent_dir", &loc)?,
                u64::from(env.agent_dir()),
            );
        }
        check_obs(
            report,
            field(entry, "obs", &loc)?,
            &env.view(),
            &obs,
            &format!("{loc}.obs"),
        )?;
    }
    Ok(())
}

/// Compares an `obs[i][j][k]` array with the view cell by cell, and its C-order
/// flattening with the `Env` buffer.
fn check_obs(
    report: &mut ReplayReport,
    expected: &Value,
    view: &View,
    flat: &[f32],
    at: &str,
) -> Result<(), String> {
    let columns = expected
        .as_array()
        .filter(|c| c.len() == VIEW)
        .ok_or_else(|| format!("{at} is not a {VIEW}-column array"))?;
    let mut expected_flat = Vec::with_capacity(VIEW * VIEW * 3);
    for (i, column) in columns.iter().enumerate() {
        let column = column
            .as_array()
            .filter(|c| c.len() == VIEW)
            .ok_or_else(|| format!("{at}[{i}] is not a {VIEW}-row array"))?;
        for (j, cell) in column.iter().enumerate() {
            let loc = format!("{at}[{i}][{j}]");
            let e = as_triple(cell, &loc)?;
            expected_flat.extend(e.map(f32::from));
            report.check(|| loc, "cell", e, view[i][j]);
        }
    }
    report.check(
        || at.to_owned(),
        "flattened Env observation",
        expected_flat.as_slice(),
        flat,
    );
    Ok(())
}

fn field<'a>(v: &'a Value, name: &str, at: &str) -> Result<&'a Value, String> {
    v.get(name).ok_or_else(|| {
        if at.is_empty() {
            format!("missing field `{name}`")
        } else {
            format!("{at}: missing field `{name}`")
        }
    })
}

fn str_field<'a>(v: &'a Value, name: &str, at: &str) -> Result<&'a str, String> {
    field(v, name, at)?
        .as_str()
        .ok_or_else(|| format!("{at}.{name} is not a string"))
}

fn u64_field(v: &Value, name: &str, at: &str) -> Result<u64, String> {
    field(v, name, at)?
        .as_u64()
        .ok_or_else(|| format!("{at}.{name} is not a non-negative integer"))
}

fn f64_field(v: &Value, name: &str, at: &str) -> Result<f64, String> {
    field(v, name, at)?
        .as_f64()
        .ok_or_else(|| format!("{at}.{name} is not a number"))
}

fn bool_field(v: &Value, name: &str, at: &str) -> Result<bool, String> {
    field(v, name, at)?
        .as_bool()
        .ok_or_else(|| format!("{at}.{name} is not a boolean"))
}

fn array_field<'a>(v: &'a Value, name: &str, at: &str) -> Result<&'a [Value], String> {
    field(v, name, at)?
        .as_array()
        .map(Vec::as_slice)
        .ok_or_else(|| format!("{at}.{name} is not an array"))
}

fn pos_field(v: &Value, name: &str, at: &str) -> Result<[usize; 2], String> {
    as_pos(field(v, name, at)?, &format!("{at}.{name}"))
}

fn as_pos(v: &Value, at: &str) -> Result<[usize; 2], String> {
    match v.as_array().map(Vec::as_slice) {
        Some([x, y]) => match (x.as_u64(), y.as_u64()) {
            (Some(x), Some(y)) => Ok([x as usize, y as usize]),
            _ => Err(format!("{at} is not an [x, y] pair of integers")),
        },
        _ => Err(format!("{at} is not an [x, y] pair")),
    }
}

fn as_triple(v: &Value, at: &str) -> Result<[u8; 3], String> {
    let bad = || format!("{at} is not a [type, colour, state] triple of bytes");
    let items = v.as_array().filter(|a| a.len() == 3).ok_or_else(bad)?;
    let mut out = [0u8; 3];
    for (o, item) in out.iter_mut().zip(items) {
        *o = item
            .as_u64()
            .and_then(|n| u8::try_from(n).ok())
            .ok_or_else(bad)?;
    }
    Ok(out)
}
