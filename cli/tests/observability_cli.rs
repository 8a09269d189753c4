//! What an orchestrator and a monitoring stack see of a launched run: the learner's and the
//! evaluator's `grpc.health.v1` (through `maskrl health`, as a probe runs it), their server
//! reflection (what `grpcurl list` asks), and both Prometheus endpoints scraped while the
//! run goes on and after its eval points are in.

mod common;

use std::io::{Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

const RUN: &str = "ct8-mask-ri-s86";

fn read_addr(dir: &Path, file: &str) -> Option<String> {
    Some(
        std::fs::read_to_string(dir.join(file))
            .ok()?
            .trim()
            .to_owned(),
    )
}

/// `GET path` over plain HTTP/1.1: the status line and the body.
fn http_get(addr: &str, path: &str) -> (String, String) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    let (head, body) = reply.split_once("\r\n\r\n").unwrap();
    (head.lines().next().unwrap().to_owned(), body.to_owned())
}

/// The value of the sample `series` (name with its labels, as written) in a scrape.
fn sample(body: &str, series: &str) -> Option<f64> {
    body.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
        .and_then(|v| v.parse().ok())
}

/// The services a server's reflection lists.
fn reflected_services(addr: &str) -> Vec<String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut client = ServerReflectionClient::new(channel);
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut replies = client
            .server_reflection_info(tokio_stream::iter([request]))
            .await
            .unwrap()
            .into_inner();
        let reply = replies.message().await.unwrap().unwrap();
        match reply.message_response.unwrap() {
            MessageResponse::ListServicesResponse(list) => {
                list.service.into_iter().map(|s| s.name).collect()
            }
            other => panic!("unexpected reflection reply {other:?}"),
        }
    })
}

#[test]
fn probes_reflection_and_metrics_of_a_launched_run() {
    let out = tempfile::tempdir().unwrap();
    let config = out.path().join("ct8-impala.toml");
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'mask-ri'\nalgorithm = 'impala'\nsteps_per_task = 102400\n\
         [impala]\nn_actors = 2\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 10240\n",
    )
    .unwrap();
    let log_path = out.path().join("launch.log");
    let mut launch = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args([
            "launch",
            config.to_str().unwrap(),
            "--scale",
            "0.05",
            "--actors",
            "2",
            "--out",
            out.path().to_str().unwrap(),
            "--metrics-listen",
            "127.0.0.1:0",
            "--evaluator-metrics-listen",
            "127.0.0.1:0",
            "--token",
            "probe-test-token",
        ])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let run_dir = out.path().join(RUN);
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut checked_live = false;
    let mut checked_evals = false;
    let status = loop {
        if let Some(status) = launch.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "the launched run did not finish");
        let addrs = [
            "learner.addr",
            "evaluator.addr",
            "learner.metrics.addr",
            "evaluator.metrics.addr",
        ]
        .map(|f| read_addr(&run_dir, f));
        if !checked_live && let [Some(learner), Some(evaluator), Some(lm), _] = addrs {
            let (line, body) = http_get(&lm, "/metrics");
            let accepted = sample(&body, "maskrl_learner_unrolls_accepted_total");
            if !accepted.is_some_and(|a| a > 0.0) {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            // Mid-run, from a probe's seat: no token, and the token-guarded RPCs still refuse.
            assert!(line.contains("200"), "{line}");
            for family in [
                "# TYPE maskrl_learner_frames_total counter",
                "# TYPE maskrl_learner_queue_depth gauge",
                "# TYPE maskrl_learner_policy_lag_mean gauge",
                "# TYPE maskrl_learner_actors_connected gauge",
                "# TYPE maskrl_learner_unrolls_dropped_total counter",
            ] {
                assert!(body.contains(family), "{family} missing:\n{body}");
            }
            assert_eq!(
                sample(&body, "maskrl_learner_run_state{state=\"training\"}"),
                Some(1.0),
                "{body}"
            );
            assert!(
                sample(
                    &body,
                    "maskrl_learner_unrolls_dropped_total{cause=\"rejected\"}"
                ) == Some(0.0),
                "{body}"
            );
            for (addr, service) in [
                (&learner, "maskrl.v1.Learner"),
                (&evaluator, "maskrl.v1.Evaluator"),
            ] {
                let health = common::maskrl(&["health", addr, "--service", service]);
                assert!(health.status.success(), "{}", common::text(&health));
                assert!(common::text(&health).contains("SERVING"));
                let services = reflected_services(addr);
                for s in [service, "grpc.health.v1.Health"] {
                    assert!(services.iter().any(|x| x == s), "{s} not in {services:?}");
                }
            }
            let unknown = common::maskrl(&["health", &learner, "--service", "no.such.Service"]);
            assert!(!unknown.status.success(), "{}", common::text(&unknown));
            let no_token = Command::new(env!("CARGO_BIN_EXE_maskrl"))
                .args(["status", run_dir.to_str().unwrap()])
                .env_remove("MASKRL_TOKEN")
                .output()
                .unwrap();
            assert!(
                common::text(&no_token).contains("not reachable"),
                "{}",
                common::text(&no_token)
            );
            checked_live = true;
        }
        if !checked_evals && let Some(em) = read_addr(&run_dir, "evaluator.metrics.addr") {
            let (_, evals) = http_get(&em, "/metrics");
            if sample(&evals, "maskrl_eval_points_total").is_some_and(|n| n >= 2.0) {
                assert!(
                    evals.contains("# TYPE maskrl_eval_points_total counter"),
                    "{evals}"
                );
                assert!(sample(&evals, "maskrl_eval_last_global_step").unwrap() > 0.0);
                assert_eq!(sample(&evals, "maskrl_eval_run_finished"), Some(0.0));
                let tasks = evals
                    .lines()
                    .filter(|l| l.starts_with("maskrl_eval_last_mean_return{task=\""))
                    .count();
                assert_eq!(tasks, 8, "{evals}");
                assert!(evals.contains("name=\"d3t7\"}"), "{evals}");
                checked_evals = true;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(status.success(), "launch failed:\n{log}");
    assert!(checked_live, "the run ended before it was scraped:\n{log}");
    assert!(
        checked_evals,
        "the evaluator's endpoint never showed 2 eval points:\n{log}"
    );
    assert!(!log.contains("panicked"), "{log}");
    // The learner process is gone with the run; the store the evaluator's endpoint read
    // holds every point it reported.
    let store = evaluator::store::Store::open_read_only(run_dir.join("results.sqlite")).unwrap();
    assert_eq!(store.eval_matrix(RUN).unwrap().means.len(), 64);
}
