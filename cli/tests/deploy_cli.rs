//! What `deploy/` ships works with this binary: every flag the systemd units pass is one
//! the subcommand takes, and the TLS recipe (deploy/tls/make-certs.sh, then `--tls-cert`
//! on the learner and `--tls-ca` on the actor) carries a whole run.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use evaluator::store::{RunStatus, Store};

/// `maskrl SUB --flag ...` of every call of the binary (spelled `marker`) in a deployment
/// file: a unit's ExecStart, a manifest's command (folded or a list), a batch script's srun
/// step. A call ends at the first `&`, `;` or `'` (each branch of a `sh -c` once).
fn invocations(text: &str, marker: &str) -> Vec<(String, Vec<String>)> {
    let text = text.replace(['"', ',', '[', ']', '\\', '\n'], " ");
    text.split(marker)
        .skip(1)
        .map(|call| {
            let call = call.split(['&', ';', '\'']).next().unwrap();
            let mut words = call.split_whitespace();
            let sub = words.next().unwrap_or_default().to_owned();
            let flags = words
                .filter(|w| w.starts_with("--"))
                .map(str::to_owned)
                .collect();
            (sub, flags)
        })
        .collect()
}

#[test]
fn every_flag_the_deployment_files_pass_is_accepted() {
    let mut files: Vec<(std::path::PathBuf, &str)> = Vec::new();
    for (dir, ext, marker) in [
        ("deploy/systemd", "service", "/usr/local/bin/maskrl "),
        ("deploy/k8s", "yaml", "/usr/local/bin/maskrl "),
        ("deploy/slurm", "sbatch", "$bin "),
        ("deploy/slurm", "sbatch", "$0 "),
    ] {
        for entry in std::fs::read_dir(common::repo().join(dir)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == ext) {
                files.push((path, marker));
            }
        }
    }
    let (mut calls, mut checked) = (0, 0);
    for (path, marker) in &files {
        let text = std::fs::read_to_string(path).unwrap();
        let text = if path.extension().is_some_and(|e| e == "service") {
            text.lines()
                .find_map(|l| l.strip_prefix("ExecStart="))
                .unwrap_or_else(|| panic!("{} has no ExecStart", path.display()))
                .to_owned()
        } else {
            text
        };
        for (sub, flags) in invocations(&text, marker) {
            calls += 1;
            let help = common::text(&common::maskrl(&[&sub, "--help"]));
            assert!(
                help.contains("Usage: maskrl"),
                "{}: `maskrl {sub}` is no subcommand:\n{help}",
                path.display()
            );
            for flag in flags {
                assert!(
                    help.contains(&format!("{flag} ")) || help.contains(&format!("{flag}\n")),
                    "{}: `maskrl {sub}` has no {flag}:\n{help}",
                    path.display()
                );
                checked += 1;
            }
        }
    }
    // 4 systemd calls, 5 in the manifests and their 5 probes, 3 in the batch script.
    assert!(calls >= 17, "only {calls} calls found");
    assert!(checked >= 60, "only {checked} flags found");
}

#[test]
fn the_kubernetes_manifests_validate_against_the_schemas() {
    let out = Command::new(common::repo().join("scripts/validate-k8s.sh"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", common::text(&out));
    assert!(
        common::text(&out).contains("4 manifest(s) valid"),
        "{}",
        common::text(&out)
    );
}

#[test]
fn the_containerfile_copies_only_what_the_repository_has() {
    let file = std::fs::read_to_string(common::repo().join("deploy/k8s/Containerfile")).unwrap();
    let mut sources = 0;
    for line in file.lines().filter(|l| l.starts_with("COPY ")) {
        let words: Vec<&str> = line.split_whitespace().collect();
        if words[1].starts_with("--from=") {
            continue;
        }
        for src in &words[1..words.len() - 1] {
            assert!(
                common::repo().join(src).exists(),
                "COPY {src}: not in the repository"
            );
            sources += 1;
        }
    }
    assert!(sources >= 3, "{sources} COPY sources");
    // The image runs the workspace's own binary.
    assert!(file.contains("cargo build --release --locked -p cli"));
    assert!(file.contains("target/release/maskrl"));
}

#[test]
fn a_run_over_tls_completes_and_a_client_without_the_ca_is_refused() {
    if Command::new("openssl").arg("version").output().is_err() {
        eprintln!("SKIP: no openssl for deploy/tls/make-certs.sh");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let tls = out.path().join("tls");
    let made = Command::new(common::repo().join("deploy/tls/make-certs.sh"))
        .args([tls.to_str().unwrap(), "localhost", "127.0.0.1"])
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", common::text(&made));
    let config = out.path().join("ct8-impala.toml");
    std::fs::write(
        &config,
        "curriculum = 'ct8'\nmethod = 'mask-ri'\nalgorithm = 'impala'\nsteps_per_task = 102400\n\
         train_tasks = [0, 1]\n[impala]\nn_actors = 1\nenvs_per_actor = 8\nbatch_size = 32\n\
         eval_interval_steps = 10240\n",
    )
    .unwrap();
    let pem = |name: &str| tls.join(name).display().to_string();
    // No actor threads of its own: the run moves only if the TLS actor streams.
    let learner = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args([
            "learner",
            config.to_str().unwrap(),
            "--scale",
            "0.05",
            "--out",
            out.path().to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
            "--tls-cert",
            &pem("server.pem"),
            "--tls-key",
            &pem("server.key"),
            "--token",
            "s3cret",
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run_dir = out.path().join("ct8-mask-ri-s86");
    let addr_file = run_dir.join("learner.addr");
    let deadline = Instant::now() + Duration::from_secs(120);
    while !addr_file.exists() {
        assert!(
            Instant::now() < deadline,
            "the learner did not start serving"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let port = std::fs::read_to_string(&addr_file).unwrap();
    let port = port.trim().rsplit(':').next().unwrap().to_owned();
    let addr = format!("localhost:{port}");

    let plain = common::maskrl(&[
        "actor",
        "--learner",
        &addr,
        "--token",
        "s3cret",
        "--patience-s",
        "1",
    ]);
    assert!(!plain.status.success(), "an actor without TLS joined");

    let actor = common::maskrl(&[
        "actor",
        "--learner",
        &addr,
        "--token",
        "s3cret",
        "--tls-ca",
        &pem("ca.pem"),
    ]);
    assert!(actor.status.success(), "{}", common::text(&actor));
    let learned = learner.wait_with_output().unwrap();
    assert!(learned.status.success(), "{}", common::text(&learned));
    let store = Store::open_read_only(run_dir.join("results.sqlite")).unwrap();
    assert_eq!(
        store.run("ct8-mask-ri-s86").unwrap().status,
        RunStatus::Completed
    );
    assert!(
        !store
            .eval_matrix("ct8-mask-ri-s86")
            .unwrap()
            .means
            .is_empty()
    );
}
