//! The IMPALA baselines as a user runs them (`maskrl run … --method online-ewc|clear`): online
//! EWC's penalty appears after the first task change and CLEAR's cloning losses once its
//! reservoir holds unrolls; runs killed within a task resume with their replay; ProcGen
//! frames are replayed as bytes; a PPO config is refused.

mod common;

use common::{kill_and_resume, maskrl, text};
use evaluator::store::{RunStatus, Store};

#[test]
fn an_online_ewc_run_penalises_after_the_first_task_and_resumes_with_its_replay() {
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("ct8-online-ewc.toml");
    // CT8 on the IMPALA learner, 20,480 frames (32 learner steps) a task, a checkpoint every
    // 4,096 frames; a Fisher of 10 replayed batches from a replay of 20,480 frames.
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'online-ewc'\nalgorithm = 'impala'\nsteps_per_task = 102400\n\
         [impala]\nn_actors = 2\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 10240\n\
         checkpoint_interval_steps = 20480\n\
         [online_ewc]\nfisher_samples = 10\nreplay_frames = 20480\n",
    )
    .unwrap();
    let run = "ct8-online-ewc-s86";
    let dir = out.path().join(run);
    let (at, log) = kill_and_resume(
        &[
            "run",
            config.to_str().unwrap(),
            "--scale",
            "0.2",
            "--out",
            out.path().to_str().unwrap(),
        ],
        &dir,
        |v| v["next_task"].as_u64() >= Some(2) && v["task_frames"].as_u64() > Some(0),
    );
    // The resume found the replay and the Fisher in the checkpoint and took the later ones.
    assert!(log.contains("online EWC: Fisher taken"), "{at}: {log}");
    assert!(!log.contains("no Fisher"), "{log}");
    let ckpt = dir.join("checkpoint");
    for f in [
        "method.online_ewc.json",
        "method.online_ewc_fisher.bin",
        "method.online_ewc_replay.bin",
    ] {
        assert!(ckpt.join(f).is_file(), "{f} missing from the checkpoint");
    }
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.join("method.online_ewc.json")).unwrap())
            .unwrap();
    assert_eq!(
        state["boundaries"], 7,
        "one Fisher per task change: {state}"
    );

    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(run).unwrap().status, RunStatus::Completed);
    let train = store.train_points(run).unwrap();
    assert_eq!(train.len(), 8 * 32);
    let penalty: Vec<f64> = train.iter().map(|p| p.losses["method"]).collect();
    assert!(
        penalty[..32].iter().all(|&p| p == 0.0),
        "no penalty before a Fisher"
    );
    assert!(
        penalty[32..].iter().all(|&p| p.is_finite() && p >= 0.0)
            && penalty[32..].iter().filter(|&&p| p > 0.0).count() > 200,
        "{penalty:?}"
    );
}

#[test]
fn a_clear_run_clones_its_replay_and_resumes_with_its_reservoir() {
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("ct8-clear.toml");
    // As above, with 32 env columns (one ring each) for the 32 replayed unrolls a batch.
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'clear'\nalgorithm = 'impala'\nsteps_per_task = 102400\n\
         [impala]\nn_actors = 4\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 10240\n\
         checkpoint_interval_steps = 20480\n\
         [clear]\nreplay_frames = 40960\n",
    )
    .unwrap();
    let run = "ct8-clear-s86";
    let dir = out.path().join(run);
    kill_and_resume(
        &[
            "run",
            config.to_str().unwrap(),
            "--scale",
            "0.1",
            "--out",
            out.path().to_str().unwrap(),
        ],
        &dir,
        |v| v["next_task"].as_u64() >= Some(1) && v["task_frames"].as_u64() > Some(0),
    );
    let ckpt = dir.join("checkpoint");
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.join("method.clear.json")).unwrap()).unwrap();
    // 8 tasks of 10,240 frames: 16 learner batches each.
    assert_eq!(state["batches"], 8 * 16, "{state}");
    assert!(ckpt.join("method.clear_replay.bin").is_file());
    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(run).unwrap().status, RunStatus::Completed);
    let train = store.train_points(run).unwrap();
    // Only the new frames count: 16 points a task, 640 frames apart.
    let steps: Vec<u64> = train.iter().map(|p| p.global_step).collect();
    assert_eq!(steps, (1..=8 * 16).map(|i| i * 640).collect::<Vec<u64>>());
    let cloning: Vec<f64> = train.iter().map(|p| p.losses["method"]).collect();
    assert!(
        // The first batch replays itself: its KL is 0 up to f32 rounding.
        cloning.iter().all(|&c| c.is_finite() && c > -1e-6)
            && cloning[1..].iter().all(|&c| c > 0.0),
        "{cloning:?}"
    );
    // The training curve is the new unrolls' alone: the policy lag is an actor's, not a
    // replayed unroll's age.
    assert!(train.iter().all(|p| p.losses["policy_lag"] < 50.0));
}

#[test]
fn the_impala_baselines_are_refused_on_the_ppo_learner() {
    for method in ["online-ewc", "clear"] {
        let out = maskrl(&["run", "ct8", "--method", method, "--scale", "0.01"]);
        assert!(!out.status.success());
        let t = text(&out);
        assert!(t.contains("`method`") && t.contains("IMPALA"), "{t}");
    }
}

