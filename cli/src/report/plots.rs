//! `maskrl report plots`: per curriculum, the continual-evaluation curves of every task and
//! the lifelong training curve, as SVG and PNG; per mask run, the β and mask-distance
//! heatmaps of its trained bank ([`super::masks`]).
//!
//! Each method is one colour: the line is the mean over seeds, the band ± one standard error
//! of the mean (SPEC §8.6's curves; no band for one seed). Vertical lines mark the task
//! boundaries; in a task's eval panel its own training window is shaded.
//!
//! Text is laid out (and, in the PNG, drawn) with a bundled DejaVu Sans subset through
//! plotters' pure-Rust `ab_glyph` backend, so no system font library is needed; the PNG is
//! encoded with the `png` crate.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

use super::{CurriculumRuns, MethodRuns, RunsArgs};

#[derive(clap::Args)]
pub struct PlotsArgs {
    #[command(flatten)]
    runs: RunsArgs,
    /// Folder the figures are written to (created if missing): `<curriculum>-eval.{svg,png}`,
    /// `<curriculum>-training.{svg,png}`, and per mask run `<curriculum>-<method>-s<seed>-beta`
    /// (LC/BLC) and `-mask-distance` `.{svg,png}`.
    #[arg(long)]
    out: PathBuf,
    /// The training curve's trailing moving average, in iterations (1: the raw curve).
    #[arg(long, default_value_t = 10)]
    smooth: usize,
}

/// DejaVu Sans cut to ASCII and a few symbols (see `cli/assets/FONT-LICENSE.txt`).
const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans-subset.ttf");
pub(crate) const FAMILY: &str = "sans-serif";

/// Tableau 10: one colour per method, in the methods' order.
const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];
const SHADE: RGBColor = RGBColor(236, 236, 236);
const BOUNDARY: RGBColor = RGBColor(170, 170, 170);

/// One method's curve: x in 10³ steps, the mean over seeds and its ± SEM band.
struct Band {
    x: Vec<f64>,
    mean: Vec<f64>,
    low: Vec<f64>,
    high: Vec<f64>,
}

/// What one figure shows.
struct Figure<'a> {
    title: String,
    methods: Vec<&'a str>,
    /// Task windows in 10³ steps, by task.
    windows: Vec<(f64, f64)>,
    x_max: f64,
    y_range: (f64, f64),
}

pub(super) fn run(args: PlotsArgs) -> anyhow::Result<usize> {
    if args.smooth == 0 {
        bail!("--smooth 0: the moving average needs at least 1 iteration");
    }
    let collection = super::collect(&args.runs, stats::TepRule::Sum, 0.75)?;
    if collection.curricula.is_empty() {
        bail!("only single-task reference runs were given: there is no curve to plot");
    }
    use_bundled_font()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    for c in &collection.curricula {
        let stem = file_stem(&c.label);
        let eval = eval_bands(c);
        let fig = figure(c, format!("{}: continual evaluation", c.label), &eval);
        let (cols, rows) = grid(c.task_names.len());
        let size = (cols as u32 * 420, rows as u32 * 290 + 70);
        let svg = |root: DrawingArea<SVGBackend, Shift>| draw_eval(root, &fig, c, &eval);
        let png = |root: DrawingArea<BitMapBackend, Shift>| draw_eval(root, &fig, c, &eval);
        write_both(&args.out, &format!("{stem}-eval"), size, svg, png)?;

        let train = training_bands(c, args.smooth);
        let title = format!(
            "{}: lifelong training curve (episode return per iteration, trailing mean of {} \
             iteration{})",
            c.label,
            args.smooth,
            if args.smooth == 1 { "" } else { "s" }
        );
        let fig = figure(c, title, &train);
        let svg = |root: DrawingArea<SVGBackend, Shift>| draw_training(root, &fig, &train);
        let png = |root: DrawingArea<BitMapBackend, Shift>| draw_training(root, &fig, &train);
        write_both(
            &args.out,
            &format!("{stem}-training"),
            (1400, 560),
            svg,
            png,
        )?;
        super::masks::draw_all(&args.out, c)?;
    }
    Ok(collection.n_skipped)
}

