//! Replay of the `ctgraph_*.json` golden files (VECTORS §1 and §2).
//!
//! Two schemas share the family prefix, told apart by their fields:
//! - env files (`config`, `episodes`, ...): the dataset with its generation
//!   intermediates, the construction draws, and scripted episodes of the raw env;
//! - the MT19937 file (`raw_u32_seed*_first*`, ...): numpy `RandomState` draws.
//!
//! Every comparison is exact; floats compare by bit pattern.

use std::fmt;

use serde_json::Value;

use super::config::CtGraphConfig;
use super::env::{CtGraph, path_to_task};
use super::images::{self, PIXELS};
use super::mt19937::Mt19937;
use crate::vectors::ReplayReport;

/// Replays one parsed `ctgraph_*` file. `Err` only when the file is structurally
/// malformed (a missing field, a wrong type, a config the env rejects).
pub fn replay(file: &Value) -> Result<ReplayReport, String> {
    let mut report = ReplayReport::new("ctgraph");
    let obj = file.as_object().ok_or("the file is not a JSON object")?;
    if obj.contains_key("episodes") {
        replay_env(file, &mut report)?;
    } else if obj.keys().any(|k| k.starts_with("raw_u32_seed")) {
        replay_rng(file, &mut report)?;
    } else {
        return Err("neither the env schema (`config`, `episodes`) nor the MT19937 schema \
                    (`raw_u32_seed<S>_first<N>`)"
            .to_owned());
    }
    Ok(report)
}

/// A float compared by bit pattern.
#[derive(Clone, Copy)]
struct Exact(f64);

impl PartialEq for Exact {
    fn eq(&self, other: &Self) -> bool {
        self.0.to_bits() == other.0.to_bits()
    }
}

impl fmt::Debug for Exact {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.0)
    }
}

fn replay_env(file: &Value, report: &mut ReplayReport) -> Result<(), String> {
    let config: CtGraphConfig = serde_json::from_value(get(file, "config", "")?.clone())
        .map_err(|e| format!("config: {e}"))?;
    let mut env = CtGraph::new(config).map_err(|e| format!("config: {e}"))?;
    check_derived(report, get(file, "derived", "")?, &env)?;

    let path = ints(get(file, "high_reward_path_after_construction(general_seed)", "")?, "")?;
    let actual: Vec<i64> = env.default_high_reward_path().iter().map(|&p| p as i64).collect();
    report.check(String::new, "high_reward_path_after_construction(general_seed)", path, actual);
    let pos = int(get(file, "env_rnd_mt19937_pos_after_construction", "")?, "")?;
    report.check(
        String::new,
        "env_rnd_mt19937_pos_after_construction",
        pos,
        env.env_rng_pos() as i64,
    );

    if !env.layout().one_d {
        check_dataset(report, file, &env)?;
    }

    for (e, episode) in array(get(file, "episodes", "")?, "episodes")?.iter().enumerate() {
        replay_episode(report, &mut env, file, episode, e)?;
    }
    Ok(())
}

fn check_derived(report: &mut ReplayReport, derived: &Value, env: &CtGraph) -> Result<(), String> {
    let l = env.layout();
    let at = "derived";
    let mdp = ints(get(derived, "MDPsize_total_wait_decision", at)?, at)?;
    let mdp_actual: Vec<i64> = l.mdp_size.iter().map(|&v| v as i64).collect();
    report.check(|| at.to_owned(), "MDPsize_total_wait_decision", mdp, mdp_actual);
    let sizes = ints(get(derived, "setSizes", at)?, at)?;
    let sizes_actual: Vec<i64> = l.set_sizes.iter().map(|&v| v as i64).collect();
    report.check(|| at.to_owned(), "setSizes", sizes, sizes_actual);
    let ranges = ints(get(derived, "OBS_ranges", at)?, at)?;
    let ranges_actual: Vec<i64> = l.obs_ranges.iter().flatten().map(|&v| v as i64).collect();
    report.check(|| at.to_owned(), "OBS_ranges", ranges, ranges_actual);
    let action_dim = int(get(derived, "action_dim", at)?, at)?;
    report.check(|| at.to_owned(), "action_dim", action_dim, (l.branch + 1) as i64);
    Ok(())
}

