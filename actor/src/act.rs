//! The actor loop (SPEC §4.1): follow the learner's head, act with its newest policy, send
//! unrolls, until the curriculum is finished. The same loop runs as an in-process thread
//! (`maskrl run`) and as a process (`maskrl actor`); only its links differ.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use envs::{EnvError, VecEnv, derive_seed, registry};
use nn::Policy;
use transport::TransportError;
use transport::board::{Head, RunState};
use transport::link::{PolicySource, UnrollSink};
use transport::tape::{TaskTape, fingerprint};

use crate::{Inputs, collect_unroll};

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
    #[error("actor {index}: replaying the task tape: {reason}")]
    Replay { index: u64, reason: String },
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
    /// Seeds the noise of a Gaussian policy's steps ([`Inputs`]).
    noise_seed: u64,
    inputs: Inputs,
}

/// Runs until the learner says the curriculum is finished (Ok) or `stop` is set.
pub fn run(
    spec: &ActorSpec,
    source: &mut dyn PolicySource,
    sink: &mut dyn UnrollSink,
    stop: &AtomicBool,
) -> Result<ActorReport, ActorError> {
    let mut report = ActorReport::default();
    run_counting(spec, source, sink, stop, &mut report)?;
    Ok(report)
}

/// [`run`], adding what it sends to `report` as it goes, so that what a lost link's
/// incarnation sent is counted too (a process actor's totals over its incarnations).
pub fn run_counting(
    spec: &ActorSpec,
    source: &mut dyn PolicySource,
    sink: &mut dyn UnrollSink,
    stop: &AtomicBool,
    report: &mut ActorReport,
) -> Result<(), ActorError> {
    // Whether the sink holds room for the next unroll (taken before it is collected).
    let mut reserved = false;
    let outcome = act(spec, source, sink, stop, report, &mut reserved);
    if reserved {
        // Stopped or failed between taking room and filling it: the room goes back, so
        // the actors that go on keep the queue's whole capacity.
        sink.release();
    }
    outcome
}

/// [`run_counting`]'s loop; `reserved` says, when it returns, whether `sink` still holds room.
fn act(
    spec: &ActorSpec,
    source: &mut dyn PolicySource,
    sink: &mut dyn UnrollSink,
    stop: &AtomicBool,
    report: &mut ActorReport,
    reserved: &mut bool,
) -> Result<(), ActorError> {
    let index = spec.index;
    let link = |source| ActorError::Link { index, source };
    let mut head = Head::default();
    let mut policy: Option<Arc<dyn Policy>> = None;
    let mut visit: Option<Visit> = None;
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
            let mut v =
                open_visit(spec, &head).map_err(|source| ActorError::Env { index, source })?;
            let mut replayed = None;
            if let Some(shard) = spec.sync {
                let tape = source.tape(head.position, shard.index).map_err(link)?;
                if let Some(tape) = tape.filter(|t| t.steps() > 0) {
                    replay(&mut v, &tape).map_err(|reason| ActorError::Replay { index, reason })?;
                    replayed = Some(tape);
                }
            }
            let inputs = match &replayed {
                Some(tape) => Inputs::resumed(p.as_ref(), &v.venv, v.noise_seed, tape.steps()),
                None => Inputs::fresh(p.as_ref(), &v.venv, v.noise_seed),
            };
            v.inputs = inputs.map_err(|source| ActorError::Policy { index, source })?;
            // IMPALA learners may replay the whole behaviour policy (CLEAR's cloning).
            v.inputs.keep_logits = spec.sync.is_none();
            if let Some(tape) = &replayed {
                landed(&v, tape).map_err(|reason| ActorError::Replay { index, reason })?;
            }
            visit = Some(v);
        }
        if !*reserved {
            // Room first, then the newest policy (back at the top): an unroll waits for a
            // slot before it starts, as torchbeast's actors wait for a free buffer, instead
            // of aging in a full queue after it was collected.
            match sink.reserve() {
                Ok(()) => {}
                Err(TransportError::RunFinished) => break,
                Err(_) if stop.load(Ordering::Relaxed) => break,
                Err(e) => return Err(link(e)),
            }
            *reserved = true;
            continue;
        }
        let v = visit.as_mut().expect("opened above");
        let unroll = collect_unroll(
            p.as_ref(),
            &mut v.venv,
            &mut v.inputs,
            (v.task, head.version),
            spec.unroll_len,
            &mut v.rng,
        )
        .map_err(|source| ActorError::Policy { index, source })?;
        let frames = (unroll.unroll_len * unroll.n_envs) as u64;
        *reserved = false;
        match sink.send(unroll, head.position) {
            Ok(()) => {}
            // The learner ended the run while this unroll waited for room (a full queue at
            // the last step), or was told to stop and closed its queue: the end, not a loss.
            Err(TransportError::RunFinished) => break,
            Err(_) if stop.load(Ordering::Relaxed) => break,
            Err(e) => return Err(link(e)),
        }
        acted = Some((head.position, head.version));
        report.unrolls += 1;
        report.frames += frames;
    }
    Ok(())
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
        noise_seed: derive_seed(seed, 3),
        inputs: Inputs::default(),
    })
}

