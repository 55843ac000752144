//! Training-step throughput: one optimiser step of each network the trainers run, with candle's own
//! autograd kernels ("candle", before #14) and with `r3dp_nn`'s (after), side by side in one run, at
//! each thread count, from HDR histograms.
//!
//! Each thread count runs in its own child process (`--worker`), because candle sizes its gemm
//! thread pool from `RAYON_NUM_THREADS`, which must be set before the first operation.

use anyhow::{Context, Result, bail, ensure};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use r3dp_models::conditional_unet1d::{self, ConditionalUnet1d};
use r3dp_models::resnet::{Normalization, ResNet18Gn};
use r3dp_models::{mvff, tfpnet, vggt};
use r3dp_nn::Kernels;
use r3dp_nn::conv::GradInput;
use r3dp_telemetry::{Histograms, Summary, write_atomic};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::common::randn;

#[derive(clap::Args)]
pub struct Args {
    /// Timed steps per case (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Thread counts, each in its own process.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Samples per batch of the ResNet + UNet step (2 views each).
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Only these cases (substring match); default all.
    #[arg(long)]
    only: Option<String>,
    /// Kernel sets to run, of `candle` (candle's autograd, before #14), `r3dp-col2im` (r3dp-nn
    /// with the col2im conv input gradient, before #44) and `r3dp` (r3dp-nn as it trains now).
    #[arg(long, value_delimiter = ',', default_value = "candle,r3dp-col2im,r3dp")]
    sets: Vec<String>,
    /// Also run the same ResNet + UNet step in PyTorch eager, from `perf/pytorch/train_step.py`, with
    /// the interpreter in `--python` (see `perf/pytorch/README.md` to set one up; never in CI).
    #[arg(long)]
    pytorch: bool,
    /// Python with torch installed, for `--pytorch`.
    #[arg(long, default_value = "perf/pytorch/.venv/bin/python")]
    python: PathBuf,
    /// Output folder for `train-step.md` and `train-step-histograms.json`.
    #[arg(long, default_value = "perf/results")]
    out: PathBuf,
    /// Internal: run the cases in this process at `--threads` and write histograms here.
    #[arg(long, hide = true)]
    worker: Option<PathBuf>,
}

/// The kernel sets compared side by side: label, kernels, stride-1 conv input gradient.
const SETS: [(&str, Kernels, GradInput); 3] = [
    ("candle", Kernels::Candle, GradInput::Correlate),
    ("r3dp-col2im", Kernels::R3dp, GradInput::Col2im),
    ("r3dp", Kernels::R3dp, GradInput::Correlate),
];

fn selected(a: &Args) -> Result<Vec<(&'static str, Kernels, GradInput)>> {
    for name in &a.sets {
        ensure!(
            SETS.iter().any(|s| s.0 == name),
            "--sets: unknown set {name:?} (expected some of candle, r3dp-col2im, r3dp)"
        );
    }
    Ok(SETS
        .into_iter()
        .filter(|s| a.sets.iter().any(|n| n == s.0))
        .collect())
}

/// Single numbers a worker reports beside its histograms (matmul rate, parameter counts).
type Facts = std::collections::BTreeMap<String, f64>;

const VIEWS: usize = 2;
const HEIGHT: usize = 126;
const WIDTH: usize = 224;
const ACTION_DIM: usize = 14;
const HORIZON: usize = 16;
const RESNET_WIDTH: usize = 16;

/// One case's phases, each a closure over the case's state.
struct Step<'a> {
    vars: Vec<Var>,
    forward: Box<dyn Fn() -> Result<Tensor> + 'a>,
}

fn images(seed: u64, n: usize) -> Result<Tensor> {
    Ok(randn(seed, &[n, 3, HEIGHT, WIDTH])?
        .affine(0.2, 0.5)?
        .clamp(0.0, 1.0)?)
}

