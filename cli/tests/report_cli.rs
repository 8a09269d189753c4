//! `maskrl report` on real (short) runs: the significance table, the per-task tables, the
//! figures (curves and mask-bank heatmaps), the TensorBoard and CSV exports, and the messages
//! bad input gets.
//!
//! Four CT8 runs are made once and shared: mask-lc seeds 1 and 2, ppo seed 1 (a method with
//! one seed: no variance, no test) and a ppo single-task reference of task 3 (so forward
//! transfer exists for task 3; the task 1 reference of this seed reaches AUC 1, where FT is
//! undefined). Evaluating every 2 iterations gives each 4-iteration task two
//! eval points inside its window.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use common::{maskrl, text};
use evaluator::store::Store;

struct Runs {
    /// Keeps the folders alive for the whole test binary.
    _dir: tempfile::TempDir,
    /// mask-lc s1, mask-lc s2, ppo s1, ppo s1 single task 3.
    folders: Vec<PathBuf>,
}

fn runs() -> &'static Runs {
    static RUNS: OnceLock<Runs> = OnceLock::new();
    RUNS.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("short.toml");
        std::fs::write(
            &config,
            "curriculum = 'ct8'\nmethod = 'mask-lc'\nscale = 0.02\n[eval]\ninterval_iterations = 2\n",
        )
        .unwrap();
        let cases: [&[&str]; 4] = [
            &["--seed", "1"],
            &["--seed", "2"],
            &["--seed", "1", "--method", "ppo"],
            &["--seed", "1", "--method", "ppo", "--single-task", "3"],
        ];
        // All four at once; each is waited for below.
        let children: Vec<_> = cases
            .iter()
            .map(|extra| {
                Command::new(env!("CARGO_BIN_EXE_maskrl"))
                    .arg("run")
                    .arg(&config)
                    .arg("--out")
                    .arg(dir.path())
                    .args(*extra)
                    .env("RUST_LOG", "warn")
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        for child in children {
            let out = child.wait_with_output().unwrap();
            assert!(out.status.success(), "{}", text(&out));
        }
        let folders = [
            "ct8-mask-lc-s1",
            "ct8-mask-lc-s2",
            "ct8-ppo-s1",
            "ct8-ppo-s1-single3",
        ]
        .iter()
        .map(|f| dir.path().join(f))
        .collect();
        Runs { _dir: dir, folders }
    })
}

fn report(args: &[&str], folders: &[&Path]) -> std::process::Output {
    let mut all: Vec<&str> = vec!["report"];
    all.extend(args);
    all.extend(folders.iter().map(|f| f.to_str().unwrap()));
    maskrl(&all)
}

fn all_folders() -> Vec<&'static Path> {
    runs().folders.iter().map(PathBuf::as_path).collect()
}