fn check_dataset(report: &mut ReplayReport, file: &Value, env: &CtGraph) -> Result<(), String> {
    let l = env.layout();
    let stored = array(get(file, "image_dataset_u8", "")?, "image_dataset_u8")?;
    report.check(String::new, "image_dataset_u8.len", stored.len(), l.nr_of_images);
    for (i, image) in stored.iter().enumerate() {
        let at = format!("image_dataset_u8[{i}]");
        let expected = ints(image, &at)?;
        match env.dataset_image(i) {
            Some(actual) => check_pixels(report, &at, "", &expected, actual),
            None => {
                report.check(|| at.clone(), "exists", true, false);
            }
        }
    }

    let (generated, _) = images::generate_dataset(l.image_seed, l.nr_of_images, l.noise);
    let recorded = array(get(file, "image_dataset_intermediates", "")?, "image_dataset_intermediates")?;
    report.check(String::new, "image_dataset_intermediates.len", recorded.len(), generated.len());
    for (i, (rec, g)) in recorded.iter().zip(&generated).enumerate() {
        let at = format!("image_dataset_intermediates[{i}]");
        report.check(|| at.clone(), "idx", int(get(rec, "idx", &at)?, &at)?, i as i64);
        let pattern = ints(get(rec, "pattern4x4", &at)?, &at)?;
        let pattern_actual: Vec<i64> = g.pattern4x4.iter().map(|&v| i64::from(v)).collect();
        report.check(|| at.clone(), "pattern4x4", pattern, pattern_actual);
        let angle = int(get(rec, "angle_deg", &at)?, &at)?;
        report.check(|| at.clone(), "angle_deg", angle, i64::from(g.angle_deg));
        let pre = floats(get(rec, "pre_rotation_values", &at)?, &at)?;
        let pre_actual: Vec<Exact> = g.pre_rotation_values.iter().map(|&v| Exact(v)).collect();
        report.check(|| at.clone(), "pre_rotation_values", pre, pre_actual);
        let rotated = floats(get(rec, "image_float_rotated", &at)?, &at)?;
        report.check(|| at.clone(), "image_float_rotated.len", rotated.len(), PIXELS);
        for (p, (e, &a)) in rotated.iter().zip(&g.image_float_rotated).enumerate() {
            let field = || format!("image_float_rotated[{}][{}]", p / 12, p % 12);
            check_value(report, &at, field, *e, Exact(a));
        }
        let u8s = ints(get(rec, "image_u8", &at)?, &at)?;
        check_pixels(report, &at, "image_u8", &u8s, &g.image_u8);
    }
    Ok(())
}

fn replay_episode(
    report: &mut ReplayReport,
    env: &mut CtGraph,
    file: &Value,
    episode: &Value,
    e: usize,
) -> Result<(), String> {
    let at = format!("episodes[{e}]");
    let path: Vec<usize> = ints(get(episode, "high_reward_path", &at)?, &at)?
        .into_iter()
        .map(|p| usize::try_from(p).map_err(|_| format!("{at}.high_reward_path: negative branch {p}")))
        .collect::<Result<_, _>>()?;
    let task = int(get(episode, "task_index", &at)?, &at)?;
    let branch = env.layout().branch;
    report.check(|| at.clone(), "task_index", task, path_to_task(&path, branch) as i64);
    env.set_high_reward_path(&path).map_err(|e| format!("{at}: {e}"))?;

    env.reset_raw();
    let reset_at = format!("{at}.reset");
    let reset_idx = int(get(file, "reset_obs_image_idx", "")?, "")?;
    report.check(|| reset_at.clone(), "reset_obs_image_idx", reset_idx, env.image_index() as i64);
    let reset_obs = ints(get(file, "reset_obs", "")?, "reset_obs")?;
    check_pixels(report, &reset_at, "reset_obs", &reset_obs, env.image());

    for (t, step) in array(get(episode, "steps", &at)?, &at)?.iter().enumerate() {
        let at = format!("{at}.steps[{t}]");
        let action = int(get(step, "action", &at)?, &at)?;
        let action = usize::try_from(action).map_err(|_| format!("{at}.action: negative {action}"))?;
        let raw = env.step_raw(action);
        let reward = float(get(step, "reward", &at)?, &at)?;
        report.check(|| at.clone(), "reward", reward, Exact(raw.reward));
        let done = get(step, "done", &at)?.as_bool().ok_or(format!("{at}.done: not a bool"))?;
        report.check(|| at.clone(), "done", done, raw.done);
        let state = int(get(step, "state_type", &at)?, &at)?;
        report.check(|| at.clone(), "state_type", state, env.state_type().code() as i64);
        let idx = int(get(step, "obs_image_idx", &at)?, &at)?;
        report.check(|| at.clone(), "obs_image_idx", idx, env.image_index() as i64);
        let obs = ints(get(step, "obs", &at)?, &at)?;
        check_pixels(report, &at, "obs", &obs, env.image());
    }
    Ok(())
}

