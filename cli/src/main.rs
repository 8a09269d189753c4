//! `maskrl`: lifelong RL with modulating masks.

mod bench;
mod enjoy;
mod envs_cmd;
mod export;
mod grid;
mod infer;
mod metrics;
mod report;
mod run;
mod service;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "maskrl",
    version,
    about = "Lifelong reinforcement learning with modulating masks"
)]
struct Cli {
    /// Threads this process may compute on (default: every core it sees). Give each process
    /// on a shared host its share: a learner that counts on a core another process holds
    /// waits for it on every pass. `maskrl launch` gives its learner the cores its actors
    /// leave free (`--threads` given to it caps the whole run's cores).
    #[arg(long, global = true, env = "MASKRL_THREADS")]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Inspect, roll out and verify environments.
    Envs {
        #[command(subcommand)]
        command: envs_cmd::EnvsCommand,
    },
    /// Train one lifelong-learning run (embedded: actor, learner and evaluator in one process).
    Run(run::RunArgs),
    /// An experiment grid (configs × methods × seeds, with the single-task references) as
    /// parallel runs: completed runs skipped, killed ones resumed, the tables printed at the end.
    Grid(grid::GridArgs),
    /// Watch a checkpointed policy on one task: its episodes as an animated PNG.
    Enjoy(enjoy::EnjoyArgs),
    /// A checkpointed policy's weights per task (effective `W ⊙ M`, or plain parameters) as
    /// one safetensors file, for PyTorch or numpy.
    Export(export::ExportArgs),
    /// Every learned task with its identity hidden (the masks scored by their policies'
    /// entropy) beside the oracle evaluation: accuracy and returns, a table and a plot.
    Infer(infer::InferArgs),
    /// The paper's metrics of runs: TPOT, final per-task eval, time to 75% of optimal,
    /// forward transfer against `--single-task` reference runs.
    Metrics(metrics::MetricsArgs),
    /// The appendix's significance tables, per-task tables and figures from many runs.
    Report {
        #[command(subcommand)]
        command: report::ReportCommand,
    },
    /// The IMPALA learner as a gRPC service (actors and an evaluator join it).
    Learner(service::learner::LearnerArgs),
    /// An actor process: joins a learner, acts, streams unrolls.
    Actor(service::actor::ActorArgs),
    /// The evaluator process: evaluates the learner's pinned snapshots, stores them, answers
    /// queries.
    Evaluator(service::evaluator::EvaluatorArgs),
    /// A multi-process run on this machine: learner, evaluator and N actors, supervised.
    Launch(service::launch::LaunchArgs),
    /// Start or stop actors of a running `maskrl launch` (RUN_DIR --actors N --shm-actors M).
    Scale(service::launch::ScaleArgs),
    /// The state of a multi-process run: learner (step, frames/s, queue, actors, drops) and
    /// evaluator (eval points stored).
    Status(service::query::StatusArgs),
    /// Ask a running evaluator: tasks, a task's curve, metrics, or watch new eval points.
    Query(service::query::QueryArgs),
    /// The standard gRPC health check of a learner or evaluator (for orchestrators' probes):
    /// exits 0 only when it is SERVING.
    Health(service::query::HealthArgs),
    /// Print performance figures (add --json for one JSON object per line).
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
}

impl Command {
    /// Whether the command's output is a report meant for a terminal or a pipe, and it
    /// neither serves nor streams over sockets for long.
    fn prints_for_a_pipe(&self) -> bool {
        matches!(
            self,
            Command::Envs { .. }
                | Command::Enjoy(_)
                | Command::Export(_)
                | Command::Infer(_)
                | Command::Metrics(_)
                | Command::Report { .. }
                | Command::Status(_)
                | Command::Query(_)
                | Command::Health(_)
        )
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // A command-line tool whose output is piped into `head` should end quietly when the pipe
    // closes, as C tools do, instead of panicking on the next print: restore SIGPIPE's
    // default action, which Rust's runtime sets to "ignore". Not in the processes that serve
    // or dial sockets: hyper writes with writev, which (unlike send) raises SIGPIPE on a
    // connection the peer reset, and a client that hung up (a refused certificate) killed
    // the learner without a word.
    if cli.command.prints_for_a_pipe() {
        // SAFETY: before any thread exists (parsing starts none); `signal` with SIG_DFL has
        // no other precondition.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    keep_freed_memory();
    nn::set_thread_budget(cli.threads);
    // A bench's output is its table: the servers and actors it starts would log every
    // join and listen at info (RUST_LOG still turns them on).
    let default_level = match cli.command {
        Command::Bench { .. } => "warn",
        _ => "info",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_level)),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal: `maskrl launch` and log files read children's stderr.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match cli.command {
        Command::Envs { command } => envs_cmd::run(command),
        Command::Run(args) => run::run(args),
        Command::Grid(args) => grid::run(args),
        Command::Metrics(args) => metrics::run(args),
        Command::Enjoy(args) => enjoy::run(args),
        Command::Export(args) => export::run(args),
        Command::Infer(args) => infer::run(args),
        Command::Report { command } => report::run(command),
        Command::Bench { command } => bench::run(command),
        Command::Learner(args) => service::learner::run(args),
        Command::Actor(args) => service::actor::run(args),
        Command::Evaluator(args) => service::evaluator::run(args),
        Command::Launch(args) => service::launch::run(args),
        Command::Scale(args) => service::launch::scale(args),
        Command::Status(args) => service::query::status(args),
        Command::Query(args) => service::query::query(args),
        Command::Health(args) => service::query::health(args),
    }
}

/// glibc hands freed blocks above 128 KiB back to the kernel (as mmap'd chunks or by trimming
/// the heap), so the activations and gradients a train step allocates and frees (one 200×200
/// weight is 160 KB) fault their pages in afresh on every step: that was half the time of a
/// batch-8 MLP train step here (883 → 420 µs with these settings, MASK LC). Freed memory
/// stays in the heap instead; only blocks of 32 MiB and more are mapped on their own.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: called at the start of main, before any thread exists; mallopt only sets
    // allocator parameters.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
