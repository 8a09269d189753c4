//! The actor loop (SPEC §4.1): follow the learner's head, act with its newest policy, send
//! unrolls, until the curriculum is finished. The same loop runs as an in-process thread
//! (`maskrl run`) and as a process (`maskrl actor`); only its links differ.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use rand::SeedableRng;
use rand_pcg::Pcg64;

use envs::{EnvError, VecEnv, derive_seed, registry};
use nn::Policy;
use transport::TransportError;
use transport::board::{Head, RunState};
use transport::link::{PolicySource, UnrollSink};

use crate::collect_unroll;

/// How long to wait on the learner while there is nothing to act on.
const IDLE_WAIT: Duration = Duration::from_millis(500);

/// Who the actor is within the run.
#[derive(Clone, Debug)]
pub struct ActorSpec {
    /// The curriculum's registry name (`ct8`, `procgen`, …).
    pub curriculum: String,
    pub envs_per_actor: usize,
    pub unroll_len: usize,
    /// The run seed: the environments of a task visit are seeded from (seed, position,
    /// actor index), the same in every process.
    pub seed: u64,
    /// The actor's index among the run's actors (its env and sampling streams).
    pub index: u64,
    /// PPO: act once per published version, as this shard of the workers. `None`: IMPALA,
    /// act continuously with the newest policy.
    pub sync: Option<Shard>,
}

/// One slice of PPO's workers: shard `index` of `count`, each `envs_per_actor` wide.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

/// Why the actor stopped early.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("actor {index}: environment: {source}")]
    Env { index: u64, source: EnvError },
    #[error("actor {index}: policy: {source}")]
    Policy { index: u64, source: nn::Error },
    #[error("actor {index}: link: {source}")]
    Link { index: u64, source: TransportError },
}

/// What the actor did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ActorReport {
    pub unrolls: u64,
    pub frames: u64,
}

/// The environments of one task visit.
struct Visit {
    position: u32,
    task: usize,
    venv: VecEnv,
    rng: Pcg64,
}

/// Runs until the learner says the curriculum is finished (Ok) or `stop` is set.
pub fn run(
    spec: &ActorSpec,
    source: &mut dyn PolicySource,
    sink: &mut dyn UnrollSink,
    stop: &AtomicBool,
) -> Result<ActorReport, ActorError> {
    let index = spec.index;
    let link = |source| ActorError::Link { index, source };
    let mut head = Head::default();
    let mut policy: Option<Arc<dyn Policy>> = None;
    let mut visit: Option<Visit> = None;
    let mut report = ActorReport::default();
    // PPO: the (position, version) last acted on; the next rollout waits for a newer one.
    let mut acted: Option<(u32, u64)> = None;
    let done_with = |head: &Head, acted: Option<(u32, u64)>| {
        spec.sync.is_some() && acted == Some((head.position, head.version))
    };
    while !stop.load(Ordering::Relaxed) {
        let acting =
            head.state == RunState::Training && policy.is_some() && !done_with(&head, acted);
        // Once acting, take whatever is newer without waiting (the learner publishes after
        // every step); otherwise wait for the learner to move.
        let wait = if acting { Duration::ZERO } else { IDLE_WAIT };
        if let Some((newer, p)) = source.newer(head.generation, wait).map_err(link)? {
            head = newer;
            if p.is_some() {
                policy = p;
            }
        }
        match head.state {
            RunState::Finished => break,
            RunState::Training => {}
            RunState::Starting | RunState::Switching => continue,
        }
        if done_with(&head, acted) {
            continue;
        }
        let Some(p) = policy.as_ref() else { continue };
        if visit.as_ref().map(|v| v.position) != Some(head.position) {
            visit =
                Some(open_visit(spec, &head).map_err(|source| ActorError::Env { index, source })?);
        }
        let v = visit.as_mut().expect("opened above");
        let unroll = collect_unroll(
            p.as_ref(),
            &mut v.venv,
            v.task,
            head.version,
            spec.unroll_len,
            &mut v.rng,
        )
        .map_err(|source| ActorError::Policy { index, source })?;
        report.frames += (unroll.unroll_len * unroll.n_envs) as u64;
        sink.send(unroll, head.position).map_err(link)?;
        acted = Some((head.position, head.version));
        report.unrolls += 1;
    }
    Ok(report)
}

/// Fresh environments for the visit at `head.position`, seeded as every process seeds them.
fn open_visit(spec: &ActorSpec, head: &Head) -> Result<Visit, EnvError> {
    let visit_seed = derive_seed(spec.seed, u64::from(head.position));
    let seed = match spec.sync {
        // The embedded PPO loop's streams: one shard is `maskrl run`, number for number.
        Some(Shard { count: 1, .. }) => visit_seed,
        Some(shard) => derive_seed(visit_seed, 100 + u64::from(shard.index)),
        None => derive_seed(visit_seed, 100 + spec.index),
    };
    let envs = (0..spec.envs_per_actor)
        .map(|_| registry::make(&spec.curriculum))
        .collect::<Result<Vec<_>, _>>()?;
    let mut venv = VecEnv::new(envs, seed);
    venv.set_task(head.task)?;
    tracing::debug!(
        actor = spec.index,
        task = head.task,
        position = head.position,
        "new task visit"
    );
    Ok(Visit {
        position: head.position,
        task: head.task,
        venv,
        rng: Pcg64::seed_from_u64(derive_seed(seed, 1)),
    })
}