#[test]
fn a_procgen_online_ewc_run_replays_its_frames_as_bytes() {
    if envs::procgen::library_path().is_err()
        && std::env::var("MASKRL_SKIP_PROCGEN").as_deref() == Ok("1")
    {
        eprintln!("SKIP (MASKRL_SKIP_PROCGEN=1): no libenv.so");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("procgen-online-ewc.toml");
    // Two train tasks of 40 frames (four learner steps of 5 × 2 frames); the change between
    // them takes a Fisher of 4 replayed batches.
    std::fs::write(
        &config,
        "curriculum = 'procgen'\nmethod = 'online-ewc'\nalgorithm = 'impala'\n\
         steps_per_task = 5000000\ntrain_tasks = [0, 2]\n\
         [impala]\nn_actors = 1\nenvs_per_actor = 2\nunroll_len = 5\nbatch_size = 2\n\
         eval_interval_steps = 5000000\n[eval]\nepisodes = 1\nmax_episode_steps = 20\n\
         [online_ewc]\nfisher_samples = 4\nreplay_frames = 1000\n",
    )
    .unwrap();
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args([
            "run",
            config.to_str().unwrap(),
            "--scale",
            "0.000008",
            "--out",
            out.path().to_str().unwrap(),
        ])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let log = text(&run);
    assert!(run.status.success(), "{log}");
    // At the change the replay held task 0's 40 frames: 8 env columns of 5 steps.
    assert!(log.contains("replay_frames=40"), "{log}");
    // At the end, 16 columns of 6 rows (5 steps and the bootstrap) of 64·64·3 frame bytes,
    // and some 600 bytes each of rewards, actions, behaviour logits and the rows' two floats;
    // as f32 the frames alone would take four times as much.
    let ckpt = out.path().join("procgen-online-ewc-s86/checkpoint");
    let replay = std::fs::metadata(ckpt.join("method.online_ewc_replay.bin"))
        .unwrap()
        .len() as usize;
    let frames = 16 * 6 * 64 * 64 * 3;
    assert!(
        (frames..frames + 16 * 800).contains(&replay),
        "{replay} bytes for 16 columns of 5 steps"
    );
}

#[test]
fn a_procgen_pnc_run_progresses_compresses_and_resumes_with_its_knowledge_base() {
    if envs::procgen::library_path().is_err()
        && std::env::var("MASKRL_SKIP_PROCGEN").as_deref() == Ok("1")
    {
        eprintln!("SKIP (MASKRL_SKIP_PROCGEN=1): no libenv.so");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("procgen-pnc.toml");
    // Three train tasks of 200 frames (20 learner steps of 5 × 2 frames), a checkpoint
    // every 50; ⌈0.00005 · 3906⌉ = 1, so steps 0 and 1 of each task progress and the other
    // 18 compress.
    std::fs::write(
        &config,
        "curriculum = 'procgen'\nmethod = 'pnc'\nalgorithm = 'impala'\n\
         steps_per_task = 4000000\ntrain_tasks = [0, 2, 4]\n\
         [impala]\nn_actors = 1\nenvs_per_actor = 2\nunroll_len = 5\nbatch_size = 2\n\
         eval_interval_steps = 4000000\ncheckpoint_interval_steps = 1000000\n\
         [eval]\nepisodes = 1\nmax_episode_steps = 20\n\
         [pnc]\nfisher_samples = 3\nreplay_frames = 100\n",
    )
    .unwrap();
    let run = "procgen-pnc-s86";
    let dir = out.path().join(run);
    let (at, log) = kill_and_resume(
        &[
            "run",
            config.to_str().unwrap(),
            "--scale",
            "0.00005",
            "--out",
            out.path().to_str().unwrap(),
        ],
        &dir,
        |v| v["next_task"].as_u64() >= Some(1) && v["task_frames"].as_u64() > Some(0),
    );
    assert!(
        log.contains("P&C: knowledge-base Fisher taken"),
        "{at}: {log}"
    );
    let ckpt = dir.join("checkpoint");
    for f in [
        "method.pnc.json",
        "method.pnc_fisher.bin",
        "method.pnc_replay.bin",
    ] {
        assert!(ckpt.join(f).is_file(), "{f} missing from the checkpoint");
    }
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.join("method.pnc.json")).unwrap()).unwrap();
    // Two task changes: two re-initialisations of the active column, two Fishers (each at
    // the first compress step of the new task), and 20 steps into the last task.
    assert_eq!(state["resets"], 2, "{state}");
    assert_eq!(state["boundaries"], 2, "{state}");
    assert_eq!(state["steps_since_boundary"], 20, "{state}");

    let store = Store::open_read_only(dir.join("results.sqlite")).unwrap();
    assert_eq!(store.run(run).unwrap().status, RunStatus::Completed);
    let train = store.train_points(run).unwrap();
    assert_eq!(train.len(), 3 * 20);
    for (i, p) in train.iter().enumerate() {
        let (impala, method) = (p.losses["total"], p.losses["method"]);
        if i % 20 < 2 {
            // Progress: the IMPALA loss on the active column.
            assert!(impala != 0.0 && method == 0.0, "step {i}: {:?}", p.losses);
        } else {
            // Compress: the distillation (and from task 1 on the penalty) instead.
            assert!(impala == 0.0 && method > 0.0, "step {i}: {:?}", p.losses);
        }
    }
    // An eval point at the first and the last step of each task, each stored once.
    let steps: Vec<u64> = store
        .eval_points(run)
        .unwrap()
        .iter()
        .map(|(p, _)| p.global_step)
        .collect();
    assert_eq!(steps, [10, 200, 210, 400, 410, 600], "{steps:?}");
}
