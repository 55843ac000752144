//! Memory of each service over a long run: resident set at start (models built, ports open), after
//! the warm-up, and at the end, with the growth after warm-up, the peak, and the shared memory each
//! service maps. The five services run through the supervisor with the simulator camera in closed
//! loop (episodes reset on success or at their step limit, so the run can last any time).

use anyhow::{Context, Result, ensure};
use r3dp_supervisor::config::{Config, Mode, Overrides};
use r3dp_supervisor::{Outcome, Supervisor};
use r3dp_telemetry::write_atomic;
use r3dp_telemetry::{Heartbeat, Memory};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct Args {
    /// Run length, seconds.
    #[arg(long, default_value_t = 600.0)]
    seconds: f64,
    /// Key-frame period τ (realtime mode).
    #[arg(long, default_value_t = 8)]
    tau: u64,
    /// Seconds between two memory samples of every service.
    #[arg(long, default_value_t = 30.0)]
    every: f64,
    /// Growth after warm-up still called flat, KiB (allocator and page-cache noise).
    #[arg(long, default_value_t = 2048)]
    flat_kib: u64,
    /// Output folder for `memory.md` and `memory.csv` (the run itself goes to `memory-run/`).
    #[arg(long, default_value = "perf/results")]
    out: PathBuf,
}

/// Each service's last heartbeat, read from `<run>/<node>/health/*.json`.
fn heartbeats(run: &Path) -> BTreeMap<String, Heartbeat> {
    let mut out = BTreeMap::new();
    let Ok(nodes) = std::fs::read_dir(run) else {
        return out;
    };
    for node in nodes.flatten() {
        if let Some(b) = Heartbeat::read_dir(&node.path().join("health")) {
            out.insert(node.file_name().to_string_lossy().into_owned(), b);
        }
    }
    out
}

/// A field of the heartbeat's current memory sample.
fn kib(b: &Heartbeat, f: fn(&Memory) -> u64) -> Option<u64> {
    b.memory.as_ref().map(f)
}

fn mib(k: Option<u64>) -> String {
    k.map_or("-".into(), |k| format!("{:.1}", k as f64 / 1024.0))
}

