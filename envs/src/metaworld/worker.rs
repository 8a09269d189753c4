//! One `cw_worker.py` process and its pipe protocol (SPEC §6.4): spawned with the set-up's
//! python, its JSON header checked, then one request at a time with a deadline. A worker
//! that exits, stalls past the deadline or answers with bytes the protocol does not allow is
//! a [`WorkerError`] naming the request; the worker is then killed, never reused.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Deserialize;

/// The worker's source, run with `python -c` so a built binary needs no source tree.
pub const WORKER_PY: &str = include_str!("../../python/cw_worker.py");
/// The protocol version this client speaks.
pub const PROTOCOL: u32 = 1;
pub const OBS_DIM: usize = 39;
pub const ACT_DIM: usize = 4;
/// No Meta-World observation (positions in metres, quaternions, the gripper) or reward comes
/// near this; a larger value is garbage on the pipe.
const MAX_MAGNITUDE: f64 = 1e3;
/// How much of the worker's stderr an error quotes (its Python traceback).
const STDERR_TAIL: usize = 2048;

/// How to start a worker and how long to wait for it.
#[derive(Clone, Debug)]
pub struct WorkerCommand {
    /// A python with metaworld 3.1.1 and mujoco 3.3.0 (`scripts/setup-metaworld.sh`).
    pub python: PathBuf,
    /// The Meta-World stack that python has.
    pub suite: super::Suite,
    /// The MT50 task-record cache the worker reads (and writes when it has to build it).
    pub task_cache: PathBuf,
    /// Fault injection for tests (`MASKRL_CW_FAULT`: `die|garbage|hang:<n>`).
    pub fault: Option<String>,
    /// From spawn to the header line (building MT50 without a cache takes minutes).
    pub startup_timeout: Duration,
    /// From a request to its whole answer.
    pub request_timeout: Duration,
}

/// The header line a worker prints first.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
pub struct Header {
    pub protocol: u32,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub dtype: String,
    pub max_path_length: usize,
    pub tasks: Vec<String>,
}

/// What a step answers besides the observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReply {
    pub reward: f64,
    /// Meta-World's `info['success']` of this step (0 or 1).
    pub success: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// A request, for error messages.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Request {
    Start,
    SetTask(u8),
    Reset,
    Step,
}

impl std::fmt::Display for Request {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Request::Start => write!(f, "start-up"),
            Request::SetTask(k) => write!(f, "set task {k} (`T`)"),
            Request::Reset => write!(f, "reset (`R`)"),
            Request::Step => write!(f, "step (`S`)"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("cannot start the Meta-World worker `{python} -c cw_worker.py`: {source}")]
    Spawn {
        python: String,
        #[source]
        source: std::io::Error,
    },
    #[error("Meta-World worker, {request}: it exited ({status}); its stderr ends: {stderr}")]
    Died {
        request: Request,
        status: String,
        stderr: String,
    },
    #[error("Meta-World worker, {request}: no answer within {seconds} s; killed")]
    Timeout { request: Request, seconds: f64 },
    #[error("Meta-World worker, {request}: {detail}")]
    Protocol { request: Request, detail: String },
    #[error("Meta-World worker, {request}: it reported: {message}")]
    Reported { request: Request, message: String },
}

/// A running worker.
pub struct Worker {
    child: Child,
    stdin: ChildStdin,
    chunks: Stdout,
    pending: VecDeque<u8>,
    stderr: Arc<Mutex<VecDeque<u8>>>,
    header: Header,
    request_timeout: Duration,
}