/// The configuration #14 measured: ResNet-18-GN (width 16) on `batch × 2` views, pooled, into the
/// `cpu_small` ConditionalUnet1D, ε-prediction MSE at random timesteps.
fn resnet_unet(batch: usize) -> Result<Step<'static>> {
    let vm = VarMap::new();
    let vb = r3dp_nn::seeded_vars(1, &vm, DType::F32, &Device::Cpu);
    let resnet = ResNet18Gn::new(
        Normalization::DiffusionPolicy,
        RESNET_WIDTH,
        vb.pp("resnet"),
    )?;
    let cond_dim = VIEWS * resnet.feature_dim();
    let unet = ConditionalUnet1d::new(
        &conditional_unet1d::Config::cpu_small(ACTION_DIM, cond_dim),
        vb.pp("unet"),
    )?;
    let imgs = images(2, batch * VIEWS)?;
    let actions = randn(3, &[batch, HORIZON, ACTION_DIM])?;
    let noise = randn(4, &[batch, HORIZON, ACTION_DIM])?;
    let ts: Vec<usize> = (0..batch).map(|i| (i * 37) % 100).collect();
    // A fixed noisy sample: the scheduler's arithmetic is not what this measures.
    let noisy = ((&actions * 0.8)? + (&noise * 0.6)?)?;
    Ok(Step {
        vars: vm.all_vars(),
        forward: Box::new(move || {
            let pooled = resnet.pooled(&imgs)?.reshape((batch, cond_dim))?;
            let pred = unet.forward(&noisy, &ts, &pooled)?;
            Ok(candle_nn::loss::mse(&pred, &noise)?)
        }),
    })
}

/// TFPNet (`cpu_small`, 4 taps of 256) on one 2-view frame, MSE to a target feature.
fn tfpnet_step() -> Result<Step<'static>> {
    let vm = VarMap::new();
    let vb = r3dp_nn::seeded_vars(5, &vm, DType::F32, &Device::Cpu);
    let cfg = tfpnet::Config::cpu_small(256, vec![1, 3, 5, 7]);
    let taps = cfg.taps.len();
    let net = tfpnet::Tfpnet::new(&cfg, vb)?;
    let n = (HEIGHT / 14) * (WIDTH / 14);
    let prev = randn(6, &[taps, VIEWS, n, 256])?;
    let target = randn(7, &[taps, VIEWS, n, 256])?;
    let imgs = images(8, VIEWS)?;
    Ok(Step {
        vars: vm.all_vars(),
        forward: Box::new(move || Ok(candle_nn::loss::mse(&net.forward(&prev, &imgs)?, &target)?)),
    })
}

/// The `cpu_small` VGGT (aggregator + DPT depth head) on one 2-view frame: depth MSE.
fn vggt_step() -> Result<Step<'static>> {
    let vm = VarMap::new();
    let vb = r3dp_nn::seeded_vars(9, &vm, DType::F32, &Device::Cpu);
    let net = vggt::Vggt::new(&vggt::Config::cpu_small(), vb)?;
    let imgs = images(10, VIEWS)?;
    let target = randn(11, &[VIEWS, HEIGHT, WIDTH])?;
    Ok(Step {
        vars: vm.all_vars(),
        forward: Box::new(move || {
            let out = net.forward(&imgs, &[])?;
            Ok(candle_nn::loss::mse(&out.depth, &target)?)
        }),
    })
}

