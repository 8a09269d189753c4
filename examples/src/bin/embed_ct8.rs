//! A CT8 lifelong run embedded as a library: the engine (`learner::lifelong`), one actor
//! thread and one evaluator thread over the in-process links, a SQLite results store.
//! It is `maskrl run configs/ct8.toml` without the command line.
//!
//! Usage: `embed_ct8 [SCALE] [RUN_DIR]` (defaults: 0.05, `runs/ct8-embedded`).

use std::error::Error;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use actor::act::{ActorSpec, Shard};
use evaluator::continual::EpisodeValue;
use evaluator::follow::EvalSettings;
use evaluator::store::{RunInfo, Store};
use learner::config::RunConfig;
use learner::lifelong::{Engine, Links, Quiet, RunPlan, Start};
use learner::method::TrainerEvents;

const CT8: &str = include_str!("../../../configs/ct8.toml");

fn main() -> Result<(), Box<dyn Error>> {
    let mut args = std::env::args().skip(1);
    let scale: f64 = args.next().map_or(Ok(0.05), |s| s.parse())?;
    let dir = args
        .next()
        .map_or("runs/ct8-embedded".into(), PathBuf::from);

    let mut cfg = RunConfig::from_toml(CT8)?;
    cfg.scale = scale;
    let plan = RunPlan::new(cfg, "ct8-embedded".into(), dir)?;
    std::fs::create_dir_all(&plan.dir)?;
    let store_path = plan.dir.join("results.sqlite");
    let mut store = Store::open(&store_path)?;
    store.create_run(&RunInfo {
        run_id: plan.run_id.clone(),
        benchmark: "CT8".into(),
        method: "mask_lc".into(),
        seed: plan.cfg.seed,
        config_toml: CT8.into(),
        started_at: "1970-01-01T00:00:00Z".into(),
        maskrl_version: env!("CARGO_PKG_VERSION").into(),
    })?;

    let links = Links::new(4);
    let evaluator = evaluator::follow::spawn_thread(
        links.evals.clone(),
        envs::registry::make("ct8")?,
        EvalSettings {
            episodes: plan.cfg.eval.episodes,
            max_steps: plan.cfg.eval.max_episode_steps,
            value: EpisodeValue::Return,
            seed: plan.cfg.seed,
        },
        None,
        Store::open(&store_path)?,
        plan.run_id.clone(),
    );
    // PPO is lock-step: one actor steps all the config's workers as shard 0 of 1.
    let spec = ActorSpec {
        curriculum: "ct8".into(),
        envs_per_actor: plan.cfg.ppo.n_workers,
        unroll_len: plan.cfg.ppo.rollout_len,
        seed: plan.cfg.seed,
        index: 0,
        sync: Some(Shard { index: 0, count: 1 }),
    };
    let mut trainer = plan.build_trainer()?;
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| -> Result<(), Box<dyn Error>> {
        let (mut source, mut sink) = (links.board.clone(), links.queue.clone());
        let (spec, stop) = (&spec, &stop);
        let actor = scope.spawn(move || actor::act::run(spec, &mut source, &mut sink, stop));
        let engine = Engine {
            plan: &plan,
            trainer: trainer.as_mut(),
            method: &mut TrainerEvents,
            links: &links,
            recorder: &mut store,
            progress: &mut Quiet,
        };
        let trained = engine.run(Start::default());
        stop.store(true, Ordering::Relaxed);
        let acted = actor.join().expect("the actor thread panicked")?;
        trained?;
        println!("actor: {} unrolls, {} frames", acted.unrolls, acted.frames);
        Ok(())
    })?;
    let stored = evaluator.join().expect("the evaluator thread panicked")?;

    let matrix = store.eval_matrix(&plan.run_id)?;
    let tpot: f64 = matrix.means.iter().flatten().sum();
    println!("eval points {stored}");
    println!("TPOT {tpot:.2}");
    Ok(())
}