impl Worker {
    /// Starts a worker and reads its header; a header this client does not speak is refused.
    pub fn spawn(cmd: &WorkerCommand) -> Result<Worker, WorkerError> {
        let mut command = Command::new(&cmd.python);
        command
            .arg("-c")
            .arg(WORKER_PY)
            .env("MASKRL_CW_CACHE", &cmd.task_cache)
            .env(super::SUITE_ENV_VAR, cmd.suite.as_str())
            .env("PYTHONUNBUFFERED", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        match &cmd.fault {
            Some(f) => command.env("MASKRL_CW_FAULT", f),
            None => command.env_remove("MASKRL_CW_FAULT"),
        };
        let mut child = command.spawn().map_err(|source| WorkerError::Spawn {
            python: cmd.python.display().to_string(),
            source,
        })?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr_pipe = child.stderr.take().expect("piped stderr");
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        spawn_stderr_tail(stderr_pipe, stderr.clone());
        let chunks = Stdout::new(stdout);
        let mut worker = Worker {
            child,
            stdin,
            chunks,
            pending: VecDeque::new(),
            stderr,
            header: Header::default(),
            request_timeout: cmd.request_timeout,
        };
        worker.header = worker.read_header(cmd.startup_timeout)?;
        Ok(worker)
    }

    pub fn header(&self) -> &Header {
        &self.header
    }

    /// Selects task `k` for the next reset.
    pub fn set_task(&mut self, k: u8) -> Result<(), WorkerError> {
        let request = Request::SetTask(k);
        self.send(request, &[b'T', k])?;
        let mut ack = [0u8; 1];
        self.read(request, &mut ack)?;
        match ack[0] {
            b'A' => self.check_in_step(request),
            other => Err(self.unexpected(request, other)),
        }
    }

    pub fn reset(&mut self, obs: &mut [f64; OBS_DIM]) -> Result<(), WorkerError> {
        self.send(Request::Reset, b"R")?;
        self.read_obs(Request::Reset, obs)?;
        self.check_in_step(Request::Reset)
    }

    /// One step with `action` (the caller clipped it to [−1, 1]).
    pub fn step(
        &mut self,
        action: &[f64; ACT_DIM],
        obs: &mut [f64; OBS_DIM],
    ) -> Result<StepReply, WorkerError> {
        self.send_step(action)?;
        self.read_step(obs)
    }

    /// Sends a step request without waiting for its answer ([`Worker::read_step`]), so that
    /// several workers can step at once.
    pub fn send_step(&mut self, action: &[f64; ACT_DIM]) -> Result<(), WorkerError> {
        let mut msg = [0u8; 1 + 8 * ACT_DIM];
        msg[0] = b'S';
        for (dst, a) in msg[1..].chunks_exact_mut(8).zip(action) {
            dst.copy_from_slice(&a.to_le_bytes());
        }
        self.send(Request::Step, &msg)
    }

    /// Reads the answer to the step [`Worker::send_step`] sent.
    pub fn read_step(&mut self, obs: &mut [f64; OBS_DIM]) -> Result<StepReply, WorkerError> {
        self.read_obs(Request::Step, obs)?;
        let mut tail = [0u8; 18];
        self.read(Request::Step, &mut tail)?;
        let f = |i: usize| f64::from_le_bytes(tail[i..i + 8].try_into().expect("8 bytes"));
        let flag = |b: u8, what: &str| match b {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(WorkerError::Protocol {
                request: Request::Step,
                detail: format!("{what} byte {other}, expected 0 or 1"),
            }),
        };
        let reply = StepReply {
            reward: f(0),
            success: f(8),
            terminated: flag(tail[16], "terminated")?,
            truncated: flag(tail[17], "truncated")?,
        };
        if reply.reward.is_nan()
            || reply.reward.abs() > MAX_MAGNITUDE
            || !(reply.success == 0.0 || reply.success == 1.0)
        {
            return Err(self.kill_with(WorkerError::Protocol {
                request: Request::Step,
                detail: format!(
                    "reward {} and success {}: expected |reward| ≤ {MAX_MAGNITUDE:e} and a \
                     success of 0 or 1",
                    reply.reward, reply.success
                ),
            }));
        }
        self.check_in_step(Request::Step)?;
        Ok(reply)
    }

    fn read_header(&mut self, timeout: Duration) -> Result<Header, WorkerError> {
        let request = Request::Start;
        let deadline = Instant::now() + timeout;
        let mut line = Vec::new();
        loop {
            let mut b = [0u8; 1];
            self.read_until(request, &mut b, deadline, timeout)?;
            if line.is_empty() && b[0] == b'E' {
                return Err(self.reported(request));
            }
            if b[0] == b'\n' {
                break;
            }
            line.push(b[0]);
            if line.len() > 64 * 1024 {
                return Err(self.kill_with(WorkerError::Protocol {
                    request,
                    detail: "a header line over 64 KiB".into(),
                }));
            }
        }
        let header: Header = serde_json::from_slice(&line).map_err(|e| WorkerError::Protocol {
            request,
            detail: format!(
                "the header line is not the protocol's JSON ({e}): {:?}",
                String::from_utf8_lossy(&line)
            ),
        })?;
        let expected = (PROTOCOL, OBS_DIM, ACT_DIM, "f64");
        let got = (
            header.protocol,
            header.obs_dim,
            header.act_dim,
            header.dtype.as_str(),
        );
        if got != expected || header.tasks.is_empty() {
            return Err(self.kill_with(WorkerError::Protocol {
                request,
                detail: format!(
                    "header {header:?}: this client speaks protocol {PROTOCOL}, {OBS_DIM} f64 \
                     observations, {ACT_DIM} actions, and needs at least one task"
                ),
            }));
        }
        Ok(header)
    }

    fn read_obs(&mut self, request: Request, obs: &mut [f64; OBS_DIM]) -> Result<(), WorkerError> {
        let mut buf = [0u8; 8 * OBS_DIM];
        self.read(request, &mut buf)?;
        if self.is_report(&buf) {
            let after: Vec<u8> = self.pending.drain(..).collect();
            self.pending.extend(buf[1..].iter().copied().chain(after));
            return Err(self.reported(request));
        }
        for (o, b) in obs.iter_mut().zip(buf.chunks_exact(8)) {
            *o = f64::from_le_bytes(b.try_into().expect("8 bytes"));
        }
        if let Some(i) = obs
            .iter()
            .position(|v| v.is_nan() || v.abs() > MAX_MAGNITUDE)
        {
            return Err(self.kill_with(WorkerError::Protocol {
                request,
                detail: format!(
                    "observation element {i} is {}, beyond Meta-World's ±{MAX_MAGNITUDE:e}",
                    obs[i]
                ),
            }));
        }
        Ok(())
    }

    /// Whether a full-length answer is in fact the worker's `E` report: an `E`, a plausible
    /// length, UTF-8 text, then the end of its stdout. An observation whose first byte is
    /// 0x45 passes the first three checks about once in 10⁷ and then waits two seconds.
    fn is_report(&mut self, answer: &[u8]) -> bool {
        if answer[0] != b'E' {
            return false;
        }
        let n = u32::from_le_bytes(answer[1..5].try_into().expect("4 bytes")) as usize;
        let text = &answer[5..answer.len().min(5 + n)];
        if n > 64 * 1024 || std::str::from_utf8(text).is_err() {
            return false;
        }
        let deadline = Instant::now() + Duration::from_secs(2);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.chunks.recv_timeout(left) {
                Ok(chunk) => self.pending.extend(chunk),
                Err(NoBytes::Closed) => return true,
                Err(NoBytes::Timeout) => return false,
            }
        }
    }

