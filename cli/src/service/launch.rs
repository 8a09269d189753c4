//! `maskrl launch`: one command for a multi-process run on this machine. Starts the learner,
//! the evaluator and N actors as child processes, streams their logs with a prefix, restarts
//! a child that dies (a learner with `--resume`), records who runs where in
//! `RUN_DIR/run.json`, and stops everything on Ctrl-C.

use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde::Serialize;

use learner::config::Algorithm;

use crate::run::RunArgs;
use crate::service::interrupted;
use crate::service::learner::LEARNER_ADDR_FILE;

/// The file in the run folder `maskrl scale` writes the wanted actor counts to (JSON,
/// [`Wanted`]).
pub(crate) const SCALE_FILE: &str = "actors.target";

/// A child that keeps dying is given up on after this many restarts.
const MAX_RESTARTS: u32 = 5;
/// How long actors may run on after the learner finished before they are stopped.
const WIND_DOWN: Duration = Duration::from_secs(60);

#[derive(clap::Args)]
pub struct LaunchArgs {
    #[command(flatten)]
    pub(crate) run: RunArgs,
    /// gRPC actor processes (default: the config's `impala.n_actors`, less `--shm-actors`).
    #[arg(long)]
    pub(crate) actors: Option<usize>,
    /// Actor processes that stream over iceoryx2 shared memory instead of gRPC.
    #[arg(long, default_value_t = 0)]
    pub(crate) shm_actors: usize,
    /// The learner's port on loopback (default: a free one).
    #[arg(long)]
    pub(crate) port: Option<u16>,
    /// Passed to the learner: drop unrolls acted with a policy more than this many learner
    /// steps old (counted), which bounds staleness on a crowded host.
    #[arg(long)]
    pub(crate) max_policy_lag: Option<u64>,
    #[arg(long, env = "MASKRL_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<String>,
    /// Passed to the learner: its Prometheus endpoint (the address lands in
    /// RUN_DIR/learner.metrics.addr).
    #[arg(long)]
    pub(crate) metrics_listen: Option<SocketAddr>,
    /// Passed to the evaluator: its Prometheus endpoint with the stored eval points
    /// (RUN_DIR/evaluator.metrics.addr).
    #[arg(long)]
    pub(crate) evaluator_metrics_listen: Option<SocketAddr>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
enum Role {
    Learner,
    Evaluator,
    Actor,
}

/// How an actor's unrolls reach the learner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
enum Transport {
    Grpc,
    Shm,
}

impl Transport {
    const ALL: [Transport; 2] = [Transport::Grpc, Transport::Shm];
}

/// What `maskrl scale` asks for; `None` leaves that kind of actor as it is.
#[derive(Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub(crate) struct Wanted {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    actors: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    shm_actors: Option<usize>,
}

impl Wanted {
    fn of(&self, t: Transport) -> Option<usize> {
        match t {
            Transport::Grpc => self.actors,
            Transport::Shm => self.shm_actors,
        }
    }
}

struct Proc {
    role: Role,
    /// Actors only.
    transport: Option<Transport>,
    name: String,
    args: Vec<String>,
    child: Option<Child>,
    restarts: u32,
    /// Exited successfully (or was stopped on purpose).
    done: bool,
    restart_at: Option<Instant>,
}

#[derive(Serialize)]
struct Manifest<'a> {
    run_dir: String,
    learner: String,
    children: Vec<ManifestEntry<'a>>,
}

#[derive(Serialize)]
struct ManifestEntry<'a> {
    role: Role,
    #[serde(skip_serializing_if = "Option::is_none")]
    transport: Option<Transport>,
    name: &'a str,
    pid: Option<u32>,
    restarts: u32,
    running: bool,
}

