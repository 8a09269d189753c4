//! The mask-bank figures of `maskrl report plots` (appendix E), one pair per lifelong mask
//! run, read from the bank of its final checkpoint (`checkpoint/bank.safetensors`, rewritten
//! at every task end, so a completed run's is the trained bank):
//!
//! - `<curriculum>-<method>-s<seed>-beta.{svg,png}` (MASK LC/BLC; Figures 7, 16, 17): one
//!   heatmap per masked layer ℓ. Row k is task k's combination weights
//!   `softmax(β_ℓ[k, 0..=k])`: column j < k the weight of task j's mask, column k that of
//!   the task's own new scores. Task 1 has no combination, so rows start at task 2. The β
//!   rows are kept as they ended training, though a learned task's mask no longer reads
//!   them (SPEC §1.7: its scores were consolidated to the combination).
//! - `<curriculum>-<method>-s<seed>-mask-distance.{svg,png}` (every mask method; Figure 15):
//!   per layer, `‖M_i − M_j‖₂` between the masks of every pair of trained tasks. Fig. 15's
//!   caption computes the distance between task *masks*, so these are the masks the network
//!   applies (0/1 for binary runs, so the squared distance counts the weights two tasks
//!   disagree on; the mask values for continuous ones), not the real-valued scores. For a
//!   learned LC/BLC task the mask is that of its consolidated scores, i.e. the combination
//!   it trained with.
//!
//! Numbers are printed in the cells. Figure text avoids β and ‖ (the bundled font subset has
//! neither) and writes "beta" and "||M_i − M_j||". The β colour scale is fixed (0 to 1) so figures compare;
//! each distance panel is scaled to its own largest distance (layers differ in size).
//! Runs without a bank (ppo) are named on stderr and drawn no figure.

use std::path::Path;

use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use learner::config::Method;
use nn::arch::{MlpActorCritic, MlpConfig, Network};
use nn::maskbank::{MaskBank, MaskMethod};

use super::plots::{FAMILY, file_stem, write_both};
use super::{CurriculumRuns, Run};

/// One heatmap: a matrix of optional cells (`None`: blank), labelled rows and columns.
#[derive(Debug)]
pub(super) struct Heatmap {
    pub(super) caption: String,
    pub(super) row_labels: Vec<String>,
    pub(super) col_labels: Vec<String>,
    pub(super) cells: Vec<Vec<Option<f64>>>,
    /// The values mapped to the ends of the colour scale.
    pub(super) scale: (f64, f64),
}

/// What one figure shows: a title, a line on how to read it, axis names, one heatmap per
/// layer.
struct Figure {
    title: String,
    subtitle: String,
    row_desc: &'static str,
    col_desc: &'static str,
    panels: Vec<Heatmap>,
    digits: usize,
}

/// Draws the β and mask-distance figures of every mask run of `c` into `out`.
pub(super) fn draw_all(out: &Path, c: &CurriculumRuns) -> anyhow::Result<()> {
    for m in &c.methods {
        for r in &m.runs {
            let name = format!("{}-{}-s{}", file_stem(&c.label), m.method, r.metrics.seed);
            let dir = r.loaded.dir.display();
            if r.loaded.config.method == Method::Ppo {
                eprintln!(
                    "maskrl report plots: {dir}: no mask bank ({}), so no beta or mask-distance \
                     figure",
                    m.method
                );
                continue;
            }
            let bank = match bank_of(r) {
                Ok(bank) => bank,
                Err(e) => {
                    eprintln!("maskrl report plots: {dir}: no beta or mask-distance figure: {e:#}");
                    continue;
                }
            };
            let who = format!("{} {} seed {}", c.label, m.method, r.metrics.seed);
            let names = layer_names(&bank);
            if bank.config().method == MaskMethod::Ri {
                eprintln!("maskrl report plots: {dir}: MASK RI has no beta, so no beta figure");
            } else {
                let fig = Figure {
                    title: format!("{who}: combination weights softmax(beta) per layer"),
                    subtitle: "row k: the weights task k's mask gives the masks of tasks 1..k \
                               (column k: its own new scores); colour 0 (dark) to 1 (yellow)"
                        .to_owned(),
                    row_desc: "task k",
                    col_desc: "mask of task j",
                    panels: beta_heatmaps(&bank, &names)?,
                    digits: 2,
                };
                draw_figure(out, &format!("{name}-beta"), &fig)?;
            }
            let fig = Figure {
                title: format!("{who}: pairwise L2 distance between task masks per layer"),
                subtitle: format!(
                    "||M_i − M_j|| over the {} masks the network applies; colour from the panel's \
                     smallest (dark) to its largest (yellow) distance between two tasks",
                    match bank.config().kind {
                        nn::maskbank::MaskKind::Binary => "binary",
                        nn::maskbank::MaskKind::Continuous => "continuous",
                    }
                ),
                row_desc: "task i",
                col_desc: "task j",
                panels: distance_heatmaps(&bank, &names)?,
                digits: 1,
            };
            draw_figure(out, &format!("{name}-mask-distance"), &fig)?;
        }
    }
    Ok(())
}

