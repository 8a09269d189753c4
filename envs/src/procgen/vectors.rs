//! Replay of `procgen_libenv_determinism.json` (VECTORS.md §4): per game, the spaces, the reset
//! frame and a stream of steps under a fixed action rule, all compared exactly.

use std::sync::Arc;

use serde_json::Value;
use sha2::{Digest, Sha256};

use super::{ProcgenLib, ProcgenOptions, ProcgenVec, Spaces, TensorType};
use crate::vectors::ReplayReport;

/// The only action rule the files use.
const ACTION_RULE: &str = "actions[t] = (7*t + 3) % 15";

fn action(t: usize) -> i32 {
    ((7 * t + 3) % 15) as i32
}

/// Replays every game of `file` with the library [`super::library_path`] finds.
/// A missing library is an error that says how to get it.
pub fn replay(file: &Value) -> Result<ReplayReport, String> {
    let lib = ProcgenLib::locate().map_err(|e| e.to_string())?;
    replay_with(&lib, file)
}

/// Replays every game of `file` with `lib`.
pub fn replay_with(lib: &Arc<ProcgenLib>, file: &Value) -> Result<ReplayReport, String> {
    let rule = str_field(file, "action_rule", "")?;
    if !rule.starts_with(ACTION_RULE) {
        return Err(format!(
            "unknown action_rule {rule:?}; this replayer implements {ACTION_RULE:?}"
        ));
    }
    let games = file
        .get("games")
        .and_then(Value::as_array)
        .ok_or("missing array `games`")?;
    let mut report = ReplayReport::new("procgen_");
    for (g, game) in games.iter().enumerate() {
        replay_game(lib, game, &format!("games[{g}]"), &mut report)?;
    }
    Ok(report)
}

fn replay_game(
    lib: &Arc<ProcgenLib>,
    game: &Value,
    at: &str,
    report: &mut ReplayReport,
) -> Result<(), String> {
    let name = str_field(game, "game", at)?;
    let options_value = game
        .get("options")
        .ok_or_else(|| format!("{at}: missing `options`"))?;
    let options: ProcgenOptions =
        serde_json::from_value(options_value.clone()).map_err(|e| format!("{at}.options: {e}"))?;
    if options.rand_seed.is_none() {
        return Err(format!(
            "{at}.options: no rand_seed, so the stream is not reproducible"
        ));
    }
    if options.env_name != name {
        return Err(format!(
            "{at}: game {name:?} but options.env_name {:?}",
            options.env_name
        ));
    }
    let mut env = ProcgenVec::new(lib, &options, 1).map_err(|e| format!("{at} ({name}): {e}"))?;

    let spaces = game
        .get("spaces")
        .ok_or_else(|| format!("{at}: missing `spaces`"))?;
    compare_spaces(env.spaces(), spaces, at, report)?;

    let reset_b64 = str_field(game, "reset_obs_b64_uint8_64x64x3", at)?;
    let expected_reset =
        decode_base64(reset_b64).map_err(|e| format!("{at}.reset_obs_b64_uint8_64x64x3: {e}"))?;
    let reset = env.frame(0).to_vec();
    report.check(
        || at.to_owned(),
        "reset_obs_b64_uint8_64x64x3",
        FrameDiff::of(&expected_reset),
        FrameDiff::against(&reset, &expected_reset),
    );
    report.check(
        || at.to_owned(),
        "reset_obs_sha256",
        str_field(game, "reset_obs_sha256", at)?.to_owned(),
        short_sha256(&reset),
    );

    let same_seed = game
        .get("deterministic_reset_same_seed")
        .and_then(Value::as_bool)
        .ok_or_else(|| format!("{at}: missing bool `deterministic_reset_same_seed`"))?;
    let twin =
        ProcgenVec::new(lib, &options, 1).map_err(|e| format!("{at} ({name}), second env: {e}"))?;
    report.check(
        || at.to_owned(),
        "deterministic_reset_same_seed",
        same_seed,
        twin.frame(0) == reset.as_slice(),
    );
    drop(twin);

    let steps = game
        .get("steps")
        .and_then(Value::as_array)
        .ok_or_else(|| format!("{at}: missing array `steps`"))?;
    for (t, step) in steps.iter().enumerate() {
        let loc = || format!("{at}.steps[{t}]");
        env.act(&[action(t)])
            .map_err(|e| format!("{}: {e}", loc()))?;
        let obs = env.observe();
        let r = step
            .get("r")
            .and_then(Value::as_f64)
            .ok_or_else(|| format!("{}: missing float `r`", loc()))?;
        report.check(loc, "r", r.to_bits(), f64::from(obs.reward[0]).to_bits());
        report.check(
            loc,
            "first",
            int_field(step, "first", &loc())?,
            i64::from(obs.first[0]),
        );
        let info = step
            .get("info")
            .ok_or_else(|| format!("{}: missing `info`", loc()))?;
        let got = env.level_info(0);
        report.check(
            loc,
            "info.prev_level_seed",
            int_field(info, "prev_level_seed", &loc())?,
            i64::from(got.prev_level_seed),
        );
        report.check(
            loc,
            "info.prev_level_complete",
            int_field(info, "prev_level_complete", &loc())?,
            i64::from(got.prev_level_complete),
        );
        report.check(
            loc,
            "info.level_seed",
            int_field(info, "level_seed", &loc())?,
            i64::from(got.level_seed),
        );
        report.check(
            loc,
            "obs_sha256",
            str_field(step, "obs_sha256", &loc())?.to_owned(),
            short_sha256(env.frame(0)),
        );
    }
    Ok(())
}

