//! Every table written, closed, reopened (read-only and writable) and read back unchanged.

mod support;

use evaluator::store::{
    BoundaryKind, EvalRecord, Inserted, RunStatus, Store, TaskBoundary, TrainPoint,
};
use support::{eval_point, records, run_info, train_point};

const N_TASKS: u32 = 4;
const N_EPISODES: usize = 10;

fn boundaries(run_id: &str) -> Vec<TaskBoundary> {
    let b = |task_k, kind, global_step| TaskBoundary {
        run_id: run_id.to_string(),
        task_k,
        cycle: 0,
        kind,
        global_step,
    };
    vec![
        b(0, BoundaryKind::Start, 0),
        b(0, BoundaryKind::End, 2048),
        b(1, BoundaryKind::Start, 2048),
        b(1, BoundaryKind::End, 4096),
    ]
}

#[test]
fn every_table_round_trips_through_a_reopen() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("results.sqlite");
    let train: Vec<TrainPoint> = (1..=6).map(|i| train_point("a", 500 * i, 0)).collect();
    {
        let mut store = Store::open(&path).unwrap();
        assert_eq!(store.create_run(&run_info("a")).unwrap(), Inserted::New);
        assert_eq!(store.create_run(&run_info("b")).unwrap(), Inserted::New);
        for e in 0..5 {
            let mut recs = records(e, N_TASKS, N_EPISODES);
            recs.reverse(); // the store sorts records by task
            let inserted = store
                .insert_eval_point(&eval_point("a", e, N_TASKS), &recs)
                .unwrap();
            assert_eq!(inserted, Inserted::New);
        }
        assert_eq!(store.insert_train_points(&train).unwrap(), train.len());
        // Inserted out of step order: reads order them.
        for b in boundaries("a").iter().rev() {
            assert_eq!(store.insert_task_boundary(b).unwrap(), Inserted::New);
        }
        store.finish_run("a", RunStatus::Completed).unwrap();
    }

    for store in [
        Store::open_read_only(&path).unwrap(),
        Store::open(&path).unwrap(),
    ] {
        let runs = store.runs().unwrap();
        let ids: Vec<&str> = runs.iter().map(|r| r.info.run_id.as_str()).collect();
        assert_eq!(ids, ["a", "b"]);
        assert_eq!(runs[0].info, run_info("a"));
        assert_eq!(runs[0].status, RunStatus::Completed);
        assert!(
            runs[0]
                .finished_at
                .as_deref()
                .is_some_and(|t| t.ends_with('Z'))
        );
        assert_eq!(store.run("b").unwrap().status, RunStatus::Running);
        assert_eq!(store.run("b").unwrap().finished_at, None);

        let points = store.eval_points("a").unwrap();
        assert_eq!(points.len(), 5);
        for (e, (point, recs)) in points.iter().enumerate() {
            let e = e as u64;
            assert_eq!(*point, eval_point("a", e, N_TASKS));
            // Bit-exact: PartialEq on f64 plus full-mantissa values.
            assert_eq!(*recs, records(e, N_TASKS, N_EPISODES));
        }
        assert!(store.eval_points("b").unwrap().is_empty());

        let matrix = store.eval_matrix("a").unwrap();
        assert_eq!(matrix.eval_indices, [0, 1, 2, 3, 4]);
        assert_eq!(matrix.global_steps, [512, 1024, 1536, 2048, 2560]);
        assert_eq!(matrix.n_tasks(), N_TASKS as usize);
        for (e, row) in matrix.means.iter().enumerate() {
            let expected: Vec<f64> = records(e as u64, N_TASKS, N_EPISODES)
                .iter()
                .map(|r| r.mean)
                .collect();
            assert_eq!(*row, expected);
        }

        assert_eq!(store.train_points("a").unwrap(), train);
        assert_eq!(store.task_boundaries("a").unwrap(), boundaries("a"));
        assert!(store.task_boundaries("b").unwrap().is_empty());
    }
}