/// Steps a fresh visit's environments through `tape` (the shard's actions so far) and
/// advances its sampling stream as acting did: one uniform draw per discrete action
/// (`Categorical::sample`), none for continuous ones. [`landed`] then checks that the
/// environments are where the tape says they were.
fn replay(visit: &mut Visit, tape: &TaskTape) -> Result<(), String> {
    let n = visit.venv.len();
    if tape.n_envs as usize != n {
        return Err(format!(
            "the tape has {} environments, the actor steps {n}",
            tape.n_envs
        ));
    }
    let mut step = vec![0usize; n];
    for chunk in tape.actions().chunks_exact(n) {
        for (s, &a) in step.iter_mut().zip(chunk) {
            *s = usize::from(a);
            let _: f32 = visit.rng.random();
        }
        visit.venv.step_discrete(&step);
    }
    // Continuous actions since the environments last all started afresh (their noise is
    // drawn per step, so no stream advances).
    let (values, dim) = tape.continuous_actions();
    for chunk in values.chunks_exact((n * dim).max(1)) {
        visit.venv.step_continuous(chunk);
    }
    Ok(())
}

/// Whether a replayed visit is where the learner's was: its observations as the policy
/// takes them (normalised where they are: the tape's fingerprint is of the unroll's rows).
fn landed(visit: &Visit, tape: &TaskTape) -> Result<(), String> {
    if fingerprint(visit.inputs.rows(&visit.venv), visit.venv.first()) != tape.obs_fingerprint() {
        return Err(format!(
            "{} steps did not reach the learner's environments (the environments are not \
             deterministic, or this build steps them differently)",
            tape.steps()
        ));
    }
    tracing::info!(
        position = tape.position,
        shard = tape.shard,
        steps = tape.steps(),
        "task visit replayed from its tape"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array1, Array2, ArrayView2};
    use transport::board::PolicyBoard;

    /// A policy for CT8's observation rows: uniform logits and zero values, or (`Broken`)
    /// an error at every step.
    enum Stub {
        Uniform,
        Broken,
    }
    use Stub::{Broken, Uniform};

    impl Policy for Stub {
        fn obs_dim(&self) -> usize {
            152
        }
        fn n_actions(&self) -> usize {
            3
        }
        fn infer(
            &self,
            _task: usize,
            obs: ArrayView2<'_, f32>,
        ) -> nn::Result<(Array2<f32>, Array1<f32>)> {
            match self {
                Uniform => Ok((Array2::zeros((obs.nrows(), 3)), Array1::zeros(obs.nrows()))),
                Broken => Err(nn::Error::shape(
                    "obs",
                    &[obs.nrows(), 0],
                    &[obs.nrows(), 152],
                )),
            }
        }
    }

    /// Takes `room` unrolls, then fails as a dropped connection does (or, with `finish`,
    /// takes one more and announces the end of the run on that board instead).
    struct Limited {
        room: usize,
        finish: Option<Arc<PolicyBoard>>,
    }

    impl UnrollSink for Limited {
        fn send(
            &mut self,
            _unroll: transport::Unroll,
            _position: u32,
        ) -> Result<(), TransportError> {
            if self.room == 0 {
                return match &self.finish {
                    Some(board) => {
                        board.set_state(RunState::Finished);
                        Ok(())
                    }
                    None => Err(TransportError::Closed("the test's stream")),
                };
            }
            self.room -= 1;
            Ok(())
        }
    }

    /// A board training task 0 with the uniform policy.
    fn training_board() -> Arc<PolicyBoard> {
        let board = Arc::new(PolicyBoard::default());
        let head = Head {
            state: RunState::Training,
            ..Head::default()
        };
        board.publish(head, Some(Arc::new(Uniform)), Default::default());
        board
    }

    /// An IMPALA actor of 2 CT8 envs and unrolls of 5 steps.
    fn ct8_spec() -> ActorSpec {
        ActorSpec {
            curriculum: "ct8".into(),
            envs_per_actor: 2,
            unroll_len: 5,
            seed: 1,
            index: 0,
            sync: None,
        }
    }

    /// A replayed tape lands a fresh visit where acting left it, environments and sampling
    /// stream alike; another task's environments do not replay to it.
    #[test]
    fn a_replayed_tape_rebuilds_the_visit_exactly() {
        let spec = ActorSpec {
            sync: Some(Shard { index: 0, count: 1 }),
            ..ct8_spec()
        };
        let head = Head {
            position: 3,
            task: 1,
            state: RunState::Training,
            ..Head::default()
        };
        let mut acted = open_visit(&spec, &head).unwrap();
        let mut tape = TaskTape::new(3, 0, 2);
        for version in 0..4 {
            let u = collect_unroll(
                &Uniform,
                &mut acted.venv,
                &mut Inputs::default(),
                (1, version),
                5,
                &mut acted.rng,
            );
            tape.record(&u.unwrap()).unwrap();
        }
        let mut replayed = open_visit(&spec, &head).unwrap();
        replay(&mut replayed, &tape).unwrap();
        assert_eq!(replayed.venv.obs(), acted.venv.obs());
        assert_eq!(replayed.venv.first(), acted.venv.first());
        assert_eq!(replayed.rng, acted.rng);

        landed(&replayed, &tape).unwrap();

        let other_task = Head { task: 2, ..head };
        let mut wrong = open_visit(&spec, &other_task).unwrap();
        replay(&mut wrong, &tape).unwrap();
        let err = landed(&wrong, &tape).unwrap_err();
        assert!(err.contains("did not reach"), "{err}");
        let mut narrow = open_visit(
            &ActorSpec {
                envs_per_actor: 1,
                ..spec
            },
            &head,
        )
        .unwrap();
        assert!(replay(&mut narrow, &tape).is_err());
    }

    #[test]
    fn a_lost_links_unrolls_count_towards_the_actors_totals() {
        let board = training_board();
        let spec = ct8_spec();
        let stop = AtomicBool::new(false);
        let mut sent = ActorReport::default();
        let mut lost = Limited {
            room: 3,
            finish: None,
        };
        let err = run_counting(&spec, &mut board.clone(), &mut lost, &stop, &mut sent);
        assert!(matches!(err, Err(ActorError::Link { .. })), "{err:?}");
        assert_eq!(
            sent,
            ActorReport {
                unrolls: 3,
                frames: 30
            }
        );
        // The next incarnation adds to the same totals; the unroll that finished the run was
        // taken by the sink too.
        let mut last = Limited {
            room: 2,
            finish: Some(board.clone()),
        };
        run_counting(&spec, &mut board.clone(), &mut last, &stop, &mut sent).unwrap();
        assert_eq!(
            sent,
            ActorReport {
                unrolls: 6,
                frames: 60
            }
        );
        assert_eq!(
            run(&spec, &mut board.clone(), &mut last, &stop).unwrap(),
            ActorReport::default()
        );
    }

    /// An actor that fails after taking room in the queue (its policy errs mid-unroll)
    /// gives the room back: the queue's one slot is free for the next actor.
    #[test]
    fn an_actor_that_fails_holding_a_slot_gives_it_back() {
        let board = Arc::new(PolicyBoard::default());
        let head = Head {
            state: RunState::Training,
            ..Head::default()
        };
        board.publish(head, Some(Arc::new(Broken)), Default::default());
        let queue = Arc::new(transport::queue::UnrollQueue::new(1));
        let stop = AtomicBool::new(false);
        let err = run(&ct8_spec(), &mut board.clone(), &mut queue.clone(), &stop);
        assert!(matches!(err, Err(ActorError::Policy { .. })), "{err:?}");
        let (tx, rx) = std::sync::mpsc::channel();
        let q = queue.clone();
        std::thread::spawn(move || tx.send(transport::queue::UnrollQueue::reserve(&q)));
        let taken = rx.recv_timeout(Duration::from_secs(10));
        queue.close(); // wakes a reserve that waits on a leaked slot
        assert_eq!(taken, Ok(true), "the failed actor kept its slot");
    }

    /// `maskrl run`'s IMPALA actors wait on a full queue while the learner ends the run
    /// (sets `Finished`, tells them to stop, closes the queue): that is the end, not a
    /// failure that fails the run.
    #[test]
    fn an_actor_waiting_on_a_full_queue_when_the_run_stops_ends_cleanly() {
        let board = training_board();
        let queue = Arc::new(transport::queue::UnrollQueue::new(1));
        let spec = ct8_spec();
        let stop = AtomicBool::new(false);
        let report = std::thread::scope(|scope| {
            let (mut source, mut sink) = (board.clone(), queue.clone());
            let (spec, stop) = (&spec, &stop);
            let actor = scope.spawn(move || run(spec, &mut source, &mut sink, stop));
            while queue.is_empty() {
                std::thread::sleep(Duration::from_millis(5));
            }
            std::thread::sleep(Duration::from_millis(100)); // the next one waits for room
            board.set_state(RunState::Finished);
            stop.store(true, Ordering::Relaxed);
            queue.close();
            actor.join().unwrap()
        });
        // The unroll the queue refused is not counted.
        assert_eq!(report.unwrap().unrolls, 1);
    }
}
