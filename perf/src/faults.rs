//! `r3dp-perf faults`: how fast each service of a running pipeline is back after a fault, and what
//! the closed loop loses meanwhile.
//!
//! The pipeline runs as a user runs it — `r3dp up` in its own process, simulator camera in closed
//! loop, realtime mode — and this harness watches it from outside: a probe node in the pipeline's
//! namespace reads every stream (frames, S3DF, R3DF, fused, action chunks), and each service's
//! heartbeat file names its pid. Faults, in turn:
//!
//! 1. `kill -9` of each service, `rounds` times, in a rotation spaced so that a service's previous
//!    failure has left its `restart_window` (every kill then meets the first back-off step, as a
//!    single crash would);
//! 2. `SIGSTOP` of each service once (a hang): the supervisor must notice the silent heartbeat
//!    after `health_check_timeout` and replace it;
//! 3. `kill -9` of the supervisor itself: every child must die with it, and the next `r3dp up` in
//!    the same namespace must start clean;
//! 4. a slow encoder that fails at every start (`--fault-fail-start`): the supervisor backs off,
//!    gives it up past `max_restarts` (it is `required = false`), and the fast path runs on.
//!
//! Times are measured from the fault on CLOCK_MONOTONIC (every process on one host shares it):
//! *ready* — the new process's first heartbeat, written as it prints `ready`; *first output* — the
//! first sample on its output stream stamped after the old process was gone; *fresh chunk* — the
//! first action chunk for an observation captured after the fault, i.e. when the closed loop acts on
//! the world as it is again. Frames captured during an outage (fault → the service's first output)
//! are followed to the end of the run: a chunk came for them (late) or none did.

use anyhow::{Context, Result, bail, ensure};
use r3dp_schemas::WireHeader as _;
use r3dp_schemas::{ActionChunkHeader, FrameHeader, Namespace, Stage, Stream, TensorHeader, clock};
use r3dp_supervisor::config::{Config, Mode, Overrides};
use r3dp_telemetry::{Heartbeat, write_atomic};
use r3dp_transport::{Delivery, PortOptions, ReadMode, Transport};
use std::fmt::Write as _;
use std::io::{BufRead, BufReader, Write as _};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline config (default: the embedded one — the trained R3DP, simulator in closed loop).
    config: Option<PathBuf>,
    /// `kill -9` of each service this many times.
    #[arg(long, default_value_t = 4)]
    rounds: u32,
    /// Seconds from one fault to the next (at least; a fault waits for the last one's recovery).
    #[arg(long, default_value_t = 13.0)]
    spacing: f64,
    /// Seconds of closed loop before the first fault (also the no-fault reference).
    #[arg(long, default_value_t = 12.0)]
    warmup: f64,
    /// Seconds a service gets to recover before the fault counts as not recovered.
    #[arg(long, default_value_t = 40.0)]
    recovery_timeout: f64,
    /// Only scenario 4, the slow encoder failing at every start (its paragraph, printed).
    #[arg(long)]
    only_failing_slow_encoder: bool,
    /// Output folder for `faults.md` (the run itself goes to `faults-run/`).
    #[arg(long, default_value = "perf/results")]
    out: PathBuf,
}

/// One sample the probe read.
#[derive(Debug, Clone, Copy)]
struct Event {
    stream: Stream,
    /// The frame it belongs to (frames: its id; features: the source frame; chunks: the observation).
    frame: u64,
    /// When it was published.
    t_send_ns: u64,
    /// When its frame was captured.
    t_capture_ns: u64,
}

type Events = Arc<Mutex<Vec<Event>>>;

fn events_of(events: &Events) -> Vec<Event> {
    events.lock().unwrap_or_else(|p| p.into_inner()).clone()
}

/// The probe thread and what the harness shares with it.
struct Prober {
    events: Events,
    stop: Arc<AtomicBool>,
    opened: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Result<Vec<(Stream, u64)>>>,
}

