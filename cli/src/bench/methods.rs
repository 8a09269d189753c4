//! `maskrl bench methods`: the ProcGen IMPALA learner's frames/s under each lifelong method
//! (plain IMPALA, MASK LC, online EWC, CLEAR, P&C), on ProcGen-sized unrolls already in
//! memory, so the figures are the learner's own cost; each baseline's ratio to plain IMPALA
//! (issue target ≥ 0.7), online EWC's and P&C's Fisher at a task change, and the replay memory
//! per frame held against the frames as bytes (target ≤ 1.2).
//!
//! Frames are new frames: CLEAR trains on twice as many columns per step (its replayed half)
//! and runs one more forward and backward pass, as the original does. P&C's two phases are
//! timed apart (progress: the knowledge base's forward, the adaptors and the active column;
//! compress: a replayed batch through both columns and the KB's backward) and its overall
//! rate is that of a task spent half in each.

use std::time::Instant;

use learner::clear::Clear;
use learner::config::{Method, RunConfig};
use learner::impala::impala_step_with;
use learner::lifelong::{CurriculumShape, build_trainer, method_for, step_config};
use learner::method::Method as _;
use learner::online_ewc::OnlineEwc;
use learner::pnc::ProgressCompress;
use learner::replay::Rings;
use learner::trainer::TrainablePolicy;
use transport::Unroll;

use super::{BenchOpts, Figure, Target};

const PROCGEN: &str = include_str!("../../../configs/procgen.toml");
/// A 64×64×3 frame, then the previous reward and action (`procgen::curriculum`).
const FRAME: usize = 64 * 64 * 3;
const OBS: usize = FRAME + 2;
const ACTIONS: usize = 15;
/// The replays hold 50 learner batches: enough to fill every ring and sample from them all,
/// small enough for a bench (about 400 MB of frames).
const REPLAY_FRAMES: u64 = 32_000;

pub fn run(opts: BenchOpts) -> anyhow::Result<Vec<Figure>> {
    let mut figures = Vec::new();
    let mut plain_fps = None;
    for method in [
        Method::Ppo,
        Method::MaskLc,
        Method::OnlineEwc,
        Method::Clear,
        Method::Pnc,
    ] {
        let mut cfg = RunConfig::from_toml(PROCGEN).map_err(anyhow::Error::msg)?;
        cfg.method = method;
        cfg.online_ewc.replay_frames = REPLAY_FRAMES;
        cfg.clear.replay_frames = REPLAY_FRAMES;
        cfg.pnc.replay_frames = REPLAY_FRAMES;
        cfg.validate()?;
        let mut trainer = build_trainer(&cfg, &CurriculumShape::discrete(12, ACTIONS, OBS))?;
        let name = crate::report::runs::method_label(&cfg);
        let fps = match method {
            Method::OnlineEwc => {
                let mut m = OnlineEwc::new(&cfg);
                let fps = steady(&cfg, trainer.as_mut(), &mut m, opts)?;
                // The task change: the Fisher over 100 replayed batches, then the penalty.
                let t0 = Instant::now();
                m.start_task(trainer.as_mut(), 2)?;
                figures.push(Figure {
                    bench: "methods",
                    case: "online-ewc Fisher at a task change (100 × 32 unrolls)".into(),
                    value: t0.elapsed().as_secs_f64(),
                    unit: "s",
                    target: None,
                    anchor: None,
                });
                let with_penalty = steady(&cfg, trainer.as_mut(), &mut m, opts)?;
                figures.push(learner_fps("online-ewc, penalty on", with_penalty));
                figures.push(replay_memory(&name, m.rings()));
                fps.min(with_penalty)
            }
            Method::Clear => {
                let mut m = Clear::new(&cfg);
                let fps = steady(&cfg, trainer.as_mut(), &mut m, opts)?;
                figures.push(replay_memory(&name, m.rings()));
                figures.extend(checkpoint_memory(&cfg, trainer.as_mut(), &m)?);
                fps
            }
            Method::Pnc => pnc(&cfg, trainer.as_mut(), opts, &mut figures)?,
            _ => {
                let mut m = method_for(&cfg);
                steady(&cfg, trainer.as_mut(), m.as_mut(), opts)?
            }
        };
        figures.push(learner_fps(&name, fps));
        match plain_fps {
            None => plain_fps = Some(fps),
            Some(plain) => figures.push(Figure {
                bench: "methods",
                case: format!("{name} frames/s ÷ plain IMPALA's"),
                value: fps / plain,
                unit: "x",
                target: matches!(method, Method::OnlineEwc | Method::Clear | Method::Pnc)
                    .then_some(Target::AtLeast(0.7)),
                anchor: None,
            }),
        }
    }
    Ok(figures)
}

