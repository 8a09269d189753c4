//! The training log of TorchBeast's monobeast as CORA writes it (`impala_logs.log` in a CORA
//! run's output folder; the IMPALA, mask, EWC, P&C and CLEAR policies all write it): every few
//! seconds a line `<time>;INFO;Steps <frames> @ <sps> SPS. Mean return <r>. Stats:` and under
//! it the stats dict, pretty-printed, whose `'episode_returns'` list holds the returns of the
//! episodes that ended since the line before. Read here as [`Window`]s, one per such line, for
//! laying the original's training curve beside maskrl's ([`crate::curves`]).

use crate::curves::EpisodeTally;
use crate::error::{Error, ErrorKind};

const LOG: &str = "impala_logs.log";

/// One logging window of monobeast.
#[derive(Clone, Debug, PartialEq)]
pub struct Window {
    /// The learner's frame count when the window was logged.
    pub frames: u64,
    /// Returns of the episodes that ended in the window.
    pub returns: Vec<f64>,
    /// Seconds since 1970-01-01 (the log's clock, local time read as UTC: only differences
    /// mean anything), `None` for a line without a time.
    pub time_s: Option<f64>,
}

impl Window {
    pub fn tally(&self) -> EpisodeTally {
        EpisodeTally {
            frames: self.frames,
            episodes: self.returns.len() as u64,
            return_sum: self.returns.iter().sum(),
        }
    }
}

/// The windows of a monobeast log, in order. A run resumed from its checkpoint logs frames
/// again from there: the windows it logged past that point (their frames are trained again)
/// are dropped. A log without a single `Steps` line is an error: it is not this log.
pub fn parse_log(text: &str) -> Result<Vec<Window>, Error> {
    let mut windows: Vec<Window> = Vec::new();
    // The current window still takes its stats dict; `list` holds an `episode_returns` list
    // that spans lines.
    let mut open = false;
    let mut list: Option<(usize, String)> = None;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if let Some((_, buf)) = list.as_mut() {
            buf.push_str(line);
            if buf.contains(']') {
                let (start, buf) = list.take().expect("a list is open");
                windows.last_mut().expect("a window is open").returns = numbers(&buf, start)?;
            }
            continue;
        }
        let (time, message) = split_time(line);
        if let Some(rest) = message.strip_prefix("Steps ") {
            let frames = rest
                .split(' ')
                .next()
                .and_then(|f| f.parse::<u64>().ok())
                .ok_or_else(|| malformed(n, "`Steps` is followed by the frame count", line))?;
            let time_s = time.map(|t| seconds(t, n, line)).transpose()?;
            if windows.last().is_some_and(|w| w.frames > frames) {
                windows.retain(|w| w.frames <= frames);
            }
            windows.push(Window {
                frames,
                returns: Vec::new(),
                time_s,
            });
            open = true;
            continue;
        }
        if time.is_some() {
            open = false;
            continue;
        }
        if open && let Some(pos) = line.find("'episode_returns': [") {
            let rest = &line[pos + "'episode_returns': [".len()..];
            if rest.contains(']') {
                windows.last_mut().expect("a window is open").returns = numbers(rest, n)?;
            } else {
                list = Some((n, rest.to_owned()));
            }
        }
    }
    if windows.is_empty() {
        return Err(ErrorKind::MalformedLog {
            log: LOG,
            line: 0,
            rule: "no `Steps <frames> @` line: not a monobeast training log",
            text: String::new(),
        }
        .into());
    }
    Ok(windows)
}

/// `2026-12-25 05:15:38,077;INFO;message` → (the time, the message); a line without the
/// logger's prefix is all message.
fn split_time(line: &str) -> (Option<&str>, &str) {
    let mut parts = line.splitn(3, ';');
    match (parts.next(), parts.next(), parts.next()) {
        (Some(time), Some(level), Some(message))
            if time.len() == 23 && time.as_bytes()[4] == b'-' && !level.contains(' ') =>
        {
            (Some(time), message)
        }
        _ => (None, line),
    }
}

/// `2026-12-25 05:15:38,077` → seconds since 1970 (read as UTC).
fn seconds(time: &str, n: usize, line: &str) -> Result<f64, Error> {
    let bad = || malformed(n, "the time reads YYYY-MM-DD HH:MM:SS,mmm", line);
    let field = |range: std::ops::Range<usize>| -> Result<i64, Error> {
        time.get(range).and_then(|s| s.parse().ok()).ok_or_else(bad)
    };
    let (y, m, d) = (field(0..4)?, field(5..7)?, field(8..10)?);
    let (hh, mm, ss, ms) = (
        field(11..13)?,
        field(14..16)?,
        field(17..19)?,
        field(20..23)?,
    );
    if !(1..=12).contains(&m) || !(1..=31).contains(&d) {
        return Err(bad());
    }
    // Days from the civil date (Howard Hinnant's algorithm).
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * ((m + 9) % 12) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Ok((days * 86_400 + hh * 3600 + mm * 60 + ss) as f64 + ms as f64 / 1000.0)
}

