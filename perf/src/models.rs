//! Fast-path model latency: TFPNet, ResNet-18-GN + MVFF, and a 10-step DDIM sample of the
//! ConditionalUnet1D head, 2 views, f32, random (seeded) weights, on a fixed number of threads.

use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor};
use r3dp_models::conditional_unet1d::{self, ConditionalUnet1d};
use r3dp_models::ddim::{self, Ddim};
use r3dp_models::mvff::{self, Mvff};
use r3dp_models::prope::{Camera, Cameras, Prope};
use r3dp_models::resnet::{Normalization, ResNet18Gn, STANDARD_WIDTH};
use r3dp_models::tfpnet::{self, Tfpnet};
use r3dp_telemetry::{Histograms, render_table, write_atomic};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Timed iterations per case (after 2 warm-up runs).
    #[arg(long, default_value_t = 20)]
    iters: usize,
    /// Threads candle may use (the fast path is budgeted for one core beside the slow encoder).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Also run the paper-size TFPNet (DINOv2-S, 12 blocks, VGGT-1B targets at 168×308): slow on a CPU.
    #[arg(long)]
    paper: bool,
    /// Write `models.md` and `models-histograms.json` here.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Everything one preset needs.
struct Preset {
    name: &'static str,
    height: usize,
    width: usize,
    tfp: tfpnet::Config,
    resnet_width: usize,
    mvff_dim: usize,
    mvff_heads: usize,
    unet: fn(usize, usize) -> conditional_unet1d::Config,
}

const VIEWS: usize = 2;
const ACTION_DIM: usize = 14;
const PROPRIO_DIM: usize = 16;
const HORIZON: usize = 8;

fn cpu() -> Preset {
    Preset {
        name: "cpu",
        height: 126,
        width: 224,
        tfp: tfpnet::Config::cpu_small(256, vec![1, 3, 5, 7]),
        resnet_width: 16,
        mvff_dim: 64,
        mvff_heads: 2,
        unet: conditional_unet1d::Config::cpu_small,
    }
}

fn paper() -> Preset {
    Preset {
        name: "paper",
        height: 168,
        width: 308,
        tfp: tfpnet::Config::paper(),
        resnet_width: STANDARD_WIDTH,
        mvff_dim: 256,
        mvff_heads: 4,
        unet: conditional_unet1d::Config::diffusion_policy,
    }
}

fn time(
    h: &mut Histograms,
    stage: &str,
    iters: usize,
    mut f: impl FnMut() -> Result<()>,
) -> Result<()> {
    for _ in 0..2 {
        f()?;
    }
    for _ in 0..iters {
        let t = Instant::now();
        f()?;
        h.record(stage, t.elapsed());
    }
    Ok(())
}

