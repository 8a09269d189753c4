//! The engine over in-process links, with actor threads on the far side: a PPO run split
//! into two actor shards, cut short after a checkpoint within a task and resumed from it,
//! trains exactly as the uninterrupted run does.

use std::sync::atomic::{AtomicBool, Ordering};

use actor::act::{ActorSpec, Shard};
use learner::config::RunConfig;
use learner::lifelong::{Engine, Links, Quiet, RunError, RunPlan, Start, checkpoint};
use learner::method::TrainerEvents;
use transport::link::ShardSink;
use transport::record::{Phase, RecordError, RunRecorder, TaskBoundary, TrainPoint};

const SHARDS: usize = 2;

/// Keeps what the engine records; fails once it holds `fail_after` train points.
#[derive(Default)]
struct Memory {
    points: Vec<TrainPoint>,
    boundaries: Vec<TaskBoundary>,
    phases: std::collections::BTreeMap<Phase, f64>,
    fail_after: Option<usize>,
}

impl RunRecorder for Memory {
    fn train_points(&mut self, points: &[TrainPoint]) -> Result<(), RecordError> {
        if self.fail_after == Some(self.points.len()) {
            return Err("the recorder was told to fail here".into());
        }
        self.points.extend_from_slice(points);
        Ok(())
    }

    fn task_boundary(&mut self, boundary: &TaskBoundary) -> Result<(), RecordError> {
        self.boundaries.push(boundary.clone());
        Ok(())
    }

    fn phase_seconds(
        &mut self,
        _run_id: &str,
        seconds: &[(Phase, f64)],
    ) -> Result<(), RecordError> {
        for (phase, s) in seconds {
            *self.phases.entry(*phase).or_default() += s;
        }
        Ok(())
    }
}

/// CT8's first two tasks at 5% (10 iterations each), a checkpoint every 3 iterations, no
/// eval point.
fn plan(dir: &std::path::Path) -> RunPlan {
    plan_of(dir, learner::config::Method::MaskLc)
}

fn plan_of(dir: &std::path::Path, method: learner::config::Method) -> RunPlan {
    let mut cfg = RunConfig::from_toml(include_str!("../../configs/ct8.toml")).unwrap();
    cfg.method = method;
    cfg.scale = 0.05;
    cfg.train_tasks = Some(vec![0, 1]);
    cfg.ppo.checkpoint_interval_iterations = 60;
    cfg.eval.interval_iterations = 1_000;
    RunPlan::new(cfg, "engine-test".into(), dir.to_path_buf()).unwrap()
}

/// Runs the engine from `start` with two actor threads, one per shard.
fn run(
    plan: &RunPlan,
    trainer: &mut dyn learner::trainer::TrainablePolicy,
    start: Start,
    recorder: &mut Memory,
) -> Result<(), RunError> {
    run_with(plan, trainer, &mut TrainerEvents, start, recorder)
}

fn run_with(
    plan: &RunPlan,
    trainer: &mut dyn learner::trainer::TrainablePolicy,
    method: &mut dyn learner::method::Method,
    start: Start,
    recorder: &mut Memory,
) -> Result<(), RunError> {
    let mut links = Links::new(4 * SHARDS);
    links.ppo_shards = SHARDS;
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let actors: Vec<_> = (0..SHARDS)
            .map(|index| {
                let spec = ActorSpec {
                    curriculum: "ct8".into(),
                    envs_per_actor: plan.cfg.ppo.n_workers / SHARDS,
                    unroll_len: plan.cfg.ppo.rollout_len,
                    seed: plan.cfg.seed,
                    index: index as u64,
                    sync: Some(Shard {
                        index: index as u32,
                        count: SHARDS as u32,
                    }),
                };
                let mut source = links.board.clone();
                let mut sink = ShardSink {
                    queue: links.queue.clone(),
                    shard: index as u32,
                };
                let stop = &stop;
                scope.spawn(move || actor::act::run(&spec, &mut source, &mut sink, stop))
            })
            .collect();
        let outcome = Engine {
            plan,
            trainer,
            method,
            links: &links,
            recorder,
            progress: &mut Quiet,
        }
        .run(start);
        stop.store(true, Ordering::Relaxed);
        for a in actors {
            a.join().unwrap().unwrap();
        }
        outcome
    })
}

