//! deploy/slurm/maskrl.sbatch on a real Slurm cluster of one node (deploy/slurm/
//! one-node-cluster.sh: Debian's slurmctld and slurmd with munge): a short CT8 run submitted
//! with `sbatch`, cancelled with `scancel` mid-run and submitted again, then requeued with
//! `scontrol requeue` mid-run; the run resumes each time and ends with every eval point
//! stored once and a trained task solved.
//!
//! Needs root and the Slurm packages (`one-node-cluster.sh install`, which `.ci/run` does);
//! skipped with a message otherwise.

mod common;

use std::path::PathBuf;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use evaluator::store::{RunStatus, Store};

const RUN: &str = "ct8-mask-ri-s86";

/// Two CT8 tasks of 409,600 frames, checkpointed every 40,960: ~20 s of learning at this
/// machine's ~30k frames/s, long enough to interrupt twice.
const CONFIG: &str = "curriculum = 'ct8'\nmethod = 'mask-ri'\nalgorithm = 'impala'\n\
     steps_per_task = 409600\ntrain_tasks = [0, 1]\n\
     [impala]\nn_actors = 2\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 20480\n\
     checkpoint_interval_steps = 40960\n";

fn cluster_script(args: &[&str]) -> Output {
    Command::new(common::repo().join("deploy/slurm/one-node-cluster.sh"))
        .args(args)
        .output()
        .unwrap()
}

/// The cluster of one test, stopped (with its jobs) when dropped.
struct Cluster {
    dir: PathBuf,
}

impl Cluster {
    fn conf(&self) -> PathBuf {
        self.dir.join("slurm.conf")
    }

    fn command(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", self.conf());
        c
    }

    fn ok(&self, program: &str, args: &[&str]) -> String {
        let out = self.command(program).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{program} {args:?}: {}",
            common::text(&out)
        );
        String::from_utf8_lossy(&out.stdout).trim().to_owned()
    }

    /// The job's state (`RUNNING`, `PENDING`, `COMPLETED`, `CANCELLED`…); finished jobs stay
    /// known for the config's MinJobAge.
    fn state(&self, job: &str) -> String {
        let shown = self.ok("scontrol", &["show", "job", job, "-o"]);
        shown
            .split_whitespace()
            .find_map(|f| f.strip_prefix("JobState="))
            .unwrap_or("")
            .to_owned()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.command("scancel").args(["--user", "root"]).status();
        std::thread::sleep(Duration::from_secs(1));
        let _ = cluster_script(&["down", self.dir.to_str().unwrap()]);
    }
}

