//! Launching and watching the services: start in dependency order with a ready handshake, restart by
//! policy with doubling back-off, kill hung services, shut everything down on SIGINT/SIGTERM.

use crate::config::{Config, Node, RestartPolicy};
use crossbeam::channel::{Receiver, Sender, unbounded};
use r3dp_schemas::Stage;
use r3dp_telemetry::Heartbeat;
use r3dp_transport::shutdown::terminate_all;
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Lines of a service's output kept for error messages.
const TAIL: usize = 12;
/// Grace between SIGTERM and SIGKILL at shutdown.
const STOP_GRACE: Duration = Duration::from_millis(1500);
const POLL: Duration = Duration::from_millis(50);

/// Supervisor errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{node}: could not start {binary}: {source}")]
    Spawn {
        node: String,
        binary: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// What a stop condition can look at.
#[derive(Debug, Clone, Copy)]
pub struct Status {
    /// The camera exited on its own (its `--frames` or its replay are done).
    pub camera_finished: bool,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// The configured duration passed (or every service finished on its own).
    Completed,
    /// SIGINT / SIGTERM.
    Interrupted,
    /// A service could not be kept running; the reason.
    Failed(String),
}

/// What each service did.
#[derive(Debug, Clone)]
pub struct NodeReport {
    pub id: String,
    pub restarts: u32,
    /// Why the supervisor stopped restarting it, for a node the run goes on without
    /// (`required = false`).
    pub given_up: Option<String>,
    /// Last heartbeat (absent if it never wrote one).
    pub heartbeat: Option<Heartbeat>,
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub outcome: Outcome,
    pub nodes: Vec<NodeReport>,
    pub elapsed: Duration,
}

struct Line {
    service: usize,
    generation: u32,
    text: String,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum State {
    Starting { since: Instant },
    Running { since: Instant },
    Backoff { until: Instant },
    Finished,
}

struct Service {
    node: Node,
    args: Vec<String>,
    out: PathBuf,
    child: Option<Child>,
    generation: u32,
    state: State,
    /// Failure times inside the restart window.
    failures: VecDeque<Instant>,
    restarts: u32,
    /// Set when a node the run can do without was given up (its state is then `Finished`).
    given_up: Option<String>,
    tail: Arc<Mutex<VecDeque<String>>>,
    /// The threads copying the child's stdout and stderr into its log.
    readers: Vec<std::thread::JoinHandle<()>>,
}

impl Service {
    fn last_lines(&self) -> String {
        let t = self.tail.lock().unwrap_or_else(|p| p.into_inner());
        if t.is_empty() {
            "(no output)".into()
        } else {
            t.iter().map(|l| format!("\n    {l}")).collect()
        }
    }

    fn spawn(&mut self, index: usize, tx: &Sender<Line>) -> Result<(), Error> {
        let log_path = self.out.join(format!("{}.log", self.node.id));
        let io = |source| Error::Io {
            path: log_path.clone(),
            source,
        };
        std::fs::create_dir_all(&self.out).map_err(io)?;
        // A stale heartbeat from an earlier run must not count for this one.
        let _ = std::fs::remove_dir_all(self.out.join("health"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(io)?;
        let log = Arc::new(Mutex::new(log));
        let mut cmd = Command::new(&self.node.binary);
        cmd.args(&self.args)
            .envs(&self.node.env)
            // Starts before this one: a restarted camera numbers its frames after the last start's.
            .env(r3dp_schemas::GENERATION_ENV, self.generation.to_string())
            .env_remove(r3dp_schemas::REALTIME_ENV)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(prio) = self.node.realtime {
            cmd.env(r3dp_schemas::REALTIME_ENV, prio.to_string());
        }
        let affinity = self.node.cpu_affinity.clone();
        // SAFETY: only async-signal-safe libc calls between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                // Own process group: terminal signals reach the supervisor, which forwards them.
                libc::setpgid(0, 0);
                // Die with the supervisor, even if it is killed: no orphans.
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                if let Some(cores) = &affinity {
                    let mut set: libc::cpu_set_t = std::mem::zeroed();
                    for &c in cores {
                        libc::CPU_SET(c, &mut set);
                    }
                    if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                }
                Ok(())
            });
        }
        let mut child = cmd.spawn().map_err(|source| Error::Spawn {
            node: self.node.id.clone(),
            binary: self.node.binary.clone(),
            source,
        })?;
        self.generation += 1;
        let generation = self.generation;
        let stdout = child.stdout.take().expect("piped");
        let stderr = child.stderr.take().expect("piped");
        for (stream, forward) in [
            (Box::new(stdout) as Box<dyn std::io::Read + Send>, true),
            (Box::new(stderr), false),
        ] {
            let (tx, log, tail) = (tx.clone(), log.clone(), self.tail.clone());
            self.readers.retain(|h| !h.is_finished());
            self.readers.push(std::thread::spawn(move || {
                for line in BufReader::new(stream).lines() {
                    let Ok(text) = line else { break };
                    if let Ok(mut f) = log.lock() {
                        let _ = writeln!(f, "{text}");
                    }
                    if let Ok(mut t) = tail.lock() {
                        if t.len() == TAIL {
                            t.pop_front();
                        }
                        t.push_back(text.clone());
                    }
                    if forward
                        && tx
                            .send(Line {
                                service: index,
                                generation,
                                text,
                            })
                            .is_err()
                    {
                        break;
                    }
                }
            }));
        }
        tracing::info!(node = %self.node.id, pid = child.id(), generation, "started");
        self.child = Some(child);
        self.state = State::Starting {
            since: Instant::now(),
        };
        Ok(())
    }

    /// CLOCK_MONOTONIC of the service's last heartbeat, if any.
    fn last_beat_ns(&self) -> Option<u64> {
        Some(self.heartbeat()?.t_ns)
    }

    fn heartbeat(&self) -> Option<Heartbeat> {
        Heartbeat::read_dir(&self.out.join("health"))
    }

    fn signal(&self, sig: libc::c_int) {
        if let Some(c) = &self.child {
            // SAFETY: plain kill(2) on our own child's pid.
            unsafe {
                libc::kill(c.id() as libc::pid_t, sig);
            }
        }
    }
}

fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown status".into(),
    }
}

