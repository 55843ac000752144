//! The R3DP supervisor (`r3dp up CONFIG`): reads a TOML pipeline config, starts the services in
//! dependency order, waits for each one's `ready`, restarts crashed or hung services by policy,
//! turns SIGINT/SIGTERM into a clean shutdown of every child, and reports per-stage latency.

pub mod config;
pub mod replay;
mod run;
pub mod session;

pub use config::{Config, ConfigError, DEFAULT_CONFIG};
pub use r3dp_transport::shutdown::{Stopped, terminate, terminate_all};
pub use run::{Error, NodeReport, Outcome, RunReport, Status, Supervisor};

use r3dp_telemetry::Histograms;
use std::fmt::Write as _;

/// Merges the services' histogram files into `<out>/histograms.json` and renders the end-of-run
/// report: the per-stage latency table, then restarts and counters per service.
pub fn report(config: &Config, run: &RunReport) -> Result<String, r3dp_telemetry::Error> {
    let mut all = Histograms::new();
    for n in &config.nodes {
        let dir = config.node_out(n);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut files: Vec<_> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "json"))
            .filter(|p| !p.ends_with(r3dp_telemetry::episodes::FILE))
            .collect();
        files.sort();
        for f in files {
            let Ok(text) = std::fs::read_to_string(&f) else {
                continue;
            };
            match Histograms::from_json(&text) {
                Ok(h) => all.merge(&h)?,
                Err(e) => {
                    tracing::warn!(file = %f.display(), error = %e, "unreadable histogram file")
                }
            }
        }
    }
    let out = &config.pipeline.out;
    r3dp_telemetry::write_atomic(&out.join("histograms.json"), all.to_json().as_bytes())?;
    let mut s = r3dp_telemetry::render_table(&all.summaries());
    let _ = writeln!(
        s,
        "\n{:<14} {:>8} {:>9} {:>9} {:>16} {:>8}",
        "service", "restarts", "produced", "rejected", "deadline misses", "dropped"
    );
    for n in &run.nodes {
        let get = |f: fn(&r3dp_telemetry::Heartbeat) -> u64| {
            n.heartbeat
                .as_ref()
                .map_or("-".to_owned(), |h| f(h).to_string())
        };
        let _ = writeln!(
            s,
            "{:<14} {:>8} {:>9} {:>9} {:>16} {:>8}",
            n.id,
            n.restarts,
            get(|h| h.produced),
            get(|h| h.rejected),
            get(|h| h.deadline_misses),
            get(|h| h.dropped)
        );
    }
    for n in run.nodes.iter().filter(|n| n.given_up.is_some()) {
        let why = n.given_up.as_deref().unwrap_or_default();
        let first = why.lines().next().unwrap_or_default();
        let _ = writeln!(s, "{}: given up, the run went on without it: {first}", n.id);
    }
    // Closed-loop outcomes of a simulator camera, next to the latency table (this run's only).
    let _ = std::fs::remove_file(out.join(r3dp_telemetry::episodes::FILE));
    for n in &config.nodes {
        let f = config.node_out(n).join(r3dp_telemetry::episodes::FILE);
        let Ok(text) = std::fs::read_to_string(&f) else {
            continue;
        };
        match serde_json::from_str::<r3dp_telemetry::episodes::Episodes>(&text) {
            Ok(e) => {
                let _ = writeln!(s, "\nepisodes ({}): {}", n.id, e.line());
                r3dp_telemetry::write_atomic(
                    &out.join(r3dp_telemetry::episodes::FILE),
                    text.as_bytes(),
                )?;
            }
            Err(e) => tracing::warn!(file = %f.display(), error = %e, "unreadable episodes file"),
        }
    }
    let _ = write!(
        s,
        "\nran {:.1} s; histograms in {}",
        run.elapsed.as_secs_f64(),
        out.join("histograms.json").display()
    );
    r3dp_telemetry::write_atomic(&out.join("summary.txt"), s.as_bytes())?;
    Ok(s)
}
