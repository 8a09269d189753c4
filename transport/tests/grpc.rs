//! The learner endpoint over real loopback sockets: what it accepts, what it refuses and
//! counts, that a flooding actor cannot grow the learner's memory, and that flooding actors
//! take turns.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use proto::v1;
use transport::TransportError;
use transport::board::RunState;
use transport::codec::{self, Origin};
use transport::grpc::client::LearnerLink;
use transport::grpc::security::{ClientSecurity, ClientTls, ServerTls};
use transport::grpc::server::{LearnerEndpoint, serve};
use transport::link::UnrollSink;

use common::{
    assert_both_had_turns, endpoint, serve_and_connect, slow_consumer, unroll, wait_until,
};

#[test]
fn a_joined_actor_streams_and_malformed_unrolls_are_refused_and_counted() {
    let ep = endpoint(64, None);
    let (server, link) = serve_and_connect(&ep);
    let join = link.join("test", "grpc").unwrap();
    assert_eq!(join.run_id, "test-run");
    assert_eq!(join.unroll_len, 2);

    let mut sink = link.unroll_sink(&join);
    sink.send(unroll(5), 1).unwrap();
    sink.send(unroll(4), 1).unwrap();
    let summary = sink.finish().unwrap();
    assert_eq!((summary.accepted, summary.rejected), (2, 0));
    assert_eq!(ep.queue.len(), 2);
    let got = ep.queue.pop(1, 5, 10, Duration::ZERO).unwrap();
    assert_eq!(got, unroll(5), "the unroll arrives bit for bit");

    // Raw messages, to break them in ways the client never would.
    let good = |seq| {
        codec::encode(
            unroll(5),
            Origin {
                actor_id: join.actor_id,
                incarnation: join.incarnation,
                seq,
                position: 1,
                shard: 0,
            },
        )
    };
    let cases: Vec<(&str, v1::Unroll)> = vec![
        ("obs", {
            let mut m = good(0);
            m.obs = m.obs.slice(..8);
            m
        }),
        ("task", {
            let mut m = good(0);
            m.task = 9;
            m
        }),
        ("policy_version", {
            let mut m = good(0);
            m.policy_version = 99;
            m
        }),
        ("incarnation", {
            let mut m = good(0);
            m.incarnation += 1;
            m
        }),
        ("actor_id", {
            let mut m = good(0);
            m.actor_id = 12345;
            m
        }),
        ("actions", {
            let mut m = good(0);
            m.actions = bytes::Bytes::from_static(&[0xff; 7]);
            m
        }),
    ];
    let rejected_before = ep.queue.counters.rejected.load(Ordering::Relaxed);
    for (field, msg) in &cases {
        let summary = raw_stream(&server.addr().to_string(), vec![msg.clone()]);
        assert_eq!(summary.rejected, 1, "{field}");
        assert!(
            summary.last_error.contains(field),
            "{field}: {}",
            summary.last_error
        );
    }
    // A gap in the sequence numbers of one stream is refused too.
    let summary = raw_stream(&server.addr().to_string(), vec![good(0), good(2)]);
    assert_eq!((summary.accepted, summary.rejected), (1, 1));
    assert!(summary.last_error.contains("seq"), "{}", summary.last_error);
    assert_eq!(
        ep.queue.counters.rejected.load(Ordering::Relaxed) - rejected_before,
        cases.len() as u64 + 1
    );
    // The service is still up and answering.
    let status = link.status().unwrap();
    assert_eq!(status.unrolls_rejected, cases.len() as u64 + 1);
    assert_eq!(status.version.unwrap().version, 5);
}

/// Streams `msgs` as they are (the decode side must cope with anything).
fn raw_stream(addr: &str, msgs: Vec<v1::Unroll>) -> v1::UnrollSummary {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut client = v1::learner_client::LearnerClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
        client
            .stream_unrolls(tokio_stream::iter(msgs))
            .await
            .unwrap()
            .into_inner()
    })
}

#[test]
fn a_wrong_or_missing_token_is_refused() {
    let server = serve(endpoint(4, Some("s3cret")), "127.0.0.1:0".parse().unwrap()).unwrap();
    let addr = server.addr().to_string();
    for token in [None, Some("wrong")] {
        let link =
            LearnerLink::connect(&addr, &ClientSecurity::token(token), Duration::from_secs(5))
                .unwrap();
        match link.join("intruder", "grpc") {
            Err(TransportError::Rpc { status, .. }) => {
                assert_eq!(status.code(), tonic::Code::Unauthenticated, "{status}")
            }
            other => panic!("token {token:?} was let in: {other:?}"),
        }
    }
    let link = LearnerLink::connect(
        &addr,
        &ClientSecurity::token(Some("s3cret")),
        Duration::from_secs(5),
    )
    .unwrap();
    assert!(link.join("friend", "grpc").is_ok());
}

#[test]
fn a_flooding_actor_drops_the_oldest_and_memory_stays_bounded() {
    // No patience: a full queue drops its oldest at once.
    let ep = LearnerEndpoint {
        room_patience: Duration::ZERO,
        ..endpoint(3, None)
    };
    let (_server, link) = serve_and_connect(&ep);
    let join = link.join("flood", "grpc").unwrap();
    let mut sink = link.unroll_sink(&join);
    for _ in 0..200 {
        sink.send(unroll(5), 1).unwrap();
        assert!(ep.queue.len() <= 3);
    }
    let summary = sink.finish().unwrap();
    assert_eq!(summary.accepted, 200);
    wait_until("the queue to settle", || {
        ep.queue.counters.accepted.load(Ordering::Relaxed) == 200
    });
    assert_eq!(ep.queue.len(), 3);
    assert_eq!(
        ep.queue.counters.dropped_oldest.load(Ordering::Relaxed),
        197
    );
    assert_eq!(link.status().unwrap().dropped_oldest, 197);
}

