//! The transport benchmark (see the crate docs for the method).

use anyhow::{Context, Result, bail, ensure};
use r3dp_schemas::{DType, Delivery, Namespace, Stream, TensorHeader, TensorKind, clock};
use r3dp_telemetry::{Histograms, render_table, write_atomic};
use r3dp_transport::{PortOptions, ReadMode, Transport, WaitStrategy};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

#[derive(clap::Args)]
pub struct Args {
    /// Measured samples per case (after the warm-up).
    #[arg(long, default_value_t = 2000)]
    samples: usize,
    /// Warm-up samples per case, not recorded.
    #[arg(long, default_value_t = 100)]
    warmup: usize,
    /// Payload sizes in bytes.
    #[arg(long, value_delimiter = ',', default_value = "64,1048576,4194304")]
    sizes: Vec<usize>,
    /// Pause between samples, µs (isolates one-way latency from throughput).
    #[arg(long, default_value_t = 2000)]
    gap_us: u64,
    /// Pin the producer to CPU 0 and the consumer to CPU 1.
    #[arg(long)]
    pin: bool,
    /// Only these cases (default: all five).
    #[arg(long, value_delimiter = ',')]
    modes: Vec<Mode>,
    /// The predict case's margin, µs: it wakes this long before a sample is due and spins until
    /// this long after (CPU ≈ 2 · margin / period).
    #[arg(long, default_value_t = 200)]
    predict_margin_us: u64,
    /// Write `transport.md`, `transport.csv` and `transport-histograms.json` here.
    #[arg(long)]
    out: Option<PathBuf>,
}

impl Args {
    /// The default cases with `samples` per case, written to `out` (for the combined report).
    pub fn with_samples(samples: usize, out: PathBuf) -> Self {
        Self {
            samples,
            warmup: 100,
            sizes: vec![64, 1 << 20, 4 << 20],
            gap_us: 2000,
            pin: false,
            modes: Vec::new(),
            predict_margin_us: 200,
            out: Some(out),
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum, Debug)]
pub enum Mode {
    /// iceoryx2, consumer sleeps on the event (WaitSet/listener) and wakes per sample.
    IoxEvent,
    /// iceoryx2, consumer spins on `receive`.
    IoxPoll,
    /// iceoryx2 event wake-up, then the consumer reads every payload byte.
    IoxEventRead,
    /// iceoryx2, consumer sleeps until just before the next sample is due, then spins
    /// (`WaitStrategy::Predict`, margin `--predict-margin-us`).
    IoxPredict,
    /// Unix domain stream socket, blocking `read_exact` of the whole message.
    Uds,
}

impl Mode {
    const ALL: [Mode; 5] = [
        Mode::IoxEvent,
        Mode::IoxPoll,
        Mode::IoxPredict,
        Mode::IoxEventRead,
        Mode::Uds,
    ];
    fn label(self) -> &'static str {
        match self {
            Mode::IoxEvent => "iceoryx2 zero-copy (event wake-up)",
            Mode::IoxPoll => "iceoryx2 zero-copy (busy-poll)",
            Mode::IoxPredict => {
                "iceoryx2 zero-copy (predict: sleep, then spin ± margin around the due time)"
            }
            Mode::IoxEventRead => "iceoryx2 zero-copy (event) + read payload",
            Mode::Uds => "unix domain socket (copy)",
        }
    }
}

#[derive(clap::Args)]
pub struct RxArgs {
    #[arg(long, value_enum)]
    mode: Mode,
    #[arg(long)]
    size: usize,
    #[arg(long)]
    count: usize,
    #[arg(long)]
    warmup: usize,
    /// Namespace (iceoryx2) or socket path (uds).
    #[arg(long)]
    endpoint: String,
    #[arg(long)]
    pin: bool,
    /// The predict case's margin, µs.
    #[arg(long, default_value_t = 200)]
    predict_margin_us: u64,
}

/// CPU seconds (user + system) this process has used.
fn cpu_seconds() -> f64 {
    // SAFETY: getrusage fills the zeroed struct we own.
    unsafe {
        let mut u: libc::rusage = std::mem::zeroed();
        libc::getrusage(libc::RUSAGE_SELF, &mut u);
        let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
        t(u.ru_utime) + t(u.ru_stime)
    }
}

