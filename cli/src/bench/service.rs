//! `maskrl bench service`: what the transport costs the learner. The IMPALA learner's
//! frames/s on unrolls already in memory (its ceiling), then fed by 1, 2, 4, 8 actors over
//! gRPC on loopback and over iceoryx2 shared memory (the overhead is the gap), for the CT8
//! MLP and for the ProcGen Nature CNN (1 and 2 actors, ProcGen-sized unrolls); and the raw
//! delivery rate of CT-graph and ProcGen-sized (64×64×3 frames) unrolls with no learner, with
//! the CPU each unroll costs both ends and what that comes to at the learner's ceiling rate.
//!
//! The actors here resend a pre-collected unroll (encoding it each time, as a real actor
//! does) as fast as the transport takes it: what holds them back is the transport's own
//! backpressure, HTTP/2 flow control or the shared-memory slots, behind the learner's
//! queue. They share the machine's cores with the learner, as `maskrl launch` actors do.
//!
//! The end-to-end cases (`--cases end-to-end`, [`super::service_e2e`]) time whole CT8 PPO
//! runs in one process and launched as processes.
//!
//! Each fed case is measured in [`ROUNDS`] rounds, each against a ceiling measured right
//! before it, and the round of median overhead is reported: this VM's speed drifts by more
//! than the transport costs.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_pcg::Pcg64;

use envs::{VecEnv, registry};
use learner::config::{Algorithm, ImpalaRunConfig, Method, RunConfig};
use learner::impala::impala_step;
use transport::Unroll;
use transport::admission::Admission;
use transport::board::{EvalBoard, Head, PolicyBoard, RunState};
use transport::codec::UnrollShape;
use transport::grpc::client::LearnerLink;
use transport::grpc::server::{
    DEFAULT_ROOM_PATIENCE, JoinInfo, LearnerEndpoint, LearnerGauges, serve,
};
use transport::link::UnrollSink;
use transport::queue::UnrollQueue;
use transport::shm::{Ingress, IngressTarget, ShmUnrollSink};

use super::{BenchOpts, Figure, Target};
use learner::lifelong::{CurriculumShape, build_trainer, step_config};

const CT8: &str = include_str!("../../../configs/ct8.toml");
const PROCGEN: &str = include_str!("../../../configs/procgen.toml");
/// The bound on the transport's cost, as a fraction of the learner ceiling.
const MAX_OVERHEAD: f64 = 0.05;
/// Ceiling-then-fed rounds per fed case.
const ROUNDS: usize = 5;
/// Ceiling-then-delivery rounds per raw-delivery case.
const DELIVERY_ROUNDS: usize = 3;

/// Which of `maskrl bench service`'s cases to run.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ServiceCases {
    /// The learner fed over gRPC and iceoryx2, and raw delivery rates.
    Transport,
    /// CT8 PPO runs: `maskrl run` beside `maskrl launch`, alone and under load.
    EndToEnd,
    All,
}

pub fn run(opts: BenchOpts, cases: ServiceCases) -> anyhow::Result<Vec<Figure>> {
    let mut figures = Vec::new();
    if cases != ServiceCases::EndToEnd {
        transport_cases(opts, &mut figures)?;
    }
    if cases != ServiceCases::Transport {
        super::service_e2e::run(opts, &mut figures)?;
    }
    Ok(figures)
}

