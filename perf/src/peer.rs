//! `r3dp-perf peer`: our fast-path models against PyTorch eager on the same weights, inputs and cores.
//!
//! Loads the shipped checkpoints (the R3DP pick-place policy's ResNet-18-GN and ConditionalUnet1D,
//! TFPNet) by key name, times each model in candle on fixed seeded inputs, writes those inputs and
//! candle's outputs to one safetensors file, then runs `perf/pytorch/peer.py`, which loads the same
//! checkpoint files into PyTorch modules with `strict=True`, checks its outputs against candle's and
//! times the same work with the same thread count. One table: p50 each side, the ratio, GFLOP/s
//! against the measured matmul rate, and the largest output difference. Never in CI: PyTorch comes
//! from PyPI (`perf/pytorch/README.md`).

use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor};
use r3dp_models::conditional_unet1d::{self, ConditionalUnet1d};
use r3dp_models::ddim::{self, Ddim};
use r3dp_models::policy::{EncoderConfig, ObsEncoder, Variant};
use r3dp_models::prope::{Camera, Cameras};
use r3dp_models::resnet::{Normalization, ResNet18Gn};
use r3dp_models::tfpnet::{self, Tfpnet};
use r3dp_telemetry::{Histograms, write_atomic};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Timed iterations per model on each side (after 2 warm-up runs).
    #[arg(long, default_value_t = 20)]
    iters: usize,
    /// Threads each side may use (candle's and torch's intra-op pools).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// The policy checkpoint whose ResNet-18-GN and U-Net are timed (its `.json` beside it).
    #[arg(long, default_value = "checkpoints/policy-r3dp-pick-place.safetensors")]
    policy: PathBuf,
    /// The TFPNet checkpoint (its `.json` beside it).
    #[arg(long, default_value = "checkpoints/tfpnet.safetensors")]
    tfpnet: PathBuf,
    /// Python with torch, numpy and safetensors (`perf/pytorch/README.md`).
    #[arg(long, default_value = "perf/pytorch/.venv/bin/python")]
    python: PathBuf,
    /// Folder for the exchanged tensors and `peer.md`.
    #[arg(long, default_value = "runs/peer")]
    out: PathBuf,
}

/// What one model costs on one side.
struct Side {
    p50_s: f64,
    max_s: f64,
}

fn timed(iters: usize, mut f: impl FnMut() -> Result<Tensor>) -> Result<(Tensor, Side)> {
    let mut y = f()?;
    f()?;
    let mut h = Histograms::new();
    for _ in 0..iters {
        let t = Instant::now();
        y = f()?;
        h.record("x", t.elapsed());
    }
    let s = &h.summaries()[0];
    Ok((
        y,
        Side {
            p50_s: s.p50_ns as f64 / 1e9,
            max_s: s.max_ns as f64 / 1e9,
        },
    ))
}