/// The supervisor: owns the children of one run.
pub struct Supervisor {
    config: Config,
    services: Vec<Service>,
    tx: Sender<Line>,
    rx: Receiver<Line>,
}

impl Supervisor {
    pub fn new(config: Config) -> Self {
        let (tx, rx) = unbounded();
        let services = config
            .nodes
            .iter()
            .map(|n| Service {
                args: config.command_args(n),
                out: config.node_out(n),
                node: n.clone(),
                child: None,
                generation: 0,
                state: State::Finished,
                failures: VecDeque::new(),
                restarts: 0,
                given_up: None,
                tail: Arc::new(Mutex::new(VecDeque::new())),
                readers: Vec::new(),
            })
            .collect();
        Self {
            config,
            services,
            tx,
            rx,
        }
    }

    /// Runs the pipeline until its duration passes, a signal arrives, or a service is beyond help;
    /// always stops every child before returning.
    pub fn run(self) -> Result<RunReport, Error> {
        self.run_until(|_| false)
    }

    /// As [`Supervisor::run`], also ending (as completed) once `done` says so.
    pub fn run_until(mut self, mut done: impl FnMut(&Status) -> bool) -> Result<RunReport, Error> {
        let start = Instant::now();
        if let Err(e) = self.config.write_resolved() {
            return Err(Error::Io {
                path: self.config.resolved_path(),
                source: std::io::Error::other(e.to_string()),
            });
        }
        let outcome = match self.start_all() {
            Ok(None) => self.watch(start, &mut done),
            Ok(Some(o)) => o,
            Err(e) => {
                self.stop_all();
                return Err(e);
            }
        };
        self.stop_all();
        Ok(RunReport {
            outcome,
            nodes: self
                .services
                .iter()
                .map(|s| NodeReport {
                    id: s.node.id.clone(),
                    restarts: s.restarts,
                    given_up: s.given_up.clone(),
                    heartbeat: s.heartbeat(),
                })
                .collect(),
            elapsed: start.elapsed(),
        })
    }