pub fn run(args: LaunchArgs) -> anyhow::Result<()> {
    let stop = interrupted();
    let mut l = Launcher::new(&args)?;
    let _ = std::fs::remove_file(l.dir.join(LEARNER_ADDR_FILE));
    let mut learner = Proc::new(Role::Learner, "learner", l.learner_args(&args.run));
    spawn_child(&l.exe, l.token.as_deref(), &mut learner)?;
    wait_for_learner(&l.dir, &mut learner)?;
    l.procs.push(learner);
    let store = l.dir.join("results.sqlite").display().to_string();
    let mut evaluator_args: Vec<String> = ["evaluator", "--learner", &l.addr, "--store", &store]
        .map(String::from)
        .to_vec();
    if let Some(addr) = args.evaluator_metrics_listen {
        evaluator_args.extend(["--metrics-listen".into(), addr.to_string()]);
    }
    l.procs
        .push(Proc::new(Role::Evaluator, "evaluator", evaluator_args));
    let (grpc, shm) = (l.n_actors, args.shm_actors);
    let actors: Vec<Proc> = (0..grpc)
        .map(|i| l.new_actor(i, Transport::Grpc))
        .chain((0..shm).map(|i| l.new_actor(grpc + i, Transport::Shm)))
        .collect();
    l.procs.extend(actors);
    l.next_actor = grpc + shm;
    let _ = std::fs::remove_file(l.dir.join(SCALE_FILE));
    for p in l.procs.iter_mut().skip(1) {
        spawn_child(&l.exe, l.token.as_deref(), p)?;
    }
    l.write_manifest()?;
    loop {
        if stop.load(Ordering::Relaxed) {
            l.stop_all()?;
            bail!(
                "interrupted: every child stopped (resume with `maskrl launch --resume {}`)",
                l.dir.display()
            );
        }
        let mut changed = l.learner_done_at.is_none() && l.apply_scaling()?;
        changed |= l.supervise()?;
        if changed {
            l.write_manifest()?;
        }
        if l.wound_down() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    l.stop_all()?;
    if !l.procs.iter().any(|p| p.role == Role::Evaluator && p.done) {
        bail!("the evaluator did not finish its eval points");
    }
    tracing::info!(dir = %l.dir.display(), "run finished");
    Ok(())
}

/// The launcher's state: what it starts, and every child it has started.
struct Launcher {
    dir: PathBuf,
    exe: PathBuf,
    /// The learner's address on loopback.
    addr: String,
    token: Option<String>,
    ppo: bool,
    /// gRPC actors at the start.
    n_actors: usize,
    /// PPO: the fixed shard count (every actor process is one).
    shards: usize,
    learner_threads: usize,
    max_policy_lag: Option<u64>,
    metrics_listen: Option<SocketAddr>,
    procs: Vec<Proc>,
    /// The index the next new actor gets.
    next_actor: usize,
    learner_done_at: Option<Instant>,
}

impl Launcher {
    fn new(args: &LaunchArgs) -> anyhow::Result<Self> {
        let dir = args.run.run_dir()?;
        let cfg = crate::run::resolve_config(&args.run).ok();
        // PPO is synchronous: every actor is one shard of the workers, fixed for the run
        // (default one, which is `maskrl run`'s numbers exactly).
        let ppo = cfg.as_ref().is_some_and(|c| c.algorithm == Algorithm::Ppo);
        let n_actors = match (args.actors, &cfg) {
            (Some(n), _) => n,
            (None, Some(_)) if ppo => usize::from(args.shm_actors == 0),
            (None, Some(c)) => c.impala.n_actors.saturating_sub(args.shm_actors),
            (None, None) => 1,
        };
        let shards = n_actors + args.shm_actors;
        if ppo && shards == 0 {
            bail!("--actors 0 --shm-actors 0: a PPO run needs at least one actor");
        }
        // The run's cores (`--threads`, else every core) less one per actor process (each
        // acts on one thread), so that the learner's team never waits on a member the actors
        // keep off a core. Lock-step PPO actors wait while the learner updates: it takes all.
        let cores = nn::Threads::all_cores().count();
        let learner_threads = if ppo {
            cores
        } else {
            cores.saturating_sub(shards).max(1)
        };
        let port = match args.port {
            Some(p) => p,
            None => free_port()?,
        };
        let addr: SocketAddr = ([127, 0, 0, 1], port).into();
        Ok(Self {
            dir,
            exe: std::env::current_exe().context("finding the maskrl binary")?,
            addr: addr.to_string(),
            token: args.token.clone(),
            ppo,
            n_actors,
            shards,
            learner_threads,
            max_policy_lag: args.max_policy_lag,
            metrics_listen: args.metrics_listen,
            procs: Vec::new(),
            next_actor: 0,
            learner_done_at: None,
        })
    }

    fn learner_args(&self, run: &RunArgs) -> Vec<String> {
        let mut a = vec!["learner".to_owned()];
        a.extend(run.to_cli());
        a.extend([
            "--listen".into(),
            self.addr.clone(),
            "--external-evaluator".into(),
            // Always: `maskrl scale --shm-actors` may add same-host actors later.
            "--shm".into(),
        ]);
        if self.ppo {
            a.extend(["--ppo-shards".into(), self.shards.to_string()]);
        }
        if let Some(lag) = self.max_policy_lag {
            a.extend(["--max-policy-lag".into(), lag.to_string()]);
        }
        if let Some(addr) = self.metrics_listen {
            a.extend(["--metrics-listen".into(), addr.to_string()]);
        }
        a.extend(["--threads".into(), self.learner_threads.to_string()]);
        a
    }

    fn new_actor(&self, i: usize, transport: Transport) -> Proc {
        let name = match transport {
            Transport::Grpc => format!("actor-{i}"),
            Transport::Shm => format!("shm-actor-{i}"),
        };
        let mut args = vec![
            "actor".into(),
            "--learner".into(),
            self.addr.clone(),
            "--name".into(),
            name.clone(),
        ];
        if transport == Transport::Shm {
            args.push("--shm".into());
        }
        if self.ppo {
            // Actors are numbered 0.. across both transports: their index is the shard.
            args.extend(["--shard".into(), i.to_string()]);
        }
        let mut p = Proc::new(Role::Actor, &name, args);
        p.transport = Some(transport);
        p
    }

    /// Starts or stops actors as `maskrl scale` asked; whether anything changed.
    fn apply_scaling(&mut self) -> anyhow::Result<bool> {
        let Some(wanted) = wanted_actors(&self.dir) else {
            return Ok(false);
        };
        if ppo_refuses_scaling(self.ppo) {
            return Ok(false);
        }
        let mut changed = false;
        for transport in Transport::ALL {
            let Some(wanted) = wanted.of(transport) else {
                continue;
            };
            let live: Vec<usize> = (0..self.procs.len())
                .filter(|&i| self.procs[i].transport == Some(transport) && !self.procs[i].done)
                .collect();
            for _ in live.len()..wanted {
                let mut p = self.new_actor(self.next_actor, transport);
                self.next_actor += 1;
                spawn_child(&self.exe, self.token.as_deref(), &mut p)?;
                self.procs.push(p);
            }
            for &i in live.iter().rev().take(live.len().saturating_sub(wanted)) {
                let p = &mut self.procs[i];
                stop_children(p.child.take().into_iter().collect());
                p.restart_at = None;
                p.done = true;
                tracing::info!(child = p.name, "stopped (scaled down)");
            }
            if wanted != live.len() {
                tracing::info!(?transport, actors = wanted, "scaled");
                changed = true;
            }
        }
        Ok(changed)
    }

    /// Restarts children whose backoff is over and notes those that exited; whether
    /// anything changed. A child that keeps failing stops the run.
    fn supervise(&mut self) -> anyhow::Result<bool> {
        let mut changed = false;
        for i in 0..self.procs.len() {
            if let Some(at) = self.procs[i].restart_at
                && Instant::now() >= at
            {
                if self.procs[i].role == Role::Learner {
                    self.procs[i].args = self.learner_args(&RunArgs::resume_of(&self.dir));
                }
                let p = &mut self.procs[i];
                p.restart_at = None;
                spawn_child(&self.exe, self.token.as_deref(), p)?;
                changed = true;
                continue;
            }
            let p = &mut self.procs[i];
            let Some(status) = p.child.as_mut().map(Child::try_wait).transpose()?.flatten() else {
                continue;
            };
            p.child = None;
            changed = true;
            let finished_role = self.learner_done_at.is_some() && p.role == Role::Actor;
            if status.success() || finished_role {
                p.done = true;
                if p.role == Role::Learner {
                    self.learner_done_at = Some(Instant::now());
                }
                tracing::info!(child = p.name, %status, "exited");
                continue;
            }
            if p.restarts >= MAX_RESTARTS {
                let name = p.name.clone();
                self.stop_all()?;
                bail!(
                    "{name} failed {} times ({status}); the run is stopped",
                    MAX_RESTARTS + 1
                );
            }
            p.restarts += 1;
            let backoff = Duration::from_millis(500) * 2u32.pow(p.restarts.min(5));
            tracing::warn!(child = p.name, %status, restart_in = ?backoff, "died; restarting");
            p.restart_at = Some(Instant::now() + backoff);
        }
        Ok(changed)
    }

    /// The learner finished, the evaluator stored everything, and the actors are done (or
    /// had their time to finish).
    fn wound_down(&self) -> bool {
        let Some(at) = self.learner_done_at else {
            return false;
        };
        let evaluator_done = self
            .procs
            .iter()
            .any(|p| p.role == Role::Evaluator && p.done);
        let actors_done = self.procs.iter().all(|p| p.role != Role::Actor || p.done);
        if evaluator_done && (actors_done || at.elapsed() > Duration::from_secs(5)) {
            return true;
        }
        if at.elapsed() > WIND_DOWN {
            tracing::warn!(
                "children still running {WIND_DOWN:?} after the learner finished; stopping them"
            );
            return true;
        }
        false
    }

    fn stop_all(&mut self) -> anyhow::Result<()> {
        stop_all(&mut self.procs);
        self.write_manifest()
    }

    fn write_manifest(&self) -> anyhow::Result<()> {
        write_manifest(&self.dir, &self.addr, &self.procs)
    }
}

/// Starts `p`'s process, its output streamed to stderr with its name as a prefix.
fn spawn_child(exe: &Path, token: Option<&str>, p: &mut Proc) -> anyhow::Result<()> {
    let mut cmd = Command::new(exe);
    cmd.args(&p.args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    if let Some(t) = token {
        cmd.env("MASKRL_TOKEN", t);
    }
    die_with_launcher(&mut cmd);
    let mut child = cmd
        .spawn()
        .with_context(|| format!("starting {} ({})", p.name, exe.display()))?;
    let out = child
        .stdout
        .take()
        .map(|s| Box::new(s) as Box<dyn std::io::Read + Send>);
    let err = child
        .stderr
        .take()
        .map(|s| Box::new(s) as Box<dyn std::io::Read + Send>);
    for stream in [out, err].into_iter().flatten() {
        let prefix = p.name.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines().map_while(Result::ok) {
                eprintln!("[{prefix}] {line}");
            }
        });
    }
    tracing::info!(child = p.name, pid = child.id(), "started");
    p.child = Some(child);
    Ok(())
}

