//! A run across hosts, on one machine: the learner, the evaluator and two actors each in a
//! network namespace of its own (scripts/netns.sh: its own address on a bridge, no loopback
//! shortcut between them), TLS and a bearer token on. One actor's host loses its link for
//! a while mid-run; the run still reaches its criterion with every eval point stored once.
//! A wrong token and a certificate from another CA are refused from a namespace.
//!
//! Needs root and iproute2; skipped with a message where namespaces cannot be made.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use evaluator::store::Store;

const RUN: &str = "ct8-mask-ri-s86";
const TOKEN: &str = "netns-test-token";

/// Two CT8 tasks, 409,600 frames each: twice service_cli's learnable run, so that the run
/// (~30k frames/s here) outlasts the lost link with time to spare.
const CONFIG: &str = "curriculum = 'ct8'\nmethod = 'mask-ri'\nalgorithm = 'impala'\n\
     steps_per_task = 409600\ntrain_tasks = [0, 1]\n\
     [impala]\nn_actors = 2\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 20480\n";

fn netns(args: &[&str]) -> Output {
    Command::new(common::repo().join("scripts/netns.sh"))
        .args(args)
        .output()
        .unwrap()
}

/// The namespaces of one test, removed (with whatever runs in them) when dropped.
struct Hosts {
    prefix: String,
    subnet: String,
    children: Vec<Child>,
}

impl Hosts {
    fn up(n: usize) -> Self {
        let pid = std::process::id();
        let hosts = Hosts {
            prefix: format!("mrl{}", pid % 100_000),
            subnet: format!("10.{}.{}", 200 + pid % 50, (pid / 50) % 250),
            children: Vec::new(),
        };
        let made = netns(&["up", &hosts.prefix, &n.to_string(), &hosts.subnet]);
        assert!(made.status.success(), "{}", common::text(&made));
        hosts
    }

    fn addr(&self, host: usize, port: u16) -> String {
        format!("{}.{}:{port}", self.subnet, host + 1)
    }

    fn ns(&self, host: usize) -> String {
        format!("{}-{host}", self.prefix)
    }

    /// `maskrl ARGS` on `host`, logging to `log`.
    fn spawn(&mut self, host: usize, args: &[&str], log: &Path) -> usize {
        let child = Command::new("ip")
            .args([
                "netns",
                "exec",
                &self.ns(host),
                env!("CARGO_BIN_EXE_maskrl"),
            ])
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap();
        self.children.push(child);
        self.children.len() - 1
    }