/// The numbers of a printed list up to its `]`: `0.0, 6.0` (numpy 2 prints
/// `np.float64(6.0)`).
fn numbers(list: &str, n: usize) -> Result<Vec<f64>, Error> {
    let body = list.split(']').next().unwrap_or_default();
    body.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            let s = s
                .strip_prefix("np.float64(")
                .or_else(|| s.strip_prefix("np.float32("))
                .map_or(s, |inner| inner.trim_end_matches(')'));
            s.parse::<f64>()
                .map_err(|_| malformed(n, "`episode_returns` holds numbers", list))
        })
        .collect()
}

fn malformed(line: usize, rule: &'static str, text: &str) -> Error {
    ErrorKind::MalformedLog {
        log: LOG,
        line,
        rule,
        text: text.chars().take(120).collect(),
    }
    .into()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shape of a CORA `impala_logs.log` (lines as monobeast and pprint write them).
    const LOG_TEXT: &str = "\
2026-12-25 05:15:12,752;INFO;No model to load, starting from scratch
2026-12-25 05:15:26,681;INFO;Actor 0 started.
2026-12-25 05:15:38,077;INFO;Steps 0 @ 0.0 SPS. Mean return nan. Stats:
{}
2026-12-25 05:15:43,510;INFO;Steps 640 @ 127.8 SPS. Mean return nan. Stats:
{'baseline_loss': 4.12,
 'episode_returns': [],
 'total_norm_count': 1}
2026-12-25 05:15:54,413;INFO;Steps 2560 @ 0.0 SPS. Mean return 0.250000. Stats:
{'baseline_loss': 42.7,
 'episode_returns': [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0],
 'mean_episode_return': 0.25}
2026-12-25 05:15:54,600;INFO;Stopping learners
 'episode_returns': [99.0],
2026-12-25 05:16:04,316;INFO;Steps 3840 @ 0.0 SPS. Mean return 1.8. Stats:
{'entropy_loss': -16.5,
 'episode_returns': [6.0,
                     1.0,
                     np.float64(2.0)],
 'pg_loss': 265.3}
";

    #[test]
    fn reads_windows_and_their_episodes() {
        let w = parse_log(LOG_TEXT).unwrap();
        let frames: Vec<u64> = w.iter().map(|w| w.frames).collect();
        assert_eq!(frames, [0, 640, 2560, 3840]);
        assert!(w[0].returns.is_empty() && w[1].returns.is_empty());
        assert_eq!(w[2].returns.iter().sum::<f64>(), 2.0);
        assert_eq!(w[2].returns.len(), 8);
        // A list outside a window's dict (after another logged line) is not the window's.
        assert_eq!(w[3].returns, [6.0, 1.0, 2.0]);
        let dt = w[3].time_s.unwrap() - w[0].time_s.unwrap();
        assert!((dt - 26.239).abs() < 1e-6, "{dt}");
        assert_eq!(w[3].tally().episodes, 3);
        assert_eq!(w[3].tally().return_sum, 9.0);
    }

    #[test]
    fn a_resumed_run_replaces_the_frames_it_trains_again() {
        let text = format!(
            "{LOG_TEXT}2026-12-25 06:00:00,000;INFO;Steps 2000 @ 0.0 SPS. Mean return 5. Stats:\n\
             {{'episode_returns': [5.0]}}\n"
        );
        let w = parse_log(&text).unwrap();
        let frames: Vec<u64> = w.iter().map(|w| w.frames).collect();
        assert_eq!(frames, [0, 640, 2000]);
        assert_eq!(w[2].returns, [5.0]);
    }

    #[test]
    fn the_time_is_read_as_utc_seconds() {
        assert_eq!(seconds("1970-01-01 00:00:01,500", 1, "").unwrap(), 1.5);
        assert_eq!(
            seconds("2000-03-01 00:00:00,000", 1, "").unwrap(),
            951_868_800.0
        );
        assert!(seconds("2000-13-01 00:00:00,000", 1, "").is_err());
    }

    #[test]
    fn what_is_not_this_log_is_named() {
        let e = parse_log("hello\nworld\n").unwrap_err();
        assert!(
            e.to_string().contains("not a monobeast training log"),
            "{e}"
        );
        let e = parse_log("2026-12-25 05:15:38,077;INFO;Steps many @ 1 SPS.\n").unwrap_err();
        assert!(e.to_string().contains("line 1"), "{e}");
        let bad = "2026-12-25 05:15:38,077;INFO;Steps 5 @ 1 SPS. Stats:\n 'episode_returns': [x]\n";
        let e = parse_log(bad).unwrap_err();
        assert!(e.to_string().contains("holds numbers"), "{e}");
    }
}