#[test]
fn record_mean_is_the_mean_of_its_episodes() {
    let record = EvalRecord::new(0, 0, vec![1.0, 2.0, 6.0]);
    assert_eq!(record.mean, 3.0);
}

#[test]
fn finish_run_back_to_running_clears_finished_at() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::open(dir.path().join("s.sqlite")).unwrap();
    store.create_run(&run_info("a")).unwrap();
    store.finish_run("a", RunStatus::Failed).unwrap();
    assert_eq!(store.run("a").unwrap().status, RunStatus::Failed);
    store.finish_run("a", RunStatus::Running).unwrap();
    let run = store.run("a").unwrap();
    assert_eq!((run.status, run.finished_at), (RunStatus::Running, None));
}

#[test]
fn json_serialisation_names_fields_for_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::open(dir.path().join("s.sqlite")).unwrap();
    store.create_run(&run_info("a")).unwrap();
    let json = serde_json::to_value(store.run("a").unwrap()).unwrap();
    assert_eq!(json["run_id"], "a");
    assert_eq!(json["status"], "running");
    assert_eq!(json["seed"], 7);
}

#[test]
fn csv_dump_has_every_table_with_all_rows() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::open(dir.path().join("s.sqlite")).unwrap();
    store.create_run(&run_info("a")).unwrap();
    for e in 0..3 {
        store
            .insert_eval_point(&eval_point("a", e, N_TASKS), &records(e, N_TASKS, 2))
            .unwrap();
    }
    let inferred = evaluator::store::InferenceRecord {
        task_k: 1,
        candidates: 2,
        inferred_mean: 0.75,
        accuracy: 0.5,
        decided_at: 2.0,
    };
    store
        .insert_eval_point_inferred(
            &eval_point("a", 3, N_TASKS),
            &records(3, N_TASKS, 2),
            &[inferred],
        )
        .unwrap();
    store
        .insert_train_points(&[train_point("a", 100, 0), train_point("a", 200, 0)])
        .unwrap();
    store.insert_task_boundary(&boundaries("a")[0]).unwrap();

    let out = dir.path().join("csv");
    let files = store.dump_csv(&out).unwrap();
    let names: Vec<String> = files
        .iter()
        .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "schema_version.csv",
            "runs.csv",
            "eval_points.csv",
            "eval_records.csv",
            "eval_episodes.csv",
            "train_points.csv",
            "task_boundaries.csv",
            "phase_times.csv",
            "inference_records.csv"
        ]
    );
    let read = |name: &str| std::fs::read_to_string(out.join(name)).unwrap();
    let n_lines = |name: &str| read(name).lines().count();
    assert_eq!(read("schema_version.csv"), "version\n3\n");
    assert_eq!(n_lines("eval_points.csv"), 1 + 4);
    assert_eq!(n_lines("eval_records.csv"), 1 + 4 * N_TASKS as usize);
    assert_eq!(n_lines("eval_episodes.csv"), 1 + 4 * N_TASKS as usize * 2);
    assert_eq!(
        read("inference_records.csv"),
        "run_id,eval_index,task_k,candidates,inferred_mean,accuracy,decided_at\n\
         a,3,1,2,0.75,0.5,2\n"
    );
    assert_eq!(n_lines("train_points.csv"), 1 + 2);
    assert_eq!(n_lines("task_boundaries.csv"), 1 + 1);

    let episodes = read("eval_episodes.csv");
    let mut lines = episodes.lines();
    assert_eq!(
        lines.next(),
        Some("run_id,eval_index,task_k,episode_idx,episode_return")
    );
    let first: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(first[..4], ["a", "0", "0", "0"]);
    // Shortest round-trip form: parsing gives back the exact value.
    assert_eq!(
        first[4].parse::<f64>().unwrap(),
        support::episode_value(0, 0, 0)
    );

    // The multi-line, comma- and quote-holding config is one RFC 4180 field.
    let quoted = format!("\"{}\"", run_info("a").config_toml.replace('"', "\"\""));
    assert!(read("runs.csv").contains(&quoted), "{}", read("runs.csv"));
}
