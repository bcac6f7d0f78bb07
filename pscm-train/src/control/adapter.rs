//! The adapter process that serves Gymnasium environments: `pscm-train` starts
//! `adapter/gym_adapter.py` (embedded in the binary) under a Python interpreter and talks to
//! it by the line protocol of `adapter/PROTOCOL.md`. Replies are read on the calling thread
//! (no hand-off between threads on the per-step path); a watchdog thread kills a child that
//! lets a reply wait past the timeout. The child is stopped and reaped when the client is
//! dropped, times out or breaks the protocol, and exits by itself when its stdin closes (the
//! parent died).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};
use thiserror::Error;

/// Version of the line protocol this client speaks (`adapter/PROTOCOL.md`).
pub const PROTOCOL_VERSION: u32 = 1;

/// The adapter program, run as `python -u -c ADAPTER_SOURCE`.
pub const ADAPTER_SOURCE: &str = include_str!("../../adapter/gym_adapter.py");

/// Where the pinned Python packages are listed, for error messages.
pub const REQUIREMENTS: &str = "pscm-train/adapter/requirements.txt";

/// Default wait for one reply.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(30);

/// Lines of the child's stderr kept for error messages.
const STDERR_TAIL_LINES: usize = 12;

/// How to start the adapter.
#[derive(Clone, Debug)]
pub struct AdapterOptions {
    /// The interpreter: `--python`, else `PSCM_PYTHON`, else `python3`.
    pub python: Option<PathBuf>,
    /// Longest wait for one reply before the child is stopped.
    pub timeout: Duration,
}

impl Default for AdapterOptions {
    fn default() -> Self {
        AdapterOptions {
            python: None,
            timeout: DEFAULT_TIMEOUT,
        }
    }
}

impl AdapterOptions {
    /// The interpreter to run: the explicit one, else `PSCM_PYTHON`, else `python3`.
    pub fn interpreter(&self) -> PathBuf {
        self.python
            .clone()
            .or_else(|| std::env::var_os("PSCM_PYTHON").map(PathBuf::from))
            .unwrap_or_else(|| PathBuf::from("python3"))
    }
}

/// Why the adapter failed, in words a user can act on.
#[derive(Debug, Error)]
pub enum AdapterError {
    /// The interpreter could not be started.
    #[error(
        "cannot start the Python interpreter `{python}`: {error}. Install Python 3 (3.8 or newer) \
         and the packages of {REQUIREMENTS}, or name an interpreter with --python or PSCM_PYTHON \
         (scripts/test-tools makes one at target/pyenv/bin/python)"
    )]
    Spawn {
        /// The interpreter.
        python: String,
        /// What the OS said.
        error: std::io::Error,
    },
    /// A Python package is missing.
    #[error(
        "the Python `{python}` lacks the package `{package}` ({detail}). Install the pinned \
         packages: `{python} -m pip install -r {REQUIREMENTS}`, or run scripts/test-tools and \
         use --python target/pyenv/bin/python"
    )]
    MissingPackage {
        /// The interpreter.
        python: String,
        /// The top-level package.
        package: String,
        /// Python's message.
        detail: String,
    },
    /// Python raised an exception; its type and text.
    #[error("{env}: the adapter reported {message}")]
    Python {
        /// The environment.
        env: String,
        /// `ExceptionType: text` as Python put it.
        message: String,
    },
    /// No reply in time; the child and its process group were stopped.
    #[error(
        "the adapter (`{python}`) sent no reply to `{op}` within {seconds} s and was stopped \
         after {waited:.1} s; raise --adapter-timeout if the environment is that slow"
    )]
    Timeout {
        /// The interpreter.
        python: String,
        /// The request waited on.
        op: String,
        /// The timeout.
        seconds: f64,
        /// Seconds from the request to the child's end, as measured.
        waited: f64,
    },
    /// The child ended (crashed, was killed) before replying.
    #[error("the adapter (`{python}`) {status} while `{op}` waited for its reply{stderr}")]
    Exited {
        /// The interpreter.
        python: String,
        /// The request waited on.
        op: String,
        /// How it ended, in words.
        status: String,
        /// The last lines of its stderr, introduced.
        stderr: String,
    },
    /// A reply that is not what the protocol says.
    #[error("the adapter (`{python}`) broke the protocol: {detail}")]
    Protocol {
        /// The interpreter.
        python: String,
        /// What was wrong.
        detail: String,
    },
}

