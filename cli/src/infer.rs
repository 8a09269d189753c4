//! `maskrl infer RUN_DIR`: every learned task evaluated with its identity hidden
//! ([`evaluator::inference`]) beside the oracle evaluation that is told it: per task the
//! inference accuracy, the step the choice settled, and the mean return of both; as a table,
//! `task-inference.csv` (and every episode in `task-inference-episodes.csv`) and a plot
//! (`task-inference.{svg,png}`).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, bail, ensure};
use plotters::coord::Shift;
use plotters::prelude::*;

use envs::curriculum::Curriculum;
use evaluator::continual::EpisodeRule;
use evaluator::inference::{InferenceEval, OwnedRelabel};
use evaluator::inference::{InferenceRule, Score, TaskComparison, compare_with_oracle};
use evaluator::store::InferencePoint;
use learner::config::{InferenceScore, RunConfig};
use learner::lifelong::RunPlan;
use learner::lifelong::checkpoint;

use crate::report::plots::{FAMILY, use_bundled_font, write_both};

#[derive(clap::Args)]
pub struct InferArgs {
    /// A run folder with a checkpoint (finished or not).
    run: PathBuf,
    /// Episodes per task, for the oracle and for inference alike.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// What a mask is scored by: its policy's entropy (the most confident wins) or its value
    /// estimate (the most hopeful wins).
    #[arg(long, value_enum, default_value_t = ScoreArg::Entropy)]
    score: ScoreArg,
    /// Steps at the start of each episode over which every learned mask is scored.
    #[arg(long, default_value_t = 3)]
    scoring_steps: usize,
    /// Score the masks on observations without a task label (by default each sees its own;
    /// the chosen mask always acts with its own).
    #[arg(long)]
    score_unlabelled: bool,
    /// Across a task's episodes, drop a candidate whose episode was worth less than this
    /// (a deployed agent meeting one unknown task again and again); the table's `first ok`
    /// is the first episode worth at least it.
    #[arg(long)]
    eliminate_below: Option<f64>,
    /// Folder for the CSV and the plot; default RUN_DIR.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Evaluate nothing: show what the run's evaluator stored at its eval points with task
    /// inference on (`eval.task_inference.enabled`, `maskrl evaluator --task-inference`),
    /// the tasks seen so far each inferred among the seen ones. The scoring options above
    /// are the run's own then.
    #[arg(long)]
    stored: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ScoreArg {
    Entropy,
    Value,
}

/// How an observation is shown as task k would show it (its label written in, or cleared);
/// a curriculum without labels (ProcGen) leaves it as it is.
pub(crate) fn relabel_for(curriculum: &str) -> anyhow::Result<OwnedRelabel> {
    let curriculum = Curriculum::of_env_name(curriculum)?;
    Ok(Box::new(move |obs: &mut [f32], k: Option<usize>| {
        match (&curriculum, k) {
            (Some(c), Some(k)) => c.write_label(obs, k),
            (Some(c), None) => c.clear_label(obs),
            (None, _) => {}
        }
    }))
}

/// The evaluator's task inference at every eval point, as `cfg.eval.task_inference` says
/// (`enable`: whatever it says), or `None` when off. Refused for continuous actions.
pub(crate) fn inference_eval(
    cfg: &RunConfig,
    enable: bool,
) -> anyhow::Result<Option<InferenceEval>> {
    let ti = &cfg.eval.task_inference;
    if !(ti.enabled || enable) {
        return Ok(None);
    }
    let env = envs::registry::make(&cfg.curriculum)?;
    ensure!(
        matches!(env.action_spec(), envs::ActionSpec::Discrete(_)),
        "eval.task_inference: {} has continuous actions; task inference scores a categorical \
         policy's entropy or value (CT-graph, Minigrid, ProcGen)",
        cfg.curriculum
    );
    ensure!(
        ti.scoring_steps > 0,
        "eval.task_inference.scoring_steps = 0: the masks need at least one observation"
    );
    Ok(Some(InferenceEval {
        rule: InferenceRule {
            score: match ti.score {
                InferenceScore::Entropy => Score::Entropy,
                InferenceScore::Value => Score::Value,
            },
            scoring_steps: ti.scoring_steps,
            score_with_own_label: ti.score_with_own_label,
            eliminate_below: ti.eliminate_below,
        },
        relabel: relabel_for(&cfg.curriculum)?,
        env,
    }))
}

/// One task's comparison, named.
struct Row {
    name: String,
    c: TaskComparison,
}

pub fn run(args: InferArgs) -> anyhow::Result<()> {
    if args.stored {
        return stored(&args.run, args.out.as_deref());
    }
    ensure!(args.episodes > 0, "--episodes 0: nothing to evaluate");
    ensure!(
        args.scoring_steps > 0,
        "--scoring-steps 0: the masks need at least one observation to be scored on"
    );
    let (cfg, run_id) = crate::run::stored_config(&args.run)?;
    let plan = RunPlan::new(cfg, run_id, args.run.clone())?;
    let all: Vec<usize> = (0..plan.n_tasks).collect();
    let (policy, at) = checkpoint::evaluated_policy(&plan, &all)?;
    let candidates = plan.trained_tasks(&at.position);
    ensure!(
        !candidates.is_empty(),
        "{}: no task has finished training yet",
        args.run.display()
    );
    let relabel = relabel_for(&plan.cfg.curriculum)?;
    let mut env = envs::registry::make(&plan.cfg.curriculum)?;
    let rule = EpisodeRule {
        episodes: args.episodes,
        ..crate::run::eval_settings(&plan.cfg)
    };
    let inference = InferenceRule {
        score: match args.score {
            ScoreArg::Entropy => Score::Entropy,
            ScoreArg::Value => Score::Value,
        },
        scoring_steps: args.scoring_steps,
        score_with_own_label: !args.score_unlabelled,
        eliminate_below: args.eliminate_below,
    };
    let rows: Vec<Row> = compare_with_oracle(
        policy.as_ref(),
        env.as_mut(),
        &candidates,
        &*relabel,
        &rule,
        &inference,
    )
    .context("running the episodes")?
    .into_iter()
    .map(|c| Row {
        name: env.task_name(c.task),
        c,
    })
    .collect();

    println!(
        "{} at global step {}: {} learned tasks, {} episodes each, {} scoring steps by {}{}",
        plan.run_id,
        at.position.global_step,
        candidates.len(),
        args.episodes,
        args.scoring_steps,
        match args.score {
            ScoreArg::Entropy => "entropy",
            ScoreArg::Value => "value",
        },
        match args.eliminate_below {
            Some(t) => format!(", candidates dropped below {t}"),
            None => String::new(),
        }
    );
    println!(
        "{:<6} {:<20} {:>8} {:>9} {:>9} {:>11} {:>10}",
        "task", "name", "oracle", "inferred", "accuracy", "decided at", "first ok"
    );
    let mut csv = String::from(
        "task,name,oracle_mean,inferred_mean,accuracy,mean_decided_at,first_ok_episode\n",
    );
    for r in &rows {
        let first_ok = args
            .eliminate_below
            .and_then(|t| r.c.first_reaching(t))
            .map_or(String::new(), |e| e.to_string());
        println!(
            "{:<6} {:<20} {:>8.3} {:>9.3} {:>9.2} {:>11.2} {:>10}",
            r.c.task,
            r.name,
            r.c.oracle,
            r.c.inferred_mean(),
            r.c.accuracy(),
            r.c.decided_at(),
            first_ok
        );
        writeln!(
            csv,
            "{},{},{},{},{},{},{first_ok}",
            r.c.task,
            r.name,
            r.c.oracle,
            r.c.inferred_mean(),
            r.c.accuracy(),
            r.c.decided_at()
        )?;
    }
    let overall = |f: fn(&TaskComparison) -> f64| {
        rows.iter().map(|r| f(&r.c)).sum::<f64>() / rows.len() as f64
    };
    println!(
        "{:<6} {:<20} {:>8.3} {:>9.3} {:>9.2} {:>11.2}",
        "mean",
        "",
        overall(|c| c.oracle),
        overall(TaskComparison::inferred_mean),
        overall(TaskComparison::accuracy),
        overall(TaskComparison::decided_at)
    );
    let out = args.out.unwrap_or_else(|| plan.dir.clone());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut episodes = String::from("task,episode,chosen,value,decided_at,candidates\n");
    for r in &rows {
        for (i, e) in r.c.inferred.iter().enumerate() {
            writeln!(
                episodes,
                "{},{i},{},{},{},{}",
                r.c.task, e.chosen, e.value, e.decided_at, e.candidates
            )?;
        }
    }
    for (name, text) in [
        ("task-inference.csv", csv),
        ("task-inference-episodes.csv", episodes),
    ] {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        println!("{}", path.display());
    }
    use_bundled_font()?;
    let title = format!(
        "{}: task inference ({} scoring steps by {}) vs the oracle",
        plan.run_id,
        args.scoring_steps,
        match args.score {
            ScoreArg::Entropy => "entropy",
            ScoreArg::Value => "value",
        }
    );
    write_both(
        &out,
        "task-inference",
        (1200, 480),
        |root| draw(root, &title, &rows),
        |root| draw(root, &title, &rows),
    )
}

/// Left: oracle and inferred mean return per task; right: inference accuracy per task.
fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    rows: &[Row],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    // Bars stand at x = 0, 1, …; each is labelled with its task's number.
    let task_label = |x: &f64| {
        let i = x.round();
        if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < rows.len() {
            (rows[i as usize].c.task + 1).to_string()
        } else {
            String::new()
        }
    };
    root.fill(&WHITE)?;
    let (top, body) = root.split_vertically(40);
    top.draw(&Text::new(title.to_owned(), (16, 10), (FAMILY, 18)))?;
    let (left, right) = body.split_horizontally(760);
    let n = rows.len() as f64;
    let values = rows
        .iter()
        .flat_map(|r| [r.c.oracle, r.c.inferred_mean()])
        .filter(|v| v.is_finite());
    let (lo, hi) = values.fold((0.0f64, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let hi = if hi - lo < 1e-9 { lo + 1.0 } else { hi * 1.1 };
    let oracle_colour = RGBColor(31, 119, 180);
    let inferred_colour = RGBColor(255, 127, 14);
    let mut chart = ChartBuilder::on(&left)
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(-0.5..n - 0.5, lo..hi)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(rows.len())
        .x_label_formatter(&task_label)
        .x_desc("task")
        .y_desc("mean episode return")
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .draw()?;
    for (i, r) in rows.iter().enumerate() {
        let x = i as f64;
        chart.draw_series([
            Rectangle::new(
                [(x - 0.38, 0.0), (x - 0.02, r.c.oracle)],
                oracle_colour.filled(),
            ),
            Rectangle::new(
                [(x + 0.02, 0.0), (x + 0.38, r.c.inferred_mean())],
                inferred_colour.filled(),
            ),
        ])?;
    }
    chart
        .draw_series([Rectangle::new(
            [(0.0, 0.0), (0.0, 0.0)],
            oracle_colour.filled(),
        )])?
        .label("oracle (task given)")
        .legend(move |(x, y)| {
            Rectangle::new([(x, y - 5), (x + 12, y + 5)], oracle_colour.filled())
        });
    chart
        .draw_series([Rectangle::new(
            [(0.0, 0.0), (0.0, 0.0)],
            inferred_colour.filled(),
        )])?
        .label("task inferred")
        .legend(move |(x, y)| {
            Rectangle::new([(x, y - 5), (x + 12, y + 5)], inferred_colour.filled())
        });
    chart
        .configure_series_labels()
        .label_font((FAMILY, 12))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;

    let mut acc = ChartBuilder::on(&right)
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(-0.5..n - 0.5, 0.0..1.05)?;
    acc.configure_mesh()
        .disable_x_mesh()
        .x_labels(rows.len())
        .x_label_formatter(&task_label)
        .x_desc("task")
        .y_desc("inference accuracy")
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .draw()?;
    acc.draw_series(rows.iter().enumerate().map(|(i, r)| {
        let x = i as f64;
        Rectangle::new(
            [(x - 0.3, 0.0), (x + 0.3, r.c.accuracy())],
            inferred_colour.filled(),
        )
    }))?;
    root.present()?;
    Ok(())
}

/// `--stored`: the evaluator's task-inference records beside its oracle records, per eval
/// point: a table of the last point, every point as CSV, and the curves over the run.
fn stored(dir: &std::path::Path, out: Option<&std::path::Path>) -> anyhow::Result<()> {
    let (cfg, run_id) = crate::run::stored_config(dir)?;
    let store = evaluator::store::Store::open_read_only(dir.join("results.sqlite"))?;
    let points = store.inference_points(&run_id)?;
    let Some(last) = points.last() else {
        bail!(
            "{}: no task-inference records: the run was evaluated without \
             eval.task_inference.enabled (or maskrl evaluator --task-inference)",
            dir.display()
        );
    };
    let env = envs::registry::make(&cfg.curriculum)?;
    println!(
        "{run_id}: eval point {} (global step {}), {} seen tasks inferred among themselves",
        last.eval_index,
        last.global_step,
        last.tasks.len()
    );
    println!(
        "{:<6} {:<20} {:>8} {:>9} {:>9} {:>11}",
        "task", "name", "oracle", "inferred", "accuracy", "decided at"
    );
    for (r, oracle) in &last.tasks {
        println!(
            "{:<6} {:<20} {:>8.3} {:>9.3} {:>9.2} {:>11.2}",
            r.task_k,
            env.task_name(r.task_k as usize),
            oracle,
            r.inferred_mean,
            r.accuracy,
            r.decided_at
        );
    }
    let mut csv = String::from(
        "eval_index,global_step,task,name,candidates,oracle_mean,inferred_mean,accuracy,mean_decided_at\n",
    );
    for p in &points {
        for (r, oracle) in &p.tasks {
            writeln!(
                csv,
                "{},{},{},{},{},{oracle},{},{},{}",
                p.eval_index,
                p.global_step,
                r.task_k,
                env.task_name(r.task_k as usize),
                r.candidates,
                r.inferred_mean,
                r.accuracy,
                r.decided_at
            )?;
        }
    }
    let out = out.map_or_else(|| dir.to_path_buf(), std::path::Path::to_path_buf);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("task-inference-continual.csv");
    std::fs::write(&path, csv).with_context(|| format!("writing {}", path.display()))?;
    println!("{}", path.display());
    use_bundled_font()?;
    let title = format!("{run_id}: the seen tasks at every eval point, told and inferred");
    write_both(
        &out,
        "task-inference-continual",
        (1000, 460),
        |root| draw_curves(root, &title, &points),
        |root| draw_curves(root, &title, &points),
    )
}

/// One curve's value at an eval point.
type PointValue = fn(&InferencePoint) -> f64;

/// Mean return over the seen tasks (oracle and inferred) and mean accuracy, per eval point.
fn draw_curves<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    points: &[InferencePoint],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (top, body) = root.split_vertically(40);
    top.draw(&Text::new(title.to_owned(), (16, 10), (FAMILY, 18)))?;
    let x_max = points
        .last()
        .map_or(1.0, |p| (p.global_step as f64).max(1.0));
    let y_hi = points
        .iter()
        .flat_map(|p| [p.oracle_mean(), p.inferred_mean(), p.accuracy()])
        .fold(1.0f64, f64::max)
        * 1.05;
    let mut chart = ChartBuilder::on(&body)
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(0.0..x_max, 0.0..y_hi)?;
    chart
        .configure_mesh()
        .x_label_formatter(&|x| format!("{:.0}k", x / 1000.0))
        .x_desc("global step")
        .y_desc("mean over the seen tasks")
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .draw()?;
    let series: [(&str, RGBColor, PointValue); 3] = [
        (
            "oracle return (task given)",
            RGBColor(31, 119, 180),
            InferencePoint::oracle_mean,
        ),
        (
            "return, task inferred",
            RGBColor(255, 127, 14),
            InferencePoint::inferred_mean,
        ),
        (
            "inference accuracy",
            RGBColor(44, 160, 44),
            InferencePoint::accuracy,
        ),
    ];
    for (label, colour, value) in series {
        chart
            .draw_series(LineSeries::new(
                points.iter().map(|p| (p.global_step as f64, value(p))),
                colour.stroke_width(2),
            ))?
            .label(label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font((FAMILY, 12))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}