/// MVFF with PRoPE (dim 64, 2 heads) on one 2-view frame's ResNet tokens and 3-D features.
fn mvff_step() -> Result<Step<'static>> {
    use r3dp_models::prope::Prope;
    let vm = VarMap::new();
    let vb = r3dp_nn::seeded_vars(12, &vm, DType::F32, &Device::Cpu);
    let (rh, rw) = ResNet18Gn::grid(HEIGHT, WIDTH);
    let cfg = mvff::Config {
        dim: 64,
        num_heads: 2,
        feat2d_dim: 8 * RESNET_WIDTH,
        feature_dim: 256,
        num_taps: 4,
        geom: true,
    };
    let net = mvff::Mvff::new(&cfg, vb)?;
    let dev = Device::Cpu;
    let prope = Prope::new(cfg.dim / cfg.num_heads, rw, rh, DType::F32, &dev)?;
    let cams = crate::models::two_cameras(WIDTH, HEIGHT)?;
    let tokens = randn(13, &[VIEWS, rh * rw, cfg.feat2d_dim])?;
    let n = (HEIGHT / 14) * (WIDTH / 14);
    let feat = randn(14, &[4, VIEWS, n, 256])?;
    let target = randn(15, &[1, net.embedding_dim(VIEWS)])?;
    Ok(Step {
        vars: vm.all_vars(),
        forward: Box::new(move || {
            let e = net.forward(&tokens, &feat, Some((&prope, &cams)))?;
            Ok(candle_nn::loss::mse(&e, &target)?)
        }),
    })
}

/// Forward FLOPs of the ResNet's convolutions for `n` images (2 · MACs), the dominant work of
/// the ResNet + UNet step; a training step costs about three times this.
fn resnet_conv_flops(n: usize) -> f64 {
    let conv = |c_in: usize, c_out: usize, k: usize, h: usize, w: usize| {
        2.0 * (n * c_out * h * w * c_in * k * k) as f64
    };
    let out = |x: usize, k: usize, s: usize, p: usize| (x + 2 * p - k) / s + 1;
    let (mut h, mut w) = (out(HEIGHT, 7, 2, 3), out(WIDTH, 7, 2, 3));
    let mut total = conv(3, RESNET_WIDTH, 7, h, w);
    (h, w) = (out(h, 3, 2, 1), out(w, 3, 2, 1));
    let mut c = RESNET_WIDTH;
    for (stage, c_out) in [1, 2, 4, 8]
        .map(|m| m * RESNET_WIDTH)
        .into_iter()
        .enumerate()
    {
        for block in 0..2 {
            let s = if stage > 0 && block == 0 { 2 } else { 1 };
            let (ho, wo) = (out(h, 3, s, 1), out(w, 3, s, 1));
            total += conv(c, c_out, 3, ho, wo) + conv(c_out, c_out, 3, ho, wo);
            if s != 1 || c != c_out {
                total += conv(c, c_out, 1, ho, wo);
            }
            (h, w, c) = (ho, wo, c_out);
        }
    }
    total
}

/// Best-of-five GFLOP/s of a 1024³ f32 matmul on this process's threads.
fn matmul_gflops() -> Result<f64> {
    let a = randn(16, &[1024, 1024])?;
    let b = randn(17, &[1024, 1024])?;
    let mut best = f64::MAX;
    for _ in 0..6 {
        let t = Instant::now();
        let c = a.matmul(&b)?;
        c.sum_all()?.to_scalar::<f32>()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * 1024f64.powi(3) / best / 1e9)
}

/// One layer at a shape the networks above run it at: `(name, inputs, f)`; the inputs that are
/// `Var`s are tracked.
type Layer = (
    &'static str,
    Vec<Var>,
    Box<dyn Fn(&[Tensor]) -> candle_core::Result<Tensor>>,
);