/// One request (see PROTOCOL.md).
#[derive(Serialize)]
#[serde(tag = "op", rename_all = "lowercase")]
pub(super) enum Request<'a> {
    Make { env: &'a str },
    Reset { seed: u64 },
    Step { action: &'a [f64] },
    Bench { steps: u64, seed: u64 },
    Close,
}

impl Request<'_> {
    fn name(&self) -> &'static str {
        match self {
            Request::Make { .. } => "make",
            Request::Reset { .. } => "reset",
            Request::Step { .. } => "step",
            Request::Bench { .. } => "bench",
            Request::Close => "close",
        }
    }
}

/// Any reply: every field a reply may carry (PROTOCOL.md says which comes with which).
#[derive(Deserialize, Default)]
#[serde(default)]
pub(super) struct Reply {
    pub(super) pscm_adapter: Option<u32>,
    pub(super) error: Option<String>,
    pub(super) missing: Option<String>,
    pub(super) gymnasium: Option<String>,
    pub(super) obs_dim: Option<usize>,
    pub(super) act_dim: Option<usize>,
    pub(super) act_low: Option<Vec<Option<f64>>>,
    pub(super) act_high: Option<Vec<Option<f64>>>,
    pub(super) max_episode_steps: Option<usize>,
    pub(super) obs: Option<Vec<f64>>,
    pub(super) reward: Option<f64>,
    pub(super) terminated: Option<bool>,
    pub(super) truncated: Option<bool>,
    pub(super) steps: Option<u64>,
    pub(super) seconds: Option<f64>,
}

/// Kills the child when a reply is awaited past its deadline.
struct Watchdog {
    /// When the reply now awaited is due (`None`: nothing awaited).
    deadline: Arc<Mutex<Option<Instant>>>,
    /// The watchdog killed the child.
    fired: Arc<AtomicBool>,
    /// The adapter is gone: the watchdog thread ends.
    retired: Arc<AtomicBool>,
}

/// How often the watchdog looks at the deadline.
const WATCHDOG_PERIOD: Duration = Duration::from_millis(20);

impl Watchdog {
    fn start(child: Arc<Mutex<Child>>) -> Watchdog {
        let deadline = Arc::new(Mutex::new(None::<Instant>));
        let fired = Arc::new(AtomicBool::new(false));
        let retired = Arc::new(AtomicBool::new(false));
        let (d, f, r) = (
            Arc::clone(&deadline),
            Arc::clone(&fired),
            Arc::clone(&retired),
        );
        thread::spawn(move || {
            while !r.load(Ordering::Relaxed) {
                thread::sleep(WATCHDOG_PERIOD);
                let due = *lock(&d);
                if due.is_some_and(|due| Instant::now() >= due) {
                    f.store(true, Ordering::SeqCst);
                    // The whole group: a grandchild that holds stdout open would keep the
                    // blocked read on the caller's thread waiting. With it gone, the read
                    // sees the end of stdout.
                    kill_group(&mut lock(&child));
                    return;
                }
            }
        });
        Watchdog {
            deadline,
            fired,
            retired,
        }
    }

    fn arm(&self, timeout: Duration) {
        *lock(&self.deadline) = Some(Instant::now() + timeout);
    }

    fn disarm(&self) {
        *lock(&self.deadline) = None;
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.retired.store(true, Ordering::Relaxed);
    }
}

