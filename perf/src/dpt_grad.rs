//! `r3dp-perf dpt-grad`: the DPT head's gradients, ours and PyTorch's, each in f32 and f64, against
//! one reference (PyTorch autograd in f64 on the official `vggt.heads.dpt_head.DPTHead`).
//!
//! #44 reported our f32 gradients 1e-3–6.3e-3 (relative) away from PyTorch's f32 gradients all
//! through the head. Two f32 results that disagree say nothing about which one is wrong; an f64
//! result of the same function says how far each is from the exact gradient. This command builds
//! the teacher's head (`cpu_small`: 2C = 256, taps 1/3/5/7, 9×16 patches = 126×224) with seeded
//! weights, computes `d/dθ [Σ depth·R₁ + Σ conf·R₂]` for fixed random R in f32 and in f64 (the f32
//! weights cast up), writes weights, inputs and gradients to one safetensors file and runs
//! `perf/pytorch/dpt_grad.py`, which loads the weights into the official head with `strict=True`
//! and does the same in both precisions. Per parameter tensor it reports `max|g − g_ref| / max|g_ref|`
//! for our f32, our f64 and PyTorch's f32. Never in CI (PyTorch and the upstream source come from
//! outside the repo: `perf/pytorch/README.md`).

use crate::common::randn;
use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use r3dp_models::dinov2::PATCH;
use r3dp_models::vggt::{AggregatorOutput, Config, DptHead, PATCH_START_IDX};
use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Patch grid `HxW` (the teacher's 126×224 images: 9x16).
    #[arg(long, default_value = "9x16")]
    grid: String,
    /// Seed of the input tokens and the loss projections (the weights stay fixed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Views (frames) in the batch.
    #[arg(long, default_value_t = 2)]
    views: usize,
    /// Python with torch, numpy and safetensors (`perf/pytorch/README.md`).
    #[arg(long, default_value = "perf/pytorch/.venv/bin/python")]
    python: PathBuf,
    /// The folder that holds the upstream `vggt/` package (facebookresearch/vggt).
    #[arg(long, default_value = "/work/refwork/vggt_src")]
    vggt_root: PathBuf,
    /// Folder for the exchanged tensors.
    #[arg(long, default_value = "runs/dpt-grad")]
    out: PathBuf,
    /// The report.
    #[arg(long, default_value = "perf/results/dpt-grad.md")]
    report: PathBuf,
}

const TAPS: [usize; 4] = [1, 3, 5, 7];

fn parse_grid(s: &str) -> Result<(usize, usize)> {
    let (h, w) = s
        .split_once('x')
        .with_context(|| format!("--grid {s:?}: expected HxW, e.g. 9x16"))?;
    let (h, w): (usize, usize) = (
        h.parse().with_context(|| format!("--grid {s:?}: height"))?,
        w.parse().with_context(|| format!("--grid {s:?}: width"))?,
    );
    ensure!(h >= 1 && w >= 1, "--grid {s:?}: both sides must be ≥ 1");
    Ok((h, w))
}

/// The head's gradients (parameters by key, then `tokens.{layer}`) for `dtype`, from `weights`.
fn gradients(
    cfg: &Config,
    weights: &HashMap<String, Tensor>,
    tokens: &BTreeMap<usize, Tensor>,
    r: (&Tensor, &Tensor),
    (gh, gw): (usize, usize),
    dtype: DType,
) -> Result<BTreeMap<String, Tensor>> {
    let vm = VarMap::new();
    {
        let mut data = vm.data().lock().expect("varmap lock");
        for (k, t) in weights {
            data.insert(k.clone(), Var::from_tensor(&t.to_dtype(dtype)?)?);
        }
    }
    let head = DptHead::new(
        cfg,
        VarBuilder::from_varmap(&vm, dtype, &Device::Cpu).pp("depth_head"),
    )?;
    let vars: BTreeMap<usize, Var> = tokens
        .iter()
        .map(|(&l, t)| Ok((l, Var::from_tensor(&t.to_dtype(dtype)?)?)))
        .collect::<Result<_>>()?;
    let out = AggregatorOutput {
        layers: vars
            .iter()
            .map(|(&l, v)| (l, v.as_tensor().clone()))
            .collect(),
        dino_patch_tokens: Tensor::zeros((1, 1, 1), dtype, &Device::Cpu)?,
        grid: (gh, gw),
    };
    let (depth, conf) = head.forward(&out, gh * PATCH, gw * PATCH)?;
    let loss = ((&depth * r.0.to_dtype(dtype)?)?.sum_all()?
        + (&conf * r.1.to_dtype(dtype)?)?.sum_all()?)?;
    let g = loss.backward()?;
    let mut grads = BTreeMap::new();
    grads.insert("output.depth".to_string(), depth.to_dtype(DType::F64)?);
    grads.insert("output.conf".to_string(), conf.to_dtype(DType::F64)?);
    for (k, v) in vm.data().lock().expect("varmap lock").iter() {
        let t = g
            .get(v)
            .with_context(|| format!("no gradient for {k}"))?
            .to_dtype(DType::F64)?;
        grads.insert(k.clone(), t);
    }
    for (l, v) in &vars {
        let t = g
            .get(v)
            .with_context(|| format!("no gradient for the tokens of layer {l}"))?
            .to_dtype(DType::F64)?;
        grads.insert(format!("tokens.{l}"), t);
    }
    Ok(grads)
}

