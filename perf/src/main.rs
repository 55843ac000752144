//! R3DP perf harness.
//!
//! `r3dp-perf transport`: one-way latency between two processes for several payload sizes, iceoryx2
//! zero-copy (event wake-up, busy-poll, and event wake-up plus reading the whole payload) against the
//! same bytes through a Unix domain socket. The producer fills the payload first (not timed), stamps
//! CLOCK_MONOTONIC right before handing it over, and pauses between samples so each one is an isolated
//! one-way latency, not a throughput figure. The consumer timestamps once the sample is usable: for
//! iceoryx2 when `receive` returns it (the bytes are already in its address space), for the socket when
//! `read_exact` has copied the last byte. Results come from HDR histograms.

mod afsc;
mod common;
mod dpt_grad;
mod faults;
mod memory;
mod models;
mod peer;
mod pipeline;
mod placement;
mod plot;
mod python_client;
mod sim;
mod train_step;
mod transport;
mod vggt;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(about = "R3DP perf harness: latency from HDR histograms")]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// iceoryx2 zero-copy vs Unix domain socket, one-way latency across two processes.
    Transport(transport::Args),
    /// Per-frame latency of the fast-path models (TFPNet, ResNet + MVFF, 10-step DDIM) at CPU and
    /// paper presets, random weights.
    Models(models::Args),
    /// The fast-path models against PyTorch eager on the same weights, inputs and cores
    /// (`perf/pytorch/peer.py`; never in CI).
    Peer(peer::Args),
    /// VGGT forward latency, effective GFLOP/s against measured matmul GFLOP/s, and peak RSS.
    Vggt(vggt::Args),
    /// The real pipeline through the supervisor: naive vs R3DP at each τ, own process and in line,
    /// obs-encoder and action latency, per-stage breakdown, CDF plot, transport — one report.
    Pipeline(pipeline::Args),
    /// Which cores and thread counts the services should get: R3DP under several placements,
    /// interleaved in rounds, each against the unpinned one with a bootstrap interval.
    Placement(placement::Args),
    /// Fault recovery under `r3dp up`: `kill -9` and SIGSTOP of each service, then of the
    /// supervisor; time to ready, first output and a fresh action chunk, frames lost meanwhile.
    Faults(faults::Args),
    /// One-way frame latency into the fast encoder: the Python client (`shared/python/`) against
    /// the Rust camera, interleaved in rounds.
    PythonClient(python_client::Args),
    /// Resident and shared memory of every service at start, after warm-up and after a long run.
    Memory(memory::Args),
    /// Simulator steps/s (physics + both views) and scripted-expert success rates.
    Sim(sim::Args),
    /// The AFSC core's late rebase: replay against the shortest form, against the in-process chain.
    Afsc(afsc::Args),
    /// The DPT head's gradients, ours and PyTorch's in f32 and f64, against PyTorch f64 on the
    /// official head (`perf/pytorch/dpt_grad.py`; never in CI).
    DptGrad(dpt_grad::Args),
    /// One training step of each network the trainers run, candle's autograd kernels vs r3dp-nn's,
    /// at 1 and 2 threads: forward/backward/optimizer, samples/s, GFLOP/s, per layer type.
    TrainStep(train_step::Args),
    /// Print the per-stage table of histogram files written by the services (`<out>/<stage>.json`),
    /// each stage prefixed by its folder's name.
    Summary {
        /// Histogram JSON files.
        files: Vec<std::path::PathBuf>,
    },
    /// Internal: the receiving process of `transport`.
    #[command(hide = true)]
    TransportRx(transport::RxArgs),
}

fn summary(files: &[std::path::PathBuf]) -> Result<()> {
    use anyhow::Context;
    let mut all = r3dp_telemetry::Histograms::new();
    for f in files {
        let text =
            std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        let h = r3dp_telemetry::Histograms::from_json(&text)
            .with_context(|| format!("parsing {}", f.display()))?;
        let run = f
            .parent()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        all.merge_prefixed(&format!("{run}: "), &h)?;
    }
    println!("{}", r3dp_telemetry::render_table(&all.summaries()));
    Ok(())
}

fn main() {
    r3dp_nn::retain_freed_memory();
    r3dp_telemetry::init("r3dp-perf", r3dp_telemetry::LogFormat::from_env());
    let result: Result<()> = match Args::parse().cmd {
        Cmd::Transport(a) => transport::run(a),
        Cmd::Models(a) => models::run(a),
        Cmd::Peer(a) => peer::run(a),
        Cmd::Vggt(a) => vggt::run(a),
        Cmd::TrainStep(a) => train_step::run(a),
        Cmd::DptGrad(a) => dpt_grad::run(a),
        Cmd::Sim(a) => sim::run(a),
        Cmd::Afsc(a) => afsc::run(a),
        Cmd::Pipeline(a) => pipeline::run(a),
        Cmd::Placement(a) => placement::run(a),
        Cmd::Memory(a) => memory::run(a),
        Cmd::Faults(a) => faults::run(a),
        Cmd::PythonClient(a) => python_client::run(a),
        Cmd::Summary { files } => summary(&files),
        Cmd::TransportRx(a) => transport::rx(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
