//! Running the `maskrl` binary from the CLI tests.

use std::process::{Command, Output};

/// Runs `maskrl ARGS` with warnings-only logging and waits for it.
// Not every test file runs maskrl this way.
#[allow(dead_code)]
pub fn maskrl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run maskrl")
}

/// Stdout then stderr, for assertions and failure messages.
pub fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Starts `maskrl run ARGS` (which writes the run folder `dir`), SIGKILLs it once the run
/// state of its checkpoint satisfies `kill_at`, and resumes `dir` to the end. Returns the run
/// state it was killed at and the resume's log.
// Not every test file kills runs.
#[allow(dead_code)]
pub fn kill_and_resume(
    args: &[&str],
    dir: &std::path::Path,
    kill_at: impl Fn(&serde_json::Value) -> bool,
) -> (serde_json::Value, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args(args)
        .env("RUST_LOG", "warn")
        .spawn()
        .unwrap();
    let state = dir.join("checkpoint/run_state.json");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(600);
    let at = loop {
        let at = std::fs::read_to_string(&state)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .filter(&kill_at);
        if let Some(at) = at {
            break at;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no such checkpoint appeared"
        );
        std::thread::sleep(std::time::Duration::from_millis(5));
    };
    child.kill().unwrap();
    assert!(
        !child.wait().unwrap().success(),
        "the run finished before it could be killed (at {at})"
    );
    let resumed = Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args(["run", "--resume", dir.to_str().unwrap()])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let log = text(&resumed);
    assert!(resumed.status.success(), "{log}");
    (at, log)
}

/// The repository's root (deploy/, scripts/).
// Not every test file reads the repository's files.
#[allow(dead_code)]
pub fn repo() -> &'static std::path::Path {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
}

/// The eval indices stored so far for `run` (none while the store is not there yet).
#[allow(dead_code)]
pub fn eval_indices(store: &std::path::Path, run: &str) -> Vec<u64> {
    evaluator::store::Store::open_read_only(store)
        .and_then(|s| s.eval_matrix(run))
        .map_or(Vec::new(), |m| m.eval_indices)
}