fn json(path: &Path) -> Result<serde_json::Value> {
    let p = path.with_extension("json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

fn uint(v: &serde_json::Value, key: &str, file: &Path) -> Result<usize> {
    v[key]
        .as_u64()
        .map(|x| x as usize)
        .with_context(|| format!("{}: no unsigned `{key}`", file.display()))
}

/// Two cameras of a `width × height` image, 0.4 m apart and turned 0.3 rad towards each other,
/// focal length 0.9 × the width: enough geometry that PRoPE's projective half is not the identity.
fn camera_rig(width: usize, height: usize) -> Vec<Camera> {
    let (w, h) = (width as f64, height as f64);
    let cam = |yaw: f64, tx: f64| {
        let (s, c) = yaw.sin_cos();
        Camera {
            k: [
                [0.9 * w, 0.0, w / 2.0],
                [0.0, 0.9 * w, h / 2.0],
                [0.0, 0.0, 1.0],
            ],
            t_cw: [
                [c, 0.0, s, tx],
                [0.0, 1.0, 0.0, 0.0],
                [-s, 0.0, c, 1.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        }
    };
    vec![cam(0.15, -0.2), cam(-0.15, 0.2)]
}

/// candle's GFLOP/s on an n×n×n f32 matmul (the ceiling both sides are measured against).
fn matmul_rate(iters: usize) -> Result<f64> {
    let n = 512;
    let a = Tensor::from_vec(r3dp_nn::init::randn_f32(7, n * n), (n, n), &Device::Cpu)?;
    let b = Tensor::from_vec(r3dp_nn::init::randn_f32(8, n * n), (n, n), &Device::Cpu)?;
    let (_, s) = timed(iters, || Ok(a.matmul(&b)?))?;
    Ok(2.0 * (n as f64).powi(3) / s.p50_s / 1e9)
}

pub fn run(a: Args) -> Result<()> {
    ensure!(
        a.threads >= 1 && a.iters >= 1,
        "--threads and --iters must be at least 1"
    );
    crate::common::set_threads(a.threads);
    let dev = Device::Cpu;
    let meta = json(&a.policy)?;
    let m = &meta["model"];
    let pj = a.policy.with_extension("json");
    let (st, shapes) = r3dp_models::checkpoint::shapes(&a.policy)?;
    let shape = |k: &str| {
        shapes
            .get(k)
            .cloned()
            .with_context(|| format!("{}: no tensor {k}", a.policy.display()))
    };
    let dsed = uint(m, "diffusion_step_embed_dim", &pj)?;
    let down_dims: Vec<usize> = m["down_dims"]
        .as_array()
        .with_context(|| format!("{}: no `down_dims`", pj.display()))?
        .iter()
        .map(|d| d.as_u64().map(|x| x as usize))
        .collect::<Option<_>>()
        .with_context(|| format!("{}: `down_dims` must be unsigned", pj.display()))?;
    let first = |k: &str, axis: usize| -> Result<usize> {
        shape(k)?
            .get(axis)
            .copied()
            .with_context(|| format!("{}: {k} has no axis {axis}", a.policy.display()))
    };
    let cond_in = first("model.down_modules.0.0.cond_encoder.1.weight", 1)?;
    let ucfg = conditional_unet1d::Config {
        input_dim: first("model.final_conv.1.weight", 0)?,
        global_cond_dim: cond_in
            .checked_sub(dsed)
            .filter(|&g| g > 0)
            .with_context(|| {
                format!(
                    "{}: the U-Net's condition width {cond_in} leaves no room for a global \
                     condition beside the step embedding ({dsed})",
                    a.policy.display()
                )
            })?,
        diffusion_step_embed_dim: dsed,
        down_dims,
        kernel_size: uint(m, "kernel_size", &pj)?,
        n_groups: uint(m, "n_groups", &pj)?,
        cond_predict_scale: true,
    };
    let width = uint(m, "resnet_width", &pj)?;
    let (resnet, _) = r3dp_models::checkpoint::load(
        &a.policy,
        st.clone(),
        &["obs_encoder.resnet."],
        &[],
        DType::F32,
        |vb| ResNet18Gn::new(Normalization::ImageNet, width, vb.pp("obs_encoder.resnet")),
    )?;
    let (unet, _) =
        r3dp_models::checkpoint::load(&a.policy, st.clone(), &["model."], &[], DType::F32, |vb| {
            ConditionalUnet1d::new(&ucfg, vb.pp("model"))
        })?;
    // The whole observation encoder of the variant, when it fuses 3-D tokens (r3dp, dp-vggt-mvff):
    // ResNet tokens, MVFF with PRoPE, keypoints on the fused tokens.
    let variant = meta["variant"].as_str().unwrap_or("");
    let encoder = match Variant::parse(variant) {
        Ok(v) if v.uses_3d() && v.uses_geometry() => {
            let cfg = EncoderConfig {
                variant: v,
                views: uint(&meta, "views", &pj)?,
                resnet_width: width,
                fuse_dim: uint(m, "fuse_dim", &pj)?,
                fuse_heads: uint(m, "fuse_heads", &pj)?,
                feature_dim: uint(&meta, "feature_dim", &pj)?,
                num_taps: uint(&meta, "num_taps", &pj)?,
                keypoints: uint(m, "keypoints", &pj)?,
            };
            let (enc, _) = r3dp_models::checkpoint::load(
                &a.policy,
                st.clone(),
                &["obs_encoder."],
                &[],
                DType::F32,
                |vb| ObsEncoder::new(&cfg, vb.pp("obs_encoder")),
            )?;
            Some((enc, cfg))
        }
        _ => None,
    };
    let tj = json(&a.tfpnet)?;
    let taps: Vec<u32> = tj["taps"]
        .as_array()
        .context("tfpnet json: no `taps`")?
        .iter()
        .map(|t| t.as_u64().map(|x| x as u32))
        .collect::<Option<_>>()
        .context("tfpnet json: `taps` must be unsigned")?;
    ensure!(
        tj["preset"] == "cpu-small",
        "{}: only the cpu-small preset is benchmarked",
        a.tfpnet.display()
    );
    let tcfg = tfpnet::Config::cpu_small(uint(&tj, "feature_dim", &a.tfpnet)?, taps);
    let tfp = Tfpnet::load(&a.tfpnet, &tcfg)?;
    let sched = Ddim::new(ddim::Config::default())?;

    // The deployed sizes: 2 views at 126×224 for TFPNet, the policy's half-scale 63×112 images.
    let cam: Vec<usize> = meta["camera_size"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|v| v.as_u64().map(|x| x as usize))
        .collect();
    let &[cw, ch] = cam.as_slice() else {
        anyhow::bail!(
            "{}: `camera_size` must be [width, height], found {}",
            pj.display(),
            meta["camera_size"]
        );
    };
    let scale = uint(m, "image_scale", &pj)?;
    ensure!(
        scale >= 1 && ch / scale >= 32 && cw / scale >= 32 && ch >= 14 && cw >= 14,
        "{}: camera_size {cw}×{ch} at image_scale {scale} is too small for the models",
        pj.display()
    );
    let (views, horizon) = (2usize, 8usize);
    let uniform = |seed, shape: (usize, usize, usize, usize)| -> Result<Tensor> {
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        Ok(
            Tensor::from_vec(r3dp_nn::init::randn_f32(seed, n), shape, &dev)?
                .affine(0.2, 0.5)?
                .clamp(0.0, 1.0)?,
        )
    };
    let mut io: HashMap<String, Tensor> = HashMap::new();
    let r_img = uniform(1, (views, 3, ch / scale, cw / scale))?;
    let t_img = uniform(2, (views, 3, ch, cw))?;
    let n = (ch / 14) * (cw / 14);
    let prev = Tensor::from_vec(
        r3dp_nn::init::randn_f32(3, tcfg.taps.len() * views * n * tcfg.feature_dim),
        (tcfg.taps.len(), views, n, tcfg.feature_dim),
        &dev,
    )?;
    let x = Tensor::from_vec(
        r3dp_nn::init::randn_f32(4, horizon * ucfg.input_dim),
        (1, horizon, ucfg.input_dim),
        &dev,
    )?;
    let cond = Tensor::from_vec(
        r3dp_nn::init::randn_f32(5, ucfg.global_cond_dim),
        (1, ucfg.global_cond_dim),
        &dev,
    )?
    .affine(0.5, 0.0)?;

    // Each model twice, one after the other: with r3dp-nn's kernels (the default) and with candle's
    // built-in conv2d / GroupNorm / max pool (`Kernels::Candle`, what inference ran before).
    let both = |f: &dyn Fn() -> Result<Tensor>| -> Result<(Tensor, Side, Side)> {
        r3dp_nn::set_kernels(r3dp_nn::Kernels::Candle);
        let before = timed(a.iters, f);
        r3dp_nn::set_kernels(r3dp_nn::Kernels::R3dp);
        let (_, before) = before?;
        let (y, after) = timed(a.iters, f)?;
        Ok((y, after, before))
    };
    let mut rows = Vec::new();
    let (y, s, b) = both(&|| -> Result<Tensor> { Ok(resnet.feature_map(&r_img)?) })?;
    io.insert("resnet.images".into(), r_img.clone());
    io.insert("resnet.out".into(), y);
    rows.push(("ResNet-18-GN", s, b));
    let (y, s, b) = both(&|| -> Result<Tensor> {
        Ok(sched.sample(x.clone(), |x, t| unet.forward(x, &[t], &cond))?)
    })?;
    io.insert("ddim.x".into(), x.clone());
    io.insert("ddim.cond".into(), cond.clone());
    io.insert("ddim.out".into(), y);
    rows.push(("ConditionalUnet1D × 10 DDIM", s, b));
    let (y, s, b) = both(&|| -> Result<Tensor> { Ok(tfp.forward(&prev, &t_img)?) })?;
    io.insert("tfpnet.prev".into(), prev.clone());
    io.insert("tfpnet.images".into(), t_img.clone());
    io.insert("tfpnet.out".into(), y);
    rows.push(("TFPNet", s, b));
    if let Some((enc, cfg)) = &encoder {
        ensure!(
            cfg.views == views
                && cfg.num_taps == tcfg.taps.len()
                && cfg.feature_dim == tcfg.feature_dim,
            "{}: the policy's views / taps / feature width ({} / {} / {}) differ from TFPNet's \
             ({views} / {} / {})",
            pj.display(),
            cfg.views,
            cfg.num_taps,
            cfg.feature_dim,
            tcfg.taps.len(),
            tcfg.feature_dim
        );
        let (rh, rw) = (ch / scale, cw / scale);
        let prope = enc
            .prope_for(rh, rw)?
            .context("a geometric variant has PRoPE tables")?;
        let rig = camera_rig(cw, ch);
        let cams = Cameras::new(std::slice::from_ref(&rig), cw, ch, DType::F32, &dev)?;
        let (y, s, b) = both(&|| -> Result<Tensor> {
            Ok(enc.encode(&r_img, Some(&prev), Some((&prope, &cams)))?)
        })?;
        // In f64, as `Cameras::new` reads them, so the peer builds bit-identical camera matrices.
        let flat = |f: &dyn Fn(&Camera) -> Vec<f64>, shape: (usize, usize, usize)| {
            Tensor::from_vec(rig.iter().flat_map(f).collect::<Vec<_>>(), shape, &dev)
        };
        io.insert(
            "obs.K".into(),
            flat(&|c| c.k.iter().flatten().copied().collect(), (views, 3, 3))?,
        );
        io.insert(
            "obs.T_cw".into(),
            flat(
                &|c| c.t_cw.iter().flatten().copied().collect(),
                (views, 4, 4),
            )?,
        );
        io.insert("obs.images".into(), r_img.clone());
        io.insert("obs.feat3d".into(), prev.clone());
        io.insert("obs.out".into(), y);
        rows.push(("ObsEncoder R3DP (ResNet + MVFF + keypoints)", s, b));
    }
    let candle_rate = matmul_rate(a.iters)?;

    std::fs::create_dir_all(&a.out)?;
    let io_path = a.out.join("io.safetensors");
    let tmp = a.out.join(".io.safetensors.tmp");
    candle_core::safetensors::save(&io, &tmp)?;
    std::fs::rename(&tmp, &io_path)?;

    let script = Path::new("perf/pytorch/peer.py");
    let v = crate::common::python_json(
        &a.python,
        script,
        [
            "--io".as_ref(),
            io_path.as_os_str(),
            "--policy".as_ref(),
            a.policy.as_os_str(),
            "--policy-json".as_ref(),
            pj.as_os_str(),
            "--tfpnet".as_ref(),
            a.tfpnet.as_os_str(),
            "--tfpnet-json".as_ref(),
            a.tfpnet.with_extension("json").as_os_str(),
            "--threads".as_ref(),
            std::ffi::OsStr::new(&a.threads.to_string()),
            "--iters".as_ref(),
            std::ffi::OsStr::new(&a.iters.to_string()),
        ],
    )?;
    let torch_rate = v["matmul_gflops"].as_f64().unwrap_or(f64::NAN);
    let cmd = std::env::args().collect::<Vec<_>>().join(" ");
    let mut md = format!(
        "# Against PyTorch eager: same weights, inputs and cores\n\n`{cmd}` — torch {}, {} \
         thread(s) each side, p50 / max over {} runs after 2 warm-ups. Weights: `{}` (ResNet-18-GN on \
         2 views at {}×{}, the U-Net with 10 DDIM steps, horizon {horizon}) and `{}` (TFPNet, 2 \
         views at {ch}×{cw}), loaded by key name on both sides (PyTorch with `strict=True`). \
         GFLOP/s: FLOPs counted by torch's `FlopCounterMode` over each side's p50; the matmul \
         ceiling is a 512³ f32 matmul on each side (candle {candle_rate:.1}, torch \
         {torch_rate:.1} GFLOP/s). |Δ|: the largest output difference (output's largest |value| \
         beside it). \"candle built-ins\": the same models in the same run with candle's own \
         conv2d, GroupNorm composition and max pool (`Kernels::Candle`, what inference ran before \
         r3dp-nn's forward kernels served it).\n\n\
         | model | candle p50 / max | candle built-ins p50 (÷ ours) | PyTorch p50 / max | candle ÷ PyTorch | GFLOP/s candle / PyTorch | max abs Δ (max abs out) |\n\
         |---|---|---|---|---|---|---|\n",
        v["torch"].as_str().unwrap_or("?"),
        a.threads,
        a.iters,
        a.policy.display(),
        ch / scale,
        cw / scale,
        a.tfpnet.display(),
    );
    let mut mismatched = Vec::new();
    let mut p50s: HashMap<&str, (f64, f64)> = HashMap::new();
    for (name, c, before) in &rows {
        let t = &v["models"][name];
        let (diff, top) = (
            t["max_abs_diff"].as_f64().unwrap_or(f64::NAN),
            t["max_abs_ref"].as_f64().unwrap_or(f64::NAN),
        );
        // f32 sums in another order: ~1e-6 of the output's scale. Far more is another computation.
        if diff.is_nan() || diff > 1e-4 * top.max(1.0) {
            mismatched.push(format!("{name}: max |Δ| {diff:e} (outputs up to {top})"));
        }
        let (tp50, tmax) = (
            t["p50_s"].as_f64().context("no p50_s")?,
            t["max_s"].as_f64().context("no max_s")?,
        );
        let flops = t["flops"].as_f64().unwrap_or(f64::NAN);
        md += &format!(
            "| {name} | {:.2} / {:.2} ms | {:.2} ms ({:.2}×) | {:.2} / {:.2} ms | **{:.2}×** | {:.2} / {:.2} | {:.1e} ({:.2}) |\n",
            c.p50_s * 1e3,
            c.max_s * 1e3,
            before.p50_s * 1e3,
            before.p50_s / c.p50_s,
            tp50 * 1e3,
            tmax * 1e3,
            c.p50_s / tp50,
            flops / c.p50_s / 1e9,
            flops / tp50 / 1e9,
            diff,
            top,
        );
        p50s.insert(*name, (c.p50_s, tp50));
    }
    // The whole CPU fast path of one inference: TFPNet, the observation encoder, the head.
    let path = [
        "TFPNet",
        "ObsEncoder R3DP (ResNet + MVFF + keypoints)",
        "ConditionalUnet1D × 10 DDIM",
    ];
    if let Some(parts) = path.iter().map(|n| p50s.get(n)).collect::<Option<Vec<_>>>() {
        let (c, t) = parts
            .iter()
            .fold((0.0, 0.0), |(c, t), &&(a, b)| (c + a, t + b));
        md += &format!(
            "\nThe whole CPU fast path (TFPNet + observation encoder + U-Net × 10 DDIM, sum of \
             p50s): candle {:.2} ms, PyTorch {:.2} ms, candle ÷ PyTorch **{:.2}×**.\n",
            c * 1e3,
            t * 1e3,
            c / t
        );
    }
    println!("{md}");
    write_atomic(&a.out.join("peer.md"), md.as_bytes())?;
    ensure!(
        mismatched.is_empty(),
        "PyTorch's outputs differ from candle's, so the timings compare different work: {}",
        mismatched.join("; ")
    );
    Ok(())
}
