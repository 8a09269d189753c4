//! `maskrl report original`: maskrl's training curves beside the original code's, frame for
//! frame. The original's runs are CORA/TorchBeast monobeast logs ([`stats::monobeast`]); both
//! sides are put into the same frame bins, each bin the mean return of the episodes that ended
//! in it ([`stats::curves`]), maskrl's seeds as mean ± sd. Prints one table per method (and a
//! CSV with `--out`), draws one panel per method, and says per bin whether each original run
//! lies within two of maskrl's seed standard deviations.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use plotters::coord::Shift;
use plotters::prelude::*;
use stats::curves::{EpisodeTally, episode_weighted_bins, episode_weighted_mean};

use super::plots::{FAMILY, file_stem, use_bundled_font, write_both};
use super::runs::{LoadedRun, method_label};
use super::table::{Cell, Format, Table, mean_and_std};

#[derive(clap::Args)]
pub struct OriginalArgs {
    /// maskrl run folders (each holds `results.sqlite`, finished or not), or folders of run
    /// folders. Grouped by method; one method's runs must train the same tasks for the same
    /// frames (their seeds are the band).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// One run of the original code: `METHOD=PATH`, METHOD as maskrl names it (`ppo` for
    /// plain IMPALA, `mask-lc`, `online-ewc`, ...), PATH a CORA output folder (searched for
    /// `impala_logs.log`) or the log itself. Repeat for more runs (seeds) or methods.
    #[arg(long = "original", required = true, value_parser = parse_original)]
    originals: Vec<(String, PathBuf)>,
    /// Bin width in frames.
    #[arg(long, default_value_t = 50_000)]
    bin: u64,
    /// Compare only the first this many frames (bins, means and figure), to look at early
    /// learning in a long run; by default as far as either side reached.
    #[arg(long)]
    until: Option<u64>,
    /// Folder for `<benchmark>[-task<k>]-vs-original.{svg,png,csv}` (created if missing);
    /// without it only the tables are printed.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn parse_original(text: &str) -> Result<(String, PathBuf), String> {
    let (method, path) = text
        .split_once('=')
        .ok_or_else(|| format!("--original {text:?}: expected METHOD=PATH"))?;
    if method.is_empty() || path.is_empty() {
        return Err(format!("--original {text:?}: expected METHOD=PATH"));
    }
    Ok((super::normalise_method(method), PathBuf::from(path)))
}

/// One side's run as tallies of ended episodes, and its frames/s.
struct Curve {
    label: String,
    tallies: Vec<EpisodeTally>,
    /// The last frame logged.
    frames: u64,
    frames_per_s: Option<f64>,
}

impl Curve {
    /// Forgets everything logged after `frames`.
    fn cut(&mut self, frames: u64) {
        self.tallies.retain(|t| t.frames <= frames);
        self.frames = self.frames.min(frames);
    }
}

/// One method: maskrl's seeds and the original's runs.
struct Comparison {
    method: String,
    /// What maskrl's runs trained, for titles.
    what: String,
    /// The output files' name: `procgen-task6`, `ct8`.
    stem: String,
    ours: Vec<Curve>,
    theirs: Vec<Curve>,
}

impl Comparison {
    /// Forgets, on both sides, everything logged after `frames`.
    fn cut(&mut self, frames: u64) {
        for r in self.ours.iter_mut().chain(&mut self.theirs) {
            r.cut(frames);
        }
    }
}

/// Bins of one comparison: per bin maskrl's seed mean and sd, and each original run's value.
struct Binned {
    /// Bin ends in frames.
    ends: Vec<u64>,
    ours: Vec<Option<(f64, Option<f64>, usize)>>,
    theirs: Vec<Vec<Option<f64>>>,
}

