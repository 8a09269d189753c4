//! The shared-memory ingress through iceoryx2 between real ports (one process, several
//! nodes): unrolls arrive bit for bit beside the gRPC ones, under the same admission; a full
//! queue holds a fast actor back, actors flooding it take turns, and an actor whose learner
//! is gone or stuck neither blocks for long nor fails.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use transport::board::RunState;
use transport::grpc::Server;
use transport::grpc::client::LearnerLink;
use transport::grpc::server::LearnerEndpoint;
use transport::link::UnrollSink;
use transport::shm::{Ingress, IngressTarget, ShmUnrollSink};

use common::{
    assert_both_had_turns, endpoint, serve_and_connect, slow_consumer, unroll, wait_until,
};

fn ingress(ep: &LearnerEndpoint) -> Ingress {
    Ingress::start(
        "test-run",
        IngressTarget {
            queue: ep.queue.clone(),
            policy: ep.policy.clone(),
            admission: ep.admission.clone(),
            shape: ep.shape,
            room_patience: ep.room_patience,
        },
    )
    .unwrap()
}

/// Serves `ep` with a shared-memory ingress that its joins name, and connects a client.
fn serve_with_shm(mut ep: LearnerEndpoint) -> (LearnerEndpoint, Ingress, Server, LearnerLink) {
    let shm = ingress(&ep);
    ep.join.shm_service = Some(shm.service().to_owned());
    let (server, link) = serve_and_connect(&ep);
    (ep, shm, server, link)
}

#[test]
fn shm_and_grpc_actors_feed_one_queue_under_one_admission() {
    let (ep, shm, _server, link) = serve_with_shm(endpoint(64, None));

    let join = link.join("shm-actor", "shm").unwrap();
    assert_eq!(join.shm_service, shm.service());
    let mut sink = ShmUnrollSink::open(&join).unwrap();
    for version in [5, 4, 3] {
        sink.send(unroll(version), 1).unwrap();
    }
    let grpc_join = link.join("grpc-actor", "grpc").unwrap();
    let mut grpc = link.unroll_sink(&grpc_join);
    grpc.send(unroll(2), 1).unwrap();
    assert_eq!(grpc.finish().unwrap().accepted, 1);

    wait_until("four unrolls", || ep.queue.len() == 4);
    let c = &ep.queue.counters;
    assert_eq!(c.accepted.load(Ordering::Relaxed), 4);
    assert_eq!(c.rejected.load(Ordering::Relaxed), 0);
    let mut versions: Vec<u64> = (0..4)
        .map(|_| {
            let got = ep.queue.pop(1, 5, 10, Duration::ZERO).unwrap();
            assert_eq!(got, unroll(got.policy_version), "bit for bit");
            got.policy_version
        })
        .collect();
    versions.sort();
    assert_eq!(versions, [2, 3, 4, 5]);
    wait_until("the publisher counted", || ep.admission.connected() == 1);

    // A version the learner never published is refused and counted; the ingress goes on.
    sink.send(unroll(9), 1).unwrap();
    sink.send(unroll(5), 1).unwrap();
    wait_until("the refusal", || c.rejected.load(Ordering::Relaxed) == 1);
    wait_until("the next unroll", || ep.queue.len() == 1);

    // An actor that never joined (another learner's incarnation, say) is refused.
    let mut stranger = join.clone();
    stranger.actor_id = 999;
    let mut forged = ShmUnrollSink::open(&stranger).unwrap();
    forged.send(unroll(5), 1).unwrap();
    wait_until("the stranger's refusal", || {
        c.rejected.load(Ordering::Relaxed) == 2
    });
    sink.send(unroll(5), 1).unwrap();
    wait_until("the joined actor's next", || ep.queue.len() == 2);
}

#[test]
fn a_learner_without_shm_is_named_and_a_gone_learner_does_not_block_the_actor() {
    let ep = endpoint(64, None);
    let (_server, link) = serve_and_connect(&ep);
    let join = link.join("shm-actor", "shm").unwrap();
    let err = ShmUnrollSink::open(&join).err().unwrap();
    assert!(err.to_string().contains("shm_service"), "{err}");

    let shm = ingress(&ep);
    let mut join = join;
    join.shm_service = shm.service().to_owned();
    let mut sink = ShmUnrollSink::open(&join).unwrap();
    sink.send(unroll(5), 1).unwrap();
    wait_until("the unroll", || ep.queue.len() == 1);
    drop(shm);
    let t0 = std::time::Instant::now();
    for _ in 0..100 {
        sink.send(unroll(5), 1).unwrap();
    }
    assert!(t0.elapsed() < Duration::from_secs(5), "sends blocked");
    assert_eq!(ep.queue.len(), 1);
}