fn stdout(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn significance_compares_every_method_with_the_baseline() {
    let out = report(&["significance", "--baseline", "mask-lc"], &all_folders());
    assert!(out.status.success(), "{}", text(&out));
    let s = stdout(&out);
    assert!(
        s.starts_with(
            "CT8: 16 eval points per run; ppo (1 seed: 1); mask-lc (2 seeds: 1, 2); 1 \
             single-task reference run(s)\n"
        ),
        "{s}"
    );
    assert!(s.contains("μ1 = mask-lc"), "{s}");
    // ppo has one seed: no TPOT test; FT pools 2 mask-lc values (task 3) against 1.
    let rows: Vec<&str> = s.lines().filter(|l| l.starts_with("ppo ")).collect();
    assert_eq!(rows.len(), 2, "a TPOT and a forward-transfer row:\n{s}");
    for row in rows {
        assert!(row.contains("2 vs 1") && row.contains("n/a"), "{row}");
    }
    assert!(s.contains("n/a: a side has fewer than 2 samples"), "{s}");
    assert!(!s.contains("NaN"), "{s}");

    let csv = report(&["significance", "--csv"], &all_folders());
    assert!(csv.status.success(), "{}", text(&csv));
    let csv = stdout(&csv);
    let lines: Vec<&str> = csv.lines().collect();
    assert!(
        lines[0].starts_with("curriculum,metric,baseline,method,"),
        "{csv}"
    );
    assert_eq!(lines.len(), 3, "tpot and forward_transfer for ppo:\n{csv}");
    assert!(lines[1].starts_with("CT8,tpot,mask-lc,ppo,2,1,"), "{csv}");

    let md = report(&["significance", "--markdown"], &all_folders());
    assert!(
        stdout(&md).contains("| method | CT8 n | CT8 p | CT8 BCI |"),
        "{}",
        text(&md)
    );
}

#[test]
fn tables_average_the_seeds_of_each_method() {
    let out = report(&["tables"], &all_folders());
    assert!(out.status.success(), "{}", text(&out));
    let s = stdout(&out);
    for title in [
        "Total evaluation performance (TPOT, SPEC §8.3), mean ± std over seeds",
        "Final performance",
        "Training steps to reach 75% of optimal",
        "Forward transfer per task (SPEC §8.4), mean over seeds",
    ] {
        assert!(s.contains(title), "no `{title}`:\n{s}");
    }
    assert!(s.contains("tasks: 1 = d3t0, 2 = d3t1,"), "{s}");
    assert!(!s.contains("NaN"), "{s}");
    // The FT rows have a value for column 4 (curriculum position 3) only.
    let ft = s.split("Forward transfer per task").nth(1).unwrap();
    let ppo = ft.lines().find(|l| l.starts_with("ppo")).unwrap();
    let cells: Vec<&str> = ppo.split_whitespace().collect();
    assert_eq!(cells.len(), 10, "{ppo}");
    assert!(cells[4].parse::<f64>().is_ok(), "{ppo}");
    let others = [1, 2, 3, 5, 6, 7, 8];
    assert!(others.iter().all(|&i| cells[i] == "-"), "{ppo}");
    assert_eq!(
        cells[9], cells[4],
        "Avg over the one task with a value: {ppo}"
    );
}

#[test]
fn plots_write_svg_and_png_figures() {
    let out_dir = tempfile::tempdir().unwrap();
    let fig_dir = out_dir.path().join("figs");
    let out = report(
        &["plots", "--out", fig_dir.to_str().unwrap()],
        &all_folders(),
    );
    assert!(out.status.success(), "{}", text(&out));
    for name in ["ct8-eval", "ct8-training"] {
        let svg = std::fs::read_to_string(fig_dir.join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{name}.svg: {}", &svg[..40]);
        assert!(
            svg.contains("mask-lc") && svg.contains("ppo"),
            "{name}.svg has a legend"
        );
        let png = std::fs::read(fig_dir.join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}.png");
        assert!(
            stdout(&out).contains(&format!("{name}.png")),
            "{}",
            text(&out)
        );
    }
    let eval = std::fs::read_to_string(fig_dir.join("ct8-eval.svg")).unwrap();
    assert!(eval.contains("task 8 (d3t7)"), "one panel per task");

    // Each mask-lc seed's bank gives a β and a mask-distance figure; ppo has no bank.
    for seed in [1, 2] {
        for kind in ["beta", "mask-distance"] {
            let name = format!("ct8-mask-lc-s{seed}-{kind}");
            let svg = std::fs::read_to_string(fig_dir.join(format!("{name}.svg"))).unwrap();
            for layer in ["l1 (200×152)", "actor (3×200)", "critic (1×200)"] {
                assert!(svg.contains(layer), "{name}.svg has a `{layer}` panel");
            }
            let png = std::fs::read(fig_dir.join(format!("{name}.png"))).unwrap();
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}.png");
        }
    }
    let beta = std::fs::read_to_string(fig_dir.join("ct8-mask-lc-s1-beta.svg")).unwrap();
    assert!(
        beta.contains("CT8 mask-lc seed 1: combination weights"),
        "{}",
        &beta[..400]
    );
    assert!(!fig_dir.join("ct8-ppo-s1-mask-distance.svg").exists());
    assert!(
        text(&out).contains("ct8-ppo-s1: no mask bank (ppo), so no beta or mask-distance figure"),
        "{}",
        text(&out)
    );
}

#[test]
fn tensorboard_export_reads_back_as_the_store_holds_it() {
    let out_dir = tempfile::tempdir().unwrap();
    let tb = out_dir.path().join("tb");
    let runs = all_folders();
    let out = report(
        &["tensorboard", "--out", tb.to_str().unwrap()],
        &[runs[0], runs[2]],
    );
    assert!(out.status.success(), "{}", text(&out));
    for (folder, id) in [(runs[0], "ct8-mask-lc-s1"), (runs[2], "ct8-ppo-s1")] {
        let files: Vec<PathBuf> = std::fs::read_dir(tb.join(id))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(files.len(), 1, "{files:?}");
        let name = files[0].file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        assert!(stdout(&out).contains(name), "{}", text(&out));

        // Every record's CRCs are checked by the reader.
        let events = stats::tensorboard::read_events(&std::fs::read(&files[0]).unwrap()).unwrap();
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        let mut by_tag: std::collections::BTreeMap<&str, Vec<(i64, f64, f32)>> = Default::default();
        for e in &events[1..] {
            assert_eq!(e.scalars.len(), 1, "{e:?}");
            let (tag, v) = &e.scalars[0];
            by_tag
                .entry(tag)
                .or_default()
                .push((e.step, e.wall_time, *v));
        }
        let store = Store::open_read_only(folder.join("results.sqlite")).unwrap();
        let matrix = store.eval_matrix(id).unwrap();
        let start = events[0].wall_time;
        for (k, task) in ["d3t0", "d3t3", "d3t7"].iter().enumerate() {
            let k = [0, 3, 7][k];
            let got = &by_tag[format!("eval/{task}").as_str()];
            assert_eq!(got.len(), matrix.means.len(), "eval/{task}");
            for ((step, wall, v), (&want_step, row)) in got
                .iter()
                .zip(matrix.global_steps.iter().zip(&matrix.means))
            {
                assert_eq!((*step as u64, *v), (want_step, row[k] as f32));
                assert!(*wall >= start, "{wall} < {start}");
            }
        }
        let train = store.train_points(id).unwrap();
        let fps = &by_tag["train/fps"];
        assert_eq!(fps.len(), train.len());
        assert!(fps.iter().all(|&(_, _, v)| v > 0.0));
        let returns = &by_tag["train/episode_return"];
        let with_return = train
            .iter()
            .filter(|p| p.episode_return_mean.is_some())
            .count();
        assert_eq!(returns.len(), with_return);
        for tag in ["losses/policy", "losses/value", "losses/approx_kl"] {
            assert!(by_tag.contains_key(tag), "no {tag}: {:?}", by_tag.keys());
        }
        // Interpolated training wall times never run backwards.
        assert!(fps.windows(2).all(|w| w[0].1 <= w[1].1));
    }
}

#[test]
fn csv_dumps_every_table_of_each_run() {
    let out_dir = tempfile::tempdir().unwrap();
    let runs = all_folders();
    let out = report(
        &["csv", "--out", out_dir.path().to_str().unwrap()],
        &[runs[0], runs[3]],
    );
    assert!(out.status.success(), "{}", text(&out));
    for id in ["ct8-mask-lc-s1", "ct8-ppo-s1-single3"] {
        let eval = std::fs::read_to_string(out_dir.path().join(id).join("eval_points.csv"))
            .unwrap_or_else(|e| panic!("{id}: {e}\n{}", text(&out)));
        assert!(eval.lines().count() > 1, "{eval}");
    }
}

#[test]
fn bad_input_gets_a_message_and_no_table_of_nan() {
    let runs = all_folders();
    let scratch = tempfile::tempdir().unwrap();

    // An empty store: left out, named, and the exit status says so; the rest is reported.
    let empty = scratch.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    drop(Store::open(empty.join("results.sqlite")).unwrap());
    let out = report(&["tables"], &[&empty, runs[0]]);
    assert!(!out.status.success());
    let t = text(&out);
    assert!(
        t.contains("left out") && t.contains("the store holds no run"),
        "{t}"
    );
    assert!(stdout(&out).contains("mask-lc (1 seed: 1)"), "{t}");

    let nothing = scratch.path().join("nothing");
    std::fs::create_dir(&nothing).unwrap();
    let cases: Vec<(Vec<&Path>, &[&str], &str)> = vec![
        (
            vec![empty.as_path()],
            &["tables"],
            "none of the 1 run folder(s)",
        ),
        (vec![nothing.as_path()], &["tables"], "no results.sqlite"),
        // A folder of run folders stands for them: here the one empty store.
        (
            vec![scratch.path()],
            &["tables"],
            "none of the 1 run folder(s)",
        ),
        (
            vec![runs[0], runs[0]],
            &["significance"],
            "are both CT8 mask-lc seed 1",
        ),
        (
            runs.clone(),
            &["significance", "--baseline", "mask-blc"],
            "--baseline mask-blc: no run of that method among the folders given (methods: ppo, \
             mask-lc)",
        ),
        (
            vec![runs[3]],
            &["tables"],
            "only single-task reference runs were given",
        ),
    ];
    for (folders, args, needle) in cases {
        let out = report(args, &folders);
        assert!(!out.status.success(), "{args:?} {folders:?} succeeded");
        assert!(text(&out).contains(needle), "{args:?}: {}", text(&out));
        assert!(!text(&out).contains("NaN"), "{}", text(&out));
    }
}

#[test]
fn forward_transfer_can_come_from_the_training_curve() {
    let folders = all_folders();
    let args: Vec<&str> = std::iter::once("metrics")
        .chain(["--json", "--ft-curve", "train"])
        .chain(folders.iter().map(|f| f.to_str().unwrap()))
        .collect();
    let out = maskrl(&args);
    assert!(out.status.success(), "{}", text(&out));
    // The mean training return of task 3's points inside its window, by hand from the store.
    let train_auc = |folder: &Path, run: &str| {
        let store = Store::open_read_only(folder.join("results.sqlite")).unwrap();
        let bounds = store.task_boundaries(run).unwrap();
        let start = bounds.iter().find(|b| b.task_k == 3).unwrap().global_step;
        let values: Vec<f64> = store
            .train_points(run)
            .unwrap()
            .into_iter()
            .filter(|p| p.task_k == 3 && p.global_step > start)
            .filter_map(|p| p.episode_return_mean)
            .collect();
        values.iter().sum::<f64>() / values.len() as f64
    };
    let reference = train_auc(folders[3], "ct8-ppo-s1-single3");
    let lifelong = train_auc(folders[0], "ct8-mask-lc-s1");
    let want = (lifelong - reference) / (1.0 - reference);
    let run: serde_json::Value = stdout(&out)
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|v| v["run"] == "ct8-mask-lc-s1")
        .unwrap();
    let got = run["tasks"][3]["forward_transfer"].as_f64().unwrap();
    assert!(
        (got - want).abs() < 1e-9,
        "FT from the training curve {got}, by hand {want}"
    );
}