pub(super) fn run(args: OriginalArgs) -> anyhow::Result<usize> {
    if args.bin == 0 {
        bail!("--bin 0: a bin holds at least one frame");
    }
    if args.until == Some(0) {
        bail!("--until 0: compare at least one frame");
    }
    let dirs = super::run_folders(&args.runs)?;
    let mut by_method: BTreeMap<String, Vec<LoadedRun>> = BTreeMap::new();
    for dir in &dirs {
        let r = super::runs::load(dir).with_context(|| format!("reading {}", dir.display()))?;
        by_method
            .entry(method_label(&r.config))
            .or_default()
            .push(r);
    }
    let given: Vec<String> = by_method.keys().cloned().collect();
    let mut theirs: BTreeMap<String, Vec<Curve>> = BTreeMap::new();
    for (method, path) in &args.originals {
        theirs
            .entry(method.clone())
            .or_default()
            .push(original_curve(path)?);
    }
    let mut comparisons = Vec::new();
    for (method, curves) in theirs {
        let Some(runs) = by_method.remove(&method) else {
            bail!(
                "--original {method}=...: no maskrl run of method {method} was given (given: {})",
                given.join(", ")
            );
        };
        let first = &runs[0];
        let stem = match first.config.single_task {
            Some(k) => format!("{}-task{k}", file_stem(&first.stored.info.benchmark)),
            None => file_stem(&first.stored.info.benchmark),
        };
        comparisons.push(Comparison {
            what: what_trained(&method, &runs)?,
            stem,
            ours: runs.iter().map(our_curve).collect(),
            theirs: curves,
            method,
        });
    }
    comparisons.sort_by_key(|c| super::method_rank(&c.method));
    if let Some(until) = args.until {
        for c in &mut comparisons {
            c.cut(until);
        }
    }

    let mut csv = Table::new(
        "training return beside the original",
        vec![
            "method".into(),
            "bin_end_frames".into(),
            "maskrl_mean".into(),
            "maskrl_sd".into(),
            "maskrl_seeds".into(),
            "original_run".into(),
            "original".into(),
        ],
    );
    let mut binned = Vec::new();
    for c in &comparisons {
        let b = bin(c, args.bin)?;
        let table = table(c, &b, args.bin);
        print!("{}", table.render(Format::Markdown));
        println!();
        for (i, end) in b.ends.iter().enumerate() {
            for (k, run) in b.theirs.iter().enumerate() {
                let (mean, sd, n) =
                    b.ours[i].map_or((None, None, 0), |(m, sd, n)| (Some(m), sd, n));
                csv.rows.push(vec![
                    Cell::plain(c.method.clone()),
                    Cell::plain(end.to_string()),
                    Cell::plain(mean.map_or(String::new(), |v| v.to_string())),
                    Cell::plain(sd.map_or(String::new(), |v| v.to_string())),
                    Cell::plain(n.to_string()),
                    Cell::plain(c.theirs[k].label.clone()),
                    Cell::plain(run[i].map_or(String::new(), |v| v.to_string())),
                ]);
            }
        }
        binned.push(b);
    }
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let stem = format!("{}-vs-original", comparisons[0].stem);
        let csv_path = out.join(format!("{stem}.csv"));
        std::fs::write(&csv_path, csv.render(Format::Csv))
            .with_context(|| format!("writing {}", csv_path.display()))?;
        println!("{}", csv_path.display());
        use_bundled_font()?;
        let size = (560 * comparisons.len() as u32, 460);
        let svg = |root: DrawingArea<SVGBackend, Shift>| draw(root, &comparisons, &binned);
        let png = |root: DrawingArea<BitMapBackend, Shift>| draw(root, &comparisons, &binned);
        write_both(out, &stem, size, svg, png)?;
    }
    Ok(0)
}

/// What one method's maskrl runs trained, the same for each: `ProcGen task 6 alone, 2000000
/// frames`.
fn what_trained(method: &str, runs: &[LoadedRun]) -> anyhow::Result<String> {
    let describe = |r: &LoadedRun| {
        let c = &r.config;
        let frames = (c.steps_per_task as f64 * c.scale).round() as u64;
        match c.single_task {
            Some(k) => format!(
                "{} task {k} alone, {frames} frames",
                r.stored.info.benchmark
            ),
            None => format!(
                "{} {} cycle(s), {frames} frames a task",
                r.stored.info.benchmark, c.cycles
            ),
        }
    };
    let first = describe(&runs[0]);
    if let Some(other) = runs.iter().find(|r| describe(r) != first) {
        bail!(
            "the {method} runs train different things: {} is {first}, {} is {}",
            runs[0].dir.display(),
            other.dir.display(),
            describe(other)
        );
    }
    Ok(first)
}