fn wait_until(
    what: &str,
    limit: Duration,
    log: &dyn Fn() -> String,
    mut done: impl FnMut() -> bool,
) {
    let deadline = Instant::now() + limit;
    while !done() {
        assert!(
            Instant::now() < deadline,
            "{what} never happened:\n{}",
            log()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn an_sbatch_run_resumes_after_scancel_and_resubmit_and_after_requeue() {
    let check = cluster_script(&["check"]);
    if !check.status.success() {
        eprintln!("SKIP: {}", common::text(&check).trim());
        return;
    }
    if Command::new("openssl").arg("version").output().is_err() {
        eprintln!("SKIP: no openssl for deploy/tls/make-certs.sh");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let o = |f: &str| out.path().join(f);
    let up = cluster_script(&["up", o("cluster").to_str().unwrap(), "8"]);
    assert!(up.status.success(), "{}", common::text(&up));
    let cluster = Cluster { dir: o("cluster") };
    std::fs::write(o("ct8.toml"), CONFIG).unwrap();
    let run_dir = o("runs").join(RUN);
    let store = run_dir.join("results.sqlite");
    let submit = || {
        let mut c = cluster.command("sbatch");
        c.args([
            "--parsable",
            "--nodes=1",
            &format!("--output={}/job-%j.out", out.path().display()),
        ])
        .arg(common::repo().join("deploy/slurm/maskrl.sbatch"))
        .args(["--actors-per-node", "2", "--learner-cpus", "1"])
        .env("MASKRL_CONFIG", o("ct8.toml"))
        .env("MASKRL_OUT", o("runs"))
        .env("MASKRL_RUN_DIR", &run_dir)
        .env("MASKRL_BIN", env!("CARGO_BIN_EXE_maskrl"))
        .env("MASKRL_HOME", common::repo())
        .env("RUST_LOG", "info");
        let done = c.output().unwrap();
        assert!(done.status.success(), "sbatch: {}", common::text(&done));
        String::from_utf8_lossy(&done.stdout)
            .trim()
            .split(';')
            .next()
            .unwrap()
            .to_owned()
    };
    let job_log =
        |job: &str| std::fs::read_to_string(o(&format!("job-{job}.out"))).unwrap_or_default();

    // First submission: cancelled once eval points and a checkpoint are in.
    let first = submit();
    let log1 = || job_log(&first);
    wait_until(
        "8 eval points in the first job",
        Duration::from_secs(300),
        &log1,
        || {
            common::eval_indices(&store, RUN).len() >= 8
                && run_dir.join("checkpoint/run_state.json").exists()
        },
    );
    cluster.ok("scancel", &[&first]);
    wait_until(
        "the cancelled job to leave",
        Duration::from_secs(60),
        &log1,
        || cluster.state(&first) == "CANCELLED",
    );
    let before = common::eval_indices(&store, RUN).len();
    assert!(log1().contains("starting"), "{}", log1());
    assert!(
        !log1().contains("done rc="),
        "the run ended before the cancel:\n{}",
        log1()
    );

    // Submitted again: resumes; requeued mid-way, it resumes again and finishes.
    let second = submit();
    let log2 = || job_log(&second);
    wait_until(
        "the resubmitted job to store 6 more points",
        Duration::from_secs(300),
        &log2,
        || common::eval_indices(&store, RUN).len() >= before + 6,
    );
    cluster.ok("scontrol", &["requeue", &second]);
    // A requeued job waits out a begin time (minutes) before it runs again; brought forward
    // to 20 s, not to now: a node that just killed the job refuses it for a moment.
    let mut restarted = false;
    let mut seen: Vec<String> = Vec::new();
    wait_until(
        "the requeued job to finish",
        Duration::from_secs(600),
        &log2,
        || {
            // Only once it is pending again: an earlier update is undone by the requeue.
            let state = cluster.state(&second);
            if seen.last() != Some(&state) {
                seen.push(state.clone());
            }
            if !restarted && state == "PENDING" {
                restarted = cluster
                    .command("scontrol")
                    .args(["update", &format!("JobId={second}"), "StartTime=now+20"])
                    .status()
                    .is_ok_and(|s| s.success());
            }
            restarted && matches!(state.as_str(), "COMPLETED" | "FAILED" | "CANCELLED")
        },
    );
    let log = format!(
        "{}\nstates after the requeue: {seen:?}\n{}\n{}",
        log2(),
        cluster.ok("scontrol", &["show", "job", &second]),
        std::fs::read_to_string(o("cluster/log/slurmd.log")).unwrap_or_default()
    );
    assert!(log.contains("start 0] resuming"), "{log}");
    assert!(log.contains("start 1] resuming"), "{log}");
    assert!(log.contains("start 1] done rc=0"), "{log}");
    assert!(!log.contains("panicked"), "{log}");

    let store = Store::open_read_only(&store).unwrap();
    assert_eq!(store.run(RUN).unwrap().status, RunStatus::Completed);
    let matrix = store.eval_matrix(RUN).unwrap();
    let n = matrix.eval_indices.len();
    assert!(n >= 40, "{n} eval points\n{log}");
    assert_eq!(
        matrix.eval_indices,
        (0..n as u64).collect::<Vec<_>>(),
        "every eval point exactly once"
    );
    let last = matrix.means.last().unwrap();
    assert!(
        last[..2].iter().any(|&m| m >= 1.0),
        "neither trained task solved at the end: {last:?}\n{log}"
    );
}
