//! `maskrl enjoy` on a finished run's checkpoint and `maskrl envs rollout --animate`: the
//! episodes run and land in an animated PNG with every recorded frame.

mod common;

use std::path::Path;

/// The APNG's frame count (its `acTL` chunk) and its size (IHDR).
fn animation(path: &Path) -> (u32, u32, u32) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let reader = decoder.read_info().unwrap();
    let info = reader.info();
    let frames = info
        .animation_control()
        .unwrap_or_else(|| panic!("{} is not animated", path.display()))
        .num_frames;
    (frames, info.width, info.height)
}

/// "wrote PATH (N frames)" → N.
fn frames_said(out: &str) -> u32 {
    let line = out.lines().find(|l| l.starts_with("wrote ")).unwrap();
    let n = line.rsplit_once('(').unwrap().1;
    n.trim_end_matches(" frames)").parse().unwrap()
}

#[test]
fn enjoy_animates_a_checkpointed_policy_and_rollout_a_scripted_one() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().to_str().unwrap();
    let run = common::maskrl(&["run", "ct8", "--scale", "0.05", "--out", dir]);
    assert!(run.status.success(), "{}", common::text(&run));
    let run_dir = out.path().join("ct8-mask-lc-s86");
    let watched = common::maskrl(&[
        "enjoy",
        run_dir.to_str().unwrap(),
        "--task",
        "1",
        "--episodes",
        "2",
    ]);
    let text = common::text(&watched);
    assert!(watched.status.success(), "{text}");
    assert!(text.contains("task 1 (d3t1)"), "{text}");
    assert!(text.contains("episode 1: return"), "{text}");
    let (frames, w, h) = animation(&run_dir.join("enjoy-task-1.png"));
    assert_eq!(frames, frames_said(&text));
    // Two CT-graph episodes of at least the depth's steps each, reset frames included.
    assert!(frames >= 8, "{frames} frames");
    assert_eq!((w, h), (252, 252), "12x12 observations enlarged 21 times");

    let bad = common::maskrl(&["enjoy", run_dir.to_str().unwrap(), "--task", "8"]);
    assert!(!bad.status.success());
    assert!(
        common::text(&bad).contains("--task 8"),
        "{}",
        common::text(&bad)
    );

    let gif = out.path().join("mg10-expert.png");
    let rolled = common::maskrl(&[
        "envs",
        "rollout",
        "mg10",
        "--task",
        "0",
        "--episodes",
        "1",
        "--animate",
        gif.to_str().unwrap(),
    ]);
    let text = common::text(&rolled);
    assert!(rolled.status.success(), "{text}");
    let (frames, _, _) = animation(&gif);
    assert_eq!(frames, frames_said(&text));
    assert!(frames >= 2, "{frames} frames");
}