    /// Starts each service in order and waits for its `ready`.
    fn start_all(&mut self) -> Result<Option<Outcome>, Error> {
        let timeout = Duration::from_secs_f64(self.config.pipeline.ready_timeout);
        for i in 0..self.services.len() {
            self.services[i].spawn(i, &self.tx)?;
            loop {
                if r3dp_transport::shutdown::requested() {
                    return Ok(Some(Outcome::Interrupted));
                }
                self.drain_lines(POLL);
                let required = self.config.required(&self.services[i].node);
                let s = &mut self.services[i];
                let how = match s.state {
                    State::Running { .. } => break,
                    State::Starting { since } if since.elapsed() > timeout => {
                        s.signal(libc::SIGKILL);
                        if let Some(c) = s.child.as_mut() {
                            let _ = c.wait();
                        }
                        format!("did not signal ready within {:.0} s", timeout.as_secs_f64())
                    }
                    _ => match s.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                        Some(status) => {
                            // Let the reader threads catch the last lines.
                            std::thread::sleep(Duration::from_millis(100));
                            format!("exited during start-up ({})", describe(status))
                        }
                        None => continue,
                    },
                };
                if required {
                    return Ok(Some(Outcome::Failed(format!(
                        "{} {how}; its last lines:{}",
                        s.node.id,
                        s.last_lines()
                    ))));
                }
                // The run can do without it: restart it by its policy while the others start.
                if let Some(why) = self.failed(i, how) {
                    return Ok(Some(Outcome::Failed(why)));
                }
                break;
            }
        }
        let waiting: Vec<&str> = self
            .services
            .iter()
            .filter(|s| !matches!(s.state, State::Running { .. }))
            .map(|s| s.node.id.as_str())
            .collect();
        if waiting.is_empty() {
            println!("all {} services ready", self.services.len());
        } else {
            println!(
                "{} of {} services ready; going on without (required = false, restarted by its policy): {}",
                self.services.len() - waiting.len(),
                self.services.len(),
                waiting.join(", ")
            );
        }
        Ok(None)
    }

    fn drain_lines(&mut self, wait: Duration) {
        let first = self.rx.recv_timeout(wait).ok();
        for line in first.into_iter().chain(self.rx.try_iter()) {
            let s = &mut self.services[line.service];
            if line.generation == s.generation
                && line.text.trim() == "ready"
                && matches!(s.state, State::Starting { .. })
            {
                s.state = State::Running {
                    since: Instant::now(),
                };
                tracing::info!(node = %s.node.id, generation = s.generation, "ready");
            }
        }
    }

    fn watch(&mut self, start: Instant, done: &mut dyn FnMut(&Status) -> bool) -> Outcome {
        let duration = self.config.pipeline.run_time();
        loop {
            let status = Status {
                camera_finished: self
                    .services
                    .iter()
                    .any(|s| s.node.stage == Some(Stage::Camera) && s.state == State::Finished),
            };
            if done(&status) {
                return Outcome::Completed;
            }
            if r3dp_transport::shutdown::requested() {
                return Outcome::Interrupted;
            }
            if duration.is_some_and(|d| start.elapsed() >= d) {
                return Outcome::Completed;
            }
            self.drain_lines(POLL);
            let now_ns = r3dp_schemas::clock::monotonic_ns();
            for i in 0..self.services.len() {
                if let Some(why) = self.check(i, now_ns) {
                    return Outcome::Failed(why);
                }
            }
            if self.services.iter().all(|s| s.state == State::Finished) {
                return Outcome::Completed;
            }
        }
    }

    /// Exit, hang and back-off handling of service `i`; `Some(reason)` when the run must end.
    fn check(&mut self, i: usize, now_ns: u64) -> Option<String> {
        let tx = self.tx.clone();
        let s = &mut self.services[i];
        match s.state {
            State::Backoff { until } if Instant::now() >= until => {
                s.restarts += 1;
                if let Err(e) = s.spawn(i, &tx) {
                    return Some(e.to_string());
                }
                return None;
            }
            State::Backoff { .. } | State::Finished => return None,
            State::Starting { since }
                if since.elapsed().as_secs_f64() > self.config.pipeline.ready_timeout =>
            {
                tracing::error!(node = %s.node.id, "not ready in time after a restart; killing it");
                s.signal(libc::SIGKILL);
            }
            State::Running { since } => {
                let timeout = s.node.health_check_timeout;
                let silent_ns = now_ns.saturating_sub(s.last_beat_ns().unwrap_or(0));
                if since.elapsed() > timeout && silent_ns > timeout.as_nanos() as u64 {
                    tracing::error!(
                        node = %s.node.id,
                        silent_s = silent_ns as f64 / 1e9,
                        "no heartbeat within health_check_timeout: hung; killing it"
                    );
                    s.signal(libc::SIGKILL);
                    if let Some(c) = s.child.as_mut() {
                        let _ = c.wait();
                    }
                    return self.failed(i, "hung (no heartbeat)".into());
                }
            }
            State::Starting { .. } => {}
        }
        let s = &mut self.services[i];
        let status = s.child.as_mut()?.try_wait().ok().flatten()?;
        std::thread::sleep(Duration::from_millis(50));
        if status.success() && s.node.restart_policy != RestartPolicy::Always {
            tracing::info!(node = %s.node.id, "finished");
            s.state = State::Finished;
            s.child = None;
            return None;
        }
        self.failed(i, describe(status))
    }

    fn failed(&mut self, i: usize, how: String) -> Option<String> {
        let required = self.config.required(&self.services[i].node);
        let s = &mut self.services[i];
        s.child = None;
        let n = &s.node;
        if n.restart_policy == RestartPolicy::Never {
            let why = format!(
                "{} stopped ({how}) and its restart_policy is never; its last lines:{}",
                n.id,
                s.last_lines()
            );
            return if required {
                Some(why)
            } else {
                self.give_up(i, why)
            };
        }
        let now = Instant::now();
        while s
            .failures
            .front()
            .is_some_and(|&t| now.duration_since(t) > n.restart_window)
        {
            s.failures.pop_front();
        }
        s.failures.push_back(now);
        let count = s.failures.len() as u32;
        if count > n.max_restarts {
            let why = format!(
                "{} failed {count} times within restart_window = {:.0} s ({how}), more than \
                 max_restarts = {}; its last lines:{}",
                n.id,
                n.restart_window.as_secs_f64(),
                n.max_restarts,
                s.last_lines()
            );
            return if required {
                Some(why)
            } else {
                self.give_up(i, why)
            };
        }
        // Doubling, in f64 and capped before it becomes a Duration (`mul_f64` panics on overflow
        // after enough failures).
        let doubled = n.restart_delay.as_secs_f64() * 2f64.powi((count as i32).saturating_sub(1));
        let delay = Duration::from_secs_f64(doubled.min(n.max_restart_delay.as_secs_f64()));
        tracing::warn!(
            node = %n.id,
            how,
            failures = count,
            delay_s = delay.as_secs_f64(),
            "restarting after back-off"
        );
        s.state = State::Backoff { until: now + delay };
        None
    }

    /// Stops restarting service `i`, which the run can do without (`required = false`); says why on
    /// stdout, beside the end-of-run report, and in the log.
    fn give_up(&mut self, i: usize, why: String) -> Option<String> {
        let s = &mut self.services[i];
        tracing::error!(node = %s.node.id, "given up; the pipeline goes on without it");
        println!(
            "{}: given up, the pipeline goes on without it (required = false): {why}",
            s.node.id
        );
        s.state = State::Finished;
        s.given_up = Some(why);
        None
    }

    /// SIGTERM to every child, SIGKILL after a grace period, reap all, clean up iceoryx2 resources.
    fn stop_all(&mut self) {
        let mut children: Vec<&mut Child> = self
            .services
            .iter_mut()
            .filter_map(|s| s.child.as_mut())
            .collect();
        for (i, stop) in terminate_all(&mut children, STOP_GRACE)
            .into_iter()
            .enumerate()
        {
            if stop.killed {
                tracing::warn!(child = i, "did not stop within 1.5 s of SIGTERM; killed");
            }
        }
        for s in &mut self.services {
            s.child = None;
        }
        // The readers copy the children's last lines (their end-of-run reports) into the logs: let
        // them finish, a second at most (a reader is only stuck if something else holds the pipe).
        let until = Instant::now() + Duration::from_secs(1);
        for s in &mut self.services {
            for h in s.readers.drain(..) {
                while !h.is_finished() && Instant::now() < until {
                    std::thread::sleep(Duration::from_millis(10));
                }
                if h.is_finished() {
                    let _ = h.join();
                }
            }
        }
        // Resources of anything that had to be killed: a node in the namespace cleans up dead ones.
        if let Ok(ns) = r3dp_schemas::Namespace::new(&self.config.pipeline.namespace)
            && let Ok(tp) = r3dp_transport::Transport::new(&ns, "supervisor")
        {
            drop(tp);
        }
    }
}