    /// A worker only writes what it is asked for, so bytes beyond an answer (or before a
    /// request) mean the stream is out of step: garbage, or an answer of the wrong length.
    fn check_in_step(&mut self, request: Request) -> Result<(), WorkerError> {
        while let Some(chunk) = self.chunks.try_recv() {
            self.pending.extend(chunk);
        }
        if self.pending.is_empty() {
            return Ok(());
        }
        let n = self.pending.len();
        Err(self.kill_with(WorkerError::Protocol {
            request,
            detail: format!("{n} byte(s) beyond the protocol's answers: the stream is out of step"),
        }))
    }

    fn send(&mut self, request: Request, bytes: &[u8]) -> Result<(), WorkerError> {
        self.check_in_step(request)?;
        let sent = self
            .stdin
            .write_all(bytes)
            .and_then(|()| self.stdin.flush());
        match sent {
            Ok(()) => Ok(()),
            Err(_) => Err(self.died(request)),
        }
    }

    /// Reads exactly `buf.len()` bytes of the answer to `request`; an answer cut short by the
    /// worker's exit is its `E` report when it starts with `E`, else a death.
    fn read(&mut self, request: Request, buf: &mut [u8]) -> Result<(), WorkerError> {
        let deadline = Instant::now() + self.request_timeout;
        self.read_until(request, buf, deadline, self.request_timeout)
    }