/// A synchronous PPO run has a fixed set of shards: scaling is refused (logged).
fn ppo_refuses_scaling(ppo: bool) -> bool {
    if ppo {
        tracing::warn!("a PPO run's actors are its fixed shards: `maskrl scale` ignored");
    }
    ppo
}

/// The actor counts `maskrl scale` asked for, if any; taken once (actors that finish or die
/// later are the restart logic's, not a reason to start more). A file that does not parse
/// is ignored with a warning (the launcher keeps running).
fn wanted_actors(dir: &Path) -> Option<Wanted> {
    let path = dir.join(SCALE_FILE);
    let text = std::fs::read_to_string(&path).ok()?;
    let _ = std::fs::remove_file(&path);
    match serde_json::from_str(&text) {
        Ok(w) => Some(w),
        Err(e) => {
            tracing::warn!(file = SCALE_FILE, text, error = %e, "ignored");
            None
        }
    }
}

#[derive(clap::Args)]
pub struct ScaleArgs {
    /// The run folder of a `maskrl launch`.
    run: PathBuf,
    /// The number of gRPC actor processes to run from now on.
    #[arg(long, required_unless_present = "shm_actors")]
    actors: Option<usize>,
    /// The number of shared-memory actor processes to run from now on.
    #[arg(long)]
    shm_actors: Option<usize>,
}