#[test]
fn a_full_queue_holds_a_fast_shm_actor_back_and_drops_nothing() {
    let (ep, _shm, _server, link) = serve_with_shm(endpoint(2, None));
    let join = link.join("fast", "shm").unwrap();
    let consumer = slow_consumer(&ep.queue, 30);
    let mut sink = ShmUnrollSink::open(&join).unwrap();
    let t0 = std::time::Instant::now();
    // Versions up to the published 5, so that the order can be checked too.
    for v in 0..30 {
        sink.send(unroll(v % 6), 1).unwrap();
    }
    // Queue, the ingress's hand and the buffer hold five: the rest waited for the consumer.
    assert!(
        t0.elapsed() >= Duration::from_millis(100),
        "{:?}",
        t0.elapsed()
    );
    let expected: Vec<u64> = (0..30).map(|v| v % 6).collect();
    assert_eq!(consumer.join().unwrap(), expected);
    assert_eq!(ep.queue.counters.dropped_oldest.load(Ordering::Relaxed), 0);
}

/// Two actors flooding a learner-bound queue take turns: neither's unrolls wait out their
/// patience behind the other's (iceoryx2 hands out the first publisher's samples first).
#[test]
fn shm_actors_on_a_learner_bound_queue_take_turns() {
    let (ep, shm, _server, link) = serve_with_shm(endpoint(2, None));
    let stop = AtomicBool::new(false);
    let (got, undelivered) = std::thread::scope(|s| {
        // The actors tell themselves apart by the version they send.
        let actors: Vec<_> = [("first", 5), ("second", 4)]
            .map(|(name, version)| {
                let (join, stop) = (link.join(name, "shm").unwrap(), &stop);
                s.spawn(move || {
                    let mut sink = ShmUnrollSink::open(&join).unwrap();
                    while !stop.load(Ordering::Relaxed) {
                        sink.send(unroll(version), 1).unwrap();
                    }
                    sink.undelivered()
                })
            })
            .into();
        let got = slow_consumer(&ep.queue, 60).join().unwrap();
        stop.store(true, Ordering::Relaxed);
        ep.queue.close();
        let undelivered: Vec<u64> = actors.into_iter().map(|a| a.join().unwrap()).collect();
        (got, undelivered)
    });
    assert_both_had_turns(&got);
    assert_eq!(undelivered, [0, 0]);
    drop(shm);
}

/// A learner whose queue of one is full and takes nothing more, its ingress waiting (as
/// good as) forever for room, and the shm actor that filled it.
fn full_queue_of_one() -> (LearnerEndpoint, Ingress, Server, ShmUnrollSink) {
    let mut ep = endpoint(1, None);
    ep.room_patience = Duration::from_secs(60);
    let (ep, shm, server, link) = serve_with_shm(ep);
    let join = link.join("stuck", "shm").unwrap();
    let mut sink = ShmUnrollSink::open(&join).unwrap();
    sink.send(unroll(5), 1).unwrap();
    wait_until("the first unroll", || ep.queue.len() == 1);
    (ep, shm, server, sink)
}

/// When the curriculum ends, an actor whose buffer is full sees its unrolls go (the ingress
/// drains until it is stopped) instead of an ingress that vanished, and learns of the end
/// from the policy board.
#[test]
fn the_end_of_the_run_lets_a_waiting_shm_actor_go() {
    let (ep, shm, _server, mut sink) = full_queue_of_one();
    // The ingress holds the next, waiting for room; the buffer takes two more.
    for _ in 0..3 {
        sink.send(unroll(5), 1).unwrap();
    }
    ep.policy.set_state(RunState::Finished);
    ep.queue.close();
    let t0 = std::time::Instant::now();
    for _ in 0..8 {
        sink.send(unroll(5), 1).unwrap();
    }
    assert_eq!(sink.undelivered(), 0);
    assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
    assert_eq!(ep.queue.counters.accepted.load(Ordering::Relaxed), 1);
    drop(shm);
}

#[test]
fn a_learner_that_stops_consuming_costs_a_send_only_its_patience() {
    let (ep, shm, _server, mut sink) = full_queue_of_one();
    sink.send(unroll(4), 1).unwrap();
    std::thread::sleep(Duration::from_millis(200)); // the ingress holds it, waiting
    let t0 = std::time::Instant::now();
    sink.send(unroll(3), 1).unwrap();
    sink.send(unroll(2), 1).unwrap();
    assert!(t0.elapsed() < Duration::from_secs(1), "the buffer had room");
    let t0 = std::time::Instant::now();
    sink.send(unroll(1), 1).unwrap();
    let waited = t0.elapsed();
    assert!(
        waited >= transport::shm::SEND_PATIENCE
            && waited < transport::shm::SEND_PATIENCE + Duration::from_secs(1),
        "{waited:?}"
    );
    // Closing the queue releases the ingress, which stops.
    ep.queue.close();
    drop(shm);
    assert_eq!(ep.queue.counters.accepted.load(Ordering::Relaxed), 1);
}