/// Kills the adapter's process group (it leads one: see [`Adapter::start`]), so that no
/// process it forked outlives it holding its pipes, then the child itself. The watchdog calls
/// it on a running child; `stop` also after the child ended by itself and was reaped, when
/// what it forked may still run — the kernel gives no new process an id that a live group
/// still uses, so the signal reaches that group or, once it is empty, nothing (ESRCH).
fn kill_group(child: &mut Child) {
    #[cfg(unix)]
    if let Some(pid) = rustix::process::Pid::from_raw(child.id() as i32) {
        // ESRCH (the group is empty) is the expected answer once everything has ended.
        let _ = rustix::process::kill_process_group(pid, rustix::process::Signal::KILL);
    }
    let _ = child.kill();
}

/// A lock that survives a panicked holder (the data are plain values).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// A running adapter process.
pub struct Adapter {
    child: Arc<Mutex<Child>>,
    pid: u32,
    stdin: Option<ChildStdin>,
    stdout: BufReader<ChildStdout>,
    watchdog: Watchdog,
    line: String,
    stderr_tail: Arc<Mutex<VecDeque<String>>>,
    stderr_reader: Option<JoinHandle<()>>,
    python: String,
    pub(super) timeout: Duration,
    /// Set once the child failed or was stopped: no more requests.
    stopped: bool,
    /// The Gymnasium version from the handshake.
    gymnasium: String,
}