/// With patience, a full queue holds the stream back instead: an actor faster than its
/// learner loses nothing, and the queue never grows past its capacity.
#[test]
fn a_full_queue_holds_a_fast_actor_back_and_drops_nothing() {
    let ep = endpoint(2, None);
    let (_server, link) = serve_and_connect(&ep);
    let join = link.join("fast", "grpc").unwrap();
    let consumer = slow_consumer(&ep.queue, 30);
    let mut sink = link.unroll_sink(&join);
    // Versions up to the published 5, so that the order can be checked too.
    for v in 0..30 {
        sink.send(unroll(v % 6), 1).unwrap();
    }
    let summary = sink.finish().unwrap();
    assert_eq!(summary.accepted, 30, "{summary:?}");
    let expected: Vec<u64> = (0..30).map(|v| v % 6).collect();
    assert_eq!(consumer.join().unwrap(), expected);
    assert_eq!(ep.queue.counters.dropped_oldest.load(Ordering::Relaxed), 0);
}

/// Two actors flooding a learner-bound queue take turns: neither's stream starves behind
/// the other's.
#[test]
fn grpc_actors_on_a_learner_bound_queue_take_turns() {
    let ep = endpoint(2, None);
    let (_server, link) = serve_and_connect(&ep);
    let stop = AtomicBool::new(false);
    let got = std::thread::scope(|s| {
        // The actors tell themselves apart by the version they send.
        for (name, version) in [("first", 5), ("second", 4)] {
            let (join, link, stop) = (link.join(name, "grpc").unwrap(), &link, &stop);
            s.spawn(move || {
                let mut sink = link.unroll_sink(&join);
                while !stop.load(Ordering::Relaxed) && sink.send(unroll(version), 1).is_ok() {}
            });
        }
        let got = slow_consumer(&ep.queue, 60).join().unwrap();
        stop.store(true, Ordering::Relaxed);
        ep.policy.set_state(RunState::Finished);
        ep.queue.close();
        got
    });
    assert_both_had_turns(&got);
}

/// An actor whose unrolls wait for room when the curriculum ends is told the run is over
/// (and its stream's summary says so); a learner that goes away otherwise is a lost link.
#[test]
fn the_end_of_the_run_ends_a_waiting_stream_cleanly_and_a_failure_does_not() {
    for finished in [true, false] {
        let ep = LearnerEndpoint {
            room_patience: Duration::from_secs(60),
            ..endpoint(1, None)
        };
        let (_server, link) = serve_and_connect(&ep);
        let join = link.join("waiting", "grpc").unwrap();
        let mut sink = link.unroll_sink(&join);
        sink.send(unroll(5), 1).unwrap();
        wait_until("the first unroll", || ep.queue.len() == 1);
        // The second waits for room in the learner; more sit in the stream's buffers.
        sink.send(unroll(5), 1).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        if finished {
            ep.policy.set_state(RunState::Finished);
        }
        ep.queue.close();
        let err = (0..1000)
            .find_map(|_| sink.send(unroll(5), 1).err())
            .expect("the stream ended");
        if finished {
            assert!(matches!(err, TransportError::RunFinished), "{err}");
            let summary = sink.finish().unwrap();
            assert!(summary.run_finished, "{summary:?}");
            assert_eq!(summary.accepted, 1, "{summary:?}");
        } else {
            let TransportError::Rpc { status, .. } = &err else {
                panic!("{err}")
            };
            assert_eq!(status.code(), tonic::Code::Unavailable, "{err}");
        }
    }
}

#[test]
fn tls_serves_who_trusts_the_certificate_and_refuses_plain_and_untrusting_clients() {
    let server_cert = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
    let other = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
    let mut ep = endpoint(4, Some("s3cret"));
    ep.tls = Some(ServerTls::from_pem(
        server_cert.cert.pem(),
        server_cert.signing_key.serialize_pem(),
    ));
    let server = serve(ep, "127.0.0.1:0".parse().unwrap()).unwrap();
    let addr = format!("localhost:{}", server.addr().port());
    let patience = Duration::from_millis(300);
    let trusting = |ca: &rcgen::Certificate| ClientSecurity {
        token: Some("s3cret".into()),
        tls: Some(ClientTls::from_pem(ca.pem(), None)),
    };

    let link = LearnerLink::connect(&addr, &trusting(&server_cert.cert), patience).unwrap();
    assert_eq!(link.join("tls", "grpc").unwrap().run_id, "test-run");

    let plain = LearnerLink::connect(&addr, &ClientSecurity::token(Some("s3cret")), patience)
        .and_then(|l| l.join("plain", "grpc"));
    assert!(plain.is_err(), "a plain-text client was served");
    let untrusting =
        LearnerLink::connect(&addr, &trusting(&other.cert), patience).and_then(|l| l.status());
    assert!(
        untrusting.is_err(),
        "a client trusting another CA connected"
    );
}