fn bank_of(r: &Run) -> anyhow::Result<MaskBank> {
    // The folder is `maskrl run`'s; the layout inside it is `learner::checkpoint`'s.
    let dir = r
        .loaded
        .dir
        .join(learner::lifelong::checkpoint::CHECKPOINT_DIR);
    let dir = learner::checkpoint::latest(&dir)
        .with_context(|| format!("{} holds no complete checkpoint", dir.display()))?;
    let state = learner::checkpoint::load(&dir)?;
    state
        .bank
        .with_context(|| format!("{} holds no bank.safetensors", dir.display()))
}

/// The masked layers' names where the shapes are those of the CT/Minigrid MLP (`l1`, …,
/// `actor`, `critic`), else `layer ℓ`; each with its weight shape.
fn layer_names(bank: &MaskBank) -> Vec<String> {
    let shapes = bank.layer_shapes();
    let mlp = shapes
        .first()
        .and_then(|s| s.get(1))
        .and_then(|&input| MlpActorCritic::masked(MlpConfig::ctgraph_minigrid(input)).ok())
        .filter(|net| net.masked_shapes() == shapes);
    let names = match mlp {
        Some(net) => net.masked_names(),
        None => (1..=shapes.len()).map(|l| format!("layer {l}")).collect(),
    };
    names
        .iter()
        .zip(&shapes)
        .map(|(n, s)| {
            let dims: Vec<String> = s.iter().map(usize::to_string).collect();
            format!("{n} ({})", dims.join("×"))
        })
        .collect()
}

/// Per layer: rows the combined tasks k ≥ 1 that were trained, columns tasks 0..K, cell
/// (k, j) = softmax(β_ℓ[k, 0..=k])_j, blank for j > k.
pub(super) fn beta_heatmaps(bank: &MaskBank, names: &[String]) -> anyhow::Result<Vec<Heatmap>> {
    let tasks = bank.seen_tasks();
    let n_cols = tasks.last().map_or(0, |&k| k + 1);
    let rows: Vec<usize> = tasks.iter().copied().filter(|&k| k > 0).collect();
    (0..bank.n_layers())
        .map(|layer| {
            let cells = rows
                .iter()
                .map(|&k| {
                    let b = match bank.config().combine {
                        nn::maskbank::Combine::AllMasks => {
                            stats::masks::softmax(bank.beta_row(layer, k)?)?
                        }
                        // A coefficient per group spread over its slots, as the combination
                        // uses them.
                        nn::maskbank::Combine::RunningAverage
                        | nn::maskbank::Combine::Templates { .. } => bank
                            .slot_weights(layer, k)?
                            .into_iter()
                            .map(f64::from)
                            .collect(),
                    };
                    Ok((0..n_cols).map(|j| b.get(j).copied()).collect())
                })
                .collect::<anyhow::Result<_>>()?;
            Ok(Heatmap {
                caption: names[layer].clone(),
                row_labels: rows.iter().map(|k| (k + 1).to_string()).collect(),
                col_labels: (1..=n_cols).map(|j| j.to_string()).collect(),
                cells,
                scale: (0.0, 1.0),
            })
        })
        .collect()
}

/// Per layer: the symmetric matrix of ‖M_i − M_j‖₂ over the trained tasks.
pub(super) fn distance_heatmaps(bank: &MaskBank, names: &[String]) -> anyhow::Result<Vec<Heatmap>> {
    let tasks = bank.seen_tasks();
    let masks: Vec<Vec<ndarray::ArrayD<f32>>> = tasks.iter().map(|&k| bank.masks(k)).collect();
    let labels: Vec<String> = tasks.iter().map(|k| (k + 1).to_string()).collect();
    (0..bank.n_layers())
        .map(|layer| {
            let flat: Vec<&[f32]> = masks
                .iter()
                .map(|m| {
                    m[layer]
                        .as_slice()
                        .expect("masks are built in standard layout")
                })
                .collect();
            let d = stats::masks::pairwise_l2(&flat)?;
            // The scale spans the distances between different tasks, not 0 (the diagonal),
            // which would leave every other cell near the top of the scale.
            let off_diagonal = d
                .iter()
                .enumerate()
                .flat_map(|(i, row)| row.iter().enumerate().filter(move |&(j, _)| j != i))
                .map(|(_, &v)| v);
            let (min, max) = off_diagonal.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
            let scale = if min < max {
                (min, max)
            } else {
                (0.0, max.max(1.0))
            };
            Ok(Heatmap {
                caption: names[layer].clone(),
                row_labels: labels.clone(),
                col_labels: labels.clone(),
                cells: d
                    .into_iter()
                    .map(|row| row.into_iter().map(Some).collect())
                    .collect(),
                scale,
            })
        })
        .collect()
}

