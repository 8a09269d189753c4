//! `maskrl infer`: a trained CT8 run evaluated with its tasks hidden. CT-graph tasks differ
//! only in where the reward is, so the masks cannot be told apart from observations: entropy
//! scoring alone picks one mask for every task, and only dropping the masks whose episodes
//! failed finds each task's own.

mod common;

use std::collections::BTreeMap;

/// task → [(chosen, value)] from task-inference-episodes.csv.
fn episodes(path: &std::path::Path) -> BTreeMap<usize, Vec<(usize, f64)>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut out: BTreeMap<usize, Vec<(usize, f64)>> = BTreeMap::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        out.entry(f[0].parse().unwrap())
            .or_default()
            .push((f[2].parse().unwrap(), f[3].parse().unwrap()));
    }
    out
}

#[test]
fn infer_hides_the_task_and_elimination_recovers_the_oracle_return() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().to_str().unwrap();
    let run = common::maskrl(&["run", "ct8", "--scale", "0.05", "--out", dir]);
    assert!(run.status.success(), "{}", common::text(&run));
    let run_dir = out.path().join("ct8-mask-lc-s86");
    let run_dir = run_dir.to_str().unwrap();

    let plain = common::maskrl(&["infer", run_dir, "--episodes", "3"]);
    let text = common::text(&plain);
    assert!(plain.status.success(), "{text}");
    assert!(text.contains("8 learned tasks"), "{text}");
    let by_task = episodes(
        &out.path()
            .join("ct8-mask-lc-s86/task-inference-episodes.csv"),
    );
    assert_eq!(by_task.len(), 8);
    let chosen: std::collections::BTreeSet<usize> = by_task
        .values()
        .flat_map(|eps| eps.iter().map(|&(c, _)| c))
        .collect();
    assert_eq!(
        chosen.len(),
        1,
        "identical observations: one mask for all: {chosen:?}"
    );
    for name in [
        "task-inference.csv",
        "task-inference.svg",
        "task-inference.png",
    ] {
        assert!(
            out.path().join("ct8-mask-lc-s86").join(name).is_file(),
            "{name}"
        );
    }

    let retry = common::maskrl(&[
        "infer",
        run_dir,
        "--episodes",
        "8",
        "--eliminate-below",
        "0.5",
    ]);
    assert!(retry.status.success(), "{}", common::text(&retry));
    let by_task = episodes(
        &out.path()
            .join("ct8-mask-lc-s86/task-inference-episodes.csv"),
    );
    // Task 0 is solved (its own mask returns 1): at most 7 failures drop the other masks,
    // after which the chosen mask succeeds every time.
    let task0 = &by_task[&0];
    let first_success = task0.iter().position(|&(_, v)| v >= 0.5);
    let first_success = first_success.unwrap_or_else(|| panic!("never recovered: {task0:?}"));
    assert!(
        task0[first_success..].iter().all(|&(_, v)| v >= 0.5),
        "{task0:?}"
    );
    assert!(
        task0[..first_success].iter().all(|&(_, v)| v < 0.5),
        "{task0:?}"
    );

    let bad = common::maskrl(&["infer", run_dir, "--scoring-steps", "0"]);
    assert!(!bad.status.success());
    assert!(common::text(&bad).contains("--scoring-steps 0"));
}

/// The evaluator's task-inference mode: every eval point also infers each task seen so far
/// among the seen ones, into the store beside the oracle's records, and the oracle's
/// episodes are those of a run without it.
#[test]
fn the_evaluator_infers_the_seen_tasks_at_every_point_and_leaves_the_oracle_alone() {
    let out = tempfile::tempdir().unwrap();
    let (with, without) = (out.path().join("with"), out.path().join("without"));
    for (dir, extra) in [
        (&with, &["--set", "eval.task_inference.enabled=true"][..]),
        (&without, &[][..]),
    ] {
        let mut args = vec!["run", "ct8", "--scale", "0.05", "--out"];
        args.push(dir.to_str().unwrap());
        args.extend(extra);
        let run = common::maskrl(&args);
        assert!(run.status.success(), "{}", common::text(&run));
    }
    let read = |dir: &std::path::Path| {
        let store =
            evaluator::store::Store::open_read_only(dir.join("ct8-mask-lc-s86/results.sqlite"))
                .unwrap();
        (
            store.eval_matrix("ct8-mask-lc-s86").unwrap(),
            store.inference_records("ct8-mask-lc-s86").unwrap(),
        )
    };
    let (oracle, inferred) = read(&with);
    let (plain, none) = read(&without);
    assert_eq!(oracle, plain, "the oracle's episodes are unchanged");
    assert!(none.is_empty());
    // CT8 trains its tasks in order, one eval point each at this scale: point e has seen
    // tasks 0..=e and infers each of them among those.
    let n_points = oracle.eval_indices.len();
    assert_eq!(n_points, 8);
    assert_eq!(inferred.len(), n_points * (n_points + 1) / 2);
    for (e, r) in &inferred {
        assert!(r.task_k as u64 <= *e, "{e}: {r:?}");
        assert_eq!(u64::from(r.candidates), e + 1, "{e}: {r:?}");
        assert!((0.0..=1.0).contains(&r.accuracy));
    }
    // At the first point the only candidate is task 0 itself: the oracle, exactly.
    let (_, first) = &inferred[0];
    assert_eq!(first.accuracy, 1.0);
    assert_eq!(first.inferred_mean, oracle.means[0][0]);

    let shown = common::maskrl(&[
        "infer",
        with.join("ct8-mask-lc-s86").to_str().unwrap(),
        "--stored",
    ]);
    let text = common::text(&shown);
    assert!(shown.status.success(), "{text}");
    assert!(
        text.contains("8 seen tasks inferred among themselves"),
        "{text}"
    );
    let csv =
        std::fs::read_to_string(with.join("ct8-mask-lc-s86/task-inference-continual.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + inferred.len());
    let refused = common::maskrl(&[
        "infer",
        without.join("ct8-mask-lc-s86").to_str().unwrap(),
        "--stored",
    ]);
    assert!(!refused.status.success());
    assert!(
        common::text(&refused).contains("no task-inference records"),
        "{}",
        common::text(&refused)
    );
}
