//! `maskrl report tensorboard`: each run's curves as a TensorBoard event file
//! (`OUT/<run id>/events.out.tfevents.<start>.maskrl`, [`stats::tensorboard`]), so that
//! `tensorboard --logdir OUT` shows the runs side by side.
//!
//! | tag | step | value |
//! |---|---|---|
//! | `eval/<task name>` | the eval point's global step | the task's eval mean |
//! | `train/episode_return` | each iteration's global step | mean return of the episodes that ended (iterations where none ended are left out) |
//! | `train/fps` | the same | environment steps per second |
//! | `losses/<key>` per stored loss key (`losses/policy`, `losses/approx_kl`, …) | the same | as recorded |
//!
//! Wall times: the run's start plus each eval point's stored seconds; the store keeps no clock
//! for training points, so theirs are interpolated in global step between the eval points
//! around them. Runs still in progress are exported as far as they got.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};

use evaluator::store::{RunStatus, Store};
use stats::tensorboard::EventWriter;

use super::RunsArgs;
use crate::report::runs::{self, LoadedRun};

#[derive(clap::Args)]
pub struct TensorboardArgs {
    #[command(flatten)]
    runs: RunsArgs,
    /// Folder the event files are written to, one sub-folder per run (created if missing).
    #[arg(long)]
    out: PathBuf,
}

/// One run as it is exported: its folder's contents and its eval points' wall times.
struct Export {
    loaded: LoadedRun,
    /// Seconds since the run started, per eval point (aligned with the eval matrix).
    eval_wall_s: Vec<f64>,
}

pub(super) fn run(args: TensorboardArgs) -> anyhow::Result<usize> {
    let mut exports = Vec::new();
    let mut n_skipped = 0;
    for dir in &args.runs.runs {
        match load(dir) {
            Ok(e) => exports.push(e),
            Err(e) => {
                eprintln!("maskrl report: left out {}: {e:#}", dir.display());
                n_skipped += 1;
            }
        }
    }
    let mut ids = BTreeSet::new();
    for e in &exports {
        let id = &e.loaded.stored.info.run_id;
        if !ids.insert(id) {
            bail!(
                "two of the folders given hold run {id}: their event files would share \
                 {}/{id}; give one folder per run",
                args.out.display()
            );
        }
    }
    for e in &exports {
        let info = &e.loaded.stored.info;
        let start = unix_seconds(&info.started_at).unwrap_or_else(|| {
            eprintln!(
                "maskrl report tensorboard: {}: start time {:?} is not RFC 3339 UTC; wall \
                 times count from the Unix epoch",
                e.loaded.dir.display(),
                info.started_at
            );
            0.0
        });
        let bytes = events(e, start).into_bytes();
        let dir = args.out.join(&info.run_id);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!("events.out.tfevents.{}.maskrl", start as u64));
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        let status = e.loaded.stored.status;
        let note = if status == RunStatus::Completed {
            String::new()
        } else {
            format!(" (run {}: exported as far as it got)", status.as_str())
        };
        println!("{}{note}", path.display());
    }
    Ok(n_skipped)
}

fn load(dir: &std::path::Path) -> anyhow::Result<Export> {
    let loaded = runs::load(dir)?;
    let store = Store::open_read_only(dir.join("results.sqlite"))?;
    let points = store.eval_points(&loaded.stored.info.run_id)?;
    let wall: BTreeMap<u64, f64> = points
        .iter()
        .map(|(p, _)| (p.eval_index, p.wall_time_s))
        .collect();
    let eval_wall_s = loaded
        .matrix
        .eval_indices
        .iter()
        .map(|i| wall.get(i).copied().unwrap_or(0.0))
        .collect();
    Ok(Export {
        loaded,
        eval_wall_s,
    })
}