/// P&C's progress and compress rates and its Fisher; returns the rate of a task spent half
/// in each phase.
fn pnc(
    cfg: &RunConfig,
    trainer: &mut (dyn TrainablePolicy + Send),
    opts: BenchOpts,
    figures: &mut Vec<Figure>,
) -> anyhow::Result<f64> {
    let progress = steady(cfg, trainer, &mut ProgressCompress::new(cfg), opts)?;
    figures.push(learner_fps("pnc, progress phase", progress));
    // Compress from the second step of each task on.
    let mut compressing = cfg.clone();
    compressing.pnc.progress_steps = 0;
    let mut m = ProgressCompress::new(&compressing);
    let compress = steady(&compressing, trainer, &mut m, opts)?;
    figures.push(learner_fps("pnc, compress phase", compress));
    let im = &cfg.impala;
    let columns: Vec<Unroll> = (0..im.batch_size / im.envs_per_actor)
        .map(|i| synthetic(im.unroll_len, im.envs_per_actor, i))
        .collect();
    let step_cfg = step_config(im);
    m.start_task(trainer, 2)?;
    let mut times = Vec::new();
    for _ in 0..2 {
        let batch = m.batch(Unroll::concat_envs(&columns).map_err(anyhow::Error::msg)?)?;
        let t0 = Instant::now();
        impala_step_with(trainer, &mut m, &batch, &step_cfg)?;
        times.push(t0.elapsed().as_secs_f64());
    }
    figures.push(Figure {
        bench: "methods",
        case: "pnc Fisher at the first compress step of a new task (100 × 32 unrolls)".into(),
        value: times[1],
        unit: "s",
        target: None,
        anchor: None,
    });
    figures.push(replay_memory("pnc", m.rings()));
    Ok(2.0 / (1.0 / progress + 1.0 / compress))
}

/// New frames per second of learner steps (batch, the method's hooks, one optimiser step)
/// once the replay has filled, the median of three rounds of `opts.seconds`.
fn steady(
    cfg: &RunConfig,
    trainer: &mut (dyn TrainablePolicy + Send),
    method: &mut dyn learner::method::Method,
    opts: BenchOpts,
) -> anyhow::Result<f64> {
    let im = &cfg.impala;
    let step_cfg = step_config(im);
    let columns: Vec<Unroll> = (0..im.batch_size / im.envs_per_actor)
        .map(|i| synthetic(im.unroll_len, im.envs_per_actor, i))
        .collect();
    let frames = (im.unroll_len * im.batch_size) as f64;
    method.start_task(trainer, 0)?;
    let mut step = |trainer: &mut (dyn TrainablePolicy + Send)| -> anyhow::Result<()> {
        let batch = method.batch(Unroll::concat_envs(&columns).map_err(anyhow::Error::msg)?)?;
        impala_step_with(trainer, method, &batch, &step_cfg)?;
        Ok(())
    };
    let fill = (REPLAY_FRAMES as f64 / frames).ceil() as usize;
    for _ in 0..fill.max(3) {
        step(trainer)?;
    }
    let mut rounds = Vec::new();
    for _ in 0..3 {
        let (t0, mut n) = (Instant::now(), 0u64);
        while n < 3 || t0.elapsed().as_secs_f64() < opts.seconds {
            step(trainer)?;
            n += 1;
        }
        rounds.push(n as f64 * frames / t0.elapsed().as_secs_f64());
    }
    rounds.sort_by(f64::total_cmp);
    Ok(rounds[1])
}

fn learner_fps(name: &str, fps: f64) -> Figure {
    Figure {
        bench: "methods",
        case: format!("{name} learner frames/s (unrolls in memory)"),
        value: fps,
        unit: "frames/s",
        target: None,
        anchor: None,
    }
}