    /// `maskrl ARGS` on `host`, waited for.
    fn run(&self, host: usize, args: &[&str]) -> Output {
        Command::new("ip")
            .args([
                "netns",
                "exec",
                &self.ns(host),
                env!("CARGO_BIN_EXE_maskrl"),
            ])
            .args(args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    }

    /// Takes host `i`'s link down (or up) at the bridge.
    fn link(&self, host: usize, up: bool) {
        let ok = Command::new("ip")
            .args([
                "-n",
                &format!("{}-hub", self.prefix),
                "link",
                "set",
                &format!("h{host}"),
                if up { "up" } else { "down" },
            ])
            .status()
            .unwrap()
            .success();
        assert!(ok, "link of host {host}");
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = netns(&["down", &self.prefix]);
    }
}

fn certificates(dir: &Path, names: &[&str]) -> (PathBuf, PathBuf, PathBuf) {
    let made = Command::new(common::repo().join("deploy/tls/make-certs.sh"))
        .arg(dir)
        .args(names)
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", common::text(&made));
    (
        dir.join("ca.pem"),
        dir.join("server.pem"),
        dir.join("server.key"),
    )
}

#[test]
fn a_run_across_namespaces_survives_a_lost_link_and_refuses_strangers() {
    let check = netns(&["check"]);
    if !check.status.success() {
        eprintln!("SKIP: {}", common::text(&check).trim());
        return;
    }
    if Command::new("openssl").arg("version").output().is_err() {
        eprintln!("SKIP: no openssl for deploy/tls/make-certs.sh");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let o = |f: &str| out.path().join(f);
    let mut hosts = Hosts::up(4);
    let (learner, evaluator) = (hosts.addr(0, 50051), hosts.addr(1, 50052));
    let ips = [hosts.addr(0, 0), hosts.addr(1, 0)].map(|a| a.trim_end_matches(":0").to_owned());
    let (ca, cert, key) = certificates(&o("tls"), &[&ips[0], &ips[1]]);
    let (other_ca, _, _) = certificates(&o("tls-other"), &[&ips[0], &ips[1]]);
    let (ca, cert, key, other_ca) = (
        ca.to_str().unwrap().to_owned(),
        cert.to_str().unwrap().to_owned(),
        key.to_str().unwrap().to_owned(),
        other_ca.to_str().unwrap().to_owned(),
    );
    std::fs::write(o("ct8.toml"), CONFIG).unwrap();
    let runs = o("runs");
    std::fs::create_dir_all(o("evaluator-host")).unwrap();
    let store = o("evaluator-host/results.sqlite");
    let tls = ["--tls-cert", &cert, "--tls-key", &key];
    let dial = ["--tls-ca", &ca, "--token", TOKEN];

    let mut learner_args = vec![
        "learner",
        o("ct8.toml").to_str().unwrap(),
        "--scale",
        "1",
        "--out",
        runs.to_str().unwrap(),
        "--listen",
        &learner,
        "--external-evaluator",
        "--token",
        TOKEN,
        "--threads",
        "1",
    ]
    .into_iter()
    .map(String::from)
    .collect::<Vec<_>>();
    learner_args.extend(tls.map(String::from));
    let learner_args: Vec<&str> = learner_args.iter().map(String::as_str).collect();
    let l = hosts.spawn(0, &learner_args, &o("learner.log"));
    let mut evaluator_args = vec![
        "evaluator",
        "--learner",
        &learner,
        "--store",
        store.to_str().unwrap(),
        "--listen",
        &evaluator,
    ];
    evaluator_args.extend(dial);
    evaluator_args.extend(tls);
    let e = hosts.spawn(1, &evaluator_args, &o("evaluator.log"));
    let mut actors = Vec::new();
    for (host, name) in [(2, "actor-a"), (3, "actor-b")] {
        let mut args = vec!["actor", "--learner", &learner, "--name", name];
        args.extend(dial);
        actors.push(hosts.spawn(host, &args, &o(&format!("{name}.log"))));
    }
    let logs = || {
        ["learner", "evaluator", "actor-a", "actor-b"]
            .map(|n| {
                let text = std::fs::read_to_string(o(&format!("{n}.log"))).unwrap_or_default();
                format!("--- {n}\n{}", tail(&text, 6000))
            })
            .join("\n")
    };

    // Strangers, from the second actor's host while the run goes on.
    let wait_for = |what: &str, done: &dyn Fn() -> bool| {
        let deadline = Instant::now() + Duration::from_secs(120);
        while !done() {
            assert!(
                Instant::now() < deadline,
                "{what} never happened:\n{}",
                logs()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    wait_for("a first eval point", &|| {
        !common::eval_indices(&store, RUN).is_empty()
    });
    let wrong_token = hosts.run(
        3,
        &[
            "query",
            &evaluator,
            "tasks",
            "--tls-ca",
            &ca,
            "--token",
            "not-the-token",
        ],
    );
    assert!(!wrong_token.status.success());
    assert!(
        common::text(&wrong_token).contains("invalid bearer token"),
        "{}",
        common::text(&wrong_token)
    );
    let wrong_ca = hosts.run(
        3,
        &[
            "query", &evaluator, "tasks", "--tls-ca", &other_ca, "--token", TOKEN,
        ],
    );
    assert!(!wrong_ca.status.success(), "{}", common::text(&wrong_ca));
    let actor_wrong_token = hosts.run(
        3,
        &[
            "actor",
            "--learner",
            &learner,
            "--tls-ca",
            &ca,
            "--token",
            "nope",
            "--patience-s",
            "3",
        ],
    );
    assert!(!actor_wrong_token.status.success());
    assert!(
        common::text(&actor_wrong_token).contains("invalid bearer token"),
        "{}",
        common::text(&actor_wrong_token)
    );
    let actor_wrong_ca = hosts.run(
        3,
        &[
            "actor",
            "--learner",
            &learner,
            "--tls-ca",
            &other_ca,
            "--token",
            TOKEN,
            "--patience-s",
            "3",
        ],
    );
    assert!(
        !actor_wrong_ca.status.success(),
        "{}",
        common::text(&actor_wrong_ca)
    );
    let right = hosts.run(
        3,
        &[
            "query", &evaluator, "tasks", "--tls-ca", &ca, "--token", TOKEN,
        ],
    );
    assert!(
        right.status.success(),
        "{}\n{}",
        common::text(&right),
        logs()
    );
    let health = hosts.run(3, &["health", &learner, "--tls-ca", &ca]);
    assert!(
        health.status.success(),
        "{}\n{}",
        common::text(&health),
        logs()
    );

    // Actor b's host is cut off for 5 s, an eighth of the way in.
    wait_for("the sixth eval point", &|| {
        common::eval_indices(&store, RUN).len() >= 6
    });
    hosts.link(3, false);
    let cut_at = Instant::now();
    let cut_off = hosts.run(
        3,
        &["health", &learner, "--tls-ca", &ca, "--timeout-s", "2"],
    );
    assert!(
        !cut_off.status.success(),
        "host 3 still reaches the learner: {}",
        common::text(&cut_off)
    );
    std::thread::sleep(Duration::from_secs(5).saturating_sub(cut_at.elapsed()));
    hosts.link(3, true);

    let deadline = Instant::now() + Duration::from_secs(900);
    let learner_status = loop {
        if let Some(s) = hosts.children[l].try_wait().unwrap() {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the run did not finish:\n{}",
            logs()
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(
        learner_status.success(),
        "the learner failed ({learner_status}):\n{}",
        logs()
    );
    for (i, what) in [(e, "evaluator")]
        .into_iter()
        .chain(actors.iter().map(|&a| (a, "actor")))
    {
        let deadline = Instant::now() + Duration::from_secs(120);
        let status = loop {
            if let Some(s) = hosts.children[i].try_wait().unwrap() {
                break s;
            }
            assert!(
                Instant::now() < deadline,
                "the {what} did not stop:\n{}",
                logs()
            );
            std::thread::sleep(Duration::from_millis(200));
        };
        assert!(status.success(), "the {what} failed:\n{}", logs());
    }
    let all = logs();
    assert!(!all.contains("panicked"), "{all}");

    let matrix = Store::open_read_only(&store)
        .unwrap()
        .eval_matrix(RUN)
        .unwrap();
    let n = matrix.eval_indices.len();
    assert!(n >= 40, "{n} eval points:\n{all}");
    assert_eq!(
        matrix.eval_indices,
        (0..n as u64).collect::<Vec<_>>(),
        "every eval point exactly once"
    );
    let last = matrix.means.last().unwrap();
    assert!(
        last[..2].iter().any(|&m| m >= 1.0),
        "neither trained task solved at the end: {last:?}\n{all}"
    );
}

fn tail(text: &str, n: usize) -> &str {
    let mut start = text.len().saturating_sub(n);
    while !text.is_char_boundary(start) {
        start += 1;
    }
    &text[start..]
}