#[test]
fn a_sharded_run_resumed_within_a_task_trains_as_the_uninterrupted_one() {
    let whole_dir = tempfile::tempdir().unwrap();
    let whole_plan = plan(whole_dir.path());
    let mut whole = Memory::default();
    let mut trainer = whole_plan.build_trainer().unwrap();
    let t0 = std::time::Instant::now();
    run(&whole_plan, trainer.as_mut(), Start::default(), &mut whole).unwrap();
    let wall = t0.elapsed().as_secs_f64();
    assert_eq!(whole.points.len(), 20);
    assert_eq!(whole.boundaries.len(), 4);
    // The learner's phases partition its clock up to the last checkpoint.
    let learner: f64 = whole.phases.values().sum();
    assert!(
        learner <= wall && learner > 0.5 * wall,
        "{:?} of {wall} s",
        whole.phases
    );
    assert!(whole.phases[&Phase::Rollout] > 0.0 && whole.phases[&Phase::Update] > 0.0);

    // Cut short at the 15th iteration: the last checkpoint is task 1's third iteration.
    let cut_dir = tempfile::tempdir().unwrap();
    let cut_plan = plan(cut_dir.path());
    let mut cut = Memory {
        fail_after: Some(15),
        ..Memory::default()
    };
    let err = run(
        &cut_plan,
        cut_plan.build_trainer().unwrap().as_mut(),
        Start::default(),
        &mut cut,
    )
    .unwrap_err();
    assert!(matches!(err, RunError::Record(_)), "{err}");

    let mut trainer = cut_plan.build_trainer().unwrap();
    let start = checkpoint::restore(
        cut_dir.path(),
        &cut_plan.cfg,
        trainer.as_mut(),
        &mut TrainerEvents,
    )
    .unwrap();
    assert_eq!(start.position.next_task, 1);
    assert_eq!(start.position.task_frames, 3 * 512);
    let tapes = &start.within_task.as_ref().unwrap().tapes;
    assert_eq!(tapes.len(), SHARDS);
    assert!(tapes.iter().all(|t| t.steps() == 3 * 128 && t.n_envs == 2));
    let resumed_from = start.position.global_step;
    let mut resumed = Memory::default();
    run(&cut_plan, trainer.as_mut(), start, &mut resumed).unwrap();

    let after = |m: &Memory| -> Vec<(u64, Option<f64>, String)> {
        m.points
            .iter()
            .filter(|p| p.global_step > resumed_from)
            .map(|p| {
                let losses = format!(
                    "{:?}",
                    p.losses
                        .iter()
                        .filter(|(k, _)| *k != "fps")
                        .collect::<Vec<_>>()
                );
                (p.global_step, p.episode_return_mean, losses)
            })
            .collect()
    };
    assert_eq!(after(&resumed).len(), 7);
    assert_eq!(after(&resumed), after(&whole));
    // The whole run and the cut one agree up to the cut, too.
    assert_eq!(cut.points.len(), 15);
    for (a, b) in cut.points.iter().zip(&whole.points) {
        assert_eq!((a.global_step, &a.losses), (b.global_step, &b.losses));
    }
}