/// Lays text out with the bundled font ([`FAMILY`]).
pub(crate) fn use_bundled_font() -> anyhow::Result<()> {
    register_font(FAMILY, FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("the bundled font does not parse"))
}

/// Writes `DIR/NAME.svg` and `DIR/NAME.png` and prints their paths.
pub(crate) fn write_both(
    dir: &Path,
    name: &str,
    (w, h): (u32, u32),
    svg: impl FnOnce(DrawingArea<SVGBackend, Shift>) -> anyhow::Result<()>,
    png: impl FnOnce(DrawingArea<BitMapBackend, Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let svg_path = dir.join(format!("{name}.svg"));
    let mut text = String::new();
    svg(SVGBackend::with_string(&mut text, (w, h)).into_drawing_area())?;
    std::fs::write(&svg_path, text).with_context(|| format!("writing {}", svg_path.display()))?;
    println!("{}", svg_path.display());

    let png_path = dir.join(format!("{name}.png"));
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    png(BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area())?;
    let file =
        File::create(&png_path).with_context(|| format!("writing {}", png_path.display()))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&rgb)?;
    writer.finish()?;
    println!("{}", png_path.display());
    Ok(())
}

/// `CT8` → `ct8`; anything but letters and digits becomes `-`.
pub(super) fn file_stem(label: &str) -> String {
    label
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect()
}

/// Panel columns and rows for `n_tasks` panels: at most 4 columns.
fn grid(n_tasks: usize) -> (usize, usize) {
    let cols = n_tasks.clamp(1, 4);
    (cols, n_tasks.div_ceil(cols).max(1))
}

/// The figure frame shared by both plots: task windows from the first run (every run of a
/// curriculum shares the schedule), the x extent and a y range over every band.
fn figure<'a>(c: &'a CurriculumRuns, title: String, bands: &[Vec<Band>]) -> Figure<'a> {
    let first = &c.methods[0].runs[0].loaded;
    let windows: Vec<(f64, f64)> = (0..c.task_names.len())
        .map(|k| {
            first.windows.get(&k).map_or((0.0, 0.0), |&(s, e)| {
                (s as f64 / 1000.0, e.min(first_last_step(c)) as f64 / 1000.0)
            })
        })
        .collect();
    let all = bands.iter().flatten();
    let x_max = all
        .clone()
        .flat_map(|b| b.x.last().copied())
        .chain(windows.iter().map(|w| w.1))
        .fold(1.0, f64::max);
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for b in all {
        lo = b.low.iter().copied().fold(lo, f64::min);
        hi = b.high.iter().copied().fold(hi, f64::max);
    }
    let pad = 0.05 * (hi - lo);
    Figure {
        title,
        methods: c.methods.iter().map(|m| m.method.as_str()).collect(),
        windows,
        x_max,
        y_range: (lo - pad, hi + pad),
    }
}

/// The last global step any run reached (bounds an open task window).
fn first_last_step(c: &CurriculumRuns) -> u64 {
    c.methods
        .iter()
        .flat_map(|m| &m.runs)
        .filter_map(|r| r.loaded.train.last().map(|p| p.global_step))
        .max()
        .unwrap_or(0)
}

/// `[task][method]`: each task's eval curve per method.
fn eval_bands(c: &CurriculumRuns) -> Vec<Vec<Band>> {
    (0..c.task_names.len())
        .map(|k| {
            c.methods
                .iter()
                .map(|m| {
                    band(m, |r| {
                        let mx = &r.loaded.matrix;
                        mx.global_steps
                            .iter()
                            .zip(&mx.means)
                            .filter_map(|(&s, row)| row.get(k).map(|&v| (s, v)))
                            .collect()
                    })
                })
                .collect()
        })
        .collect()
}