pub fn run(a: Args) -> Result<()> {
    r3dp_transport::shutdown::install()?;
    ensure!(
        a.seconds > 0.0 && a.every > 0.0,
        "--seconds and --every must be positive"
    );
    let run_dir = a.out.join("memory-run");
    let mut c = Config::embedded_default()?;
    // The seeded presets, as RESULTS.md measured them.
    c.with_random_weights();
    c.apply(&Overrides {
        mode: Some(Mode::Realtime),
        namespace: Some(r3dp_schemas::Namespace::unique("memory").to_string()),
        tau: Some(a.tau),
        duration: Some(a.seconds),
        out: Some(run_dir.clone()),
        ..Overrides::default()
    })?;
    let p = &c.pipeline;
    let ns = r3dp_schemas::Namespace::new(&p.namespace)?;
    eprintln!(
        "memory: {} services, realtime τ = {}, sim camera at {} Hz, {} s …",
        c.nodes.len(),
        a.tau,
        p.rate_hz,
        a.seconds
    );
    let start = Instant::now();
    let mut next = Duration::ZERO;
    let mut series = String::from("t_s,service,rss_kib,anon_kib,shmem_kib,shm_mapped_kib\n");
    let (mut shm_files_kib, mut shm_alloc_kib) = (0u64, 0u64);
    let report = Supervisor::new(c.clone()).run_until(|_| {
        let t = start.elapsed();
        if t >= next {
            next += Duration::from_secs_f64(a.every);
            for (id, b) in heartbeats(&run_dir) {
                let _ = writeln!(
                    series,
                    "{:.0},{id},{},{},{},{}",
                    t.as_secs_f64(),
                    kib(&b, |m| m.rss_kib).unwrap_or(0),
                    kib(&b, |m| m.anon_kib).unwrap_or(0),
                    kib(&b, |m| m.shmem_kib).unwrap_or(0),
                    kib(&b, |m| m.shm_mapped_kib).unwrap_or(0),
                );
            }
            // The namespace's segments in /dev/shm: reserved (file sizes) and allocated (pages).
            let (mut reserved, mut allocated) = (0, 0);
            for m in r3dp_transport::Transport::leftovers(&ns)
                .iter()
                .filter(|p| p.starts_with("/dev/shm"))
                .filter_map(|p| std::fs::metadata(p).ok())
            {
                reserved += m.len() / 1024;
                allocated += m.blocks() * 512 / 1024;
            }
            shm_files_kib = shm_files_kib.max(reserved);
            shm_alloc_kib = shm_alloc_kib.max(allocated);
        }
        false
    })?;
    if let Outcome::Failed(why) = &report.outcome {
        anyhow::bail!("memory run: {why}");
    }
    let mut md = format!(
        "# Service memory over a {:.0}-minute run\n\n`cargo run --release -p r3dp-perf -- memory \
         --seconds {} --tau {}` — five services through the supervisor, realtime mode, τ = {}, \
         simulator camera in closed loop at 10 Hz, CPU presets. MiB. *Start* = once the service is \
         ready (models built, ports open); *warm* = 60 s later; *end* = at its last heartbeat. \
         *Shm mapped / resident* = the service's mappings of this pipeline's iceoryx2 segments \
         (`/proc/self/smaps`). Flat = growth after warm-up ≤ {} KiB.\n\n\
         | service | restarts | outputs | RSS start | RSS warm | RSS end | growth after warm-up | peak RSS | private (anon) end | shm mapped | shm resident | flat |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
        a.seconds / 60.0,
        a.seconds,
        a.tau,
        a.tau,
        a.flat_kib
    );
    let mut all_flat = true;
    for n in &report.nodes {
        let Some(b) = &n.heartbeat else {
            let _ = writeln!(md, "| {} | {} | no heartbeat ||||||||||", n.id, n.restarts);
            all_flat = false;
            continue;
        };
        let (warm, end) = (b.memory_warm.map(|m| m.rss_kib), kib(b, |m| m.rss_kib));
        let growth = match (warm, end) {
            (Some(w), Some(e)) => Some(e as i64 - w as i64),
            _ => None,
        };
        let flat = growth.map(|g| g <= a.flat_kib as i64);
        all_flat &= flat == Some(true);
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            n.id,
            n.restarts,
            b.produced,
            mib(b.memory_start.map(|m| m.rss_kib)),
            mib(warm),
            mib(end),
            growth.map_or("-".into(), |g| format!("{:+.1}", g as f64 / 1024.0)),
            mib(kib(b, |m| m.peak_rss_kib)),
            mib(kib(b, |m| m.anon_kib)),
            mib(kib(b, |m| m.shm_mapped_kib)),
            mib(kib(b, |m| m.shm_resident_kib)),
            match flat {
                Some(true) => "yes",
                Some(false) => "**no**",
                None => "-",
            },
        );
    }
    let _ = writeln!(
        md,
        "\nThe pipeline's iceoryx2 segments in `/dev/shm`: {:.1} MiB reserved (worst-case \
         preallocation), {:.1} MiB of it allocated (tmpfs allocates on first touch). Every service \
         maps the segments of the streams it publishes or reads; its resident part is only the \
         chunks it has touched. Samples every {} s: `memory.csv`. All flat: **{}**.",
        shm_files_kib as f64 / 1024.0,
        shm_alloc_kib as f64 / 1024.0,
        a.every,
        if all_flat { "yes" } else { "no" }
    );
    println!("{md}");
    write_atomic(&a.out.join("memory.md"), md.as_bytes())?;
    write_atomic(&a.out.join("memory.csv"), series.as_bytes()).context("writing memory.csv")?;
    Ok(())
}