    fn read_until(
        &mut self,
        request: Request,
        buf: &mut [u8],
        deadline: Instant,
        timeout: Duration,
    ) -> Result<(), WorkerError> {
        let mut filled = 0;
        while filled < buf.len() {
            if let Some(b) = self.pending.pop_front() {
                buf[filled] = b;
                filled += 1;
                continue;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.chunks.recv_timeout(left) {
                Ok(chunk) => self.pending.extend(chunk),
                Err(NoBytes::Timeout) => {
                    return Err(self.kill_with(WorkerError::Timeout {
                        request,
                        seconds: timeout.as_secs_f64(),
                    }));
                }
                Err(NoBytes::Closed) => {
                    if filled == 0 || buf[0] != b'E' {
                        return Err(self.died(request));
                    }
                    // An error report shorter than the answer it replaces.
                    self.pending.extend(buf[1..filled].iter().copied());
                    return Err(self.reported(request));
                }
            }
        }
        Ok(())
    }

    fn unexpected(&mut self, request: Request, first: u8) -> WorkerError {
        if first == b'E' {
            return self.reported(request);
        }
        self.kill_with(WorkerError::Protocol {
            request,
            detail: format!("answer byte {first:#04x}, expected `A`"),
        })
    }

    /// The worker's `E` report, its `E` byte consumed: the length and the message follow.
    fn reported(&mut self, request: Request) -> WorkerError {
        let quick = Duration::from_secs(2);
        let deadline = Instant::now() + quick;
        let mut len = [0u8; 4];
        let message = match self.read_until(request, &mut len, deadline, quick) {
            Ok(()) => {
                let n = (u32::from_le_bytes(len) as usize).min(64 * 1024);
                let mut text = vec![0u8; n];
                match self.read_until(request, &mut text, deadline, quick) {
                    Ok(()) => String::from_utf8_lossy(&text).into_owned(),
                    Err(e) => format!("(a truncated report: {e})"),
                }
            }
            Err(e) => format!("(no report: {e})"),
        };
        self.kill_with(WorkerError::Reported { request, message })
    }

    fn died(&mut self, request: Request) -> WorkerError {
        // The stdout reader saw EOF; give the process a moment to be reaped.
        let status = (0..20)
            .find_map(|_| match self.child.try_wait() {
                Ok(Some(s)) => Some(s.to_string()),
                _ => {
                    std::thread::sleep(Duration::from_millis(25));
                    None
                }
            })
            .unwrap_or_else(|| "still running, its stdout closed".into());
        let err = WorkerError::Died {
            request,
            status,
            stderr: self.stderr_tail(),
        };
        self.kill_with(err)
    }

    fn kill_with(&mut self, err: WorkerError) -> WorkerError {
        let _ = self.child.kill();
        let _ = self.child.wait();
        err
    }

    fn stderr_tail(&self) -> String {
        // The stderr thread may still be draining the last lines.
        std::thread::sleep(Duration::from_millis(50));
        let tail = self.stderr.lock().expect("stderr tail lock");
        let text = String::from_utf8_lossy(&tail.iter().copied().collect::<Vec<_>>()).into_owned();
        if text.trim().is_empty() {
            "(nothing)".into()
        } else {
            text.trim().to_owned()
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.stdin.write_all(b"Q").and_then(|()| self.stdin.flush());
        let deadline = Instant::now() + Duration::from_millis(500);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Keeps the last [`STDERR_TAIL`] bytes of the worker's stderr for error messages.
/// The worker's stdout, read on the calling thread: `poll(2)` waits for bytes up to a
/// deadline, so an answer wakes the thread that asked for it without a hand-over from a
/// reader thread (one wake-up per step instead of two: on a shared 2-core host the second
/// one cost a quarter of the step).
struct Stdout {
    pipe: std::process::ChildStdout,
    buf: Box<[u8; 4096]>,
}

/// Why [`Stdout::recv_timeout`] returned no bytes.
#[derive(Debug, PartialEq, Eq)]
enum NoBytes {
    Timeout,
    /// The worker closed its stdout (it exited).
    Closed,
}

impl Stdout {
    fn new(pipe: std::process::ChildStdout) -> Self {
        Self {
            pipe,
            buf: Box::new([0u8; 4096]),
        }
    }

    /// The next bytes, waiting up to `wait` for them.
    fn recv_timeout(&mut self, wait: Duration) -> Result<&[u8], NoBytes> {
        use std::os::fd::AsRawFd;
        let deadline = Instant::now() + wait;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let mut fd = libc::pollfd {
                fd: self.pipe.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            };
            // Rounded up, so that a wait never ends before its deadline.
            let ms = left.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32;
            // SAFETY: one valid pollfd, for the duration of the call.
            let ready = unsafe { libc::poll(&mut fd, 1, ms) };
            if ready < 0 {
                if std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(NoBytes::Closed);
            }
            if ready == 0 {
                if Instant::now() >= deadline {
                    return Err(NoBytes::Timeout);
                }
                continue;
            }
            return match self.pipe.read(&mut self.buf[..]) {
                Ok(0) => Err(NoBytes::Closed),
                Ok(n) => Ok(&self.buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(_) => Err(NoBytes::Closed),
            };
        }
    }

    /// Bytes already waiting, without blocking.
    fn try_recv(&mut self) -> Option<&[u8]> {
        self.recv_timeout(Duration::ZERO).ok()
    }
}

fn spawn_stderr_tail(pipe: std::process::ChildStderr, tail: Arc<Mutex<VecDeque<u8>>>) {
    let _ = std::thread::Builder::new()
        .name("cw-worker-stderr".into())
        .spawn(move || {
            let mut reader = BufReader::new(pipe);
            let mut line = Vec::new();
            while reader.read_until(b'\n', &mut line).is_ok_and(|n| n > 0) {
                let mut t = tail.lock().expect("stderr tail lock");
                t.extend(line.drain(..));
                while t.len() > STDERR_TAIL {
                    t.pop_front();
                }
            }
        });
}