impl Prober {
    /// Starts [`probe`] on its own thread (iceoryx2 ports are not `Send`).
    fn start(ns: &Namespace, delivery: Vec<(Stream, Delivery)>) -> Self {
        let events: Events = Arc::default();
        let (stop, opened) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let thread = {
            let (ns, events, stop, opened) =
                (ns.clone(), events.clone(), stop.clone(), opened.clone());
            std::thread::spawn(move || probe(&ns, &delivery, &events, &stop, &opened))
        };
        Self {
            events,
            stop,
            opened,
            thread,
        }
    }

    fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }

    /// Whether the probe has subscribed to every stream.
    fn opened(&self) -> bool {
        self.opened.load(Ordering::SeqCst)
    }

    /// Stops the probe; its own losses per stream.
    fn finish(self) -> Result<Vec<(Stream, u64)>> {
        self.stop.store(true, Ordering::SeqCst);
        match self.thread.join() {
            Ok(r) => r.context("the probe"),
            Err(_) => bail!("the probe panicked"),
        }
    }
}

/// The stream a stage publishes.
fn output(stage: Stage) -> Stream {
    match stage {
        Stage::Camera => Stream::Frames,
        Stage::SlowEncoder => Stream::S3df,
        Stage::FastEncoder => Stream::R3df,
        Stage::Fuser => Stream::Fused,
        Stage::Policy => Stream::Actions,
    }
}