fn replay_rng(file: &Value, report: &mut ReplayReport) -> Result<(), String> {
    let obj = file.as_object().ok_or("the file is not a JSON object")?;
    for (key, value) in obj {
        if let Some(seed) = key.strip_prefix("raw_u32_seed") {
            let seed = parse_seed(seed.split('_').next().unwrap_or_default(), key)?;
            let mut rng = Mt19937::new(seed);
            for (i, word) in ints(value, key)?.into_iter().enumerate() {
                let actual = i64::from(rng.next_u32());
                check_value(report, key, || format!("[{i}]"), word, actual);
            }
        } else if key.starts_with("general_seed") {
            replay_sequential_draws(report, key, value)?;
        } else if let Some(rest) = key.strip_prefix("seed") {
            let seed = parse_seed(rest.split('_').next().unwrap_or_default(), key)?;
            // One stream across all images; per image the sized draw (the pattern)
            // comes before the scalar one (the angle), as in `compute_random_set`.
            let mut rng = Mt19937::new(seed);
            for (i, image) in array(value, key)?.iter().enumerate() {
                let at = format!("{key}[{i}]");
                let draws = image.as_object().ok_or(format!("{at}: not an object"))?;
                let mut ordered: Vec<(Draw, &Value)> = draws
                    .iter()
                    .map(|(k, v)| Ok((Draw::parse(k).ok_or(format!("{at}: unknown draw `{k}`"))?, v)))
                    .collect::<Result<_, String>>()?;
                ordered.sort_by_key(|(d, _)| !matches!(d, Draw::RandintArray { .. }));
                for (draw, expected) in ordered {
                    draw.check(report, &mut rng, &at, expected)?;
                }
            }
        }
    }
    Ok(())
}

/// `general_seed<S>_draws`: `seed`, then draws from that one stream.
///
/// serde_json's map does not keep the file's key order, so the order is VECTORS §2's:
/// the first draw (a key without `then `), then `rand() x<n>`, then scalar
/// `randint(a,b)`, then sized `randint(a,b,n)`.
fn replay_sequential_draws(report: &mut ReplayReport, key: &str, value: &Value) -> Result<(), String> {
    let draws = value.as_object().ok_or(format!("{key}: not an object"))?;
    let seed = int(draws.get("seed").ok_or(format!("{key}: no `seed`"))?, key)?;
    let seed = u32::try_from(seed).map_err(|_| format!("{key}.seed: {seed} is not a u32"))?;
    let mut rng = Mt19937::new(seed);
    let mut ordered = Vec::new();
    for (k, v) in draws.iter().filter(|(k, _)| k.as_str() != "seed") {
        let (rank_then, body) = match k.strip_prefix("then ") {
            Some(body) => (1, body),
            None => (0, k.as_str()),
        };
        let draw = Draw::parse(body).ok_or(format!("{key}: unknown draw `{k}`"))?;
        let rank_kind = match draw {
            Draw::Rand { .. } => 0,
            Draw::Randint { .. } => 1,
            Draw::RandintArray { .. } => 2,
        };
        ordered.push(((rank_then, rank_kind), k.clone(), draw, v));
    }
    ordered.sort_by_key(|(rank, ..)| *rank);
    for (_, k, draw, expected) in ordered {
        draw.check(report, &mut rng, &format!("{key}.{k}"), expected)?;
    }
    Ok(())
}

/// One numpy call named by a vector key.
#[derive(Clone, Copy, Debug)]
enum Draw {
    /// `rand() x<n>`.
    Rand { n: usize },
    /// `randint(low,high)`.
    Randint { low: i64, high: i64 },
    /// `randint(low,high,n)`.
    RandintArray { low: i64, high: i64, n: usize },
}

