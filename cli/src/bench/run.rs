//! Where a CT8 PPO iteration's time goes: snapshot, rollout, update, and one eval point, at
//! the first and the last task (MASK LC's cost grows with the number of combined masks), and
//! the projected wall time of a full CT8 run.

use std::time::Instant;

use envs::{VecEnv, registry};
use evaluator::continual::evaluate_task;
use learner::config::{Method, RunConfig};
use learner::ppo::ppo_update;
use learner::trainer::for_method;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::{BenchOpts, Figure, Target};

/// The original `dlpbc/mask-lrl` on this machine kind (the learner issue): 0.36 s per
/// iteration plus 0.1 s of logging, 0.4 s per eval round; a full CT8 run took 822 s
/// (MASK LC) and 632 s (PPO).
const PYTHON_ITERATION_MS: f64 = 460.0;
const PYTHON_EVAL_MS: f64 = 400.0;
const PYTHON_RUN_S: [(Method, f64); 2] = [(Method::MaskLc, 822.0), (Method::Ppo, 632.0)];
/// The learner issue's target for a full CT8 MASK LC run.
const RUN_TARGET_S: f64 = 60.0;

const CT8: &str = include_str!("../../../configs/ct8.toml");

pub fn run(opts: BenchOpts) -> anyhow::Result<Vec<Figure>> {
    let mut figures = Vec::new();
    for method in [Method::MaskLc, Method::Ppo] {
        let mut cfg = RunConfig::from_toml(CT8).map_err(anyhow::Error::msg)?;
        cfg.method = method;
        let name = match method {
            Method::Ppo => "ppo",
            _ => "mask-lc",
        };
        let n_tasks = registry::make(&cfg.curriculum)?.num_tasks();
        let mut per_task = Vec::new();
        for task in [0, n_tasks - 1] {
            let split = measure(&cfg, task, opts.seconds)?;
            per_task.push(split.total());
            for (phase, ms) in [
                ("snapshot", split.snapshot),
                ("rollout", split.rollout),
                ("update", split.update),
            ] {
                figures.push(Figure {
                    bench: "run",
                    case: format!("ct8 {name} task {task}: {phase} per iteration"),
                    value: ms,
                    unit: "ms",
                    target: None,
                    anchor: None,
                });
            }
            figures.push(Figure {
                bench: "run",
                case: format!("ct8 {name} task {task}: iteration (all phases)"),
                value: split.total(),
                unit: "ms",
                target: None,
                anchor: Some(PYTHON_ITERATION_MS),
            });
            if task == 0 {
                figures.push(Figure {
                    bench: "run",
                    case: format!("ct8 {name}: one eval point (8 tasks x 10 episodes)"),
                    value: split.eval,
                    unit: "ms",
                    target: None,
                    anchor: Some(PYTHON_EVAL_MS),
                });
            }
        }
        // The cost grows linearly with the task index (LC combines k+1 masks); the evaluator
        // runs on its own thread, beside training.
        let iterations = cfg.iterations_per_task() as f64;
        let projected: f64 = (0..n_tasks)
            .map(|k| {
                let f = k as f64 / (n_tasks - 1) as f64;
                iterations * (per_task[0] + f * (per_task[1] - per_task[0]))
            })
            .sum::<f64>()
            / 1000.0;
        figures.push(Figure {
            bench: "run",
            case: format!("ct8 {name}: projected full run (1,600 iterations)"),
            value: projected,
            unit: "s",
            target: (method == Method::MaskLc).then_some(Target::AtMost(RUN_TARGET_S)),
            anchor: PYTHON_RUN_S
                .iter()
                .find(|(m, _)| *m == method)
                .map(|&(_, s)| s),
        });
    }
    Ok(figures)
}

/// Median milliseconds per phase.
struct Split {
    snapshot: f64,
    rollout: f64,
    update: f64,
    eval: f64,
}

impl Split {
    fn total(&self) -> f64 {
        self.snapshot + self.rollout + self.update
    }
}

/// Iterations of `cfg` on `task` (after tasks 0..task were started and ended, so that MASK LC
/// combines task+1 masks) for about `seconds`, at least three.
fn measure(cfg: &RunConfig, task: usize, seconds: f64) -> anyhow::Result<Split> {
    let ppo = &cfg.ppo;
    let probe = registry::make(&cfg.curriculum)?;
    let n_tasks = probe.num_tasks();
    let mut trainer = for_method(
        cfg.method,
        cfg.mask_kind,
        (probe.obs_spec().len(), 3, n_tasks),
        cfg.seed,
        ppo,
    )?;
    for k in 0..task {
        trainer.start_task(k)?;
        trainer.end_task()?;
    }
    trainer.start_task(task)?;
    let envs: Vec<Box<dyn envs::Env>> = (0..ppo.n_workers)
        .map(|_| registry::make(&cfg.curriculum))
        .collect::<Result<_, _>>()?;
    let mut venv = VecEnv::new(envs, cfg.seed);
    venv.set_task(task)?;
    let mut rng = Pcg64::seed_from_u64(cfg.seed);
    let (mut snapshot, mut rollout, mut update) = (Vec::new(), Vec::new(), Vec::new());
    let mut inputs = actor::Inputs::fresh(
        trainer.snapshot(n_tasks, &[task])?.as_ref(),
        &venv,
        cfg.seed,
    )?;
    let start = Instant::now();
    while snapshot.len() < 3 || start.elapsed().as_secs_f64() < seconds {
        let t = Instant::now();
        let acting = trainer.snapshot(n_tasks, &[task])?;
        snapshot.push(ms(t));
        let t = Instant::now();
        let unroll = actor::collect_unroll(
            acting.as_ref(),
            &mut venv,
            &mut inputs,
            (task, 0),
            ppo.rollout_len,
            &mut rng,
        )?;
        if let Some(n) = unroll.normaliser.clone() {
            trainer.set_normaliser(n)?;
        }
        rollout.push(ms(t));
        let t = Instant::now();
        ppo_update(trainer.as_mut(), &unroll, ppo, &mut rng)?;
        update.push(ms(t));
    }
    let all: Vec<usize> = (0..n_tasks).collect();
    let snap = trainer.snapshot(n_tasks, &all)?;
    let mut eval_env = registry::make(&cfg.curriculum)?;
    let t = Instant::now();
    let rule = crate::run::eval_settings(cfg);
    for k in 0..n_tasks {
        let mut rng = evaluator::continual::episode_stream(cfg.seed, 0, k);
        evaluate_task(snap.as_ref(), eval_env.as_mut(), k, &rule, &mut rng)?;
    }
    let eval = ms(t);
    Ok(Split {
        snapshot: median(snapshot),
        rollout: median(rollout),
        update: median(update),
        eval,
    })
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1000.0
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}