fn our_curve(r: &LoadedRun) -> Curve {
    let tallies = r
        .train
        .iter()
        .filter_map(|p| {
            p.episode_return_mean
                .map(|m| EpisodeTally::from_mean(p.global_step, p.episodes, m))
        })
        .collect();
    // The learner's frames/s over the run: each point's frames over its own rate.
    let mut seconds = 0.0;
    let mut previous = 0;
    for p in &r.train {
        if p.fps > 0.0 {
            seconds += (p.global_step - previous) as f64 / p.fps;
        }
        previous = p.global_step;
    }
    let frames = r.train.last().map_or(0, |p| p.global_step);
    Curve {
        label: format!("maskrl seed {}", r.config.seed),
        tallies,
        frames,
        frames_per_s: (seconds > 0.0).then(|| frames as f64 / seconds),
    }
}

fn original_curve(path: &Path) -> anyhow::Result<Curve> {
    let log = if path.is_dir() {
        find_log(path)?.with_context(|| {
            format!(
                "{}: no impala_logs.log under it (a CORA output folder?)",
                path.display()
            )
        })?
    } else {
        path.to_path_buf()
    };
    let text =
        std::fs::read_to_string(&log).with_context(|| format!("reading {}", log.display()))?;
    let windows =
        stats::monobeast::parse_log(&text).with_context(|| format!("reading {}", log.display()))?;
    let frames = windows.last().map_or(0, |w| w.frames);
    let timed: Vec<(u64, f64)> = windows
        .iter()
        .filter_map(|w| w.time_s.map(|t| (w.frames, t)))
        .collect();
    let frames_per_s = match (timed.first(), timed.last()) {
        (Some(a), Some(b)) if b.1 > a.1 => Some((b.0 - a.0) as f64 / (b.1 - a.1)),
        _ => None,
    };
    Ok(Curve {
        label: path.display().to_string(),
        tallies: windows
            .iter()
            .map(stats::monobeast::Window::tally)
            .collect(),
        frames,
        frames_per_s,
    })
}

/// The one `impala_logs.log` under `dir` (CORA nests it as `<experiment>/<run>/`).
fn find_log(dir: &Path) -> anyhow::Result<Option<PathBuf>> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).with_context(|| format!("listing {}", d.display()))? {
            let path = entry?.path();
            if path.is_dir() {
                stack.push(path);
            } else if path.file_name().is_some_and(|n| n == "impala_logs.log") {
                found.push(path);
            }
        }
    }
    match found.len() {
        0 => Ok(None),
        1 => Ok(found.pop()),
        n => bail!(
            "{}: {n} impala_logs.log files under it; give one run's folder or log",
            dir.display()
        ),
    }
}

/// Bins up to the furthest frame either side reached; a run that stopped earlier has no value
/// past its last full bin.
fn bin(c: &Comparison, width: u64) -> anyhow::Result<Binned> {
    let last = c
        .ours
        .iter()
        .chain(&c.theirs)
        .map(|r| r.frames)
        .max()
        .unwrap_or(0);
    let n_bins = last.div_ceil(width) as usize;
    let binned = |r: &Curve| -> anyhow::Result<Vec<Option<f64>>> {
        let mut bins = episode_weighted_bins(&r.tallies, width, n_bins)?;
        // A bin the run did not finish holds only its first episodes.
        for (i, b) in bins.iter_mut().enumerate() {
            if (i as u64 + 1) * width > r.frames {
                *b = None;
            }
        }
        Ok(bins)
    };
    let ours_by_seed: Vec<Vec<Option<f64>>> =
        c.ours.iter().map(binned).collect::<Result<_, _>>()?;
    let ours = (0..n_bins)
        .map(|i| {
            let values: Vec<f64> = ours_by_seed.iter().filter_map(|s| s[i]).collect();
            mean_and_std(&values).map(|(m, sd)| (m, sd, values.len()))
        })
        .collect();
    Ok(Binned {
        ends: (1..=n_bins as u64).map(|i| i * width).collect(),
        ours,
        theirs: c.theirs.iter().map(binned).collect::<Result<_, _>>()?,
    })
}