/// Compares the spaces with the file's `{"1": [[name, shape, dtype], ...], "2": ..., "3": ...}`.
fn compare_spaces(
    got: &Spaces,
    expected: &Value,
    at: &str,
    report: &mut ReplayReport,
) -> Result<(), String> {
    for (key, space) in [
        ("1", &got.observation),
        ("2", &got.action),
        ("3", &got.info),
    ] {
        let want = expected
            .get(key)
            .and_then(Value::as_array)
            .ok_or_else(|| format!("{at}.spaces: missing list \"{key}\""))?;
        let want: Vec<(String, Vec<usize>, String)> =
            serde_json::from_value(Value::Array(want.clone())).map_err(|e| {
                format!("{at}.spaces[\"{key}\"]: expected [name, shape, dtype] triples: {e}")
            })?;
        let got: Vec<(String, Vec<usize>, String)> = space
            .iter()
            .map(TensorType::signature)
            .map(|(n, s, d)| (n, s, d.to_owned()))
            .collect();
        report.check(|| at.to_owned(), &format!("spaces[\"{key}\"]"), want, got);
    }
    Ok(())
}

/// A frame comparison that reports the first differing byte instead of 12,288 numbers.
#[derive(Debug, PartialEq)]
struct FrameDiff {
    len: usize,
    first_difference: Option<(usize, u8)>,
}

impl FrameDiff {
    fn of(expected: &[u8]) -> Self {
        FrameDiff {
            len: expected.len(),
            first_difference: None,
        }
    }

    fn against(got: &[u8], expected: &[u8]) -> Self {
        FrameDiff {
            len: got.len(),
            first_difference: got
                .iter()
                .zip(expected)
                .position(|(a, b)| a != b)
                .map(|i| (i, got[i])),
        }
    }
}

/// The first 16 lowercase hex digits of SHA-256.
fn short_sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)[..8]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn str_field<'a>(v: &'a Value, key: &str, at: &str) -> Result<&'a str, String> {
    v.get(key)
        .and_then(Value::as_str)
        .ok_or_else(|| format!("{at}: missing string `{key}`"))
}

fn int_field(v: &Value, key: &str, at: &str) -> Result<i64, String> {
    match v.get(key) {
        Some(Value::Bool(b)) => Ok(i64::from(*b)),
        Some(n) => n
            .as_i64()
            .ok_or_else(|| format!("{at}: `{key}` is not an integer: {n}")),
        None => Err(format!("{at}: missing integer `{key}`")),
    }
}

/// Standard base64 with padding (RFC 4648 §4).
fn decode_base64(text: &str) -> Result<Vec<u8>, String> {
    fn sextet(c: u8) -> Option<u32> {
        match c {
            b'A'..=b'Z' => Some(u32::from(c - b'A')),
            b'a'..=b'z' => Some(u32::from(c - b'a') + 26),
            b'0'..=b'9' => Some(u32::from(c - b'0') + 52),
            b'+' => Some(62),
            b'/' => Some(63),
            _ => None,
        }
    }
    let bytes = text.as_bytes();
    if !bytes.len().is_multiple_of(4) {
        return Err(format!("length {} is not a multiple of 4", bytes.len()));
    }
    let mut out = Vec::with_capacity(bytes.len() / 4 * 3);
    for (q, quad) in bytes.chunks_exact(4).enumerate() {
        let last = q + 1 == bytes.len() / 4;
        let pad = quad.iter().rev().take_while(|&&c| c == b'=').count();
        if pad > 2 || (pad > 0 && !last) {
            return Err(format!("misplaced padding in group {q}"));
        }
        let mut n = 0u32;
        for (i, &c) in quad.iter().enumerate() {
            let v = if i >= 4 - pad {
                0
            } else {
                sextet(c)
                    .ok_or_else(|| format!("invalid character {:?} at {}", c as char, q * 4 + i))?
            };
            n = (n << 6) | v;
        }
        out.extend_from_slice(&n.to_be_bytes()[1..4 - pad]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_decodes_rfc4648_examples() {
        for (text, plain) in [
            ("", ""),
            ("Zg==", "f"),
            ("Zm8=", "fo"),
            ("Zm9v", "foo"),
            ("Zm9vYg==", "foob"),
            ("Zm9vYmFy", "foobar"),
        ] {
            assert_eq!(decode_base64(text).unwrap(), plain.as_bytes(), "{text}");
        }
        assert_eq!(decode_base64("//+A").unwrap(), [0xff, 0xff, 0x80]);
        assert!(decode_base64("Zm9").unwrap_err().contains("multiple of 4"));
        assert!(decode_base64("Zg==Zg==").unwrap_err().contains("padding"));
        assert!(decode_base64("Zm!v").unwrap_err().contains('!'));
    }

    #[test]
    fn short_sha256_is_16_hex_digits() {
        // sha256("abc") = ba7816bf8f01cfea...
        assert_eq!(short_sha256(b"abc"), "ba7816bf8f01cfea");
    }

    #[test]
    fn the_action_rule_cycles_through_all_15_actions() {
        assert_eq!((0..4).map(action).collect::<Vec<_>>(), [3, 10, 2, 9]);
        let mut seen: Vec<i32> = (0..15).map(action).collect();
        seen.sort();
        assert_eq!(seen, (0..15).collect::<Vec<_>>());
    }

    #[test]
    fn frame_diff_points_at_the_first_differing_byte() {
        assert_eq!(
            FrameDiff::against(&[1, 2, 3], &[1, 2, 3]),
            FrameDiff::of(&[1, 2, 3])
        );
        assert_eq!(
            FrameDiff::against(&[1, 9, 3], &[1, 2, 3]),
            FrameDiff {
                len: 3,
                first_difference: Some((1, 9))
            }
        );
        assert_ne!(
            FrameDiff::against(&[1, 2], &[1, 2, 3]),
            FrameDiff::of(&[1, 2, 3])
        );
    }
}