pub fn run(a: Args) -> Result<()> {
    let (gh, gw) = parse_grid(&a.grid)?;
    ensure!(a.views >= 1, "--views must be at least 1");
    let dev = Device::Cpu;
    let cfg = Config {
        dpt_taps: TAPS,
        ..Config::cpu_small()
    };
    // Seeded f32 weights with the official key names; the LayerNorm moved off its identity init.
    let vm = VarMap::new();
    DptHead::new(
        &cfg,
        r3dp_nn::seeded_vars(11, &vm, DType::F32, &dev).pp("depth_head"),
    )?;
    let mut weights: HashMap<String, Tensor> = HashMap::new();
    for (k, v) in vm.data().lock().expect("varmap lock").iter() {
        let mut t = v.as_tensor().clone();
        if k.starts_with("depth_head.norm.") {
            let jitter = randn(k.len() as u64, t.dims())?;
            t = (t + (jitter * 0.3)?)?;
        }
        weights.insert(k.clone(), t);
    }
    let (h, w) = (gh * PATCH, gw * PATCH);
    let tokens: BTreeMap<usize, Tensor> = TAPS
        .iter()
        .map(|&l| {
            let shape = [a.views, PATCH_START_IDX + gh * gw, 2 * cfg.embed_dim];
            Ok((l, randn(a.seed * 1000 + 100 + l as u64, &shape)?))
        })
        .collect::<Result<_>>()?;
    let r1 = randn(a.seed * 1000 + 201, &[a.views, h, w])?;
    let r2 = randn(a.seed * 1000 + 202, &[a.views, h, w])?;
    let g32 = gradients(&cfg, &weights, &tokens, (&r1, &r2), (gh, gw), DType::F32)?;
    let g64 = gradients(&cfg, &weights, &tokens, (&r1, &r2), (gh, gw), DType::F64)?;
    let rel = |k: &str| -> Result<f64> {
        let d = (&g32[k] - &g64[k])?.abs()?.max_all()?.to_scalar::<f64>()?;
        Ok(d / g64[k].abs()?.max_all()?.to_scalar::<f64>()?)
    };
    let forward_rel = rel("output.depth")?.max(rel("output.conf")?);

    let mut io: HashMap<String, Tensor> = weights.clone();
    for (l, t) in &tokens {
        io.insert(format!("input.tokens.{l}"), t.clone());
    }
    io.insert("input.r1".into(), r1);
    io.insert("input.r2".into(), r2);
    for (k, t) in &g32 {
        io.insert(format!("ours32.{k}"), t.clone());
    }
    for (k, t) in &g64 {
        io.insert(format!("ours64.{k}"), t.clone());
    }
    let io_path = a.out.join("io.safetensors");
    r3dp_train::save_tensors_atomic(&io, &io_path)?;
    let script = PathBuf::from("perf/pytorch/dpt_grad.py");
    let v = crate::common::python_json(
        &a.python,
        &script,
        [
            io_path.as_os_str(),
            std::ffi::OsStr::new("--vggt-root"),
            a.vggt_root.as_os_str(),
        ],
    )?;
    let rows = v["rows"]
        .as_array()
        .with_context(|| format!("{}: no `rows`", script.display()))?;
    let mut md = String::new();
    writeln!(
        md,
        "# DPT head gradients: ours and PyTorch's, f32 and f64, against PyTorch f64\n\n\
         Command: `cargo run --release -p r3dp-perf -- dpt-grad --grid {} --views {} --python {} \
         --vggt-root {} --seed {}` (torch {}). The teacher's head (`cpu_small`, taps {:?}), {}×{} images, \
         seeded weights; loss `Σ depth·R₁ + Σ conf·R₂`. Each cell: `max|g − g_ref| / max|g_ref|` over \
         the tensor, g_ref = PyTorch autograd in f64 on the official `DPTHead`.\n",
        a.grid,
        a.views,
        a.python.display(),
        a.vggt_root.display(),
        a.seed,
        v["torch"].as_str().unwrap_or("?"),
        TAPS,
        h,
        w
    )?;
    writeln!(
        md,
        "| tensor | ours f32 | PyTorch f32 | ours f64 | ours f32 vs PyTorch f32 |\n|---|---|---|---|---|"
    )?;
    let mut worst = [0.0f64; 4];
    for r in rows {
        let cell = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        let c = [
            cell("ours32"),
            cell("torch32"),
            cell("ours64"),
            cell("ours32_vs_torch32"),
        ];
        for (w, x) in worst.iter_mut().zip(c) {
            *w = w.max(x);
        }
        writeln!(
            md,
            "| `{}` | {:.1e} | {:.1e} | {:.1e} | {:.1e} |",
            r["name"].as_str().unwrap_or("?"),
            c[0],
            c[1],
            c[2],
            c[3]
        )?;
    }
    writeln!(
        md,
        "| **largest** | **{:.1e}** | **{:.1e}** | **{:.1e}** | **{:.1e}** |",
        worst[0], worst[1], worst[2], worst[3]
    )?;
    writeln!(
        md,
        "\nForward (depth and confidence), ours f32 against ours f64: {forward_rel:.1e}."
    )?;
    println!("{md}");
    r3dp_telemetry::write_atomic(&a.report, md.as_bytes())?;
    eprintln!("wrote {}", a.report.display());
    Ok(())
}