fn table(c: &Comparison, b: &Binned, width: u64) -> Table {
    let mut header = vec!["frames".to_owned(), "maskrl (mean ± sd)".to_owned()];
    header.extend((1..=c.theirs.len()).map(|k| format!("original {k}")));
    let mut t = Table::new(
        format!(
            "{}: training return beside the original ({}; episodes that ended in each {width}-frame bin)",
            c.method, c.what
        ),
        header,
    );
    let (mut within, mut compared) = (0, 0);
    for (i, end) in b.ends.iter().enumerate() {
        let mut row = vec![
            Cell::plain(end.to_string()),
            Cell::plain(match b.ours[i] {
                Some((m, Some(sd), n)) => format!("{m:.2} ± {sd:.2} ({n})"),
                Some((m, None, n)) => format!("{m:.2} ({n})"),
                None => "-".into(),
            }),
        ];
        for run in &b.theirs {
            let far = match (run[i], b.ours[i]) {
                (Some(v), Some((m, Some(sd), _))) => {
                    compared += 1;
                    let far = (v - m).abs() > 2.0 * sd;
                    within += usize::from(!far);
                    far
                }
                _ => false,
            };
            // A marked cell lies more than two seed sds from maskrl's mean.
            row.push(Cell::marked(
                run[i].map_or("-".into(), |v| format!("{v:.2}")),
                far,
            ));
        }
        t.rows.push(row);
    }
    t.notes.push(format!(
        "bold: more than 2 sd of maskrl's seeds from their mean; {within} of {compared} original \
         bin(s) lie within 2 sd"
    ));
    let shared = c
        .ours
        .iter()
        .chain(&c.theirs)
        .map(|r| r.frames)
        .min()
        .unwrap_or(0);
    let whole = |r: &Curve| {
        episode_weighted_mean(&r.tallies, shared).map_or("-".into(), |v| format!("{v:.2}"))
    };
    let fps = |r: &Curve| r.frames_per_s.map_or("-".into(), |v| format!("{v:.0}"));
    for r in c.ours.iter().chain(&c.theirs) {
        t.notes.push(format!(
            "{}: {} frames, mean over the first {shared} frames {}, {} frames/s",
            r.label,
            r.frames,
            whole(r),
            fps(r)
        ));
    }
    t.notes.push(
        "frames/s: maskrl's learner over its training points; the original's from its log's \
         clock, first window to last (both as run, on whatever else shared the machine)"
            .into(),
    );
    t
}