/// EWC_MH (penalty from task 1 on, the task's rollouts in the method's checkpoint files):
/// cut within task 1 and resumed, it trains as the uninterrupted run, penalty included.
#[test]
fn an_ewc_run_resumed_within_a_task_trains_as_the_uninterrupted_one() {
    let ewc = learner::config::Method::EwcMh;
    let whole_dir = tempfile::tempdir().unwrap();
    let whole_plan = plan_of(whole_dir.path(), ewc);
    let mut whole = Memory::default();
    let mut method = learner::lifelong::method_for(&whole_plan.cfg);
    let trainer = &mut *whole_plan.build_trainer().unwrap();
    run_with(
        &whole_plan,
        trainer,
        method.as_mut(),
        Start::default(),
        &mut whole,
    )
    .unwrap();
    let penalty = |p: &TrainPoint| p.losses.get("method").copied();
    assert!(whole.points[..10].iter().all(|p| penalty(p).is_none()));
    assert!(
        whole.points[10..]
            .iter()
            .all(|p| penalty(p).is_some_and(|v| v > 0.0))
    );

    let cut_dir = tempfile::tempdir().unwrap();
    let cut_plan = plan_of(cut_dir.path(), ewc);
    let mut cut = Memory {
        fail_after: Some(15),
        ..Memory::default()
    };
    let mut method = learner::lifelong::method_for(&cut_plan.cfg);
    let trainer = &mut *cut_plan.build_trainer().unwrap();
    let err = run_with(
        &cut_plan,
        trainer,
        method.as_mut(),
        Start::default(),
        &mut cut,
    );
    assert!(matches!(err, Err(RunError::Record(_))));

    let mut trainer = cut_plan.build_trainer().unwrap();
    let mut method = learner::lifelong::method_for(&cut_plan.cfg);
    let start = checkpoint::restore(
        cut_dir.path(),
        &cut_plan.cfg,
        trainer.as_mut(),
        method.as_mut(),
    )
    .unwrap();
    assert_eq!(
        (start.position.next_task, start.position.task_frames),
        (1, 3 * 512)
    );
    let resumed_from = start.position.global_step;
    let mut resumed = Memory::default();
    run_with(
        &cut_plan,
        trainer.as_mut(),
        method.as_mut(),
        start,
        &mut resumed,
    )
    .unwrap();
    let after = |m: &Memory| -> Vec<(u64, String)> {
        m.points
            .iter()
            .filter(|p| p.global_step > resumed_from)
            .map(|p| (p.global_step, format!("{:?}", p.losses)))
            .collect()
    };
    assert_eq!(after(&resumed).len(), 7);
    assert_eq!(after(&resumed), after(&whole));
}

/// A replay method's reservoir goes into the run's checkpoint, written in pieces beside the
/// method's other files, and a resume reads it back as it was.
#[test]
fn a_methods_replay_comes_back_from_the_checkpoint_as_it_was() {
    use learner::method::Method;
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = RunConfig::from_toml(include_str!("../../configs/ct8.toml")).unwrap();
    cfg.method = learner::config::Method::Clear;
    cfg.algorithm = learner::config::Algorithm::Impala;
    cfg.clear.replay_frames = 6_400;
    let plan = RunPlan::new(cfg.clone(), "replay-test".into(), dir.path().to_path_buf()).unwrap();
    let trainer = plan.build_trainer().unwrap();
    let mut clear = learner::clear::Clear::new(&cfg);
    let (t, b, obs_len) = (cfg.impala.unroll_len, cfg.impala.batch_size, 152);
    for version in 0..3 {
        let mut u = transport::Unroll::with_capacity(0, version, t, b, obs_len);
        for i in 0..(t + 1) * b {
            u.obs
                .extend((0..obs_len).map(|k| ((i * 7 + k) % 5) as f32 * 0.25));
            u.values.push(i as f32);
        }
        u.actions = (0..t * b).map(|i| i % 3).collect();
        u.log_probs = vec![-1.1; t * b];
        u.rewards = (0..t * b).map(|i| (i % 2) as f32).collect();
        u.dones = (0..t * b).map(|i| i % 11 == 0).collect();
        clear.batch(u).unwrap();
    }
    let held = clear.rings().expect("the batches went into the reservoir");
    assert!(held.frames() > 0);
    checkpoint::save(
        dir.path(),
        trainer.as_ref(),
        &clear,
        &learner::lifelong::Position::default(),
        None,
    )
    .unwrap();
    let file = dir.path().join("checkpoint/method.clear_replay.bin");
    let mut written = Vec::new();
    held.write_to(&mut written).unwrap();
    assert_eq!(
        std::fs::metadata(&file).unwrap().len() as usize,
        written.len()
    );

    let mut back = learner::clear::Clear::new(&cfg);
    let mut fresh = plan.build_trainer().unwrap();
    checkpoint::restore(dir.path(), &cfg, fresh.as_mut(), &mut back).unwrap();
    assert_eq!(back.rings(), Some(held));

    // A cut replay file is refused by name, and nothing is restored.
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
    let mut cut = learner::clear::Clear::new(&cfg);
    let err = checkpoint::restore(dir.path(), &cfg, fresh.as_mut(), &mut cut).unwrap_err();
    assert!(err.to_string().contains("clear_replay.bin"), "{err}");
    assert!(cut.rings().is_none());
}