/// Reads every stream of the namespace into `events` until `stop`; returns the samples it lost
/// itself per stream (so the accounting below can be trusted).
fn probe(
    ns: &Namespace,
    delivery: &[(Stream, Delivery)],
    events: &Events,
    stop: &AtomicBool,
    opened: &AtomicBool,
) -> Result<Vec<(Stream, u64)>> {
    let tp = Transport::new(ns, "faults-probe")?;
    let opts = |s: Stream| match delivery.iter().find(|(x, _)| *x == s) {
        Some((_, d)) => PortOptions::default().delivery(*d),
        None => PortOptions::default(),
    };
    let mut frames =
        tp.subscriber::<FrameHeader>(Stream::Frames, ReadMode::Queue, opts(Stream::Frames))?;
    let mut tensors = Vec::new();
    for s in [Stream::S3df, Stream::R3df, Stream::Fused] {
        tensors.push((
            s,
            tp.subscriber::<TensorHeader>(s, ReadMode::Queue, opts(s))?,
        ));
    }
    let mut actions = tp.subscriber::<ActionChunkHeader>(
        Stream::Actions,
        ReadMode::Queue,
        opts(Stream::Actions),
    )?;
    opened.store(true, Ordering::SeqCst);
    let mut batch = Vec::new();
    while !stop.load(Ordering::SeqCst) {
        while let Some(s) = frames.try_next()? {
            let h = s.header();
            batch.push(Event {
                stream: Stream::Frames,
                frame: h.frame_id,
                t_send_ns: h.meta().t_send_ns,
                t_capture_ns: h.t_capture_ns,
            });
        }
        for (stream, sub) in &mut tensors {
            while let Some(s) = sub.try_next()? {
                let h = s.header();
                batch.push(Event {
                    stream: *stream,
                    frame: h.source_frame_id,
                    t_send_ns: h.meta().t_send_ns,
                    t_capture_ns: h.t_capture_ns,
                });
            }
        }
        while let Some(s) = actions.try_next()? {
            let h = s.header();
            batch.push(Event {
                stream: Stream::Actions,
                frame: h.obs_frame_id,
                t_send_ns: h.meta().t_send_ns,
                t_capture_ns: h.t_obs_ns,
            });
        }
        if !batch.is_empty() {
            events
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .append(&mut batch);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut lost = vec![(Stream::Frames, frames.stats().dropped)];
    lost.extend(tensors.iter().map(|(s, sub)| (*s, sub.stats().dropped)));
    lost.push((Stream::Actions, actions.stats().dropped));
    Ok(lost)
}

/// Whether `pid` still runs (a zombie has stopped running: it only waits to be reaped).
fn running(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => s
            .rsplit_once(')')
            .is_some_and(|(_, rest)| !rest.trim_start().starts_with('Z')),
        Err(_) => false,
    }
}

/// Sends `sig` to `pid`.
fn signal(pid: u32, sig: libc::c_int) -> Result<()> {
    // SAFETY: plain kill(2).
    if unsafe { libc::kill(pid as libc::pid_t, sig) } != 0 {
        bail!("kill({pid}, {sig}): {}", std::io::Error::last_os_error());
    }
    Ok(())
}

/// Polls until `pid` stops running; when it did (CLOCK_MONOTONIC), or `None` after `timeout`.
fn wait_gone(pid: u32, timeout: Duration) -> Option<u64> {
    let until = Instant::now() + timeout;
    while Instant::now() < until {
        if !running(pid) {
            return Some(clock::monotonic_ns());
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    None
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Kill,
    Hang,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Kill => "kill -9",
            Kind::Hang => "SIGSTOP (hang)",
        }
    }
}

/// One fault and what followed, times in ns after the fault.
#[derive(Debug, Clone)]
struct Fault {
    node: String,
    kind: Kind,
    t_fault_ns: u64,
    /// The old process gone (killed by us, or by the supervisor for a hang).
    dead: Option<u64>,
    ready: Option<u64>,
    first_output: Option<u64>,
    fresh_chunk: Option<u64>,
    /// The first output's absolute time (the end of the outage).
    t_first_output_ns: Option<u64>,
}

/// A service's node folder and stage.
struct Target {
    id: String,
    stage: Stage,
    health: PathBuf,
    restart_window: Duration,
    health_timeout: Duration,
}

/// The running `r3dp up`, killed if the harness stops early.
struct Up(Option<Child>);

impl Drop for Up {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A started `r3dp up`: the process, whether it has said all services are ready, and the thread
/// copying its stdout into the log (done once the process has exited and the pipe is drained).
type Started = (Up, Arc<AtomicBool>, std::thread::JoinHandle<()>);

/// Starts `r3dp up` with the harness's overrides; its stdout goes to `log`.
fn start_up(
    r3dp: &Path,
    config: Option<&Path>,
    ns: &Namespace,
    run: &Path,
    duration: f64,
    log: &Path,
) -> Result<Started> {
    std::fs::create_dir_all(run).with_context(|| format!("creating {}", run.display()))?;
    let file = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    let mut cmd = Command::new(r3dp);
    cmd.arg("up");
    if let Some(c) = config {
        cmd.arg(c);
    }
    cmd.args([
        "--duration",
        &duration.to_string(),
        "--namespace",
        ns.as_str(),
    ])
    .arg("--out")
    .arg(run)
    .stdin(Stdio::null())
    .stdout(Stdio::piped())
    .stderr(file.try_clone()?);
    let mut child = cmd
        .spawn()
        .with_context(|| format!("starting {} up", r3dp.display()))?;
    let stdout = child.stdout.take().context("stdout is piped")?;
    let ready = Arc::new(AtomicBool::new(false));
    let flag = ready.clone();
    let reader = std::thread::spawn(move || {
        let mut file = file;
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            let _ = writeln!(file, "{line}");
            if line.starts_with("all ") && line.ends_with(" services ready") {
                flag.store(true, Ordering::SeqCst);
            }
        }
    });
    Ok((Up(Some(child)), ready, reader))
}

/// Waits for `cond`, checking that `up` still runs; errors after `timeout`.
fn wait_for(
    up: &mut Up,
    timeout: Duration,
    what: &str,
    mut cond: impl FnMut() -> bool,
) -> Result<()> {
    let until = Instant::now() + timeout;
    while !cond() {
        if let Some(c) = &mut up.0
            && let Some(status) = c.try_wait()?
        {
            bail!("r3dp up exited ({status}) while waiting for {what}");
        }
        ensure!(
            Instant::now() < until,
            "no {what} within {:.0} s",
            timeout.as_secs_f64()
        );
        ensure!(!r3dp_transport::shutdown::requested(), "interrupted");
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// Applies one fault to `t` and follows the recovery.
fn inject(t: &Target, kind: Kind, events: &Events, timeout: Duration) -> Result<Fault> {
    let old = Heartbeat::read_dir(&t.health)
        .with_context(|| format!("{}: no heartbeat in {}", t.id, t.health.display()))?;
    ensure!(
        running(old.pid),
        "{}: its heartbeat's pid {} does not run",
        t.id,
        old.pid
    );
    let t_fault_ns = clock::monotonic_ns();
    let mut f = Fault {
        node: t.id.clone(),
        kind,
        t_fault_ns,
        dead: None,
        ready: None,
        first_output: None,
        fresh_chunk: None,
        t_first_output_ns: None,
    };
    let after = |ns: u64| ns.saturating_sub(t_fault_ns);
    match kind {
        Kind::Kill => {
            signal(old.pid, libc::SIGKILL)?;
            f.dead = wait_gone(old.pid, Duration::from_secs(5)).map(after);
        }
        Kind::Hang => {
            signal(old.pid, libc::SIGSTOP)?;
            // The supervisor's health check kills it (SIGKILL ends a stopped process too).
            f.dead = wait_gone(old.pid, t.health_timeout + timeout).map(after);
            if f.dead.is_none() {
                let _ = signal(old.pid, libc::SIGKILL);
            }
        }
    }
    let Some(dead) = f.dead.map(|d| d + t_fault_ns) else {
        return Ok(f);
    };
    let stream = output(t.stage);
    let until = Instant::now() + timeout;
    while Instant::now() < until
        && (f.ready.is_none() || f.first_output.is_none() || f.fresh_chunk.is_none())
    {
        if f.ready.is_none()
            && let Some(b) = Heartbeat::read_dir(&t.health)
            && b.pid != old.pid
        {
            // The monitor starts its clock as the service prints `ready`.
            let started = b.t_ns.saturating_sub((b.uptime_s * 1e9) as u64);
            f.ready = Some(after(started));
        }
        let ev = events_of(events);
        if f.first_output.is_none()
            && let Some(e) = ev
                .iter()
                .filter(|e| e.stream == stream && e.t_send_ns > dead)
                .min_by_key(|e| e.t_send_ns)
        {
            f.first_output = Some(after(e.t_send_ns));
            f.t_first_output_ns = Some(e.t_send_ns);
        }
        if f.fresh_chunk.is_none()
            && let Some(e) = ev
                .iter()
                .filter(|e| e.stream == Stream::Actions && e.t_capture_ns > t_fault_ns)
                .min_by_key(|e| e.t_send_ns)
        {
            f.fresh_chunk = Some(after(e.t_send_ns));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(f)
}

/// For instants spread over `[from, to)`: time to the first chunk of an observation captured after
/// the instant — what *fresh chunk* is without a fault.
fn reference(events: &[Event], from: u64, to: u64, n: u64) -> Vec<u64> {
    let chunks: Vec<&Event> = events
        .iter()
        .filter(|e| e.stream == Stream::Actions)
        .collect();
    (0..n)
        .filter_map(|i| {
            let t = from + (to - from) / n * i;
            chunks
                .iter()
                .filter(|e| e.t_capture_ns > t)
                .map(|e| e.t_send_ns)
                .min()
                .map(|s| s - t)
        })
        .collect()
}

fn ms(ns: u64) -> String {
    format!("{:.0}", ns as f64 / 1e6)
}

/// `p50 / max` in ms of the recovered ones, with the count that did not recover.
fn stat(xs: &[Option<u64>]) -> String {
    let mut v: Vec<u64> = xs.iter().flatten().copied().collect();
    let missing = xs.len() - v.len();
    if v.is_empty() {
        return "not recovered".into();
    }
    v.sort_unstable();
    let s = format!("{} / {}", ms(v[(v.len() - 1) / 2]), ms(v[v.len() - 1]));
    if missing > 0 {
        format!("{s} ({missing} not recovered)")
    } else {
        s
    }
}

/// Frames captured during `f`'s outage, and how many of them got an action chunk.
fn outage_frames(f: &Fault, events: &[Event]) -> (usize, usize) {
    let end = f
        .t_first_output_ns
        .unwrap_or(f.t_fault_ns + f.dead.unwrap_or(0));
    let frames: Vec<u64> = events
        .iter()
        .filter(|e| {
            e.stream == Stream::Frames && e.t_capture_ns > f.t_fault_ns && e.t_capture_ns < end
        })
        .map(|e| e.frame)
        .collect();
    let acted = frames
        .iter()
        .filter(|&&id| {
            events
                .iter()
                .any(|e| e.stream == Stream::Actions && e.frame == id)
        })
        .count();
    (frames.len(), acted)
}

pub fn run(a: Args) -> Result<()> {
    r3dp_transport::shutdown::install()?;
    ensure!(a.rounds > 0, "--rounds must be at least 1");
    ensure!(
        a.spacing > 0.0 && a.warmup > 0.0 && a.recovery_timeout > 0.0,
        "--spacing, --warmup and --recovery-timeout must be positive"
    );
    let ns = Namespace::unique("faults");
    let run_dir = a.out.join("faults-run");
    let _ = std::fs::remove_dir_all(&run_dir);
    if a.only_failing_slow_encoder {
        println!("{}", failing_slow_encoder(&a, &run_dir)?);
        return Ok(());
    }
    let mut c = Config::load_or_default(a.config.as_deref())?;
    c.apply(&Overrides {
        namespace: Some(ns.to_string()),
        duration: Some(0.0),
        out: Some(run_dir.clone()),
        ..Overrides::default()
    })?;
    ensure!(
        c.pipeline.mode == Mode::Realtime,
        "the fault benchmark runs the realtime mode (the config says {:?}): in lockstep a \
         dead service stops the world, there is nothing to recover in time",
        c.pipeline.mode
    );
    let r3dp = c
        .nodes
        .iter()
        .find(|n| n.stage.is_some())
        .map(|n| n.binary.clone())
        .context("the config runs no built-in service")?;
    let targets: Vec<Target> = Stage::ALL
        .iter()
        .filter_map(|&stage| {
            let n = c.nodes.iter().find(|n| n.stage == Some(stage))?;
            Some(Target {
                id: n.id.clone(),
                stage,
                health: c.node_out(n).join("health"),
                restart_window: n.restart_window,
                health_timeout: n.health_check_timeout,
            })
        })
        .collect();
    ensure!(
        targets.len() == Stage::ALL.len(),
        "the config must run all five built-in services (it runs {})",
        targets.len()
    );
    let delivery: Vec<(Stream, Delivery)> = Stream::ALL
        .iter()
        .map(|&s| (s, c.pipeline.delivery(s)))
        .collect();

    eprintln!(
        "faults: r3dp up ({}) in namespace {ns}, {} kills of each service every ≥ {} s, then a hang \
         of each, then the supervisor …",
        c.file, a.rounds, a.spacing
    );
    let (mut up, ready, _reader) = start_up(
        &r3dp,
        a.config.as_deref(),
        &ns,
        &run_dir,
        0.0,
        &run_dir.join("up.log"),
    )?;
    wait_for(
        &mut up,
        Duration::from_secs_f64(c.pipeline.ready_timeout * 6.0),
        "ready services",
        || ready.load(Ordering::SeqCst),
    )?;
    let prober = Prober::start(&ns, delivery);
    let events = prober.events.clone();
    wait_for(&mut up, Duration::from_secs(30), "probe", || {
        prober.opened() || prober.is_finished()
    })?;
    wait_for(
        &mut up,
        Duration::from_secs(60),
        "first action chunk",
        || {
            prober.is_finished()
                || events_of(&events)
                    .iter()
                    .any(|e| e.stream == Stream::Actions)
        },
    )?;
    let warm_from = clock::monotonic_ns();
    std::thread::sleep(Duration::from_secs_f64(a.warmup));
    let warm_to = clock::monotonic_ns();

    // The schedule: `rounds` kills of each service, then a hang of each, in rotation.
    let mut faults: Vec<Fault> = Vec::new();
    let mut last_fault: Vec<Option<Instant>> = vec![None; targets.len()];
    let mut next = Instant::now();
    let spacing = Duration::from_secs_f64(a.spacing);
    let timeout = Duration::from_secs_f64(a.recovery_timeout);
    let schedule = (0..a.rounds)
        .flat_map(|_| (0..targets.len()).map(|i| (i, Kind::Kill)))
        .chain((0..targets.len()).map(|i| (i, Kind::Hang)));
    for (i, kind) in schedule {
        if prober.is_finished() {
            break; // its error is reported below
        }
        let t = &targets[i];
        // Out of the service's restart window, so the supervisor's back-off starts afresh.
        if let Some(l) = last_fault[i] {
            next = next.max(l + t.restart_window + Duration::from_secs(1));
        }
        wait_for(
            &mut up,
            next.saturating_duration_since(Instant::now()) + Duration::from_secs(1),
            "the next fault's time",
            || Instant::now() >= next,
        )?;
        last_fault[i] = Some(Instant::now());
        let f = inject(t, kind, &events, timeout)?;
        eprintln!(
            "  {:<13} {:<15} gone {:>6} ms, ready {:>6} ms, first output {:>6} ms, fresh chunk {:>6} ms",
            f.node,
            kind.name(),
            f.dead.map_or("-".into(), ms),
            f.ready.map_or("-".into(), ms),
            f.first_output.map_or("-".into(), ms),
            f.fresh_chunk.map_or("-".into(), ms),
        );
        faults.push(f);
        next = Instant::now().max(last_fault[i].unwrap_or_else(Instant::now) + spacing);
        std::thread::sleep(Duration::from_secs(1));
    }
    // Let the last outage's frames get their chunks, then stop looking.
    std::thread::sleep(Duration::from_secs(3));
    let counters: Vec<(String, Option<Heartbeat>)> = targets
        .iter()
        .map(|t| (t.id.clone(), Heartbeat::read_dir(&t.health)))
        .collect();
    let lost = prober.finish()?;
    let events = events_of(&events);

    // The supervisor killed: its children must die with it; the next `r3dp up` starts clean.
    let pids: Vec<u32> = counters
        .iter()
        .filter_map(|(_, b)| b.as_ref().map(|b| b.pid))
        .collect();
    let sup = up.0.take().context("r3dp up is running")?;
    let t_kill = clock::monotonic_ns();
    signal(sup.id(), libc::SIGKILL)?;
    let mut sup = Up(Some(sup));
    if let Some(c) = &mut sup.0 {
        let _ = c.wait();
    }
    let children_gone: Vec<Option<u64>> = pids
        .iter()
        .map(|&p| wait_gone(p, Duration::from_secs(5)).map(|t| t.saturating_sub(t_kill)))
        .collect();
    let left_before = Transport::leftovers(&ns).len();
    let rerun = run_dir.join("rerun");
    let (mut again, again_ready, reader) = start_up(
        &r3dp,
        a.config.as_deref(),
        &ns,
        &rerun,
        8.0,
        &run_dir.join("rerun.log"),
    )?;
    let mut rerun_ok = false;
    if let Some(child) = &mut again.0 {
        let status = child.wait()?;
        let _ = reader.join();
        rerun_ok = status.success() && again_ready.load(Ordering::SeqCst);
    }
    again.0 = None;
    let left_after = Transport::leftovers(&ns).len();

    let mut md = render(
        &a,
        &c,
        &targets,
        &faults,
        &events,
        &lost,
        &counters,
        (warm_from, warm_to),
        &children_gone,
        (left_before, left_after, rerun_ok),
    );
    md += &failing_slow_encoder(&a, &run_dir)?;
    println!("{md}");
    write_atomic(&a.out.join("faults.md"), md.as_bytes())?;
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn render(
    a: &Args,
    c: &Config,
    targets: &[Target],
    faults: &[Fault],
    events: &[Event],
    lost: &[(Stream, u64)],
    counters: &[(String, Option<Heartbeat>)],
    warm: (u64, u64),
    children_gone: &[Option<u64>],
    rerun: (usize, usize, bool),
) -> String {
    let p = &c.pipeline;
    let mut md = format!(
        "# Faults: recovery of each service\n\n`cargo run --release -p r3dp-perf -- faults{}{}` — \
         `r3dp up` ({}) in realtime mode, τ = {}, simulator camera in closed loop at {} Hz with {} \
         execution (one observation every {:.0} ms). Times in ms from the fault, p50 / max over the \
         faults. *Ready*: the new process's first heartbeat (written as it prints `ready`); *first \
         output*: its first sample on its output stream; *fresh chunk*: the first action chunk for \
         an observation captured after the fault. *Outage frames*: frames captured between the \
         fault and the service's first output; *acted on*: of those, frames an action chunk was \
         published for (late) — the others never got one.\n\n\
         | service | fault | n | gone | ready | first output | fresh chunk | outage frames | acted on |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        if a.rounds != 4 {
            format!(" --rounds {}", a.rounds)
        } else {
            String::new()
        },
        a.config
            .as_ref()
            .map_or(String::new(), |c| format!(" {}", c.display())),
        c.file,
        p.tau,
        p.rate_hz,
        p.execution.as_str(),
        p.frame_period().as_secs_f64() * 1e3,
    );
    for kind in [Kind::Kill, Kind::Hang] {
        for t in targets {
            let fs: Vec<&Fault> = faults
                .iter()
                .filter(|f| f.node == t.id && f.kind == kind)
                .collect();
            if fs.is_empty() {
                continue;
            }
            let col =
                |g: fn(&Fault) -> Option<u64>| stat(&fs.iter().map(|f| g(f)).collect::<Vec<_>>());
            let (mut during, mut acted) = (0, 0);
            for f in &fs {
                let (d, n) = outage_frames(f, events);
                during += d;
                acted += n;
            }
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                t.id,
                kind.name(),
                fs.len(),
                col(|f| f.dead),
                col(|f| f.ready),
                col(|f| f.first_output),
                col(|f| f.fresh_chunk),
                during,
                acted
            );
        }
    }
    let mut refs = reference(events, warm.0, warm.1, 50);
    refs.sort_unstable();
    if let (Some(mid), Some(max)) = (refs.get((refs.len().max(1) - 1) / 2), refs.last()) {
        let _ = writeln!(
            md,
            "| *no fault* (reference: 50 instants of the warm-up) | — | {} | — | — | — | {} / {} | — | — |",
            refs.len(),
            ms(*mid),
            ms(*max)
        );
    }
    let _ = writeln!(
        md,
        "\nThe probe's own losses (samples overwritten before it read them): {}.",
        lost.iter()
            .map(|(s, n)| format!("{} {n}", s.as_str()))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        md,
        "\nCounters of each service's last generation at the end (`produced / rejected / dropped / \
         deadline misses`): {}.",
        counters
            .iter()
            .map(|(id, b)| match b {
                Some(b) => format!(
                    "{id} {} / {} / {} / {}",
                    b.produced, b.rejected, b.dropped, b.deadline_misses
                ),
                None => format!("{id} (no heartbeat)"),
            })
            .collect::<Vec<_>>()
            .join("; ")
    );
    let gone: Vec<u64> = children_gone.iter().flatten().copied().collect();
    let (left_before, left_after, rerun_ok) = rerun;
    let _ = writeln!(
        md,
        "\n**The supervisor killed** (`kill -9` of `r3dp up`): {} of {} services gone, the last \
         {} ms after the kill (`PR_SET_PDEATHSIG`). It left {} iceoryx2 files of the namespace; \
         the next `r3dp up --duration 8` in the same namespace {} and left {} files.",
        gone.len(),
        children_gone.len(),
        gone.iter().max().map_or("-".into(), |&m| ms(m)),
        left_before,
        if rerun_ok {
            "started, ran and stopped cleanly"
        } else {
            "**failed** (see faults-run/rerun.log)"
        },
        left_after,
    );
    md
}

/// Scenario 4: the same pipeline with a slow encoder that fails at every start, run in process for
/// long enough to pass its back-off; action chunks counted before and after it is given up.
fn failing_slow_encoder(a: &Args, run_dir: &Path) -> Result<String> {
    let ns = Namespace::unique("faults-fs");
    let mut c = Config::load_or_default(a.config.as_deref())?;
    let out = run_dir.join("failing-slow-encoder");
    c.apply(&Overrides {
        namespace: Some(ns.to_string()),
        duration: Some(0.0),
        out: Some(out.clone()),
        ..Overrides::default()
    })?;
    let Some(slow) = c
        .nodes
        .iter_mut()
        .find(|n| n.stage == Some(Stage::SlowEncoder))
    else {
        bail!("the config runs no slow encoder");
    };
    slow.args.push("--fault-fail-start".into());
    let (id, required) = (slow.id.clone(), slow.required);
    // Its back-off: restart_delay doubling up to max_restart_delay, max_restarts times.
    let backoff: f64 = (0..slow.max_restarts)
        .map(|k| {
            (slow.restart_delay.as_secs_f64() * 2f64.powi(k as i32))
                .min(slow.max_restart_delay.as_secs_f64())
        })
        .sum();
    let seconds = backoff + 25.0;
    eprintln!("faults: a slow encoder failing at every start, {seconds:.0} s in process …");
    let delivery: Vec<(Stream, Delivery)> = Stream::ALL
        .iter()
        .map(|&s| (s, c.pipeline.delivery(s)))
        .collect();
    let prober = Prober::start(&ns, delivery);
    let events = prober.events.clone();
    let t0 = clock::monotonic_ns();
    let started = Instant::now();
    let report = r3dp_supervisor::Supervisor::new(c.clone())
        .run_until(|_| started.elapsed().as_secs_f64() >= seconds || prober.is_finished())?;
    prober.finish()?;
    let node = report.nodes.iter().find(|n| n.id == id);
    let chunks: Vec<u64> = events_of(&events)
        .iter()
        .filter(|e| e.stream == Stream::Actions)
        .map(|e| e.t_send_ns.saturating_sub(t0))
        .collect();
    let split = (backoff * 1e9) as u64;
    let before = chunks.iter().filter(|&&t| t < split).count();
    let after = chunks.len() - before;
    Ok(format!(
        "\n**A slow encoder failing at every start** (`--fault-fail-start`, `required = {required}`): \
         {} restarts, then {} — {seconds:.0} s in all, {:.1} s of it its back-off ({}). Action \
         chunks meanwhile: {before} in the first {backoff:.1} s (the services' start-up included), \
         {after} in the {:.0} s after (the fast encoder waits 5 s for an episode's first S3DF, then \
         goes on without). Outcome: {:?}.\n",
        node.map_or(0, |n| n.restarts),
        match node.and_then(|n| n.given_up.as_deref()) {
            Some(why) => format!("given up (“{}”)", why.lines().next().unwrap_or_default()),
            None => "**not given up**".into(),
        },
        backoff,
        if required {
            "required: the run stops"
        } else {
            "the run goes on"
        },
        seconds - backoff,
        report.outcome,
    ))
}