impl Adapter {
    /// Starts the adapter and checks its handshake (protocol version, Gymnasium importable).
    pub fn start(options: &AdapterOptions) -> Result<Adapter, AdapterError> {
        let interpreter = options.interpreter();
        let python = interpreter.display().to_string();
        let mut command = Command::new(&interpreter);
        command
            .arg("-u")
            .arg("-c")
            .arg(ADAPTER_SOURCE)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        // Its own process group (pgid = its pid), which a timeout or a stop kills whole:
        // an interpreter that forks (a wrapper script, a simulator's worker) leaves nothing.
        #[cfg(unix)]
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        let mut child = command.spawn().map_err(|error| AdapterError::Spawn {
            python: python.clone(),
            error,
        })?;
        let (stdin, stdout, stderr) =
            (child.stdin.take(), child.stdout.take(), child.stderr.take());
        let Some(stdout) = stdout else {
            kill_group(&mut child);
            let _ = child.wait();
            return Err(AdapterError::Protocol {
                python,
                detail: "the child has no stdout".into(),
            });
        };
        let stderr_tail = Arc::new(Mutex::new(VecDeque::new()));
        let stderr_reader = stderr.map(|stderr| {
            let tail = Arc::clone(&stderr_tail);
            thread::spawn(move || {
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    let mut tail = lock(&tail);
                    if tail.len() == STDERR_TAIL_LINES {
                        tail.pop_front();
                    }
                    tail.push_back(line);
                }
            })
        });
        let pid = child.id();
        let child = Arc::new(Mutex::new(child));
        let mut adapter = Adapter {
            watchdog: Watchdog::start(Arc::clone(&child)),
            child,
            pid,
            stdin,
            stdout: BufReader::new(stdout),
            line: String::new(),
            stderr_tail,
            stderr_reader,
            python,
            timeout: options.timeout,
            stopped: false,
            gymnasium: String::new(),
        };
        let hello = adapter.receive("handshake", options.timeout)?;
        match hello.pscm_adapter {
            Some(PROTOCOL_VERSION) => {}
            Some(v) => {
                return Err(adapter.protocol(format!(
                    "it speaks protocol version {v}, this pscm-train speaks {PROTOCOL_VERSION}"
                )));
            }
            None => return Err(adapter.protocol("the handshake has no `pscm_adapter` version")),
        }
        if let Some(detail) = hello.error {
            adapter.stop();
            return Err(AdapterError::MissingPackage {
                python: adapter.python.clone(),
                package: hello.missing.unwrap_or_else(|| "gymnasium".into()),
                detail,
            });
        }
        adapter.gymnasium = hello.gymnasium.unwrap_or_default();
        Ok(adapter)
    }

    /// The child's process id (for tests and diagnostics).
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// The Gymnasium version the adapter imported.
    pub fn gymnasium_version(&self) -> &str {
        &self.gymnasium
    }

    /// Runs `steps` uniform random steps inside Python and returns the seconds they took
    /// there: the reference the adapter's per-step overhead is measured against.
    pub fn bench_inside(&mut self, steps: u64, seed: u64) -> Result<f64, AdapterError> {
        let timeout = self.timeout + Duration::from_millis(steps);
        let r = self.request(&Request::Bench { steps, seed }, timeout, "")?;
        r.seconds
            .filter(|s| s.is_finite())
            .ok_or_else(|| self.protocol("the bench reply has no `seconds`"))
    }

    pub(super) fn request(
        &mut self,
        request: &Request,
        timeout: Duration,
        env: &str,
    ) -> Result<Reply, AdapterError> {
        let op = request.name();
        if self.stopped {
            return Err(AdapterError::Exited {
                python: self.python.clone(),
                op: op.into(),
                status: "had already stopped".into(),
                stderr: String::new(),
            });
        }
        let line = serde_json::to_string(request).map_err(|e| self.protocol(e.to_string()))?;
        let written = match self.stdin.as_mut() {
            Some(stdin) => writeln!(stdin, "{line}").and_then(|()| stdin.flush()),
            None => Err(std::io::ErrorKind::BrokenPipe.into()),
        };
        if written.is_err() {
            // The child is gone; say how it ended.
            return Err(self.exited(op));
        }
        let reply = self.receive(op, timeout)?;
        match reply.error {
            None => Ok(reply),
            Some(message) => match reply.missing {
                Some(package) => Err(AdapterError::MissingPackage {
                    python: self.python.clone(),
                    package,
                    detail: message,
                }),
                None => Err(AdapterError::Python {
                    env: env.into(),
                    message,
                }),
            },
        }
    }

    fn receive(&mut self, op: &str, timeout: Duration) -> Result<Reply, AdapterError> {
        self.line.clear();
        let waiting = Instant::now();
        self.watchdog.arm(timeout);
        let read = self.stdout.read_line(&mut self.line);
        self.watchdog.disarm();
        if self.watchdog.fired.load(Ordering::SeqCst) {
            self.stop();
            return Err(AdapterError::Timeout {
                python: self.python.clone(),
                op: op.into(),
                seconds: timeout.as_secs_f64(),
                waited: waiting.elapsed().as_secs_f64(),
            });
        }
        match read {
            Ok(0) => Err(self.exited(op)),
            Ok(_) => serde_json::from_str(self.line.trim_end()).map_err(|e| {
                let shown: String = self.line.trim_end().chars().take(120).collect();
                self.protocol(format!(
                    "reply to `{op}` is not a protocol message ({e}): {shown}"
                ))
            }),
            Err(e) => Err(self.protocol(format!("reading the reply to `{op}`: {e}"))),
        }
    }

    /// The error for a child that went away while `op` waited, with its exit status and the
    /// end of its stderr.
    fn exited(&mut self, op: &str) -> AdapterError {
        let status = self.wait_briefly(Duration::from_secs(2));
        self.stop();
        // Its stderr closes when it ends; let the reader take the last lines.
        if let Some(reader) = self.stderr_reader.take() {
            let until = Instant::now() + Duration::from_secs(1);
            while !reader.is_finished() && Instant::now() < until {
                thread::sleep(Duration::from_millis(10));
            }
        }
        let tail: Vec<String> = lock(&self.stderr_tail).iter().cloned().collect();
        AdapterError::Exited {
            python: self.python.clone(),
            op: op.into(),
            status: describe(status),
            stderr: if tail.is_empty() {
                String::new()
            } else {
                format!("; its last words on stderr:\n  {}", tail.join("\n  "))
            },
        }
    }

    pub(super) fn protocol(&mut self, detail: impl Into<String>) -> AdapterError {
        self.stop();
        AdapterError::Protocol {
            python: self.python.clone(),
            detail: detail.into(),
        }
    }

    fn wait_briefly(&mut self, limit: Duration) -> Option<ExitStatus> {
        let until = Instant::now() + limit;
        loop {
            match lock(&self.child).try_wait() {
                Ok(Some(status)) => return Some(status),
                Ok(None) if Instant::now() < until => thread::sleep(Duration::from_millis(10)),
                _ => return None,
            }
        }
    }

    /// Stops the child (if it still runs) and reaps it.
    fn stop(&mut self) {
        self.stopped = true;
        self.stdin = None;
        let mut child = lock(&self.child);
        // The group even when the child itself has ended: what it forked may still run.
        kill_group(&mut child);
        let _ = child.wait();
    }
}

