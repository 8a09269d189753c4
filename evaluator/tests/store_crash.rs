//! A writer SIGKILLed mid-run leaves a database that opens, passes SQLite's integrity check,
//! holds only complete eval points, and accepts the resumed run's writes.
//!
//! The writer is this test binary re-executed with `CHILD_ENV` set: the same test function then
//! writes eval points in a bounded loop instead of supervising. The parent polls the database
//! (with a deadline) until enough points exist, kills the child and inspects what is left.

mod support;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use evaluator::store::Store;
use support::{eval_point, records, run_info};

/// Set (to the database path) in the re-executed writer.
const CHILD_ENV: &str = "MASKRL_STORE_CRASH_CHILD";
const TEST_NAME: &str = "sigkill_mid_write_leaves_only_complete_eval_points";
const RUN_ID: &str = "crash";
const N_TASKS: u32 = 8;
const N_EPISODES: usize = 10;
/// Points the parent waits for before killing the writer.
const N_POINTS_BEFORE_KILL: usize = 25;
/// Bound on the writer's loop; it is killed long before.
const MAX_POINTS: u64 = 100_000;
/// Generous: a debug build on a loaded two-core machine.
const DEADLINE: Duration = Duration::from_secs(120);
/// Between two looks at the database while waiting for the writer.
const POLL_INTERVAL: Duration = Duration::from_millis(5);

#[test]
fn sigkill_mid_write_leaves_only_complete_eval_points() {
    if let Some(path) = std::env::var_os(CHILD_ENV) {
        write_until_killed(std::path::Path::new(&path));
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("crash.sqlite");
    Store::open(&path)
        .unwrap()
        .create_run(&run_info(RUN_ID))
        .unwrap();

    let mut writer = KillOnDrop(
        Command::new(std::env::current_exe().unwrap())
            .args(["--exact", TEST_NAME, "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, &path)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let n_seen = wait_for_points(&path, &mut writer.0);
    writer.0.kill().unwrap();
    let status = writer.0.wait().unwrap();
    assert!(
        !status.success(),
        "the writer was killed, not finished: {status}"
    );

    let conn = rusqlite::Connection::open(&path).unwrap();
    let check: String = conn
        .query_row("PRAGMA integrity_check", [], |r| r.get(0))
        .unwrap();
    assert_eq!(check, "ok");
    drop(conn);

    let reader = Store::open_read_only(&path).unwrap();
    let points = reader.eval_points(RUN_ID).unwrap();
    assert!(
        points.len() >= n_seen,
        "{} points after the kill, {n_seen} seen before",
        points.len()
    );
    assert!(
        (points.len() as u64) < MAX_POINTS,
        "the writer ran to the end: no kill happened"
    );
    for (e, (point, recs)) in points.iter().enumerate() {
        let e = e as u64;
        assert_eq!(*point, eval_point(RUN_ID, e, N_TASKS), "eval point {e}");
        assert_eq!(
            *recs,
            records(e, N_TASKS, N_EPISODES),
            "records of eval point {e}"
        );
    }
    assert_eq!(
        reader.eval_matrix(RUN_ID).unwrap().n_tasks(),
        N_TASKS as usize
    );
    drop(reader);

    // The resumed run continues writing into the same file.
    let mut store = Store::open(&path).unwrap();
    let next = points.len() as u64;
    store
        .insert_eval_point(
            &eval_point(RUN_ID, next, N_TASKS),
            &records(next, N_TASKS, N_EPISODES),
        )
        .unwrap();
    assert_eq!(store.eval_points(RUN_ID).unwrap().len(), points.len() + 1);
}

/// The child's work: eval points 0, 1, 2, ... until killed (or `MAX_POINTS`).
fn write_until_killed(path: &std::path::Path) {
    let mut store = Store::open(path).unwrap();
    for e in 0..MAX_POINTS {
        store
            .insert_eval_point(
                &eval_point(RUN_ID, e, N_TASKS),
                &records(e, N_TASKS, N_EPISODES),
            )
            .unwrap();
    }
}

/// Polls the database until it holds `N_POINTS_BEFORE_KILL` eval points; returns how many it
/// saw. Fails if the writer exits on its own or the deadline passes.
fn wait_for_points(path: &std::path::Path, writer: &mut Child) -> usize {
    let reader = Store::open_read_only(path).unwrap();
    let started = Instant::now();
    loop {
        let n_points = reader.eval_matrix(RUN_ID).unwrap().eval_indices.len();
        if n_points >= N_POINTS_BEFORE_KILL {
            return n_points;
        }
        if let Some(status) = writer.try_wait().unwrap() {
            panic!("the writer exited early ({status}) after {n_points} points");
        }
        assert!(
            started.elapsed() < DEADLINE,
            "only {n_points} points after {DEADLINE:?}"
        );
        std::thread::sleep(POLL_INTERVAL);
    }
}

/// Kills the writer if the test fails before it does, so no child outlives the test.
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        // Already dead after a normal run: both calls then just report that.
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