fn pin_to(cpu: usize) {
    // SAFETY: a zeroed cpu_set_t is valid; CPU_SET writes within it; sched_setaffinity(0) is this thread.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set);
    }
}

fn stage(size: usize) -> String {
    match size {
        s if s >= 1 << 20 && s % (1 << 20) == 0 => format!("{} MiB", s >> 20),
        s if s >= 1 << 10 && s % (1 << 10) == 0 => format!("{} KiB", s >> 10),
        s => format!("{s} B"),
    }
}

fn tensor_header(size: usize) -> TensorHeader {
    let mut h = TensorHeader {
        kind: TensorKind::Fused as u32,
        dtype: DType::U8 as u32,
        ..Default::default()
    };
    h.set_shape(&[size]);
    h
}

pub fn run(args: Args) -> Result<()> {
    ensure!(args.samples > 0, "--samples must be at least 1");
    ensure!(
        !args.sizes.is_empty() && args.sizes.iter().all(|&s| s > 0),
        "--sizes must be positive"
    );
    if args.pin {
        pin_to(0);
    }
    let exe = std::env::current_exe().context("locating r3dp-perf")?;
    let mut all = Histograms::new();
    let mut rows = Vec::new();
    for &size in &args.sizes {
        for mode in Mode::ALL {
            if !args.modes.is_empty() && !args.modes.contains(&mode) {
                continue;
            }
            eprintln!("measuring {} for {} ...", mode.label(), stage(size));
            let (h, cpu, caught) = measure(&exe, &args, mode, size)
                .with_context(|| format!("{} at {}", mode.label(), stage(size)))?;
            let name = format!("{} | {}", stage(size), mode.label());
            all.merge_prefixed(&name, &h)?;
            let mut s = h.summaries().pop().context("no samples recorded")?;
            s.stage = name;
            rows.push((size, mode, s, cpu, caught));
        }
    }
    let summaries: Vec<_> = rows.iter().map(|r| r.2.clone()).collect();
    let table = render_table(&summaries);
    // The consumer's CPU while it waits: what each wake-up strategy costs.
    // Where the consumer was when each measured sample came: spinning for it, or asleep on the
    // event (the rest were there at once).
    let mut cpu_table = String::from(
        "| size | case | consumer CPU (share of one core) | p50 µs | p99 µs | caught spinning / asleep |\n\
         |---|---|---|---|---|---|\n",
    );
    for (_, _, s, cpu, caught) in &rows {
        let caught = caught.map_or("-".into(), |(spun, slept, n)| {
            let pct = |k: u64| 100.0 * k as f64 / n.max(1) as f64;
            format!("{:.0} % / {:.0} %", pct(spun), pct(slept))
        });
        cpu_table.push_str(&format!(
            "| {} | {:.1} % | {:.1} | {:.1} | {caught} |\n",
            s.stage,
            cpu * 100.0,
            s.p50_ns as f64 / 1e3,
            s.p99_ns as f64 / 1e3
        ));
    }
    let mut ratios = String::new();
    for &size in &args.sizes {
        let p = |m: Mode| {
            rows.iter()
                .find(|r| r.0 == size && r.1 == m)
                .map(|r| r.2.p50_ns as f64)
        };
        if let (Some(ev), Some(poll), Some(uds)) =
            (p(Mode::IoxEvent), p(Mode::IoxPoll), p(Mode::Uds))
        {
            ratios.push_str(&format!(
                "{}: socket p50 / iceoryx2 p50 = {:.1}× (event wake-up), {:.1}× (busy-poll)\n",
                stage(size),
                uds / ev,
                uds / poll
            ));
        }
    }
    let cmd = std::env::args().collect::<Vec<_>>().join(" ");
    println!("{table}\n{cpu_table}\n{ratios}\nreproduce: {cmd}");
    if let Some(dir) = &args.out {
        let md = format!(
            "```\n{table}```\n\n{cpu_table}\n{ratios}\nsamples per case: {} (+{} warm-up), gap {} µs, \
             pinned: {}, predict margin {} µs; CPU = the consumer's user + system time over its \
             measured samples' wall time\n",
            args.samples, args.warmup, args.gap_us, args.pin, args.predict_margin_us
        );
        write_atomic(&dir.join("transport.md"), md.as_bytes())?;
        write_atomic(
            &dir.join("transport.csv"),
            r3dp_telemetry::to_csv(&summaries).as_bytes(),
        )?;
        write_atomic(
            &dir.join("transport-histograms.json"),
            all.to_json().as_bytes(),
        )?;
        eprintln!("wrote {}", dir.display());
    }
    Ok(())
}