impl Drop for Adapter {
    /// Asks the child to close, gives it a moment, then kills and reaps it.
    fn drop(&mut self) {
        if !self.stopped {
            if let Some(stdin) = self.stdin.as_mut() {
                if let Ok(line) = serde_json::to_string(&Request::Close) {
                    let _ = writeln!(stdin, "{line}").and_then(|()| stdin.flush());
                }
            }
            self.stdin = None;
            self.wait_briefly(Duration::from_secs(2));
        }
        self.stop();
    }
}

/// An exit status in words.
fn describe(status: Option<ExitStatus>) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(signal) = status.and_then(|s| s.signal()) {
            return format!("was killed by signal {signal}");
        }
    }
    match status.and_then(|s| s.code()) {
        Some(code) => format!("exited with status {code}"),
        None => "stopped answering".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stand-in interpreter: a shell script that ignores the adapter source it is given.
    ///
    /// A `sh` child writes it, so this multi-threaded test process never holds the script
    /// open for writing: a concurrent test's fork would inherit that descriptor, and executing
    /// the script while any process has it open fails with "Text file busy" (ETXTBSY).
    fn fake_python(dir: &std::path::Path, body: &str) -> PathBuf {
        let path = dir.join("python");
        let status = std::process::Command::new("sh")
            .args([
                "-c",
                "printf '%s' \"$1\" > \"$2\" && chmod 755 \"$2\"",
                "sh",
            ])
            .arg(format!("#!/bin/sh\n{body}\n"))
            .arg(&path)
            .status()
            .unwrap();
        assert!(status.success());
        path
    }

    fn options(python: PathBuf, seconds: f64) -> AdapterOptions {
        AdapterOptions {
            python: Some(python),
            timeout: Duration::from_secs_f64(seconds),
        }
    }

    #[test]
    fn a_missing_interpreter_names_it_and_what_to_install() {
        let e = Adapter::start(&options("/nonexistent/python3".into(), 5.0))
            .err()
            .unwrap();
        let msg = e.to_string();
        assert!(msg.contains("`/nonexistent/python3`"), "{msg}");
        assert!(msg.contains("--python or PSCM_PYTHON"), "{msg}");
    }

    #[test]
    fn a_silent_child_times_out_and_is_reaped() {
        let dir = tempfile::tempdir().unwrap();
        let python = fake_python(dir.path(), "echo '{\"pscm_adapter\": 1}'\nexec sleep 60");
        let mut adapter = Adapter::start(&options(python, 0.5)).unwrap();
        let pid = adapter.pid();
        let start = Instant::now();
        let e = adapter
            .request(&Request::Reset { seed: 0 }, adapter.timeout, "gym:X")
            .err()
            .unwrap();
        assert!(matches!(e, AdapterError::Timeout { .. }), "{e}");
        assert!(start.elapsed() < Duration::from_secs(10));
        // Reaped: no process of that id is left, not even a zombie.
        assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists());
        // The dead adapter refuses further requests at once.
        let e = adapter
            .request(&Request::Reset { seed: 0 }, adapter.timeout, "gym:X")
            .err()
            .unwrap();
        assert!(e.to_string().contains("had already stopped"), "{e}");
    }

    /// True while process `pid` runs (a zombie has ended; only its parent's reaping is left).
    fn running(pid: u32) -> bool {
        match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
            // `pid (comm) S …`: the state follows the command's closing parenthesis.
            Ok(stat) => stat
                .rsplit_once(')')
                .is_some_and(|(_, rest)| !rest.trim_start().starts_with('Z')),
            Err(_) => false,
        }
    }

    #[test]
    fn a_timeout_stops_what_the_interpreter_forked_and_says_how_long_it_waited() {
        let dir = tempfile::tempdir().unwrap();
        let marker = dir.path().join("grandchild");
        // The interpreter is a shell that forks a `sleep` holding its stdout, as a wrapper
        // script would; killing the shell alone left the read blocked for the whole sleep.
        let python = fake_python(
            dir.path(),
            &format!(
                "echo '{{\"pscm_adapter\": 1}}'\nsleep 20 &\necho $! > '{}'\nwait",
                marker.display()
            ),
        );
        let mut adapter = Adapter::start(&options(python, 0.5)).unwrap();
        let pid = adapter.pid();
        let start = Instant::now();
        let e = adapter
            .request(&Request::Reset { seed: 0 }, adapter.timeout, "gym:X")
            .err()
            .unwrap();
        let elapsed = start.elapsed();
        let AdapterError::Timeout { waited, .. } = e else {
            panic!("{e}")
        };
        assert!(elapsed < Duration::from_secs(5), "blocked {elapsed:?}");
        assert!(
            (0.5..elapsed.as_secs_f64() + 1e-3).contains(&waited),
            "{waited} of {elapsed:?}"
        );
        assert!(e.to_string().contains("stopped after"), "{e}");
        let grandchild: u32 = std::fs::read_to_string(&marker)
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        let until = Instant::now() + Duration::from_secs(2);
        while running(grandchild) && Instant::now() < until {
            thread::sleep(Duration::from_millis(10));
        }
        assert!(
            !running(grandchild),
            "the forked sleep {grandchild} still runs"
        );
        assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists());
    }

    #[test]
    fn a_child_that_dies_reports_its_status_and_last_stderr_lines() {
        let dir = tempfile::tempdir().unwrap();
        let python = fake_python(
            dir.path(),
            "echo '{\"pscm_adapter\": 1}'\nread line\necho 'Traceback: boom' >&2\nexit 3",
        );
        let mut adapter = Adapter::start(&options(python, 5.0)).unwrap();
        let e = adapter
            .request(&Request::Reset { seed: 0 }, adapter.timeout, "gym:X")
            .err()
            .unwrap();
        let msg = e.to_string();
        assert!(msg.contains("exited with status 3"), "{msg}");
        assert!(msg.contains("Traceback: boom"), "{msg}");
    }

    #[test]
    fn wrong_versions_and_garbage_are_protocol_errors() {
        let dir = tempfile::tempdir().unwrap();
        let python = fake_python(dir.path(), "echo '{\"pscm_adapter\": 7}'\nexec sleep 60");
        let e = Adapter::start(&options(python, 5.0)).err().unwrap();
        assert!(e.to_string().contains("protocol version 7"), "{e}");
        let python = fake_python(dir.path(), "echo 'hello there'\nexec sleep 60");
        let e = Adapter::start(&options(python, 5.0)).err().unwrap();
        assert!(e.to_string().contains("not a protocol message"), "{e}");
    }

    #[test]
    fn requests_are_one_json_object_per_line() {
        let step = serde_json::to_string(&Request::Step {
            action: &[0.5, -1.0],
        })
        .unwrap();
        assert_eq!(step, r#"{"op":"step","action":[0.5,-1.0]}"#);
        let make = serde_json::to_string(&Request::Make { env: "Swimmer-v5" }).unwrap();
        assert_eq!(make, r#"{"op":"make","env":"Swimmer-v5"}"#);
        assert_eq!(
            serde_json::to_string(&Request::Close).unwrap(),
            r#"{"op":"close"}"#
        );
    }
}