/// Panels per row, panel size in pixels.
const PANEL_COLS: usize = 3;
const PANEL: (u32, u32) = (440, 440);
const HEADER: u32 = 70;

fn draw_figure(out: &Path, name: &str, fig: &Figure) -> anyhow::Result<()> {
    let cols = fig.panels.len().clamp(1, PANEL_COLS);
    let rows = fig.panels.len().div_ceil(cols).max(1);
    let size = (cols as u32 * PANEL.0, rows as u32 * PANEL.1 + HEADER);
    let svg = |root: DrawingArea<SVGBackend, Shift>| draw(root, fig, (rows, cols));
    let png = |root: DrawingArea<BitMapBackend, Shift>| draw(root, fig, (rows, cols));
    write_both(out, name, size, svg, png)
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    fig: &Figure,
    grid: (usize, usize),
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (top, body) = root.split_vertically(HEADER);
    top.draw(&Text::new(fig.title.clone(), (16, 10), (FAMILY, 20)))?;
    top.draw(&Text::new(fig.subtitle.clone(), (16, 40), (FAMILY, 14)))?;
    for (panel, heatmap) in body.split_evenly(grid).iter().zip(&fig.panels) {
        draw_heatmap(panel, fig, heatmap)?;
    }
    root.present()?;
    Ok(())
}

/// One heatmap in `area`: caption on top, column labels above the cells, row labels to the
/// left, each cell coloured by its value and labelled with it.
fn draw_heatmap<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    fig: &Figure,
    h: &Heatmap,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let (w, ht) = area.dim_in_pixel();
    let (left, top, right, bottom) = (58i32, 62i32, 14i32, 14i32);
    let n_rows = h.row_labels.len().max(1) as i32;
    let n_cols = h.col_labels.len().max(1) as i32;
    let cell = ((w as i32 - left - right) / n_cols)
        .min((ht as i32 - top - bottom) / n_rows)
        .max(1);
    let centre = Pos::new(HPos::Center, VPos::Center);
    let caption = TextStyle::from((FAMILY, 15)).pos(Pos::new(HPos::Center, VPos::Top));
    area.draw(&Text::new(
        h.caption.clone(),
        (left + cell * n_cols / 2, 6),
        caption,
    ))?;
    let desc = TextStyle::from((FAMILY, 12)).pos(centre);
    area.draw(&Text::new(
        fig.col_desc,
        (left + cell * n_cols / 2, 30),
        desc.clone(),
    ))?;
    area.draw(&Text::new(
        fig.row_desc,
        (22, top + cell * n_rows / 2),
        desc.transform(FontTransform::Rotate270),
    ))?;
    let label = TextStyle::from((FAMILY, 12)).pos(centre);
    for (j, l) in h.col_labels.iter().enumerate() {
        let x = left + cell * j as i32 + cell / 2;
        area.draw(&Text::new(l.clone(), (x, top - 10), label.clone()))?;
    }
    for (i, l) in h.row_labels.iter().enumerate() {
        let y = top + cell * i as i32 + cell / 2;
        area.draw(&Text::new(l.clone(), (left - 12, y), label.clone()))?;
    }
    let font = (cell / 3).clamp(8, 14);
    for (i, row) in h.cells.iter().enumerate() {
        for (j, value) in row.iter().enumerate() {
            let Some(v) = *value else { continue };
            let (x0, y0) = (left + cell * j as i32, top + cell * i as i32);
            let t = ((v - h.scale.0) / (h.scale.1 - h.scale.0)).clamp(0.0, 1.0);
            area.draw(&Rectangle::new(
                [(x0, y0), (x0 + cell, y0 + cell)],
                viridis(t).filled(),
            ))?;
            let ink = if t < 0.6 { WHITE } else { BLACK };
            let style = TextStyle::from((FAMILY, font)).pos(centre).color(&ink);
            area.draw(&Text::new(
                format!("{v:.*}", fig.digits),
                (x0 + cell / 2, y0 + cell / 2),
                style,
            ))?;
        }
    }
    Ok(())
}

