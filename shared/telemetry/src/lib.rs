//! Telemetry for R3DP processes: log set-up and per-stage latency histograms.
//!
//! - [`init`] installs the `tracing` subscriber once per process (`RUST_LOG` filter, text or JSON).
//! - [`Histograms`] keeps one HDR histogram per stage (3 significant digits), each with its [`Unit`]:
//!   nanoseconds ([`Histograms::record_ns`]) or plain counts ([`Histograms::record_count`]). It
//!   serialises to JSON with each histogram in the standard compressed HdrHistogram V2 encoding
//!   (base64) and its unit, so a supervisor can merge the histograms of all its children without
//!   losing precision.
//! - [`Summary`] rows (p50/p90/p99/p99.9/max/mean/count) render as a table or CSV, times with a
//!   time unit and counts as plain numbers.
//! - [`Memory`] samples the process's resident set and shared-memory mappings for heartbeats.
//! - [`Heartbeat`] is the service heartbeat written to `<out>/health/<stage>.json`.
//! - [`episodes`]: closed-loop episode outcomes and their success rate with a Wilson interval.
//!
//! ```
//! use r3dp_telemetry::Histograms;
//! let mut h = Histograms::new();
//! for us in 1..=100 { h.record_ns("fast-encoder.compute", us * 1_000); }
//! let back = Histograms::from_json(&h.to_json()).unwrap();
//! let s = &back.summaries()[0];
//! assert_eq!(s.count, 100);
//! assert!((49_900..=50_100).contains(&s.p50_ns));
//! ```

pub mod episodes;
mod heartbeat;
mod histograms;
mod memory;
mod report;

pub use heartbeat::Heartbeat;
pub use histograms::{Histograms, Summary, Unit};
pub use memory::Memory;
pub use report::{render_table, to_csv, write_atomic};

use std::io::IsTerminal;

/// Errors of the telemetry crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A serialised histogram set could not be read.
    #[error("histogram set: {0}")]
    Decode(String),
    /// Two histograms could not be merged.
    #[error("merging stage {stage:?}: {why}")]
    Merge {
        /// Stage name.
        stage: String,
        /// Why.
        why: String,
    },
    /// A file (e.g. a heartbeat) could not be read or parsed.
    #[error("reading {path}: {why}")]
    Read {
        /// The file.
        path: String,
        /// What went wrong.
        why: String,
    },
    /// Writing a report file failed.
    #[error("writing {path}: {source}")]
    Write {
        /// Target file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFormat {
    /// Human-readable lines (ANSI colours only on a terminal).
    Text,
    /// One JSON object per line, for collectors.
    Json,
}

impl LogFormat {
    /// `R3DP_LOG_FORMAT=json` selects JSON; anything else text.
    pub fn from_env() -> Self {
        match std::env::var("R3DP_LOG_FORMAT").as_deref() {
            Ok("json") => LogFormat::Json,
            _ => LogFormat::Text,
        }
    }
}

/// Installs the process's `tracing` subscriber, logging to stderr. The filter comes from `RUST_LOG`
/// (default `info`). `service` is attached to every event through a process-wide span. Calling it
/// twice is harmless (the second call does nothing).
pub fn init(service: &str, format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    let installed = match format {
        LogFormat::Text => builder.with_target(false).try_init().is_ok(),
        LogFormat::Json => builder.json().with_current_span(true).try_init().is_ok(),
    };
    if installed {
        // Entered for the life of the process: every event carries the service name.
        let span = tracing::info_span!("process", service = %service);
        std::mem::forget(span.entered());
    }
}
