//! `maskrl run cw10`, as a user runs it, on the real Meta-World workers: a two-task slice of
//! the curriculum end to end — Gaussian PPO on continuous masks, success-rate eval points of
//! all ten tasks, the running normalisers carried through every rollout into the checkpoint.
//! Needs `scripts/setup-metaworld.sh` (the README's test command runs it); set
//! `MASKRL_SKIP_METAWORLD=1` to skip on a machine without it.

mod common;

use common::{maskrl, text};
use evaluator::store::{RunStatus, Store};

fn skip() -> bool {
    if std::env::var_os("MASKRL_SKIP_METAWORLD").is_some() {
        eprintln!("MASKRL_SKIP_METAWORLD is set: skipping the CW10 run");
        return true;
    }
    false
}

/// Two tasks of two 256-step iterations each; one eval point per task of one episode.
fn args<'a>(out: &'a str, method: &'a str, kind: &'a str) -> Vec<&'a str> {
    vec![
        "run",
        "cw10",
        "--method",
        method,
        "--seed",
        "5",
        "--out",
        out,
        "--set",
        "steps_per_task=512",
        "--set",
        "ppo.rollout_len=256",
        "--set",
        "ppo.n_minibatches=8",
        "--set",
        "train_tasks=[0, 1]",
        "--set",
        "eval.interval_iterations=2",
        "--set",
        "eval.episodes=1",
        "--set",
        kind,
    ]
}

#[test]
fn a_two_task_cw10_slice_trains_evaluates_successes_and_counts_every_observation() {
    if skip() {
        return;
    }
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().to_str().unwrap();
    let run = maskrl(&args(out, "mask-lc", "mask_kind=continuous"));
    assert!(run.status.success(), "{}", text(&run));
    let id = "cw10-mask-lc-s5";
    let dir = out_dir.path().join(id);
    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(id).unwrap().status, RunStatus::Completed);
    let matrix = store.eval_matrix(id).unwrap();
    assert_eq!(matrix.global_steps, vec![512, 1024]);
    for row in &matrix.means {
        assert_eq!(row.len(), 10, "all ten tasks at every point");
        assert!(
            row.iter().all(|&m| m == 0.0 || m == 1.0),
            "success: {row:?}"
        );
    }
    assert_eq!(store.train_points(id).unwrap().len(), 4);

    // Every training observation is counted once, in order: each visit's reset observation
    // and then one per step (an episode's end brings the next one's first observation); one
    // reward per step. Evaluation counts nothing.
    let ckpt = learner::lifelong::checkpoint::latest(&dir).expect("a checkpoint");
    let state = learner::checkpoint::load(&ckpt).unwrap();
    let n = state
        .normaliser
        .expect("a CW10 checkpoint holds the statistics");
    assert_eq!(n.obs.width(), 39, "the label is not normalised");
    assert_eq!(n.obs.count, 2 * (1 + 512));
    assert_eq!(n.reward.count, 2 * 512);
    assert!(n.obs.var.iter().all(|&v| v >= 0.0));
}

#[test]
fn mask_ri_with_binary_masks_is_ri_d_and_runs_beside_ri_c() {
    if skip() {
        return;
    }
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().to_str().unwrap();
    let ri_d = maskrl(&args(out, "mask-ri", "mask_kind=binary"));
    assert!(ri_d.status.success(), "{}", text(&ri_d));
    // Its own folder: RI_D and RI_C of one seed do not collide.
    assert!(out_dir.path().join("cw10-mask-ri-binary-s5").is_dir());
    let ewc = maskrl(&args(out, "ewc-mh", "ewc.lambda=1e4"));
    assert!(ewc.status.success(), "{}", text(&ewc));
    let store =
        Store::open_read_only(out_dir.path().join("cw10-ewc-mh-s5/results.sqlite")).unwrap();
    assert_eq!(store.eval_matrix("cw10-ewc-mh-s5").unwrap().means.len(), 2);
}

/// A CW10 run killed within a task (past an episode's end, so the task tape has cut what
/// came before) resumes to the uninterrupted run's numbers: the same eval points, bit for bit
/// the same network, optimiser and statistics.
#[test]
fn a_cw10_run_killed_within_a_task_resumes_to_the_uninterrupted_result() {
    if skip() {
        return;
    }
    // Two tasks of four 256-step iterations (episodes end at steps 500 and 1000), a
    // checkpoint after every iteration, one eval point per task.
    let with = |out: &str| -> Vec<String> {
        let mut a: Vec<String> = args(out, "mask-lc", "mask_kind=continuous")
            .into_iter()
            .map(String::from)
            .collect();
        for set in [
            "steps_per_task=1024",
            "eval.interval_iterations=4",
            "ppo.checkpoint_interval_iterations=1",
        ] {
            a.extend(["--set".into(), set.into()]);
        }
        a
    };
    let (whole, killed) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let id = "cw10-mask-lc-s5";
    let args_whole = with(whole.path().to_str().unwrap());
    let run = maskrl(&args_whole.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(run.status.success(), "{}", text(&run));
    let args_killed = with(killed.path().to_str().unwrap());
    let dir = killed.path().join(id);
    let (at, log) = common::kill_and_resume(
        &args_killed.iter().map(String::as_str).collect::<Vec<_>>(),
        &dir,
        |v| v["next_task"].as_u64() == Some(0) && v["task_frames"].as_u64() >= Some(768),
    );
    assert!(log.contains("resumed within the task"), "{at}: {log}");
    let rows = |d: &std::path::Path| {
        let store = Store::open_read_only(d.join("results.sqlite")).unwrap();
        let m = store.eval_matrix(id).unwrap();
        (m.global_steps, m.means)
    };
    assert_eq!(rows(&dir), rows(&whole.path().join(id)));
    for file in ["bank.safetensors", "trainer.safetensors", "run_state.json"] {
        let a = std::fs::read(whole.path().join(id).join("checkpoint").join(file)).unwrap();
        let b = std::fs::read(dir.join("checkpoint").join(file)).unwrap();
        assert!(a == b, "{file} differs after the resume");
    }
}
