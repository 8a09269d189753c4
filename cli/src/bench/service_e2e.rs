//! `maskrl bench service`'s end-to-end cases: a CT8 PPO run (MASK LC) in one process
//! (`maskrl run`) beside the same run launched as processes (`maskrl launch`: learner,
//! evaluator and 1 or 4 gRPC actors, or 1 iceoryx2 actor), then all of them again with a
//! second CPU-bound process on the host. Training frames/s come from each run's own train
//! points (steps over the summed iteration times: start-up and the last eval are left out),
//! so the runs compare on the work they share.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use anyhow::{Context, bail};

use evaluator::store::Store;

use super::{BenchOpts, Figure, Target};

/// The fraction of CT8's steps each run trains (8 tasks × 10 PPO iterations at 0.05).
const SCALE: &str = "0.05";
/// The bar: a launched run with 1 actor keeps this share of `maskrl run`'s rate.
const LAUNCH_SHARE: f64 = 0.9;

/// How a case runs the CT8 job.
#[derive(Clone, Copy)]
enum Way {
    InProcess,
    Launch { grpc: usize, shm: usize },
}

impl Way {
    fn label(self) -> String {
        match self {
            Way::InProcess => "maskrl run".into(),
            Way::Launch { grpc, shm: 0 } => format!("maskrl launch, {grpc} gRPC actor(s)"),
            Way::Launch { shm, .. } => format!("maskrl launch, {shm} iceoryx2 actor(s)"),
        }
    }

    fn args(self, out: &Path) -> Vec<String> {
        let mut a: Vec<String> = match self {
            Way::InProcess => vec!["run".into()],
            Way::Launch { .. } => vec!["launch".into()],
        };
        a.extend(["ct8", "--scale", SCALE, "--force", "--out"].map(String::from));
        a.push(out.display().to_string());
        if let Way::Launch { grpc, shm } = self {
            a.extend(["--actors".into(), grpc.to_string()]);
            a.extend(["--shm-actors".into(), shm.to_string()]);
        }
        a
    }
}

pub(super) fn run(_opts: BenchOpts, figures: &mut Vec<Figure>) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("finding the maskrl binary")?;
    let ways = [
        Way::InProcess,
        Way::Launch { grpc: 1, shm: 0 },
        Way::Launch { grpc: 4, shm: 0 },
        Way::Launch { grpc: 0, shm: 1 },
    ];
    for loaded in [false, true] {
        let hog = loaded.then(cpu_hog).transpose()?;
        let mut alone = None;
        for way in ways {
            let fps = frames_per_s(&exe, way)?;
            let load = if loaded {
                ", beside a CPU-bound process"
            } else {
                ""
            };
            figures.push(figure(
                format!("ct8 ppo {}{load}", way.label()),
                fps,
                "frames/s",
                None,
            ));
            match (way, alone) {
                (Way::InProcess, _) => alone = Some(fps),
                (Way::Launch { grpc: 1, shm: 0 }, Some(base)) => figures.push(figure(
                    format!("ct8 ppo launch (1 gRPC actor) / run{load}"),
                    fps / base,
                    "ratio",
                    Some(Target::AtLeast(LAUNCH_SHARE)),
                )),
                _ => {}
            }
        }
        if let Some(mut hog) = hog {
            let _ = hog.kill();
            let _ = hog.wait();
        }
    }
    Ok(())
}

/// One CT8 run the `way` says; its training frames/s.
fn frames_per_s(exe: &Path, way: Way) -> anyhow::Result<f64> {
    let dir = tempfile::tempdir()?;
    let t0 = Instant::now();
    let out = Command::new(exe)
        .args(way.args(dir.path()))
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("starting {}", way.label()))?;
    if !out.status.success() {
        bail!(
            "{} failed ({}): {}",
            way.label(),
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    tracing::debug!(
        case = way.label(),
        wall_s = t0.elapsed().as_secs_f64(),
        "ran"
    );
    let store = Store::open_read_only(dir.path().join("ct8-mask-lc-s86").join("results.sqlite"))?;
    let points = store.train_points("ct8-mask-lc-s86")?;
    let mut prev = 0;
    let (mut steps, mut seconds) = (0u64, 0f64);
    for p in &points {
        let n = p.global_step - prev;
        prev = p.global_step;
        steps += n;
        seconds += n as f64 / p.fps;
    }
    if seconds <= 0.0 {
        bail!("{}: no train points", way.label());
    }
    Ok(steps as f64 / seconds)
}

/// A process that keeps one core busy until killed.
fn cpu_hog() -> anyhow::Result<Child> {
    Command::new("sh")
        .args(["-c", "while :; do :; done"])
        .stdin(Stdio::null())
        .spawn()
        .context("starting a CPU-bound shell loop")
}

fn figure(case: String, value: f64, unit: &'static str, target: Option<Target>) -> Figure {
    Figure {
        bench: "service",
        case,
        value,
        unit,
        target,
        anchor: None,
    }
}
