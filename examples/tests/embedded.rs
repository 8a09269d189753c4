//! The embedded example runs a CT8 run to its end and reports what it stored.

use std::process::Command;

#[test]
fn the_embedded_ct8_example_runs_to_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("ct8");
    let out = Command::new(env!("CARGO_BIN_EXE_embed_ct8"))
        .arg("0.05")
        .arg(&run_dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // CT8 at 5% of its steps: 10 iterations per task, an eval point every 10 iterations.
    let points: u64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("eval points "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no eval point count in: {stdout}"));
    assert_eq!(points, 8, "{stdout}");
    assert!(stdout.contains("TPOT "), "{stdout}");
    assert!(run_dir.join("checkpoint").join("COMPLETE").is_file());
}
