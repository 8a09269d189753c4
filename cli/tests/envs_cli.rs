//! The `maskrl envs` commands, run as a user would run them.

mod common;

use std::path::Path;

use common::{maskrl, text};

#[test]
fn replay_passes_on_every_env_vector_file() {
    for family in envs::vectors::FAMILIES {
        let files = testkit::family_files(family);
        let args: Vec<&str> = ["envs", "replay"]
            .into_iter()
            .chain(files.iter().map(|p| p.to_str().unwrap()))
            .collect();
        let out = maskrl(&args);
        assert!(out.status.success(), "{}", text(&out));
        assert_eq!(
            text(&out).matches("PASS").count(),
            files.len(),
            "{}",
            text(&out)
        );
    }
}

#[test]
fn replay_reports_a_tampered_file_with_its_location() {
    let files = testkit::family_files("ctgraph_ct8");
    let original = std::fs::read_to_string(&files[0]).unwrap();
    let mut value: serde_json::Value = serde_json::from_str(&original).unwrap();
    // Flip the reward of the first step of the first episode.
    let reward = value
        .pointer_mut("/episodes/0/steps/0/reward")
        .expect("episodes[0].steps[0].reward exists in the CT-graph format");
    *reward = serde_json::json!(reward.as_f64().unwrap() + 0.5);
    let dir = std::env::temp_dir().join(format!("maskrl-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(files[0].file_name().unwrap());
    std::fs::write(&path, serde_json::to_string(&value).unwrap()).unwrap();

    let out = maskrl(&["envs", "replay", path.to_str().unwrap()]);
    assert!(!out.status.success(), "{}", text(&out));
    let t = text(&out);
    assert!(
        t.contains("FAIL") && t.contains("episodes[0]") && t.contains("reward"),
        "{t}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn replay_rejects_a_file_of_another_family() {
    let dir = std::env::temp_dir().join(format!("maskrl-family-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("vtrace_x.json");
    std::fs::write(&path, "{}").unwrap();
    let out = maskrl(&["envs", "replay", path.to_str().unwrap()]);
    assert!(!out.status.success());
    let t = text(&out);
    assert!(
        t.contains("unknown vector family") && t.contains("ctgraph_*.json"),
        "{t}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn expert_rollouts_reach_the_optimal_return() {
    let out = maskrl(&["envs", "rollout", "ct8", "--episodes", "1"]);
    assert!(out.status.success(), "{}", text(&out));
    let means: Vec<f64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.contains(" mean "))
        .map(|l| l.split_whitespace().last().unwrap().parse().unwrap())
        .collect();
    assert_eq!(means, vec![1.0; 8]);

    let out = maskrl(&["envs", "rollout", "mg10", "--episodes", "1", "--task", "5"]);
    assert!(out.status.success(), "{}", text(&out));
    // SPEC §6.2: task 5 (S9N3, seed 861) has L* = 19, optimal return 1 - 0.9*19/324.
    assert!(text(&out).contains("0.947222"), "{}", text(&out));
}

#[test]
fn show_renders_ascii_and_png() {
    let png = std::env::temp_dir().join(format!("maskrl-show-{}.png", std::process::id()));
    let out = maskrl(&[
        "envs",
        "show",
        "mg10",
        "--task",
        "6",
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains('#'));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    std::fs::remove_file(&png).ok();
    assert!(Path::new(env!("CARGO_BIN_EXE_maskrl")).exists());
}

#[test]
fn bad_input_is_a_clear_error_not_a_panic() {
    for (args, needle) in [
        (vec!["envs", "show", "ct9"], "unknown environment `ct9`"),
        (
            vec!["envs", "show", "ct8", "--task", "8"],
            "task index 8 out of range",
        ),
        (
            vec!["envs", "rollout", "MiniGrid-SimpleCrossingS9N1-v0@abc"],
            "abc",
        ),
    ] {
        let out = maskrl(&args);
        assert!(!out.status.success(), "{args:?}");
        let t = text(&out);
        assert!(
            t.contains(needle) && !t.contains("panicked"),
            "{args:?}: {t}"
        );
    }
}