/// The run's event file: the eval points first, then the training curve (TensorBoard sorts
/// each tag by step, so the order between tags does not matter).
fn events(e: &Export, start: f64) -> EventWriter {
    let r = &e.loaded;
    let mut file = EventWriter::new(start);
    let tags = eval_tags(&r.config.curriculum, r.matrix.n_tasks());
    for ((&step, row), &wall) in r
        .matrix
        .global_steps
        .iter()
        .zip(&r.matrix.means)
        .zip(&e.eval_wall_s)
    {
        for (tag, &v) in tags.iter().zip(row) {
            file.scalar(tag, step, start + wall, v as f32);
        }
    }
    let anchors: Vec<(u64, f64)> = r
        .matrix
        .global_steps
        .iter()
        .copied()
        .zip(e.eval_wall_s.iter().copied())
        .collect();
    for p in &r.train {
        let wall = start + interpolate(&anchors, p.global_step);
        let step = p.global_step;
        if let Some(v) = p.episode_return_mean.filter(|v| v.is_finite()) {
            file.scalar("train/episode_return", step, wall, v as f32);
        }
        if p.fps.is_finite() && p.fps > 0.0 {
            file.scalar("train/fps", step, wall, p.fps as f32);
        }
        for (key, &v) in &p.losses {
            if v.is_finite() {
                file.scalar(&loss_tag(key), step, wall, v as f32);
            }
        }
    }
    file
}