/// `maskrl scale RUN [--actors N] [--shm-actors M]`: asks the run's `maskrl launch` to
/// start or stop actors.
pub fn scale(args: ScaleArgs) -> anyhow::Result<()> {
    if !args.run.join("run.json").exists() {
        bail!(
            "{} has no run.json: not the folder of a running `maskrl launch`",
            args.run.display()
        );
    }
    let wanted = Wanted {
        actors: args.actors,
        shm_actors: args.shm_actors,
    };
    let tmp = args.run.join(format!("{SCALE_FILE}.tmp"));
    std::fs::write(&tmp, serde_json::to_vec(&wanted)?)?;
    std::fs::rename(&tmp, args.run.join(SCALE_FILE))?;
    println!(
        "asked the launcher of {} for {}; run.json lists them",
        args.run.display(),
        serde_json::to_string(&wanted)?
    );
    Ok(())
}

impl Proc {
    fn new(role: Role, name: &str, args: Vec<String>) -> Self {
        Self {
            role,
            transport: None,
            name: name.to_owned(),
            args,
            child: None,
            restarts: 0,
            done: false,
            restart_at: None,
        }
    }
}

/// Waits for the learner to write its address (it is then serving), or to die trying.
fn wait_for_learner(dir: &Path, learner: &mut Proc) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(300);
    while !dir.join(LEARNER_ADDR_FILE).exists() {
        if let Some(status) = learner
            .child
            .as_mut()
            .and_then(|c| c.try_wait().ok().flatten())
        {
            bail!("the learner exited ({status}) before serving; see its log above");
        }
        if Instant::now() > deadline {
            bail!("the learner did not start serving within 300 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

/// How long a child has to exit after SIGTERM before it is killed.
const STOP_GRACE: Duration = Duration::from_secs(10);

fn stop_all(procs: &mut [Proc]) {
    for p in procs.iter_mut() {
        p.restart_at = None;
    }
    stop_children(procs.iter_mut().filter_map(|p| p.child.take()).collect());
}

/// SIGTERM to every child, up to [`STOP_GRACE`] for them all to exit, then SIGKILL.
fn stop_children(mut children: Vec<Child>) {
    for c in &children {
        terminate(c);
    }
    let deadline = Instant::now() + STOP_GRACE;
    for c in &mut children {
        wait_or_kill(c, deadline);
    }
}

fn terminate(c: &Child) {
    let Ok(pid) = libc::pid_t::try_from(c.id()) else {
        return;
    };
    // SAFETY: `kill` only sends a signal; the child is not reaped yet (we hold its `Child`
    // and have not waited on it), so the pid is still this child's.
    unsafe {
        libc::kill(pid, libc::SIGTERM);
    }
}

fn wait_or_kill(c: &mut Child, deadline: Instant) {
    while Instant::now() < deadline {
        if !matches!(c.try_wait(), Ok(None)) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    tracing::warn!(
        pid = c.id(),
        "a child ignored SIGTERM for {STOP_GRACE:?}; killing it"
    );
    let _ = c.kill();
    let _ = c.wait();
}

/// A child gets SIGTERM when the launcher dies, even by SIGKILL, so that no learner or actor
/// outlives it (Linux: `PR_SET_PDEATHSIG`; the launcher spawns from its main thread).
pub(crate) fn die_with_launcher(cmd: &mut Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        let launcher = std::process::id();
        // SAFETY: the hook runs in the forked child before exec and calls only `prctl` and
        // `getppid`, both async-signal-safe; it allocates nothing.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) == -1 {
                    return Err(std::io::Error::last_os_error());
                }
                // The launcher may have died before the flag was set.
                if libc::getppid() as u32 != launcher {
                    return Err(std::io::Error::other("the launcher exited"));
                }
                Ok(())
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = cmd;
}

fn free_port() -> anyhow::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

fn write_manifest(dir: &Path, learner: &str, procs: &[Proc]) -> anyhow::Result<()> {
    let manifest = Manifest {
        run_dir: dir.display().to_string(),
        learner: learner.to_owned(),
        children: procs
            .iter()
            .map(|p| ManifestEntry {
                role: p.role,
                transport: p.transport,
                name: &p.name,
                pid: p.child.as_ref().map(Child::id),
                restarts: p.restarts,
                running: p.child.is_some(),
            })
            .collect(),
    };
    let path: PathBuf = dir.join("run.json");
    let tmp = dir.join("run.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(&manifest)?)?;
    std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