/// matplotlib's viridis, linear between five of its stops.
fn viridis(t: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let x = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let mix = |p: f64, q: f64| (p + f * (q - p)).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

#[cfg(test)]
mod tests {
    use nn::maskbank::{MaskBankConfig, MaskKind, UnseenTaskPolicy};

    use super::*;

    fn bank(method: MaskMethod, n_tasks: usize) -> MaskBank {
        let config = MaskBankConfig {
            method,
            kind: MaskKind::Binary,
            seed: 3,
            unseen_task_policy: UnseenTaskPolicy::MaskZero,
            init_beta_on_new_task: true,
            combine: Default::default(),
        };
        let mut bank = MaskBank::new(config, &[vec![6, 4], vec![3, 6]]).unwrap();
        for k in 0..n_tasks {
            bank.start_task(k).unwrap();
            bank.task_train_end().unwrap();
        }
        bank
    }

    #[test]
    fn beta_rows_are_the_initial_weights_of_an_untrained_bank() {
        let names = ["a".to_owned(), "b".to_owned()];
        let lc = beta_heatmaps(&bank(MaskMethod::Lc, 3), &names).unwrap();
        assert_eq!(lc.len(), 2);
        assert_eq!(lc[0].row_labels, ["2", "3"]);
        assert_eq!(lc[0].col_labels, ["1", "2", "3"]);
        // LC starts uniform over the k + 1 masks; nothing trained, so it stays so.
        let third = Some(1.0 / 3.0);
        let close = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => (a - b).abs() < 1e-7,
            (a, b) => a == b,
        };
        let want = [[Some(0.5), Some(0.5), None], [third, third, third]];
        for (got, want) in lc[1].cells.iter().zip(want) {
            assert!(
                got.iter().zip(want).all(|(&g, w)| close(g, w)),
                "{:?}",
                lc[1].cells
            );
        }
        // BLC: half to the new scores, the rest shared by the old masks.
        let blc = beta_heatmaps(&bank(MaskMethod::Blc, 3), &names).unwrap();
        let want = [Some(0.25), Some(0.25), Some(0.5)];
        assert!(blc[0].cells[1].iter().zip(want).all(|(&g, w)| close(g, w)));
    }

    #[test]
    fn distances_are_symmetric_with_a_zero_diagonal() {
        let names = ["a".to_owned(), "b".to_owned()];
        let ri = distance_heatmaps(&bank(MaskMethod::Ri, 3), &names).unwrap();
        let d = &ri[0].cells;
        assert_eq!(d.len(), 3);
        for (i, row) in d.iter().enumerate() {
            assert_eq!(row[i], Some(0.0));
            for (j, &v) in row.iter().enumerate() {
                assert_eq!(v, d[j][i]);
                // Binary masks: the squared distance is a count of weights (24 in layer 0).
                let sq = v.unwrap().powi(2);
                assert!((sq - sq.round()).abs() < 1e-9 && sq <= 24.0, "{sq}");
            }
        }
        // Independent random scores disagree somewhere; the colour scale spans the
        // off-diagonal distances.
        let off = [d[0][1], d[0][2], d[1][2]].map(Option::unwrap);
        let lo = off.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = off.iter().copied().fold(0.0, f64::max);
        assert!(hi > 0.0);
        if lo < hi {
            assert_eq!(ri[0].scale, (lo, hi));
        }
    }

    #[test]
    fn mlp_layers_are_named() {
        let config = MaskBankConfig {
            method: MaskMethod::Lc,
            kind: MaskKind::Binary,
            seed: 3,
            unseen_task_policy: UnseenTaskPolicy::MaskZero,
            init_beta_on_new_task: true,
            combine: Default::default(),
        };
        let shapes = MlpConfig::ctgraph_minigrid(152).masked_shapes();
        let bank = MaskBank::new(config, &shapes).unwrap();
        let names = layer_names(&bank);
        assert_eq!(names[0], "l1 (200×152)");
        assert_eq!(names[4], "critic (1×200)");
        let other = MaskBank::new(config, &[vec![6, 4]]).unwrap();
        assert_eq!(layer_names(&other), ["layer 1 (6×4)"]);
    }

    #[test]
    fn viridis_ends() {
        assert_eq!(viridis(0.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0), RGBColor(253, 231, 37));
        assert_eq!(viridis(2.0), viridis(1.0));
    }
}
