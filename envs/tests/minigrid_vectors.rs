//! Golden vectors: every `minigrid_*.json` file is replayed through the port.

use std::time::Instant;

use envs::minigrid::{Crossing, CrossingTask};
use envs::{Action, Env};

#[test]
fn minigrid_vectors_replay_without_mismatch() {
    let Some(files) = testkit::family_files("minigrid_") else {
        return;
    };
    let mut failed = Vec::new();
    for path in files {
        let report = envs::vectors::replay(&path)
            .unwrap_or_else(|e| panic!("{}: cannot replay: {e}", path.display()));
        eprintln!(
            "{}: {} checks, {} mismatches",
            path.display(),
            report.checks,
            report.mismatches.len()
        );
        for m in &report.mismatches {
            eprintln!("  {m}");
        }
        if !report.passed() {
            failed.push(path.display().to_string());
        }
    }
    assert!(failed.is_empty(), "mismatching vector files: {failed:?}");
}

/// Steps per second on one core over the ten MG10 layouts, with a fixed
/// pseudo-random policy. Run with
/// `cargo test --release -p envs --test minigrid_vectors -- --ignored --nocapture`.
#[test]
#[ignore = "benchmark; run in release"]
fn bench_crossing_steps_per_second() {
    let ids = [
        ("MiniGrid-SimpleCrossingS9N1-v0", 860),
        ("MiniGrid-SimpleCrossingS9N1-v0", 861),
        ("MiniGrid-SimpleCrossingS9N2-v0", 860),
        ("MiniGrid-SimpleCrossingS9N2-v0", 861),
        ("MiniGrid-SimpleCrossingS9N3-v0", 860),
        ("MiniGrid-SimpleCrossingS9N3-v0", 861),
        ("MiniGrid-LavaCrossingS9N1-v0", 860),
        ("MiniGrid-LavaCrossingS9N1-v0", 861),
        ("MiniGrid-LavaCrossingS9N2-v0", 860),
        ("MiniGrid-LavaCrossingS9N2-v0", 861),
    ];
    let tasks: Vec<CrossingTask> = ids
        .iter()
        .map(|&(id, seed)| CrossingTask::from_gym_id(id, seed).unwrap())
        .collect();
    let mut env = Crossing::new(tasks).unwrap();
    let mut obs = vec![0.0f32; env.obs_spec().len()];
    let steps = 5_000_000u64;
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut checksum = 0.0f64;
    let mut episodes = 0u64;
    env.reset(&mut obs);
    let start = Instant::now();
    for _ in 0..steps {
        // xorshift: a cheap, fixed action stream.
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let s = env.step(Action::Discrete((state % 3) as usize), &mut obs);
        checksum += f64::from(s.reward) + f64::from(obs[10]);
        if s.done {
            episodes += 1;
            env.set_task((episodes % 10) as usize).unwrap();
            env.reset(&mut obs);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "{steps} steps, {episodes} episodes in {secs:.3} s: {:.0} steps/s (checksum {checksum})",
        steps as f64 / secs
    );
}