fn transport_cases(opts: BenchOpts, figures: &mut Vec<Figure>) -> anyhow::Result<()> {
    let mut cfg = RunConfig::from_toml(CT8).map_err(anyhow::Error::msg)?;
    cfg.algorithm = Algorithm::Impala;
    cfg.method = Method::MaskLc;
    let im = cfg.impala.clone();
    let probe = registry::make(&cfg.curriculum)?;
    let (n_tasks, obs_len) = (probe.num_tasks(), probe.obs_spec().len());
    let mut trainer = build_trainer(&cfg, &CurriculumShape::discrete(n_tasks, 3, obs_len))?;
    trainer.start_task(0)?;
    // One real unroll per actor slot of a batch, collected with the initial policy.
    let envs: Vec<Box<dyn envs::Env>> = (0..im.envs_per_actor)
        .map(|_| registry::make(&cfg.curriculum))
        .collect::<Result<_, _>>()?;
    let mut venv = VecEnv::new(envs, cfg.seed);
    venv.set_task(0)?;
    let mut rng = Pcg64::seed_from_u64(cfg.seed);
    let acting = trainer.snapshot(n_tasks, &[0])?;
    let unroll = actor::collect_unroll(
        acting.as_ref(),
        &mut venv,
        &mut actor::Inputs::default(),
        (0, 0),
        im.unroll_len,
        &mut rng,
    )?;
    let shape = UnrollShape {
        unroll_len: im.unroll_len,
        n_envs: im.envs_per_actor,
        obs_len,
        n_tasks,
        n_actions: 3,
        action_dim: 0,
    };
    let ct8 = Learner {
        name: "ct8",
        payload: "ct8",
        trainer: trainer.as_mut(),
        unroll: &unroll,
        shape,
        im: &im,
    };
    learner_cases(ct8, &[1, 2, 4, 8], opts, figures)?;

    // The ProcGen learner (Nature CNN, masks on every layer) on ProcGen-sized unrolls.
    let mut pg = RunConfig::from_toml(PROCGEN).map_err(anyhow::Error::msg)?;
    pg.method = Method::MaskLc;
    // A 64×64×3 frame, then the previous reward and action (`procgen::curriculum`).
    let procgen_obs = 64 * 64 * 3 + 2;
    let mut pg_trainer = build_trainer(&pg, &CurriculumShape::discrete(12, 15, procgen_obs))?;
    pg_trainer.start_task(0)?;
    let mut pg_unroll = synthetic(pg.impala.unroll_len, pg.impala.envs_per_actor, procgen_obs);
    for (i, row) in pg_unroll.obs.chunks_mut(procgen_obs).enumerate() {
        row[procgen_obs - 2] = 0.0;
        row[procgen_obs - 1] = (i % 15) as f32;
    }
    let procgen = Learner {
        name: "procgen",
        payload: "procgen-sized",
        trainer: pg_trainer.as_mut(),
        unroll: &pg_unroll,
        shape: UnrollShape {
            unroll_len: pg.impala.unroll_len,
            n_envs: pg.impala.envs_per_actor,
            obs_len: procgen_obs,
            n_tasks: 12,
            n_actions: 15,
            action_dim: 0,
        },
        im: &pg.impala,
    };
    learner_cases(procgen, &[1, 2], opts, figures)
}

/// A learner to measure: its trainer, a representative unroll and the run's shapes.
struct Learner<'a> {
    name: &'static str,
    /// What its unrolls are called in the raw-delivery figures.
    payload: &'static str,
    trainer: &'a mut (dyn learner::trainer::TrainablePolicy + Send),
    unroll: &'a Unroll,
    shape: UnrollShape,
    im: &'a ImpalaRunConfig,
}

