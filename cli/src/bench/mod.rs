//! `maskrl bench ...`: performance figures, printed as a table or as JSON lines
//! (`{"bench":..,"case":..,"value":..,"unit":..}`).

mod envs;
mod methods;
mod nn;
mod run;
mod service;
mod service_e2e;

use clap::{Args, Subcommand};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Environment steps/s: one env on one core, and vectorised on all cores.
    Envs {
        #[command(flatten)]
        opts: BenchOpts,
    },
    /// Latency of the hand-written networks: masked MLP and Nature CNN train steps and
    /// inference, each with the GFLOP/s of its matrix products, and the effective-weight
    /// recompute W ⊙ M.
    Nn {
        #[command(flatten)]
        opts: BenchOpts,
        /// A Python with PyTorch: the batch-640 conv train step is then timed beside
        /// PyTorch's plain (unmasked) step of the same network, in turns, and their ratio is
        /// checked against the target (at most 0.7).
        #[arg(long, env = "MASKRL_TORCH_PYTHON")]
        torch_python: Option<std::path::PathBuf>,
    },
    /// A CT8 PPO iteration split into snapshot, rollout and update (first and last task,
    /// MASK LC and the PPO baseline), one eval point, and the projected full-run time.
    Run {
        #[command(flatten)]
        opts: BenchOpts,
    },
    /// The transport's cost: the IMPALA learner's frames/s on unrolls in memory and fed by
    /// 1, 2, 4, 8 actors over gRPC (loopback) and iceoryx2 shared memory (CT8 MLP and ProcGen
    /// CNN learners), and raw delivery rates of CT-graph and ProcGen-sized unrolls.
    Service {
        #[command(flatten)]
        opts: BenchOpts,
        /// Which cases: the transport's cost, whole CT8 PPO runs (`maskrl run` beside
        /// `maskrl launch` with 1 and 4 gRPC actors and 1 iceoryx2 actor, alone and beside a
        /// CPU-bound process), or both.
        #[arg(long, value_enum, default_value_t = service::ServiceCases::All)]
        cases: service::ServiceCases,
    },
    /// The ProcGen IMPALA learner's frames/s under each lifelong method (plain IMPALA, MASK
    /// LC, online EWC, CLEAR, P&C and its two phases) on unrolls in memory, each baseline's
    /// ratio to plain IMPALA, online EWC's and P&C's Fisher times and the replays' memory per
    /// frame.
    Methods {
        #[command(flatten)]
        opts: BenchOpts,
    },
}

#[derive(Args, Clone, Copy)]
pub struct BenchOpts {
    /// Print one JSON object per line instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Seconds to measure each case for.
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
    /// The widest SIMD the hand-vectorised paths may use: `avx2` times a CPU with AVX-512 as
    /// one without it would run (the `gemm` crate's large products keep their own choice;
    /// without AVX2 the short products go to it too).
    #[arg(long, value_enum, default_value_t = IsaCap::Widest)]
    pub isa: IsaCap,
}

/// `--isa`.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum IsaCap {
    /// Whatever the CPU has.
    Widest,
    /// At most AVX2 with FMA.
    Avx2,
    /// Baseline x86-64 loops.
    Portable,
}

impl IsaCap {
    fn level(self) -> ::nn::simd::Isa {
        match self {
            IsaCap::Widest => ::nn::simd::Isa::Avx512,
            IsaCap::Avx2 => ::nn::simd::Isa::Avx2,
            IsaCap::Portable => ::nn::simd::Isa::Portable,
        }
    }
}

/// One measured figure.
pub struct Figure {
    pub bench: &'static str,
    pub case: String,
    pub value: f64,
    pub unit: &'static str,
    /// What the figure should reach, where the project set a target.
    pub target: Option<Target>,
    /// The same figure for the original Python code on this machine kind (STACK.md).
    pub anchor: Option<f64>,
}

impl Figure {
    /// How many times better than `anchor` the figure is: value/anchor for rates, anchor/value
    /// for times.
    fn speedup_over(&self, anchor: f64) -> f64 {
        if matches!(self.unit, "s" | "ms" | "µs" | "ns") {
            anchor / self.value
        } else {
            self.value / anchor
        }
    }
}

/// A performance target: at least (throughputs) or at most (latencies) `value`.
#[derive(Clone, Copy)]
pub enum Target {
    AtLeast(f64),
    AtMost(f64),
}

impl Target {
    fn met(self, value: f64) -> bool {
        match self {
            Target::AtLeast(t) => value >= t,
            Target::AtMost(t) => value <= t,
        }
    }

    fn describe(self) -> String {
        match self {
            Target::AtLeast(t) => format!(">= {}", human(t)),
            Target::AtMost(t) => format!("<= {}", human(t)),
        }
    }
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    let (BenchCommand::Envs { opts }
    | BenchCommand::Nn { opts, .. }
    | BenchCommand::Run { opts }
    | BenchCommand::Service { opts, .. }
    | BenchCommand::Methods { opts }) = &command;
    ::nn::simd::set_isa_cap(opts.isa.level());
    let (opts, figures) = match command {
        BenchCommand::Envs { opts } => (opts, envs::run(opts)?),
        BenchCommand::Nn { opts, torch_python } => (opts, nn::run(opts, torch_python.as_deref())?),
        BenchCommand::Run { opts } => (opts, run::run(opts)?),
        BenchCommand::Service { opts, cases } => (opts, service::run(opts, cases)?),
        BenchCommand::Methods { opts } => (opts, methods::run(opts)?),
    };
    report(&figures, opts.json);
    Ok(())
}

/// Prints figures side by side (table) or as JSON lines.
fn report(figures: &[Figure], json: bool) {
    if json {
        for f in figures {
            println!(
                "{}",
                serde_json::json!({"bench": f.bench, "case": f.case, "value": f.value, "unit": f.unit})
            );
        }
        return;
    }
    println!("{}", header());
    println!(
        "{:<8} {:<44} {:>14} {:<8} {:>14} {:>18}",
        "bench", "case", "value", "unit", "target", "python (speed-up)"
    );
    for f in figures {
        let (target, verdict) = match f.target {
            Some(t) => (t.describe(), if t.met(f.value) { "ok" } else { "MISSED" }),
            None => (String::new(), ""),
        };
        let anchor = f
            .anchor
            .map(|a| format!("{} ({:.1}x)", human(a), f.speedup_over(a)))
            .unwrap_or_default();
        println!(
            "{:<8} {:<44} {:>14} {:<8} {:>14} {:>18} {verdict}",
            f.bench,
            f.case,
            human(f.value),
            f.unit,
            target,
            anchor
        );
    }
}

/// The machine and build the figures come from.
fn header() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let profile = if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    };
    let isa = ::nn::simd::isa().name();
    format!("# maskrl bench profile={profile} cpu=\"{cpu}\" cores={cores} simd={isa}")
}

/// A number with thousands separators (integers) or 3 significant decimals.
fn human(v: f64) -> String {
    if v.abs() >= 1000.0 {
        let s = format!("{:.0}", v);
        let (sign, digits) = s.split_at(usize::from(s.starts_with('-')));
        let mut out = String::new();
        for (i, c) in digits.chars().enumerate() {
            if i > 0 && (digits.len() - i) % 3 == 0 {
                out.push(',');
            }
            out.push(c);
        }
        format!("{sign}{out}")
    } else {
        format!("{v:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::human;

    #[test]
    fn human_numbers() {
        assert_eq!(human(2_345_678.4), "2,345,678");
        assert_eq!(human(-1000.0), "-1,000");
        assert_eq!(human(12.34567), "12.346");
    }
}