/// Follows run `run_id`'s store while it trains (`maskrl run --tensorboard`): every few
/// seconds, appends the eval and training points stored since the last look to
/// `dir/events.out.tfevents.<now>.maskrl`, with the same tags as the export and wall times
/// read off the clock. Returns once `stop` is set, after a last look.
pub(crate) fn follow(
    store_path: &Path,
    run_id: &str,
    curriculum: &str,
    n_tasks: usize,
    dir: &Path,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let now = || {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64())
    };
    let path = dir.join(format!("events.out.tfevents.{}.maskrl", now() as u64));
    let mut out =
        std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut file = EventWriter::new(now());
    let tags = eval_tags(curriculum, n_tasks);
    let (mut next_eval, mut next_train_step) = (0u64, 0u64);
    loop {
        let last_look = stop.load(Ordering::Relaxed);
        // The run creates its store before this thread starts; a failed read (a writer
        // mid-checkpoint) is retried at the next look.
        if let Ok(store) = Store::open_read_only(store_path) {
            let wall = now();
            for (p, records) in store.eval_points(run_id).unwrap_or_default() {
                if p.eval_index < next_eval {
                    continue;
                }
                next_eval = p.eval_index + 1;
                for r in records {
                    if let Some(tag) = tags.get(r.task_k as usize) {
                        file.scalar(tag, p.global_step, wall, r.mean as f32);
                    }
                }
            }
            for p in store.train_points(run_id).unwrap_or_default() {
                if p.global_step < next_train_step {
                    continue;
                }
                next_train_step = p.global_step + 1;
                if let Some(v) = p.episode_return_mean.filter(|v| v.is_finite()) {
                    file.scalar("train/episode_return", p.global_step, wall, v as f32);
                }
                if p.fps.is_finite() && p.fps > 0.0 {
                    file.scalar("train/fps", p.global_step, wall, p.fps as f32);
                }
                for (key, &v) in &p.losses {
                    if v.is_finite() {
                        file.scalar(&loss_tag(key), p.global_step, wall, v as f32);
                    }
                }
            }
        }
        out.write_all(&file.take_bytes())
            .and_then(|()| out.flush())
            .with_context(|| format!("writing {}", path.display()))?;
        if last_look {
            return Ok(());
        }
        for _ in 0..20 {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// A stored loss key as a tag: `losses/<key>` (the PPO loop stores bare names: `policy`,
/// `approx_kl`, …), kept as it is when it already has a group.
fn loss_tag(key: &str) -> String {
    if key.contains('/') {
        key.to_owned()
    } else {
        format!("losses/{key}")
    }
}

/// `eval/<task name>` per task, the names from the curriculum (`eval/task<k>` where it
/// cannot be built, e.g. ProcGen without `libenv.so`); a name that repeats gets its task
/// number, so no two tasks share a tag.
fn eval_tags(curriculum: &str, n_tasks: usize) -> Vec<String> {
    let env = envs::registry::make(curriculum).ok();
    let names: Vec<String> = (0..n_tasks)
        .map(|k| match &env {
            Some(env) if k < env.num_tasks() => env.task_name(k),
            _ => format!("task{k}"),
        })
        .collect();
    names
        .iter()
        .enumerate()
        .map(|(k, n)| {
            if names.iter().filter(|m| *m == n).count() > 1 {
                format!("eval/{n} (task {})", k + 1)
            } else {
                format!("eval/{n}")
            }
        })
        .collect()
}

/// Seconds since the run started at `step`: linear between the `(step, seconds)` anchors, from
/// (0, 0) before the first and flat after the last.
fn interpolate(anchors: &[(u64, f64)], step: u64) -> f64 {
    let mut prev = (0u64, 0.0f64);
    for &(s, t) in anchors {
        if step <= s {
            if s == prev.0 {
                return t;
            }
            let f = (step - prev.0.min(step)) as f64 / (s - prev.0) as f64;
            return prev.1 + f * (t - prev.1);
        }
        prev = (s, t);
    }
    prev.1
}

/// `YYYY-MM-DDTHH:MM:SSZ` (what `maskrl run` stores) as seconds since the Unix epoch.
fn unix_seconds(text: &str) -> Option<f64> {
    let b = text.as_bytes();
    if b.len() != 20 || b[4] != b'-' || b[7] != b'-' || b[10] != b'T' || b[19] != b'Z' {
        return None;
    }
    let num = |r: std::ops::Range<usize>| text.get(r)?.parse::<i64>().ok();
    let (y, m, d) = (num(0..4)?, num(5..7)?, num(8..10)?);
    let (hh, mm, ss) = (num(11..13)?, num(14..16)?, num(17..19)?);
    if !(1..=12).contains(&m) || !(1..=31).contains(&d) || hh > 23 || mm > 59 || ss > 60 {
        return None;
    }
    // Howard Hinnant's days-from-civil, the inverse of `maskrl run`'s civil-from-days.
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some((days * 86_400 + hh * 3600 + mm * 60 + ss) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_utc_to_unix_seconds() {
        assert_eq!(unix_seconds("1970-01-01T00:00:00Z"), Some(0.0));
        assert_eq!(unix_seconds("2000-03-01T00:00:00Z"), Some(951_868_800.0));
        assert_eq!(unix_seconds("2024-02-29T12:34:56Z"), Some(1_709_210_096.0));
        assert_eq!(unix_seconds(""), None);
        assert_eq!(unix_seconds("2024-13-01T00:00:00Z"), None);
        assert_eq!(unix_seconds("2024-02-29 12:34:56Z"), None);
    }

    #[test]
    fn training_wall_times_lie_between_the_eval_points() {
        let anchors = [(100, 10.0), (300, 30.0), (300, 31.0), (500, 35.0)];
        assert_eq!(interpolate(&anchors, 0), 0.0);
        assert_eq!(interpolate(&anchors, 50), 5.0);
        assert_eq!(interpolate(&anchors, 200), 20.0);
        assert_eq!(interpolate(&anchors, 300), 30.0);
        assert_eq!(interpolate(&anchors, 400), 33.0);
        assert_eq!(interpolate(&anchors, 900), 35.0);
        assert_eq!(interpolate(&[], 7), 0.0);
    }

    #[test]
    fn ct8_tags_are_its_task_names() {
        let tags = eval_tags("ct8", 8);
        assert_eq!(tags[0], "eval/d3t0");
        assert_eq!(tags[7], "eval/d3t7");
        assert_eq!(
            eval_tags("no-such-curriculum", 2),
            ["eval/task0", "eval/task1"]
        );
    }
}