/// The learner's ceiling on unrolls already in memory, then its frames/s fed by each count
/// of `actors` over each transport, and the overhead against the ceiling; then the raw
/// delivery of its unrolls by 1 and 2 actors and the CPU that costs.
fn learner_cases(
    l: Learner<'_>,
    actors: &[usize],
    opts: BenchOpts,
    figures: &mut Vec<Figure>,
) -> anyhow::Result<()> {
    let Learner {
        name,
        payload,
        trainer,
        unroll,
        shape,
        im,
    } = l;
    let per_step = im.batch_size / im.envs_per_actor;
    let frames_per_step = (im.unroll_len * im.batch_size) as f64;
    let step_cfg = step_config(im);
    // The ceiling batches separate unrolls as the fed learner does (and `maskrl run`), so
    // that the gap between them is the transport alone.
    let in_memory = vec![unroll.clone(); per_step];
    let batch_of = |unrolls: &[Unroll]| Unroll::concat_envs(unrolls).map_err(anyhow::Error::msg);
    // Warm caches and allocations first: the first steps run ~40% slower.
    for _ in 0..3 {
        impala_step(trainer, &batch_of(&in_memory)?, &step_cfg)?;
    }
    // The ceiling is measured again right before each fed round, and each overhead is
    // against its own: this VM's speed drifts by tens of percent over a minute, far more
    // than the transport costs.
    let ceiling_of = |trainer: &mut (dyn learner::trainer::TrainablePolicy + Send)| {
        let start = Instant::now();
        let mut steps = 0u64;
        while steps < 3 || start.elapsed().as_secs_f64() < opts.seconds {
            impala_step(trainer, &batch_of(&in_memory)?, &step_cfg)?;
            steps += 1;
        }
        anyhow::Ok(steps as f64 * frames_per_step / start.elapsed().as_secs_f64())
    };
    let mut ceilings = Vec::new();
    let mut fed_cases = Vec::new();
    for (transport, n) in Transport::ALL
        .into_iter()
        .flat_map(|t| actors.iter().map(move |&n| (t, n)))
    {
        let mut rounds = Vec::with_capacity(ROUNDS);
        for _ in 0..ROUNDS {
            let ceiling = ceiling_of(trainer)?;
            ceilings.push(ceiling);
            let fed = feed(
                transport,
                shape,
                unroll,
                n,
                opts.seconds,
                |queue, senders| {
                    // The clock starts on a full queue: the actors' connecting and joining
                    // and their first unrolls are not the steady cost of feeding a learner.
                    wait_until_full(queue)?;
                    let (t0, mut steps) = (Instant::now(), 0u64);
                    while !senders.stop.load(Ordering::Relaxed)
                        && (steps < 3 || t0.elapsed().as_secs_f64() < opts.seconds)
                    {
                        let mut got = Vec::with_capacity(per_step);
                        while got.len() < per_step {
                            if let Ok(u) = queue.pop(0, 0, u64::MAX, Duration::from_millis(100)) {
                                got.push(u);
                            }
                        }
                        impala_step(trainer, &batch_of(&got)?, &step_cfg)?;
                        steps += 1;
                    }
                    Ok(steps as f64 * frames_per_step / t0.elapsed().as_secs_f64())
                },
            )?;
            rounds.push((1.0 - fed / ceiling, fed, ceiling));
        }
        rounds.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (overhead, fed, ceiling) = rounds[ROUNDS / 2];
        fed_cases.push(Figure {
            bench: "service",
            case: format!("{name} learner fed by {n} {} actor(s)", transport.name()),
            value: fed,
            unit: "frames/s",
            target: Some(Target::AtLeast(ceiling * (1.0 - MAX_OVERHEAD))),
            anchor: None,
        });
        fed_cases.push(Figure {
            bench: "service",
            case: format!(
                "{name} {} transport overhead, {n} actor(s)",
                transport.name()
            ),
            value: 100.0 * overhead,
            unit: "%",
            target: Some(Target::AtMost(100.0 * MAX_OVERHEAD)),
            anchor: None,
        });
    }
    // Raw delivery, no learner. The process does nothing else meanwhile, so its CPU time is
    // the transport's: both ends' encoding, copies, system calls and wake-ups. Priced at the
    // learner's ceiling rate (measured right before), that is the share of the machine the
    // transport takes to keep the learner fed: a ratio of two figures that this VM's drift
    // moves together, where it blurs the fed-versus-ceiling gap above.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let frames_per_unroll = (shape.unroll_len * shape.n_envs) as f64;
    let mut delivery_cases = Vec::new();
    for (transport, n) in Transport::ALL
        .into_iter()
        .flat_map(|t| [1, 2].map(|n| (t, n)))
    {
        let mut rounds = Vec::with_capacity(DELIVERY_ROUNDS);
        for _ in 0..DELIVERY_ROUNDS {
            let ceiling = ceiling_of(trainer)?;
            ceilings.push(ceiling);
            let (rate, cpu_per_unroll) = deliver(transport, shape, unroll, n, opts.seconds)?;
            let share = cpu_per_unroll * ceiling / frames_per_unroll / cores;
            rounds.push((share, rate, cpu_per_unroll));
        }
        rounds.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (share, rate, cpu_per_unroll) = rounds[DELIVERY_ROUNDS / 2];
        let via = transport.name();
        delivery_cases.extend([
            Figure {
                bench: "service",
                case: format!("{payload} unrolls delivered over {via}, {n} actor(s)"),
                value: rate,
                unit: "unrolls/s",
                target: None,
                anchor: None,
            },
            Figure {
                bench: "service",
                case: format!("{payload} {via} CPU per unroll, {n} actor(s)"),
                value: cpu_per_unroll * 1e6,
                unit: "µs",
                target: None,
                anchor: None,
            },
            Figure {
                bench: "service",
                case: format!("{name} {via} CPU at the learner ceiling, {n} actor(s), % of cores"),
                value: 100.0 * share,
                unit: "%",
                target: Some(Target::AtMost(100.0 * MAX_OVERHEAD)),
                anchor: None,
            },
        ]);
    }
    ceilings.sort_by(f64::total_cmp);
    figures.push(Figure {
        bench: "service",
        case: format!("{name} learner ceiling (unrolls in memory), median"),
        value: ceilings[ceilings.len() / 2],
        unit: "frames/s",
        target: None,
        anchor: None,
    });
    figures.extend(fed_cases);
    figures.extend(delivery_cases);
    Ok(())
}

