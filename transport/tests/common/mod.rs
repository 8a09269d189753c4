//! What the transport tests share: a learner endpoint with a published policy (version 5,
//! task 1 at position 1) and unrolls of its shape.
#![allow(dead_code)] // each test binary uses its own part

use std::sync::{Arc, Mutex};
use std::time::Duration;

use transport::Unroll;
use transport::admission::Admission;
use transport::board::{EvalBoard, Head, PolicyBoard, RunState};
use transport::codec::UnrollShape;
use transport::grpc::client::LearnerLink;
use transport::grpc::server::{JoinInfo, LearnerEndpoint, LearnerGauges, serve};
use transport::queue::UnrollQueue;

pub const SHAPE: UnrollShape = UnrollShape {
    unroll_len: 2,
    n_envs: 2,
    obs_len: 3,
    n_tasks: 4,
    n_actions: 3,
    action_dim: 0,
};

pub fn endpoint(capacity: usize, token: Option<&str>) -> LearnerEndpoint {
    let policy = Arc::new(PolicyBoard::default());
    policy.publish(
        Head {
            version: 5,
            state: RunState::Training,
            task: 1,
            position: 1,
            ..Head::default()
        },
        None,
        bytes::Bytes::from_static(b"weights"),
    );
    LearnerEndpoint {
        queue: Arc::new(UnrollQueue::new(capacity)),
        policy,
        evals: Arc::new(EvalBoard::new(4)),
        gauges: Arc::new(LearnerGauges::default()),
        admission: Arc::new(Admission::new()),
        shape: SHAPE,
        join: JoinInfo {
            config_toml: "curriculum = 'ct8'".into(),
            envs_per_actor: SHAPE.n_envs,
            unroll_len: SHAPE.unroll_len,
            run_id: "test-run".into(),
            shm_service: None,
            ppo_shards: 0,
        },
        token: token.map(str::to_owned),
        tls: None,
        checkpoint: Arc::new(Mutex::new(None)),
        room_patience: transport::grpc::server::DEFAULT_ROOM_PATIENCE,
    }
}

pub fn unroll(version: u64) -> Unroll {
    let (t, n, d) = (SHAPE.unroll_len, SHAPE.n_envs, SHAPE.obs_len);
    Unroll {
        task: 1,
        policy_version: version,
        unroll_len: t,
        n_envs: n,
        obs_len: d,
        obs: vec![0.5; (t + 1) * n * d],
        actions: vec![0, 1, 2, 1],
        action_dim: 0,
        continuous_actions: Vec::new(),
        normaliser: None,
        log_probs: vec![-1.0; t * n],
        values: vec![0.0; (t + 1) * n],
        rewards: vec![0.0, 1.0, 0.0, 0.0],
        dones: vec![false, true, false, false],
        episode_returns: vec![1.0],
        episode_envs: vec![1],
        // Behaviour logits travel as IMPALA actors send them.
        logits: (0..t * n * SHAPE.n_actions)
            .map(|i| i as f32 * 0.1)
            .collect(),
        lead_logits: vec![0.0; n * SHAPE.n_actions],
        lead_values: vec![0.0; n],
    }
}

pub fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    for _ in 0..200 {
        if f() {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("timed out waiting for {what}");
}

/// Serves `ep` on a free loopback port and connects a client without credentials.
pub fn serve_and_connect(ep: &LearnerEndpoint) -> (transport::grpc::Server, LearnerLink) {
    let server = serve(ep.clone(), "127.0.0.1:0".parse().unwrap()).unwrap();
    let link = LearnerLink::connect(
        &server.addr().to_string(),
        &Default::default(),
        Duration::from_secs(5),
    )
    .unwrap();
    (server, link)
}

/// A learner slower than its actors: pops `n` unrolls of position 1, one every 5 ms, and
/// returns their versions (fewer if some never come), checking that the queue never holds
/// more than its capacity.
pub fn slow_consumer(queue: &Arc<UnrollQueue>, n: usize) -> std::thread::JoinHandle<Vec<u64>> {
    let queue = queue.clone();
    std::thread::spawn(move || {
        let mut got = Vec::new();
        while got.len() < n {
            std::thread::sleep(Duration::from_millis(5));
            match queue.pop(1, 5, u64::MAX, Duration::from_secs(3)) {
                Ok(u) => got.push(u.policy_version),
                Err(_) => break, // what was dropped never comes
            }
            assert!(queue.len() <= queue.capacity());
        }
        got
    })
}

/// Checks that two actors flooding a queue, told apart by the versions 5 and 4 they send,
/// each had at least a quarter of the 60 unrolls `got`.
pub fn assert_both_had_turns(got: &[u64]) {
    assert_eq!(got.len(), 60);
    for version in [5, 4] {
        let share = got.iter().filter(|&&v| v == version).count();
        assert!(share >= 15, "version {version}: {share} of 60: {got:?}");
    }
}
