//! VGGT (aggregator + DPT depth head) forward latency with seeded random weights, the aggregator's
//! analytic FLOPs turned into effective GFLOP/s, next to this machine's f32 matmul GFLOP/s, and the
//! process's peak RSS (`VmHWM`). Run one preset per process so the RSS is that preset's.

use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor};
use r3dp_models::vggt::{Config, Vggt};
use r3dp_telemetry::{Histograms, render_table};
use std::time::Instant;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Preset {
    /// CPU preset, 2 views at 126×224.
    CpuSmall,
    /// The official VGGT-1B architecture, 2 views at 168×308.
    #[value(name = "vggt-1b")]
    Vggt1b,
}

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, value_enum, default_value = "cpu-small")]
    preset: Preset,
    /// Timed forward passes (after one warm-up).
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Threads candle may use.
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

/// Peak resident set size of this process, MiB.
fn peak_rss_mib() -> Result<f64> {
    let s = std::fs::read_to_string("/proc/self/status").context("reading /proc/self/status")?;
    let kb: f64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .context("no VmHWM line")?;
    Ok(kb / 1024.0)
}

/// Matmul FLOPs (2·MACs) of the DINO blocks and the aggregator for `s` frames of `n` patches.
fn aggregator_flops(cfg: &Config, s: usize, n: usize) -> f64 {
    let block = |tokens: f64, kv: f64, d: f64| 24.0 * tokens * d * d + 4.0 * tokens * kv * d;
    let (sf, d) = (s as f64, cfg.embed_dim as f64);
    let dino_tokens = (n + 1 + cfg.dino.num_register_tokens) as f64;
    let p = (n + 5) as f64;
    let dino =
        cfg.dino.depth as f64 * sf * block(dino_tokens, dino_tokens, cfg.dino.embed_dim as f64);
    let frame = cfg.depth as f64 * sf * block(p, p, d);
    let global = cfg.depth as f64 * block(sf * p, sf * p, d);
    dino + frame + global
}

fn matmul_gflops() -> Result<f64> {
    let a = Tensor::from_vec(
        r3dp_nn::init::randn_f32(1, 1024 * 1024),
        (1024, 1024),
        &Device::Cpu,
    )?;
    let _ = a.matmul(&a)?;
    let t = Instant::now();
    let reps = 10;
    for _ in 0..reps {
        let _ = a.matmul(&a)?;
    }
    Ok(2.0 * 1024f64.powi(3) * reps as f64 / t.elapsed().as_secs_f64() / 1e9)
}

pub fn run(a: Args) -> Result<()> {
    ensure!(
        a.iters >= 1 && a.threads >= 1,
        "--iters and --threads must be at least 1"
    );
    crate::common::set_threads(a.threads);
    let (cfg, h, w, name) = match a.preset {
        Preset::CpuSmall => (Config::cpu_small(), 126, 224, "vggt cpu-small, 2×126×224"),
        Preset::Vggt1b => (
            Config::vggt_1b(),
            168,
            308,
            "vggt-1b (random weights), 2×168×308",
        ),
    };
    let gflops_mm = matmul_gflops()?;
    let t0 = Instant::now();
    let model = Vggt::new(
        &cfg,
        r3dp_nn::seeded_var_builder(0, DType::F32, &Device::Cpu),
    )?;
    let init_s = t0.elapsed().as_secs_f64();
    let rss_model = peak_rss_mib()?;
    let images = Tensor::from_vec(
        r3dp_nn::init::randn_f32(2, 2 * 3 * h * w),
        (2, 3, h, w),
        &Device::Cpu,
    )?
    .affine(0.1, 0.5)?
    .clamp(0.0, 1.0)?;
    let keep = cfg.dpt_taps.to_vec();
    model.forward(&images, &keep)?;
    let mut hist = Histograms::new();
    for _ in 0..a.iters {
        let t = Instant::now();
        model.forward(&images, &keep)?;
        hist.record(name, t.elapsed());
    }
    let s = hist.summaries().pop().context("no samples")?;
    let flops = aggregator_flops(&cfg, 2, (h / 14) * (w / 14));
    println!("{}", render_table(&hist.summaries()));
    println!(
        "aggregator + DINO matmul work {:.1} GFLOP per forward → {:.1} GFLOP/s effective at p50 (DPT head's convs not counted)\n\
         f32 matmul 1024³ on {} thread(s): {:.1} GFLOP/s\n\
         peak RSS: {:.0} MiB after building the model ({:.1} s seeded init), {:.0} MiB after the forward passes",
        flops / 1e9,
        flops / (s.p50_ns as f64),
        a.threads,
        gflops_mm,
        rss_model,
        init_s,
        peak_rss_mib()?
    );
    println!(
        "reproduce: {}",
        std::env::args().collect::<Vec<_>>().join(" ")
    );
    Ok(())
}