fn replay_memory(name: &str, rings: Option<&Rings>) -> Figure {
    let (bytes, frames) = rings.map_or((0, 0), |r| (r.bytes(), r.frames()));
    Figure {
        bench: "methods",
        case: format!("{name} replay memory ÷ frames held as bytes"),
        value: bytes as f64 / (frames.max(1) as f64 * FRAME as f64),
        unit: "x",
        target: Some(Target::AtMost(1.2)),
        anchor: None,
    }
}

/// The memory a checkpoint of CLEAR's replay takes beyond the run's, as a share of the
/// replay's bytes: the save writes it in pieces, the resume reads it in pieces into the
/// reservoir it rebuilds (so ~1 there). Peak resident memory over each, Linux only (none
/// elsewhere).
fn checkpoint_memory(
    cfg: &RunConfig,
    trainer: &mut (dyn TrainablePolicy + Send),
    m: &Clear,
) -> anyhow::Result<Vec<Figure>> {
    let Some(bytes) = m.rings().map(|r| r.bytes() as f64) else {
        return Ok(Vec::new());
    };
    let dir = tempfile::tempdir()?;
    let at = learner::lifelong::Position::default();
    let Some(save) = peak_beyond(|| {
        learner::lifelong::checkpoint::save(dir.path(), trainer, m, &at, None).map(|_| ())
    })?
    else {
        return Ok(Vec::new());
    };
    let mut back = Clear::new(cfg);
    let restore = peak_beyond(|| {
        learner::lifelong::checkpoint::restore(dir.path(), cfg, trainer, &mut back).map(|_| ())
    })?;
    anyhow::ensure!(back.rings() == m.rings(), "the replay came back changed");
    let figure = |case: &str, peak: f64| Figure {
        bench: "methods",
        case: format!("clear checkpoint {case}: peak memory beyond the run's ÷ replay bytes"),
        value: peak / bytes,
        unit: "x",
        target: None,
        anchor: None,
    };
    Ok([
        Some(figure("save", save)),
        restore.map(|r| figure("resume", r)),
    ]
    .into_iter()
    .flatten()
    .collect())
}

/// How far `f` raises the process's peak resident memory above what it holds before it
/// (bytes; `None` where `/proc` cannot say).
fn peak_beyond<E: Into<anyhow::Error>>(
    f: impl FnOnce() -> Result<(), E>,
) -> anyhow::Result<Option<f64>> {
    let status_kb = |field: &str| -> Option<f64> {
        let status = std::fs::read_to_string("/proc/self/status").ok()?;
        let line = status.lines().find(|l| l.starts_with(field))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    // "5" resets the peak to the current resident size (Linux ≥ 4.0).
    if std::fs::write("/proc/self/clear_refs", "5").is_err() {
        return Ok(None);
    }
    let Some(before) = status_kb("VmRSS:") else {
        return Ok(None);
    };
    f().map_err(Into::into)?;
    Ok(status_kb("VmHWM:").map(|peak| (peak - before).max(0.0) * 1024.0))
}

/// An unroll of `n` ProcGen-sized envs: byte-valued frames, the previous reward and action,
/// behaviour logits (as IMPALA actors keep them) and varied actions and rewards.
fn synthetic(t_len: usize, n: usize, tag: usize) -> Unroll {
    let mut u = Unroll::with_capacity(0, 0, t_len, n, OBS);
    for row in 0..(t_len + 1) * n {
        u.obs
            .extend((0..FRAME).map(|k| ((k * 7 + row * 13 + tag) % 256) as f32));
        u.obs.extend([0.0, (row % ACTIONS) as f32]);
        u.values.push(0.0);
    }
    let steps = t_len * n;
    u.actions = (0..steps).map(|i| (i + tag) % ACTIONS).collect();
    u.log_probs = vec![-(ACTIONS as f32).ln(); steps];
    u.rewards = (0..steps).map(|i| (i % 5) as f32 * 0.5).collect();
    u.dones = (0..steps).map(|i| i % 97 == 0).collect();
    u.logits = (0..steps * ACTIONS)
        .map(|i| (i % 11) as f32 * 0.01)
        .collect();
    u.lead_logits = vec![0.0; n * ACTIONS];
    u.lead_values = vec![0.0; n];
    u
}
