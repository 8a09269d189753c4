//! Golden vectors: every `minigrid_*.json` file is replayed through the port.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use envs::minigrid::{Crossing, CrossingTask};
use envs::{Action, Env};

/// Counts allocations per thread, so the no-allocation test below is not
/// disturbed by tests running in parallel.
struct CountingAlloc;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: defers to the system allocator; the counter is a const-initialised
// thread-local, which needs no allocation itself.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

fn allocations() -> usize {
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn step_and_reset_do_not_allocate() {
    let tasks = vec![
        CrossingTask::from_gym_id("MiniGrid-LavaCrossingS9N2-v0", 861).unwrap(),
        CrossingTask::from_gym_id("MiniGrid-SimpleCrossingS11N5-v0", 3).unwrap(),
    ];
    let mut env = Crossing::new(tasks).unwrap();
    let mut obs = vec![0.0f32; env.obs_spec().len()];
    let before = allocations();
    for episode in 0..20 {
        env.set_task(episode % 2).unwrap();
        env.reset(&mut obs);
        for t in 0..500 {
            if env
                .step(Action::Discrete((t * 7 + episode) % 3), &mut obs)
                .done
            {
                break;
            }
        }
    }
    assert_eq!(allocations() - before, 0, "reset/step allocated");
}

#[test]
fn minigrid_vectors_replay_without_mismatch() {
    let files = testkit::family_files("minigrid_");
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

/// A file made with `gym_minigrid` 1.0.2 itself (`tests/data/gen_minigrid_crosscheck.py`)
/// for sizes, crossing counts and seeds beyond MG10, in the same format.
#[test]
fn gym_minigrid_crosscheck_replays_without_mismatch() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/minigrid_gym_minigrid102_crosscheck.json");
    let report = envs::vectors::replay(&path).unwrap();
    for m in &report.mismatches {
        eprintln!("  {m}");
    }
    assert!(
        report.passed(),
        "{} of {} checks mismatch",
        report.mismatches.len(),
        report.checks
    );
}