impl Draw {
    fn parse(key: &str) -> Option<Draw> {
        if let Some(n) = key.strip_prefix("rand() x") {
            return Some(Draw::Rand { n: n.trim().parse().ok()? });
        }
        let args = key.strip_prefix("randint(")?.strip_suffix(')')?;
        let args: Vec<i64> = args.split(',').map(|a| a.trim().parse().ok()).collect::<Option<_>>()?;
        match args[..] {
            [low, high] => Some(Draw::Randint { low, high }),
            [low, high, n] => Some(Draw::RandintArray { low, high, n: usize::try_from(n).ok()? }),
            _ => None,
        }
    }

    fn check(self, report: &mut ReplayReport, rng: &mut Mt19937, at: &str, expected: &Value) -> Result<(), String> {
        match self {
            Draw::Rand { n } => {
                let values = floats(expected, at)?;
                report.check(|| at.to_owned(), "len", values.len(), n);
                for (i, e) in values.into_iter().enumerate() {
                    check_value(report, at, || format!("[{i}]"), e, Exact(rng.random_sample()));
                }
            }
            Draw::Randint { low, high } => {
                let e = int(expected, at)?;
                let actual = rng.randint(low, high).ok_or(format!("{at}: empty range"))?;
                report.check(|| at.to_owned(), "value", e, actual);
            }
            Draw::RandintArray { low, high, n } => {
                let values = ints(expected, at)?;
                report.check(|| at.to_owned(), "len", values.len(), n);
                let mut actual = vec![0i64; n];
                if !rng.randint_fill(low, high, &mut actual) {
                    return Err(format!("{at}: empty range"));
                }
                for (i, (e, a)) in values.into_iter().zip(actual).enumerate() {
                    check_value(report, at, || format!("[{i}]"), e, a);
                }
            }
        }
        Ok(())
    }
}

fn parse_seed(text: &str, key: &str) -> Result<u32, String> {
    text.parse().map_err(|_| format!("{key}: cannot read a u32 seed from `{text}`"))
}

/// Records one comparison, building the field name only on a mismatch.
fn check_value<T: PartialEq + fmt::Debug>(
    report: &mut ReplayReport,
    at: &str,
    field: impl FnOnce() -> String,
    expected: T,
    actual: T,
) {
    if expected == actual {
        report.checks += 1;
    } else {
        report.check(|| at.to_owned(), &field(), expected, actual);
    }
}

/// Compares an image pixel by pixel (`field[row][col]`, 12 columns for 2-D images).
fn check_pixels(report: &mut ReplayReport, at: &str, field: &str, expected: &[i64], actual: &[u8]) {
    report.check(|| at.to_owned(), &format!("{field}.len"), expected.len(), actual.len());
    let width = if actual.len() == PIXELS { 12 } else { 1 };
    for (p, (&e, &a)) in expected.iter().zip(actual).enumerate() {
        let name = || format!("{field}[{}][{}]", p / width, p % width);
        check_value(report, at, name, e, i64::from(a));
    }
}

fn get<'a>(v: &'a Value, key: &str, at: &str) -> Result<&'a Value, String> {
    v.get(key).ok_or_else(|| format!("{at}: missing field `{key}`"))
}

fn array<'a>(v: &'a Value, at: &str) -> Result<&'a Vec<Value>, String> {
    v.as_array().ok_or_else(|| format!("{at}: not an array"))
}

fn int(v: &Value, at: &str) -> Result<i64, String> {
    v.as_i64().ok_or_else(|| format!("{at}: `{v}` is not an integer"))
}

fn float(v: &Value, at: &str) -> Result<Exact, String> {
    v.as_f64().map(Exact).ok_or_else(|| format!("{at}: `{v}` is not a number"))
}

/// All integers of a nested array, outermost index first.
fn ints(v: &Value, at: &str) -> Result<Vec<i64>, String> {
    let mut out = Vec::new();
    flatten(v, at, &mut |x| int(x, at).map(|i| out.push(i)))?;
    Ok(out)
}

/// All numbers of a nested array, outermost index first.
fn floats(v: &Value, at: &str) -> Result<Vec<Exact>, String> {
    let mut out = Vec::new();
    flatten(v, at, &mut |x| float(x, at).map(|f| out.push(f)))?;
    Ok(out)
}

fn flatten(v: &Value, at: &str, leaf: &mut dyn FnMut(&Value) -> Result<(), String>) -> Result<(), String> {
    match v {
        Value::Array(items) => items.iter().try_for_each(|x| flatten(x, at, leaf)),
        _ => leaf(v),
    }
}