/// `actors` senders deliver `unroll` to a queue that is only emptied: unrolls/s, and the
/// process's CPU seconds per unroll (without the senders' copies of the unroll).
fn deliver(
    transport: Transport,
    shape: UnrollShape,
    unroll: &Unroll,
    actors: usize,
    seconds: f64,
) -> anyhow::Result<(f64, f64)> {
    feed(
        transport,
        shape,
        unroll,
        actors,
        seconds,
        |queue, senders| {
            let (t0, mut n) = (Instant::now(), 0u64);
            let cpu0 = process_cpu().saturating_sub(senders.copy_cpu());
            while t0.elapsed().as_secs_f64() < seconds {
                if queue
                    .pop(0, 0, u64::MAX, Duration::from_millis(100))
                    .is_ok()
                {
                    n += 1;
                }
            }
            let cpu = (process_cpu().saturating_sub(senders.copy_cpu()) - cpu0).as_secs_f64();
            let n = n.max(1) as f64;
            Ok((n / t0.elapsed().as_secs_f64(), cpu / n))
        },
    )
}

/// Waits until the actors have filled `queue`.
fn wait_until_full(queue: &UnrollQueue) -> anyhow::Result<()> {
    const PATIENCE: Duration = Duration::from_secs(10);
    let deadline = Instant::now() + PATIENCE;
    while queue.len() < queue.capacity() {
        anyhow::ensure!(
            Instant::now() < deadline,
            "the actors filled {} of the queue's {} slots in {PATIENCE:?}",
            queue.len(),
            queue.capacity()
        );
        std::thread::sleep(Duration::from_micros(200));
    }
    Ok(())
}

/// CPU time (user and system) of the whole process so far.
fn process_cpu() -> Duration {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::uninit();
    // SAFETY: getrusage fills the struct it is given; RUSAGE_SELF is always valid.
    let usage = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr());
        usage.assume_init()
    };
    let tv = |t: libc::timeval| Duration::new(t.tv_sec as u64, t.tv_usec as u32 * 1000);
    tv(usage.ru_utime) + tv(usage.ru_stime)
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Transport {
    Grpc,
    Shm,
}

impl Transport {
    const ALL: [Transport; 2] = [Transport::Grpc, Transport::Shm];

    fn name(self) -> &'static str {
        match self {
            Transport::Grpc => "gRPC",
            Transport::Shm => "iceoryx2",
        }
    }
}

