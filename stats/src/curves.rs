//! Training curves laid side by side: the returns of the episodes that ended, summed into
//! fixed frame bins, so that runs which log at different moments (maskrl per learner step,
//! the original code per few-second window) are compared at the same frames.

use crate::error::{Error, ErrorKind};

/// Episodes that ended by one logged point of a run: the frame count it was logged at, how
/// many ended since the point before, and the sum of their returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeTally {
    pub frames: u64,
    pub episodes: u64,
    pub return_sum: f64,
}

impl EpisodeTally {
    /// The tally of a logged mean over `episodes` episodes.
    pub fn from_mean(frames: u64, episodes: u64, mean: f64) -> Self {
        Self {
            frames,
            episodes,
            return_sum: mean * episodes as f64,
        }
    }
}

/// The episode-weighted mean return in each of `n_bins` bins of `width` frames: bin `i` holds
/// the tallies logged at frames in `(i·width, (i+1)·width]` (a tally at frame 0 counts to the
/// first), `None` where no episode ended. Every episode counts once, so a bin is the mean of
/// the episodes that ended in it however often the run logged. Tallies past the last bin are
/// left out.
pub fn episode_weighted_bins(
    tallies: &[EpisodeTally],
    width: u64,
    n_bins: usize,
) -> Result<Vec<Option<f64>>, Error> {
    if width == 0 {
        return Err(ErrorKind::Parameter {
            field: "width",
            value: 0.0,
            rule: "a bin holds at least one frame",
        }
        .into());
    }
    crate::error::check_finite("tallies.return_sum", tallies.iter().map(|t| &t.return_sum))?;
    let mut sums = vec![(0u64, 0.0f64); n_bins];
    for t in tallies {
        let bin = (t.frames.saturating_sub(1) / width) as usize;
        if let Some((n, sum)) = sums.get_mut(bin) {
            *n += t.episodes;
            *sum += t.return_sum;
        }
    }
    Ok(sums
        .into_iter()
        .map(|(n, sum)| (n > 0).then(|| sum / n as f64))
        .collect())
}

/// The episode-weighted mean return of the tallies logged at or before `up_to` frames; `None`
/// when no episode ended there.
pub fn episode_weighted_mean(tallies: &[EpisodeTally], up_to: u64) -> Option<f64> {
    let (n, sum) = tallies
        .iter()
        .filter(|t| t.frames <= up_to)
        .fold((0u64, 0.0), |(n, s), t| (n + t.episodes, s + t.return_sum));
    (n > 0).then(|| sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tally(frames: u64, returns: &[f64]) -> EpisodeTally {
        EpisodeTally {
            frames,
            episodes: returns.len() as u64,
            return_sum: returns.iter().sum(),
        }
    }

    #[test]
    fn bins_weight_each_episode_once() {
        // Two points in the first bin: one episode of 4, three of 0 → 1, not (4 + 0) / 2.
        let t = [
            tally(0, &[]),
            tally(40, &[4.0]),
            tally(100, &[0.0, 0.0, 0.0]),
            tally(101, &[2.0]),
            tally(350, &[9.0]),
        ];
        let bins = episode_weighted_bins(&t, 100, 3).unwrap();
        assert_eq!(bins, [Some(1.0), Some(2.0), None]);
        assert_eq!(episode_weighted_mean(&t, 100), Some(1.0));
        assert_eq!(episode_weighted_mean(&t, 1000), Some(2.5));
        assert_eq!(episode_weighted_mean(&t[..1], 1000), None);
    }

    #[test]
    fn from_mean_keeps_the_sum() {
        let t = EpisodeTally::from_mean(640, 4, 2.5);
        assert_eq!(t.return_sum, 10.0);
        assert_eq!(
            episode_weighted_bins(&[t], 640, 1).unwrap(),
            [Some(2.5)],
            "the last frame of a bin belongs to it"
        );
    }

    #[test]
    fn bad_input_is_named() {
        let e = episode_weighted_bins(&[], 0, 1).unwrap_err();
        assert!(e.to_string().contains("width = 0"), "{e}");
        let e = episode_weighted_bins(&[tally(1, &[f64::NAN])], 10, 1).unwrap_err();
        assert!(e.to_string().contains("tallies.return_sum[0]"), "{e}");
    }
}