/// `[[method]]`: the training curve per method, each seed smoothed first.
fn training_bands(c: &CurriculumRuns, smooth: usize) -> Vec<Vec<Band>> {
    let bands = c
        .methods
        .iter()
        .map(|m| {
            band(m, |r| {
                let raw: Vec<(u64, f64)> = r
                    .loaded
                    .train
                    .iter()
                    .map(|p| (p.global_step, p.episode_return_mean.unwrap_or(0.0)))
                    .collect();
                trailing_mean(&raw, smooth)
            })
        })
        .collect();
    vec![bands]
}

/// A trailing moving average over the last `window` points (fewer at the start).
fn trailing_mean(curve: &[(u64, f64)], window: usize) -> Vec<(u64, f64)> {
    let mut sum = 0.0;
    curve
        .iter()
        .enumerate()
        .map(|(i, &(step, v))| {
            sum += v;
            if i >= window {
                sum -= curve[i - window].1;
            }
            (step, sum / (i + 1).min(window) as f64)
        })
        .collect()
}

/// Mean and ± SEM over the seeds of `m`, point by point (points matched by step).
fn band(m: &MethodRuns, curve: impl Fn(&super::Run) -> Vec<(u64, f64)>) -> Band {
    let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for r in &m.runs {
        for (step, v) in curve(r) {
            by_step.entry(step).or_default().push(v);
        }
    }
    let mut b = Band {
        x: Vec::new(),
        mean: Vec::new(),
        low: Vec::new(),
        high: Vec::new(),
    };
    for (step, values) in by_step {
        let (mean, sd) = super::table::mean_and_std(&values).expect("a step has a value");
        let sem = sd.map_or(0.0, |sd| sd / (values.len() as f64).sqrt());
        b.x.push(step as f64 / 1000.0);
        b.mean.push(mean);
        b.low.push(mean - sem);
        b.high.push(mean + sem);
    }
    b
}

/// The title and a legend strip: one coloured line and name per method.
fn draw_header<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &Figure,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.draw(&Text::new(fig.title.clone(), (16, 10), (FAMILY, 20)))?;
    let mut x = 16;
    for (i, method) in fig.methods.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        root.draw(&PathElement::new(
            vec![(x, 50), (x + 28, 50)],
            colour.stroke_width(3),
        ))?;
        root.draw(&Text::new(method.to_string(), (x + 34, 42), (FAMILY, 15)))?;
        x += 34 + 9 * method.len() as i32 + 28;
    }
    Ok(())
}

fn draw_eval<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    fig: &Figure,
    c: &CurriculumRuns,
    eval: &[Vec<Band>],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (top, body) = root.split_vertically(70);
    draw_header(&top, fig)?;
    let (cols, rows) = grid(c.task_names.len());
    let panels = body.split_evenly((rows, cols));
    for (k, (panel, bands)) in panels.iter().zip(eval).enumerate() {
        let caption = format!("task {} ({})", k + 1, c.task_names[k]);
        draw_panel(panel, fig, &caption, Some(k), bands, "eval value")?;
    }
    root.present()?;
    Ok(())
}

fn draw_training<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    fig: &Figure,
    train: &[Vec<Band>],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (top, body) = root.split_vertically(70);
    draw_header(&top, fig)?;
    draw_panel(&body, fig, "", None, &train[0], "training episode return")?;
    root.present()?;
    Ok(())
}