const OURS: RGBColor = RGBColor(31, 119, 180);
const THEIRS: [RGBColor; 3] = [
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
];

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    comparisons: &[Comparison],
    binned: &[Binned],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (top, body) = root.split_vertically(60);
    top.draw(&Text::new(
        format!("{}: training return", comparisons[0].what),
        (16, 8),
        (FAMILY, 17),
    ))?;
    top.draw(&Text::new(
        "maskrl: mean ± sd over seeds; the original: one line a run",
        (16, 32),
        (FAMILY, 13),
    ))?;
    let panels = body.split_evenly((1, comparisons.len()));
    for ((panel, c), b) in panels.iter().zip(comparisons).zip(binned) {
        let x = |i: usize| b.ends[i] as f64 / 1e6;
        let values = b
            .ours
            .iter()
            .flatten()
            .flat_map(|&(m, sd, _)| [m - sd.unwrap_or(0.0), m + sd.unwrap_or(0.0)])
            .chain(b.theirs.iter().flatten().flatten().copied());
        let (lo, hi) = values.fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let (lo, hi) = if lo <= hi { (lo, hi) } else { (0.0, 1.0) };
        let pad = 0.05 * (hi - lo).max(1e-6);
        let x_max = b.ends.last().map_or(1.0, |&e| e as f64 / 1e6);
        let mut chart = ChartBuilder::on(panel)
            .margin(12)
            .caption(
                format!(
                    "{} ({} seed(s), {} original run(s))",
                    c.method,
                    c.ours.len(),
                    c.theirs.len()
                ),
                (FAMILY, 15),
            )
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("frames (millions)")
            .y_desc("training episode return")
            .label_style((FAMILY, 12))
            .axis_desc_style((FAMILY, 13))
            .draw()?;
        let ours: Vec<(f64, f64, f64)> = b
            .ours
            .iter()
            .enumerate()
            .filter_map(|(i, v)| v.map(|(m, sd, _)| (x(i), m, sd.unwrap_or(0.0))))
            .collect();
        let mut band: Vec<(f64, f64)> = ours.iter().map(|&(x, m, sd)| (x, m + sd)).collect();
        band.extend(ours.iter().rev().map(|&(x, m, sd)| (x, m - sd)));
        chart.draw_series(std::iter::once(Polygon::new(band, OURS.mix(0.2).filled())))?;
        chart
            .draw_series(LineSeries::new(
                ours.iter().map(|&(x, m, _)| (x, m)),
                OURS.stroke_width(2),
            ))?
            .label("maskrl")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], OURS.stroke_width(2)));
        for (k, run) in b.theirs.iter().enumerate() {
            let colour = THEIRS[k % THEIRS.len()];
            chart
                .draw_series(LineSeries::new(
                    run.iter()
                        .enumerate()
                        .filter_map(|(i, v)| v.map(|v| (x(i), v))),
                    colour.stroke_width(2),
                ))?
                .label(format!("original {}", k + 1))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart.draw_series(
                run.iter()
                    .enumerate()
                    .filter_map(|(i, v)| v.map(|v| Circle::new((x(i), v), 3, colour.filled()))),
            )?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font((FAMILY, 12))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(label: &str, frames: u64, points: &[(u64, &[f64])]) -> Curve {
        Curve {
            label: label.into(),
            tallies: points
                .iter()
                .map(|&(f, r)| EpisodeTally {
                    frames: f,
                    episodes: r.len() as u64,
                    return_sum: r.iter().sum(),
                })
                .collect(),
            frames,
            frames_per_s: None,
        }
    }

    #[test]
    fn seeds_band_and_an_unfinished_run_stops_at_its_last_full_bin() {
        let c = Comparison {
            method: "ppo".into(),
            what: "test".into(),
            stem: "test".into(),
            ours: vec![
                curve("s1", 300, &[(100, &[1.0]), (200, &[2.0]), (300, &[3.0])]),
                curve(
                    "s2",
                    300,
                    &[(100, &[3.0]), (200, &[2.0, 4.0]), (300, &[5.0])],
                ),
            ],
            // Stopped at 150 frames: its second bin holds only the first half's episodes.
            theirs: vec![curve("orig", 150, &[(90, &[9.0]), (150, &[2.0])])],
        };
        let b = bin(&c, 100).unwrap();
        assert_eq!(b.ends, [100, 200, 300]);
        let (m, sd, n) = b.ours[0].unwrap();
        assert_eq!((m, n), (2.0, 2));
        assert!((sd.unwrap() - 2f64.sqrt()).abs() < 1e-12);
        // Seed 2's second bin is the mean of its two episodes (3), not of its points.
        assert_eq!(b.ours[1].unwrap().0, 2.5);
        assert_eq!(b.theirs[0], [Some(9.0), None, None]);

        let t = table(&c, &b, 100);
        // 9 is more than 2 sd (2.83) from 2: marked.
        assert!(t.rows[0][2].significant);
        assert!(t.notes[0].contains("0 of 1"), "{}", t.notes[0]);
    }

    #[test]
    fn a_cut_comparison_ends_at_the_cut() {
        let mut c = Comparison {
            method: "ppo".into(),
            what: "test".into(),
            stem: "test".into(),
            ours: vec![curve(
                "s1",
                300,
                &[(100, &[1.0]), (200, &[2.0]), (300, &[3.0])],
            )],
            theirs: vec![curve("orig", 300, &[(150, &[4.0]), (250, &[8.0])])],
        };
        c.cut(200);
        let b = bin(&c, 100).unwrap();
        assert_eq!(b.ends, [100, 200]);
        assert_eq!(b.theirs[0], [None, Some(4.0)]);
        let t = table(&c, &b, 100);
        assert!(
            t.notes
                .iter()
                .any(|n| n.contains("orig: 200 frames, mean over the first 200 frames 4.00")),
            "{:?}",
            t.notes
        );
    }

    #[test]
    fn original_needs_method_and_path() {
        assert_eq!(
            parse_original("MASK_LC=/tmp/x").unwrap(),
            ("mask-lc".to_owned(), PathBuf::from("/tmp/x"))
        );
        assert!(parse_original("/tmp/x").is_err());
        assert!(parse_original("ppo=").is_err());
    }
}