/// The layer types of the ResNet + UNet step at their largest shapes there (batch 16 × 2 views).
fn layers(batch: usize) -> Result<Vec<Layer>> {
    let n = batch * VIEWS;
    let var =
        |seed, shape: &[usize]| -> Result<Var> { Ok(Var::from_tensor(&randn(seed, shape)?)?) };
    let conv = |stride: usize, pad: usize| {
        Box::new(move |t: &[Tensor]| r3dp_nn::conv::conv2d(&t[0], &t[1], None, stride, pad))
            as Box<dyn Fn(&[Tensor]) -> candle_core::Result<Tensor>>
    };
    Ok(vec![
        (
            "conv2d 7×7/2 3→16 at 126×224 (stem; weight grad only)",
            vec![var(20, &[16, 3, 7, 7])?],
            Box::new({
                let x = images(21, n)?;
                move |t: &[Tensor]| r3dp_nn::conv::conv2d(&x, &t[0], None, 2, 3)
            }),
        ),
        (
            "conv2d 3×3 16→16 at 32×56 (layer1)",
            vec![var(22, &[n, 16, 32, 56])?, var(23, &[16, 16, 3, 3])?],
            conv(1, 1),
        ),
        (
            "conv2d 3×3/2 16→32 at 32×56 (layer2 entry)",
            vec![var(24, &[n, 16, 32, 56])?, var(25, &[32, 16, 3, 3])?],
            conv(2, 1),
        ),
        (
            "GroupNorm 16 ch / 1 group at 63×112 (stem)",
            vec![
                var(26, &[n, 16, 63, 112])?,
                var(27, &[16])?,
                var(28, &[16])?,
            ],
            Box::new(|t: &[Tensor]| r3dp_nn::norm::group_norm(&t[0], 1, &t[1], &t[2], 1e-5)),
        ),
        (
            "GroupNorm 16 ch / 1 group at 32×56 (layer1)",
            vec![var(29, &[n, 16, 32, 56])?, var(30, &[16])?, var(31, &[16])?],
            Box::new(|t: &[Tensor]| r3dp_nn::norm::group_norm(&t[0], 1, &t[1], &t[2], 1e-5)),
        ),
        (
            "max-pool 3/2 at 63×112 (stem)",
            vec![var(32, &[n, 16, 63, 112])?],
            Box::new(|t: &[Tensor]| r3dp_nn::conv::max_pool2d_k3s2p1(&t[0])),
        ),
        (
            "conv1d k5 64→64 at 8 (UNet)",
            vec![var(33, &[batch, 64, 8])?, var(34, &[64, 64, 5])?],
            Box::new(|t: &[Tensor]| r3dp_nn::conv::conv1d(&t[0], &t[1], None, 1, 2)),
        ),
    ])
}

/// Times a layer's forward and forward + backward (loss `sum(y ⊙ R)`).
fn measure_layer(h: &mut Histograms, name: &str, l: &Layer, iters: usize) -> Result<()> {
    let ts: Vec<Tensor> = l.1.iter().map(|v| v.as_tensor().clone()).collect();
    let y = (l.2)(&ts)?;
    let r = randn(40, y.dims())?;
    for i in 0..=iters {
        let t0 = Instant::now();
        let y = (l.2)(&ts)?;
        let loss = (y * &r)?.sum_all()?;
        loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let g = loss.backward()?;
        let t2 = Instant::now();
        ensure!(
            l.1.iter().all(|v| g.get(v).is_some()),
            "{name}: an input received no gradient"
        );
        if i > 0 {
            h.record(&format!("{name}: forward"), t1 - t0);
            h.record(&format!("{name}: backward"), t2 - t1);
        }
    }
    Ok(())
}

/// Times forward, backward and the AdamW update of `step`, `iters` times after one warm-up.
fn measure(
    h: &mut Histograms,
    facts: &mut Facts,
    name: &str,
    step: &Step,
    iters: usize,
) -> Result<()> {
    let mut opt = AdamW::new(step.vars.clone(), ParamsAdamW::default())?;
    for i in 0..=iters {
        let t0 = Instant::now();
        let loss = (step.forward)()?;
        loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads: GradStore = loss.backward()?;
        let t2 = Instant::now();
        opt.step(&grads)?;
        let t3 = Instant::now();
        if i == 0 {
            let missing = step.vars.iter().filter(|v| grads.get(v).is_none()).count();
            ensure!(missing == 0, "{name}: {missing} vars received no gradient");
            let params: usize = step.vars.iter().map(|v| v.elem_count()).sum();
            facts.insert(format!("{name}: parameters"), params as f64);
            continue;
        }
        h.record(&format!("{name}: forward"), t1 - t0);
        h.record(&format!("{name}: backward"), t2 - t1);
        h.record(&format!("{name}: optimizer"), t3 - t2);
        h.record(&format!("{name}: step"), t3 - t0);
    }
    Ok(())
}

