//! Every `procgen_*.json` golden file, replayed against procgen's `libenv.so`.
//!
//! The library is fetched by `scripts/fetch-procgen.sh` (CI runs it first). When the vectors are
//! there but the library is not, the test fails, unless `MASKRL_SKIP_PROCGEN=1` says to skip.
//! `MASKRL_SLOW_TESTS=1` adds a stepping-speed measurement (run it with `--release`).

use std::sync::Arc;
use std::time::Instant;

use envs::procgen::{self, ProcgenLib, ProcgenOptions, ProcgenVec};

fn library() -> Option<Arc<ProcgenLib>> {
    match ProcgenLib::locate() {
        Ok(lib) => Some(lib),
        Err(e) if std::env::var("MASKRL_SKIP_PROCGEN").as_deref() == Ok("1") => {
            eprintln!("SKIP (MASKRL_SKIP_PROCGEN=1): procgen vectors not replayed: {e}");
            None
        }
        Err(e) => panic!("{e}\n(set MASKRL_SKIP_PROCGEN=1 to skip the procgen tests locally)"),
    }
}

#[test]
fn every_procgen_vector_file_replays_exactly() {
    let files = testkit::family_files("procgen_");
    let Some(_) = library() else { return };
    for path in files {
        let report = envs::vectors::replay(&path).unwrap_or_else(|e| panic!("{e}"));
        let shown: Vec<String> = report
            .mismatches
            .iter()
            .take(20)
            .map(ToString::to_string)
            .collect();
        assert!(
            report.passed(),
            "{}: {} of {} checks differ:\n{}",
            path.display(),
            report.mismatches.len(),
            report.checks,
            shown.join("\n")
        );
        eprintln!("{}: {} checks passed", path.display(), report.checks);
    }
}

#[test]
fn a_tampered_stream_is_reported_with_its_location() {
    let files = testkit::family_files("procgen_");
    let Some(lib) = library() else { return };
    let mut value = envs::vectors::load(&files[0]).unwrap();
    let step = value
        .pointer_mut("/games/1/steps/17")
        .expect("games[1].steps[17] exists");
    step["obs_sha256"] = "0000000000000000".into();
    step["first"] = (1 - step["first"].as_i64().unwrap()).into();
    let report = procgen::vectors::replay_with(&lib, &value).unwrap();
    let found: Vec<(&str, &str)> = report
        .mismatches
        .iter()
        .map(|m| (m.location.as_str(), m.field.as_str()))
        .collect();
    assert_eq!(
        found,
        [
            ("games[1].steps[17]", "first"),
            ("games[1].steps[17]", "obs_sha256")
        ]
    );
}

#[test]
fn a_missing_library_error_says_how_to_get_it() {
    // Runs in a child process so the variable does not leak into the other tests.
    if std::env::var_os("PROCGEN_CHILD").is_some() {
        let err = procgen::library_path().unwrap_err().to_string();
        assert!(
            err.contains("scripts/fetch-procgen.sh") && err.contains("MASKRL_PROCGEN_LIB"),
            "{err}"
        );
        let err = procgen::vectors::replay(&serde_json::json!({})).unwrap_err();
        assert!(err.contains("scripts/fetch-procgen.sh"), "{err}");
        return;
    }
    let status = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "a_missing_library_error_says_how_to_get_it",
            "--nocapture",
        ])
        .env("PROCGEN_CHILD", "1")
        .env("MASKRL_PROCGEN_LIB", "/nonexistent/libenv.so")
        .status()
        .unwrap();
    assert!(status.success());
}

/// Steps per second, one core: each curriculum game alone, then as a vector of 16.
#[test]
fn stepping_speed() {
    if std::env::var("MASKRL_SLOW_TESTS").as_deref() != Ok("1") {
        eprintln!("skipped: set MASKRL_SLOW_TESTS=1 (and use --release) to measure stepping speed");
        return;
    }
    let Some(lib) = library() else { return };
    let mut single = Vec::new();
    for &game in procgen::CURRICULUM_GAMES {
        for num_envs in [1usize, 16] {
            let options = ProcgenOptions {
                rand_seed: Some(1),
                ..ProcgenOptions::train(game)
            };
            let mut vec = ProcgenVec::new(&lib, &options, num_envs).unwrap();
            let steps = 40_000 / num_envs;
            let mut actions = vec![0i32; num_envs];
            let mut state = 0x9e37_79b9u32;
            let (start, cpu_start) = (Instant::now(), thread_cpu_ns());
            for _ in 0..steps {
                for a in &mut actions {
                    state ^= state << 13;
                    state ^= state >> 17;
                    state ^= state << 5;
                    *a = (state % 15) as i32;
                }
                vec.act(&actions).unwrap();
            }
            let wall = start.elapsed().as_secs_f64();
            // On a shared machine the wall clock counts other processes' time slices too;
            // the thread's own CPU time gives the per-core rate.
            let cpu = thread_cpu_ns()
                .zip(cpu_start)
                .map(|(end, start)| (end - start) as f64 * 1e-9);
            let total = (steps * num_envs) as f64;
            let rate = cpu.map_or(total / wall, |cpu| total / cpu);
            eprintln!(
                "procgen {game:>9} x{num_envs:<2}: {rate:>8.0} env steps/s per core (wall clock: {:.0}/s)",
                total / wall
            );
            if num_envs == 1 {
                single.push(rate);
            }
        }
    }
    single.sort_by(f64::total_cmp);
    let median = single[single.len() / 2];
    eprintln!("median single-env rate: {median:.0} steps/s per core");
    assert!(
        median >= 30_000.0,
        "median single-env rate {median:.0} steps/s is under 30k"
    );
}

/// CPU time this thread has run, in ns (Linux `/proc/thread-self/schedstat`, first field).
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}