/// Of a case's measured samples: caught spinning, caught asleep, in all.
type Caught = (u64, u64, u64);

/// Runs one case — spawn the receiver, produce, collect — and returns the consumer's histogram,
/// its CPU share, and for iceoryx2 cases where it caught the samples.
fn measure(
    exe: &std::path::Path,
    args: &Args,
    mode: Mode,
    size: usize,
) -> Result<(Histograms, f64, Option<Caught>)> {
    let endpoint = match mode {
        Mode::Uds => std::env::temp_dir()
            .join(format!("r3dp-perf-{}-{size}.sock", std::process::id()))
            .display()
            .to_string(),
        _ => Namespace::unique("perf").to_string(),
    };
    let total = args.samples + args.warmup;
    let uds_listener = if mode == Mode::Uds {
        let _ = std::fs::remove_file(&endpoint);
        Some(UnixListener::bind(&endpoint).with_context(|| format!("binding {endpoint}"))?)
    } else {
        None
    };
    let mut child = Command::new(exe)
        .args(["transport-rx", "--mode"])
        .arg(
            clap::ValueEnum::to_possible_value(&mode)
                .expect("no skipped variants")
                .get_name(),
        )
        .args(["--size", &size.to_string(), "--count", &total.to_string()])
        .args([
            "--warmup",
            &args.warmup.to_string(),
            "--endpoint",
            &endpoint,
        ])
        .args(if args.pin { &["--pin"][..] } else { &[][..] })
        .args(["--predict-margin-us", &args.predict_margin_us.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .context("spawning the receiver")?;
    let gap = Duration::from_micros(args.gap_us);
    let produced = match uds_listener {
        Some(l) => produce_uds(l, size, total, gap),
        None => produce_iox(&endpoint, size, total, gap),
    };
    let (mut out, mut cpu, mut caught) = (String::new(), String::new(), String::new());
    let mut lines = BufReader::new(child.stdout.take().expect("piped"));
    lines
        .read_line(&mut out)
        .context("reading the receiver's histogram")?;
    lines
        .read_line(&mut cpu)
        .context("reading the receiver's CPU use")?;
    lines
        .read_line(&mut caught)
        .context("reading the receiver's wake-up counts")?;
    let status = child.wait()?;
    if mode == Mode::Uds {
        let _ = std::fs::remove_file(&endpoint);
    }
    produced?;
    if !status.success() {
        bail!("receiver exited with {status}");
    }
    let cpu: f64 = cpu
        .trim()
        .parse()
        .with_context(|| format!("the receiver's CPU fraction {cpu:?}"))?;
    let caught: Vec<u64> = caught
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .with_context(|| format!("the receiver's wake-up counts {caught:?}"))?;
    let caught = match caught[..] {
        [spun, slept, n] if mode != Mode::Uds => Some((spun, slept, n)),
        _ => None,
    };
    Ok((Histograms::from_json(out.trim())?, cpu, caught))
}

fn produce_iox(ns: &str, size: usize, total: usize, gap: Duration) -> Result<()> {
    let ns = Namespace::new(ns)?;
    let tp = Transport::new(&ns, "perf-tx")?;
    let opts = PortOptions::new(size)
        .delivery(Delivery::Lossless { depth: 4 })
        .max_subscribers(1);
    let mut publisher = tp.publisher::<TensorHeader>(Stream::Fused, opts)?;
    ensure!(
        publisher.wait_for_subscribers(1, Duration::from_secs(30))?,
        "receiver did not subscribe within 30 s"
    );
    let header = tensor_header(size);
    for i in 0..total {
        let mut loan = publisher.loan(size)?;
        loan.payload_mut().fill(i as u8); // producer-side work, not part of the latency
        *loan.header_mut() = header;
        loan.send()?; // stamps t_send right before the hand-over
        std::thread::sleep(gap);
    }
    Ok(())
}

fn produce_uds(listener: UnixListener, size: usize, total: usize, gap: Duration) -> Result<()> {
    let (mut stream, _) = listener.accept().context("accepting the receiver")?;
    let mut msg = vec![0u8; 8 + size];
    for i in 0..total {
        msg[8..].fill(i as u8);
        msg[..8].copy_from_slice(&clock::monotonic_ns().to_le_bytes());
        stream.write_all(&msg)?;
        std::thread::sleep(gap);
    }
    Ok(())
}

/// Reads every byte, 8 at a time (vectorises): what a consumer pays to touch a payload once.
fn sum_words(bytes: &[u8]) -> u64 {
    let mut words = bytes.chunks_exact(8);
    let mut acc = 0u64;
    for w in &mut words {
        acc = acc.wrapping_add(u64::from_le_bytes(w.try_into().expect("8 bytes")));
    }
    words
        .remainder()
        .iter()
        .fold(acc, |a, &b| a.wrapping_add(u64::from(b)))
}

/// The receiving process: records `now - t_send` per sample and prints the histogram as JSON.
pub fn rx(a: RxArgs) -> Result<()> {
    if a.pin {
        pin_to(1);
    }
    let mut h = Histograms::new();
    // CPU and wall time from the first measured sample on.
    let mut from: Option<(f64, std::time::Instant)> = None;
    // Of the measured samples: caught spinning, caught asleep, in all (iceoryx2 cases).
    let mut caught: Caught = (0, 0, 0);
    let mut record = |i: usize, t_send: u64, now: u64| {
        if i + 1 == a.warmup.max(1) {
            from = Some((cpu_seconds(), std::time::Instant::now()));
        }
        if i >= a.warmup {
            h.record_ns("one-way", now.saturating_sub(t_send));
        }
    };
    match a.mode {
        Mode::Uds => {
            let mut s = UnixStream::connect(&a.endpoint)?;
            let mut buf = vec![0u8; 8 + a.size];
            for i in 0..a.count {
                s.read_exact(&mut buf)?;
                let now = clock::monotonic_ns();
                record(i, u64::from_le_bytes(buf[..8].try_into()?), now);
            }
        }
        mode => {
            let ns = Namespace::new(&a.endpoint)?;
            let tp = Transport::new(&ns, "perf-rx")?;
            let opts = PortOptions::default()
                .delivery(Delivery::Lossless { depth: 4 })
                .max_subscribers(1);
            let mut sub = tp.subscriber::<TensorHeader>(Stream::Fused, ReadMode::Queue, opts)?;
            match mode {
                Mode::IoxPoll => sub.set_wait_strategy(WaitStrategy::BusyPoll),
                Mode::IoxPredict => sub.set_wait_strategy(WaitStrategy::Predict {
                    margin: Duration::from_micros(a.predict_margin_us),
                }),
                _ => {}
            }
            let mut sink = 0u64;
            for i in 0..a.count {
                let before = sub.stats();
                let s = sub
                    .wait_next(Duration::from_secs(30))?
                    .with_context(|| format!("sample {i} did not arrive"))?;
                if i >= a.warmup {
                    let after = sub.stats();
                    caught.0 += after.caught_spinning - before.caught_spinning;
                    caught.1 += after.caught_sleeping - before.caught_sleeping;
                    caught.2 += 1;
                }
                if mode == Mode::IoxEventRead {
                    sink = sink.wrapping_add(sum_words(s.payload()));
                }
                let now = clock::monotonic_ns();
                record(i, s.header().meta.t_send_ns, now);
            }
            std::hint::black_box(sink);
        }
    }
    let cpu = from.map_or(0.0, |(c0, t0)| {
        (cpu_seconds() - c0) / t0.elapsed().as_secs_f64().max(1e-9)
    });
    println!("{}", h.to_json());
    println!("{cpu:.4}");
    println!("{} {} {}", caught.0, caught.1, caught.2);
    Ok(())
}