/// Builds one case's step (weights, inputs, forward closure).
type Builder<'a> = Box<dyn Fn() -> Result<Step<'static>> + 'a>;

/// The child process: every case with both kernel sets; a case that fails is recorded as such.
fn worker(a: &Args, out: &Path) -> Result<()> {
    let mut h = Histograms::new();
    let mut errors = Vec::new();
    let cases: [(&str, Builder); 4] = [
        (
            "ResNet-18-GN + UNet1D",
            Box::new(|| resnet_unet(a.batch)) as Builder,
        ),
        ("TFPNet", Box::new(tfpnet_step)),
        ("VGGT cpu-small + DPT", Box::new(vggt_step)),
        ("MVFF", Box::new(mvff_step)),
    ];
    let mut facts = Facts::new();
    let sets = selected(a)?;
    facts.insert("matmul 1024³ GFLOP/s".into(), matmul_gflops()?);
    for (case, build) in &cases {
        if a.only.as_ref().is_some_and(|o| !case.contains(o.as_str())) {
            continue;
        }
        for &(set, kernels, gi) in &sets {
            r3dp_nn::set_kernels(kernels);
            r3dp_nn::conv::set_grad_input(gi);
            let name = format!("{set} {case}");
            if let Err(e) = build().and_then(|s| measure(&mut h, &mut facts, &name, &s, a.iters)) {
                errors.push(format!("{name}: {e:#}"));
            }
        }
    }
    if a.only.is_none() {
        for &(set, kernels, gi) in &sets {
            r3dp_nn::set_kernels(kernels);
            r3dp_nn::conv::set_grad_input(gi);
            for l in layers(a.batch)? {
                let name = format!("{set} layer {}", l.0);
                if let Err(e) = measure_layer(&mut h, &name, &l, a.iters) {
                    errors.push(format!("{name}: {e:#}"));
                }
            }
        }
    }
    r3dp_nn::set_kernels(Kernels::R3dp);
    r3dp_nn::conv::set_grad_input(GradInput::Correlate);
    let text = serde_json::to_string(&(h.to_json(), errors, facts))?;
    write_atomic(out, text.as_bytes())?;
    Ok(())
}

fn p50_s(s: &[Summary], stage: &str) -> Option<f64> {
    s.iter()
        .find(|x| x.stage == stage)
        .map(|x| x.p50_ns as f64 / 1e9)
}