/// One chart: shaded own window (eval panels), task boundaries, then per method its band and
/// mean line. Task numbers label the windows along the top of the training chart.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    fig: &Figure,
    caption: &str,
    own_task: Option<usize>,
    bands: &[Band],
    y_desc: &str,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let (y_lo, y_hi) = fig.y_range;
    let mut builder = ChartBuilder::on(area);
    builder
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(52);
    if !caption.is_empty() {
        builder.caption(caption, (FAMILY, 15));
    }
    let mut chart = builder.build_cartesian_2d(0.0..fig.x_max, y_lo..y_hi)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("steps (×10³)")
        .y_desc(y_desc)
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .draw()?;
    if let Some(k) = own_task {
        let (s, e) = fig.windows[k];
        chart.draw_series(std::iter::once(Rectangle::new(
            [(s, y_lo), (e, y_hi)],
            SHADE.filled(),
        )))?;
    }
    // A task never trained (ProcGen's test variants, a curriculum's held-out tasks) has an
    // empty window at 0: no boundary, no label.
    let trained = |w: &&(f64, f64)| w.1 > w.0;
    let boundaries = fig
        .windows
        .iter()
        .filter(trained)
        .map(|w| w.1)
        .filter(|&e| e < fig.x_max);
    chart.draw_series(
        boundaries.map(|e| PathElement::new(vec![(e, y_lo), (e, y_hi)], BOUNDARY.stroke_width(1))),
    )?;
    if own_task.is_none() {
        chart.draw_series(
            fig.windows
                .iter()
                .enumerate()
                .filter(|(_, w)| trained(w))
                .map(|(k, &(s, e))| {
                    let y = y_hi - 0.04 * (y_hi - y_lo);
                    Text::new(format!("{}", k + 1), ((s + e) / 2.0, y), (FAMILY, 13))
                }),
        )?;
    }
    for (i, b) in bands.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        if b.low != b.high {
            let mut outline: Vec<(f64, f64)> =
                b.x.iter().copied().zip(b.high.iter().copied()).collect();
            outline.extend(b.x.iter().copied().zip(b.low.iter().copied()).rev());
            chart.draw_series(std::iter::once(Polygon::new(
                outline,
                colour.mix(0.2).filled(),
            )))?;
        }
        chart.draw_series(LineSeries::new(
            b.x.iter().copied().zip(b.mean.iter().copied()),
            colour.stroke_width(2),
        ))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tasks never trained (ProcGen's test variants) get neither a boundary nor a label at 0.
    #[test]
    fn the_training_chart_labels_only_trained_tasks() {
        use_bundled_font().unwrap();
        let fig = Figure {
            title: "t".into(),
            methods: vec!["ppo"],
            windows: vec![(0.0, 100.0), (0.0, 0.0), (100.0, 200.0), (0.0, 0.0)],
            x_max: 200.0,
            y_range: (0.5, 0.9),
        };
        let mut svg = String::new();
        draw_training(
            SVGBackend::with_string(&mut svg, (1400, 560)).into_drawing_area(),
            &fig,
            &[Vec::new()],
        )
        .unwrap();
        let texts: Vec<&str> = svg
            .split("<text")
            .skip(1)
            .filter_map(|t| Some(t.split_once('>')?.1.split("</text>").next()?.trim()))
            .collect();
        let label = |k: usize| texts.contains(&k.to_string().as_str());
        assert!(label(1) && label(3), "{texts:?}");
        assert!(!label(2) && !label(4), "{texts:?}");
    }

    #[test]
    fn trailing_mean_uses_fewer_points_at_the_start() {
        let c = [(1, 1.0), (2, 3.0), (3, 5.0), (4, 7.0)];
        let got: Vec<f64> = trailing_mean(&c, 2).iter().map(|p| p.1).collect();
        assert_eq!(got, [1.0, 2.0, 4.0, 6.0]);
        assert_eq!(trailing_mean(&c, 1), c);
    }

    #[test]
    fn panels_wrap_at_four_columns() {
        assert_eq!(grid(8), (4, 2));
        assert_eq!(grid(12), (4, 3));
        assert_eq!(grid(3), (3, 1));
        assert_eq!(file_stem("CT8"), "ct8");
    }
}