/// Two cameras 0.4 m apart looking along +z, focal length 0.9 × the image width: the geometry
/// the benchmarks give MVFF's PRoPE.
pub(crate) fn two_cameras(width: usize, height: usize) -> Result<Cameras> {
    let (w, h) = (width as f64, height as f64);
    let cam = |tx: f64| Camera {
        k: [
            [0.9 * w, 0.0, w / 2.0],
            [0.0, 0.9 * w, h / 2.0],
            [0.0, 0.0, 1.0],
        ],
        t_cw: [
            [1.0, 0.0, 0.0, tx],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 1.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    };
    Ok(Cameras::new(
        &[vec![cam(0.0), cam(0.4)]],
        width,
        height,
        DType::F32,
        &Device::Cpu,
    )?)
}

fn run_preset(p: &Preset, iters: usize, h: &mut Histograms) -> Result<()> {
    let dev = Device::Cpu;
    let vb = r3dp_nn::seeded_var_builder(0, DType::F32, &dev);
    let (gh, gw) = (p.height / 14, p.width / 14);
    let taps = p.tfp.taps.len();
    let fd = p.tfp.feature_dim;
    let tfp = Tfpnet::new(&p.tfp, vb.pp("tfpnet"))?;
    let resnet = ResNet18Gn::new(Normalization::ImageNet, p.resnet_width, vb.pp("resnet"))?;
    let mcfg = mvff::Config {
        dim: p.mvff_dim,
        num_heads: p.mvff_heads,
        feat2d_dim: resnet.feature_dim(),
        feature_dim: fd,
        num_taps: taps,
        geom: true,
    };
    let fuser = Mvff::new(&mcfg, vb.pp("mvff"))?;
    let ucfg = (p.unet)(ACTION_DIM, fuser.embedding_dim(VIEWS) + PROPRIO_DIM);
    let unet = ConditionalUnet1d::new(&ucfg, vb.pp("unet"))?;
    let sched = Ddim::new(ddim::Config::default())?;

    let images = Tensor::from_vec(
        r3dp_nn::init::randn_f32(1, VIEWS * 3 * p.height * p.width),
        (VIEWS, 3, p.height, p.width),
        &dev,
    )?
    .affine(0.1, 0.5)?
    .clamp(0.0, 1.0)?;
    let prev = Tensor::from_vec(
        r3dp_nn::init::randn_f32(2, taps * VIEWS * gh * gw * fd),
        (taps, VIEWS, gh * gw, fd),
        &dev,
    )?;
    let (rh, rw) = ResNet18Gn::grid(p.height, p.width);
    let prope = Prope::new(p.mvff_dim / p.mvff_heads, rw, rh, DType::F32, &dev)?;
    let cams = two_cameras(p.width, p.height)?;
    let proprio = Tensor::zeros((1, PROPRIO_DIM), DType::F32, &dev)?;

    let name = p.name;
    let mut feat = prev.clone();
    time(h, &format!("{name}: TFPNet"), iters, || {
        feat = tfp.forward(&prev, &images)?;
        Ok(())
    })?;
    let mut emb = Tensor::zeros(1, DType::F32, &dev)?;
    time(h, &format!("{name}: ResNet-18-GN + MVFF"), iters, || {
        let tokens = resnet.tokens(&images)?;
        emb = fuser.forward(&tokens, &feat, Some((&prope, &cams)))?;
        Ok(())
    })?;
    let cond = Tensor::cat(&[&emb, &proprio], 1)?;
    time(h, &format!("{name}: DDIM 10 steps"), iters, || {
        let x = Tensor::from_vec(
            r3dp_nn::init::randn_f32(3, HORIZON * ACTION_DIM),
            (1, HORIZON, ACTION_DIM),
            &dev,
        )?;
        sched.sample(x, |x, t| unet.forward(x, &[t], &cond))?;
        Ok(())
    })?;
    time(h, &format!("{name}: whole fast path"), iters, || {
        let f = tfp.forward(&prev, &images)?;
        let e = fuser.forward(&resnet.tokens(&images)?, &f, Some((&prope, &cams)))?;
        let c = Tensor::cat(&[&e, &proprio], 1)?;
        let x = Tensor::from_vec(
            r3dp_nn::init::randn_f32(3, HORIZON * ACTION_DIM),
            (1, HORIZON, ACTION_DIM),
            &dev,
        )?;
        sched.sample(x, |x, t| unet.forward(x, &[t], &c))?;
        Ok(())
    })?;
    Ok(())
}

pub fn run(a: Args) -> Result<()> {
    ensure!(
        a.threads >= 1 && a.iters >= 1,
        "--threads and --iters must be at least 1"
    );
    crate::common::set_threads(a.threads);
    let mut h = Histograms::new();
    run_preset(&cpu(), a.iters, &mut h).context("cpu preset")?;
    if a.paper {
        run_preset(&paper(), a.iters.min(5), &mut h).context("paper preset")?;
    }
    let table = render_table(&h.summaries());
    let cmd = std::env::args().collect::<Vec<_>>().join(" ");
    println!(
        "{table}\n2 views, f32, {} thread(s); cpu preset 126×224, paper preset 168×308\nreproduce: {cmd}",
        a.threads
    );
    if let Some(dir) = &a.out {
        write_atomic(
            &dir.join("models.md"),
            format!("```\n{table}```\n\n{} thread(s)\n", a.threads).as_bytes(),
        )?;
        write_atomic(&dir.join("models-histograms.json"), h.to_json().as_bytes())?;
    }
    Ok(())
}