/// Serves a learner endpoint (and its shared-memory ingress), starts `actors` sender
/// threads resending `unroll` over `transport`, and runs `consume` on the learner's queue;
/// returns what `consume` measured.
fn feed<T>(
    transport: Transport,
    shape: UnrollShape,
    unroll: &Unroll,
    actors: usize,
    seconds: f64,
    consume: impl FnOnce(&UnrollQueue, &Senders) -> anyhow::Result<T>,
) -> anyhow::Result<T> {
    let queue = Arc::new(UnrollQueue::new(16));
    let policy = Arc::new(PolicyBoard::default());
    policy.publish(
        Head {
            state: RunState::Training,
            ..Head::default()
        },
        None,
        Default::default(),
    );
    let admission = Arc::new(Admission::new());
    let ingress = match transport {
        Transport::Grpc => None,
        Transport::Shm => Some(Ingress::start(
            "bench",
            IngressTarget {
                queue: queue.clone(),
                policy: policy.clone(),
                admission: admission.clone(),
                shape,
                room_patience: DEFAULT_ROOM_PATIENCE,
            },
        )?),
    };
    let endpoint = LearnerEndpoint {
        queue: queue.clone(),
        policy,
        evals: Arc::new(EvalBoard::new(1)),
        gauges: Arc::new(LearnerGauges::default()),
        admission,
        shape,
        join: JoinInfo {
            config_toml: String::new(),
            envs_per_actor: shape.n_envs,
            unroll_len: shape.unroll_len,
            run_id: "bench".into(),
            shm_service: ingress.as_ref().map(|i| i.service().to_owned()),
            ppo_shards: 0,
        },
        token: None,
        tls: None,
        checkpoint: Default::default(),
        room_patience: DEFAULT_ROOM_PATIENCE,
    };
    let server = serve(endpoint, "127.0.0.1:0".parse()?)?;
    let addr = server.addr().to_string();
    let senders_state = Senders::default();
    let deadline = Instant::now() + Duration::from_secs_f64(seconds * 2.0 + 5.0);
    std::thread::scope(|scope| -> anyhow::Result<T> {
        let senders: Vec<_> = (0..actors)
            .map(|_| {
                let (addr, state) = (&addr, &senders_state);
                scope.spawn(move || -> anyhow::Result<()> {
                    let pump = |sink: &mut dyn UnrollSink| -> anyhow::Result<()> {
                        while !state.stop.load(Ordering::Relaxed) && Instant::now() < deadline {
                            // A real actor moves the unroll it collected into the sink; the
                            // copy made here is the bench's, and its CPU is kept apart.
                            let t0 = thread_cpu();
                            let copy = unroll.clone();
                            let ns = (thread_cpu() - t0).as_nanos() as u64;
                            state.copy_cpu_ns.fetch_add(ns, Ordering::Relaxed);
                            sink.send(copy, 0)?;
                        }
                        Ok(())
                    };
                    let link =
                        LearnerLink::connect(addr, &Default::default(), Duration::from_secs(5))?;
                    match transport {
                        Transport::Grpc => {
                            let join = link.join("bench", "grpc")?;
                            let mut sink = link.unroll_sink(&join);
                            pump(&mut sink)?;
                            sink.finish()?;
                        }
                        Transport::Shm => {
                            let join = link.join("bench", "shm")?;
                            pump(&mut ShmUnrollSink::open(&join)?)?;
                        }
                    }
                    Ok(())
                })
            })
            .collect();
        let measured = consume(&queue, &senders_state);
        senders_state.stop.store(true, Ordering::Relaxed);
        // Senders may wait on a full queue; make room until they are gone.
        while senders.iter().any(|s| !s.is_finished()) {
            let _ = queue.pop(0, 0, u64::MAX, Duration::from_millis(10));
        }
        for s in senders {
            s.join()
                .map_err(|_| anyhow::anyhow!("a sender thread panicked"))??;
        }
        measured
    })
}

/// What the sender threads of [`feed`] share with its consumer.
#[derive(Default)]
struct Senders {
    /// Set when the consumer is done.
    stop: AtomicBool,
    /// CPU the senders spent copying the unroll they resend (not the transport's).
    copy_cpu_ns: AtomicU64,
}

impl Senders {
    fn copy_cpu(&self) -> Duration {
        Duration::from_nanos(self.copy_cpu_ns.load(Ordering::Relaxed))
    }
}

/// CPU time of the calling thread so far.
fn thread_cpu() -> Duration {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given; the clock id is valid on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

/// An unroll of `obs_len`-wide observations (values do not matter to the transport).
fn synthetic(unroll_len: usize, n_envs: usize, obs_len: usize) -> Unroll {
    let steps = unroll_len * n_envs;
    Unroll {
        task: 0,
        policy_version: 0,
        unroll_len,
        n_envs,
        obs_len,
        obs: (0..(unroll_len + 1) * n_envs * obs_len)
            .map(|i| (i % 256) as f32)
            .collect(),
        actions: (0..steps).map(|i| i % 3).collect(),
        action_dim: 0,
        continuous_actions: Vec::new(),
        normaliser: None,
        log_probs: vec![-1.1; steps],
        values: vec![0.0; (unroll_len + 1) * n_envs],
        rewards: vec![0.0; steps],
        dones: vec![false; steps],
        episode_returns: Vec::new(),
        episode_envs: Vec::new(),
        logits: Vec::new(),
        lead_logits: Vec::new(),
        lead_values: Vec::new(),
    }
}