fn fmt_s(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

/// PyTorch's p50 forward / backward / step for the ResNet + UNet case, by its own script.
fn pytorch(a: &Args, threads: usize) -> Result<(f64, f64, f64, String, u64)> {
    let script = Path::new("perf/pytorch/train_step.py");
    let (t, b, i) = (
        threads.to_string(),
        a.batch.to_string(),
        a.iters.to_string(),
    );
    let v = crate::common::python_json(
        &a.python,
        script,
        ["--threads", &t, "--batch", &b, "--iters", &i],
    )?;
    let get = |k: &str| {
        v[k].as_f64()
            .with_context(|| format!("{} output lacks {k}", script.display()))
    };
    Ok((
        get("forward_s")?,
        get("backward_s")?,
        get("step_s")?,
        v["torch"].as_str().unwrap_or("?").to_string(),
        v["parameters"].as_u64().unwrap_or(0),
    ))
}

pub fn run(a: Args) -> Result<()> {
    ensure!(
        a.iters >= 1 && a.batch >= 1,
        "--iters and --batch must be at least 1"
    );
    ensure!(
        !a.threads.is_empty() && a.threads.iter().all(|&t| t >= 1),
        "--threads must list counts of at least 1"
    );
    if let Some(out) = &a.worker {
        return worker(&a, out);
    }
    let sets = selected(&a)?;
    let exe = std::env::current_exe()?;
    let mut report = format!(
        "# Training step: candle's kernels, r3dp-nn's before #44 (col2im conv input gradient) and now\n\n\
         `cargo run --release -p r3dp-perf -- train-step --iters {} --batch {} --threads {}{}` — \
         p50 seconds over {} steps after one warm-up, f32, AdamW; each thread count in its own \
         process. ResNet-18-GN + UNet1D: width-16 ResNet-18-GN on {} × 2 views at {HEIGHT}×{WIDTH}, \
         pooled, into the `cpu_small` ConditionalUnet1D (horizon {HORIZON}, {ACTION_DIM} actions), \
         ε-MSE. TFPNet, VGGT and MVFF: one 2-view frame per step (CPU presets). GFLOP/s counts the \
         ResNet's convolutions only (3 × forward FLOPs per step).\n\n",
        a.iters,
        a.batch,
        a.threads
            .iter()
            .map(|t| t.to_string())
            .collect::<Vec<_>>()
            .join(","),
        if a.pytorch { " --pytorch" } else { "" },
        a.iters,
        a.batch,
    );
    let mut all = Histograms::new();
    let mut errors = Vec::new();
    let mut facts = Facts::new();
    for &t in &a.threads {
        let tmp = a.out.join(format!(".train-step-{t}.json"));
        std::fs::create_dir_all(&a.out)?;
        eprintln!("train-step: {t} thread(s) …");
        let mut cmd = std::process::Command::new(&exe);
        cmd.args(["train-step", "--worker"])
            .arg(&tmp)
            .args(["--threads", &t.to_string()])
            .args(["--iters", &a.iters.to_string()])
            .args(["--batch", &a.batch.to_string()])
            .env("RAYON_NUM_THREADS", t.to_string())
            .env("CANDLE_NUM_THREADS", t.to_string());
        if let Some(o) = &a.only {
            cmd.args(["--only", o]);
        }
        cmd.args(["--sets", &a.sets.join(",")]);
        let status = cmd.status()?;
        if !status.success() {
            bail!("train-step worker at {t} thread(s) failed ({status})");
        }
        let text = std::fs::read_to_string(&tmp)?;
        std::fs::remove_file(&tmp)?;
        let (json, errs, f): (String, Vec<String>, Facts) = serde_json::from_str(&text)?;
        facts.extend(f.into_iter().map(|(k, v)| (format!("{t}t {k}"), v)));
        all.merge_prefixed(&format!("{t}t "), &Histograms::from_json(&json)?)?;
        errors.extend(errs.into_iter().map(|e| format!("{t} thread(s): {e}")));
    }
    let s = all.summaries();
    let flops = 3.0 * resnet_conv_flops(a.batch * VIEWS);
    let _ = writeln!(
        report,
        "| threads | case | kernels | forward | backward | backward / forward | optimizer | step | samples/s | vs candle | vs r3dp-col2im | GFLOP/s (ResNet convs) | matmul GFLOP/s |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for &t in &a.threads {
        let mm = facts.get(&format!("{t}t matmul 1024³ GFLOP/s"));
        for (case, samples) in [
            ("ResNet-18-GN + UNet1D", a.batch),
            ("TFPNet", 1),
            ("VGGT cpu-small + DPT", 1),
            ("MVFF", 1),
        ] {
            let before = p50_s(&s, &format!("{t}t candle {case}: step"));
            let col2im = p50_s(&s, &format!("{t}t r3dp-col2im {case}: step"));
            for &(set, _, _) in &sets {
                let p = |ph: &str| p50_s(&s, &format!("{t}t {set} {case}: {ph}"));
                let Some(step) = p("step") else {
                    continue;
                };
                let (f, b) = (p("forward"), p("backward"));
                let gflops = if case.starts_with("ResNet") {
                    format!("{:.1}", flops / step / 1e9)
                } else {
                    "-".into()
                };
                let _ = writeln!(
                    report,
                    "| {t} | {case} | {set} | {} | {} | {} | {} | {:.3} | {:.2} | {} | {} | {gflops} | {} |",
                    fmt_s(f),
                    fmt_s(b),
                    f.zip(b)
                        .map_or("-".into(), |(f, b)| format!("{:.2}", b / f)),
                    fmt_s(p("optimizer")),
                    step,
                    samples as f64 / step,
                    before.map_or("-".into(), |b| format!("{:.2}×", b / step)),
                    col2im.map_or("-".into(), |b| format!("{:.2}×", b / step)),
                    mm.map_or("-".into(), |m| format!("{m:.0}")),
                );
            }
        }
    }
    let _ = writeln!(
        report,
        "\n## Per layer type (p50 seconds; forward, and backward alone)\n\n\
         | threads | layer | kernels | forward | backward | backward / forward | backward vs candle |\n\
         |---|---|---|---|---|---|---|"
    );
    for &t in &a.threads {
        for (name, _, _) in layers(a.batch)? {
            let p = |set: &str, ph: &str| p50_s(&s, &format!("{t}t {set} layer {name}: {ph}"));
            let cb = p("candle", "backward");
            for &(set, _, _) in &sets {
                let (f, b) = (p(set, "forward"), p(set, "backward"));
                let _ = writeln!(
                    report,
                    "| {t} | {name} | {set} | {} | {} | {} | {} |",
                    fmt_s(f),
                    fmt_s(b),
                    f.zip(b)
                        .map_or("-".into(), |(f, b)| format!("{:.2}", b / f)),
                    cb.zip(b)
                        .map_or("-".into(), |(c, r)| format!("{:.1}×", c / r)),
                );
            }
        }
    }
    if !errors.is_empty() {
        let _ = writeln!(
            report,
            "\nFailed cases (a before/after row is missing for each):\n"
        );
        for e in &errors {
            let _ = writeln!(report, "- {e}");
        }
    }
    if a.pytorch {
        let _ = writeln!(
            report,
            "\n## PyTorch eager, same ResNet-18-GN + UNet1D step (`perf/pytorch/train_step.py`)\n\n\
             | threads | torch | parameters (ours / PyTorch) | forward | backward | step | ours / PyTorch forward | ours / PyTorch backward | ours / PyTorch step |\n\
             |---|---|---|---|---|---|---|---|---|"
        );
        for &t in &a.threads {
            let (pf, pb, ps, ver, pp) = pytorch(&a, t)?;
            let ours_params = facts
                .get(&format!("{t}t r3dp ResNet-18-GN + UNet1D: parameters"))
                .map_or("-".into(), |p| format!("{p:.0}"));
            let ours = |ph: &str| p50_s(&s, &format!("{t}t r3dp ResNet-18-GN + UNet1D: {ph}"));
            let ratio = |o: Option<f64>, p: f64| o.map_or("-".into(), |o| format!("{:.2}", o / p));
            let _ = writeln!(
                report,
                "| {t} | {ver} | {ours_params} / {pp} | {pf:.3} | {pb:.3} | {ps:.3} | {} | {} | {} |",
                ratio(ours("forward"), pf),
                ratio(ours("backward"), pb),
                ratio(ours("step"), ps),
            );
        }
    }
    println!("{report}");
    write_atomic(&a.out.join("train-step.md"), report.as_bytes())?;
    write_atomic(
        &a.out.join("train-step-histograms.json"),
        all.to_json().as_bytes(),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resnet_flops_match_a_hand_count_of_the_stem() {
        // The stem alone: 2 · 63·112 · 16 · 3·49 MACs per image.
        let stem = 2.0 * (63 * 112 * 16 * 3 * 49) as f64;
        let all = resnet_conv_flops(1);
        assert!(all > stem && all < 10.0 * stem, "{all} vs stem {stem}");
        assert_eq!(resnet_conv_flops(4), 4.0 * all);
    }
}
