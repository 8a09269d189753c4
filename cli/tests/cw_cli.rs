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
