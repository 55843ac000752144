//! `r3dp vggt run`: VGGT on a stack of images, writing every aggregator layer (teacher features for
//! TFPNet), the backbone's patch tokens, depth and confidence.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use r3dp_models::checkpoint;
use r3dp_models::vggt::{Config, PATCH_START_IDX, Vggt};
use r3dp_train::teacher::colour;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Preset {
    /// The official VGGT-1B architecture.
    #[value(name = "vggt-1b")]
    Vggt1b,
    /// The small CPU architecture.
    CpuSmall,
}

#[derive(clap::Args)]
pub struct RunArgs {
    /// Checkpoint (safetensors, official key names). Without it: the preset with seeded random weights.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Architecture when no weights are given.
    #[arg(long, value_enum, default_value = "cpu-small")]
    preset: Preset,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// DPT tap layers, four of them: `--taps 4 11 17 23` or `--taps 4,11,17,23` (default: the
    /// preset's; for checkpoints those in the `.json` that `r3dp train export` writes beside them,
    /// else 4,11,17,23).
    #[arg(long, value_delimiter = ',', num_args = 1..=4)]
    taps: Option<Vec<usize>>,
    /// Input safetensors with key `images`: [S, 3, H, W] f32 in [0, 1], H and W multiples of 14.
    #[arg(long)]
    images: PathBuf,
    /// Output safetensors: `layer.{i}`, `patch_start_idx`, `depth`, `depth_conf`, `dino_patch_tokens`.
    #[arg(long)]
    out: PathBuf,
    /// Also write colourised depth maps `depth_{s}.png` here.
    #[arg(long)]
    png: Option<PathBuf>,
}

fn read_images(path: &Path) -> Result<Tensor> {
    let t = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("reading {}", path.display()))?;
    let images = r3dp_models::vggt::images::take_images(t)
        .map_err(|why| anyhow::anyhow!("{}: {why}", path.display()))?;
    let (lo, hi) = r3dp_models::vggt::images::value_range(&images);
    if lo < 0.0 || hi > 1.0 {
        tracing::warn!(
            min = lo,
            max = hi,
            "images are outside [0, 1]; VGGT expects RGB in [0, 1]"
        );
    }
    Ok(images)
}

/// The four `--taps`, however they were separated (spaces, commas or both).
fn dpt_taps(taps: Option<&[usize]>) -> Result<Option<[usize; 4]>> {
    taps.map(|t| {
        <[usize; 4]>::try_from(t).map_err(|_| {
            anyhow::anyhow!(
                "--taps needs exactly 4 layer ids (e.g. --taps 4,11,17,23), got {}: {t:?}",
                t.len()
            )
        })
    })
    .transpose()
}

/// The DPT taps recorded beside weights that `r3dp train export` wrote (`<weights>.json`).
fn trained_taps(weights: &Path) -> Result<Option<[usize; 4]>> {
    let info = weights.with_extension("json");
    if !info.is_file() {
        return Ok(None);
    }
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&info)?)
        .with_context(|| format!("{}: not a weights description", info.display()))?;
    let taps: [usize; 4] = serde_json::from_value(v["dpt_taps"].clone())
        .with_context(|| format!("{}: dpt_taps is not four layer ids", info.display()))?;
    Ok(Some(taps))
}

/// Loads the checkpoint (architecture from its shapes) or builds the preset with random weights.
fn model(a: &RunArgs, taps: Option<[usize; 4]>) -> Result<Vggt> {
    match &a.weights {
        Some(path) => {
            let (st, shapes) = checkpoint::shapes(path)?;
            let taps = match taps {
                Some(t) => t,
                None => trained_taps(path)?.unwrap_or([4, 11, 17, 23]),
            };
            let cfg = Config::from_shapes(&shapes, taps)?;
            let (m, skipped) = checkpoint::load(
                path,
                st,
                &["aggregator.", "depth_head."],
                &["aggregator.patch_embed.mask_token"],
                DType::F32,
                |vb| Vggt::new(&cfg, vb),
            )?;
            if skipped > 0 {
                tracing::info!(
                    skipped,
                    "skipped tensors of heads this runtime does not use (camera_head, point_head, track_head)"
                );
            }
            tracing::info!(
                embed_dim = cfg.embed_dim,
                layers = cfg.depth,
                heads = cfg.num_heads,
                dino_blocks = cfg.dino.depth,
                "loaded {}",
                path.display()
            );
            Ok(m)
        }
        None => {
            let mut cfg = match a.preset {
                Preset::Vggt1b => Config::vggt_1b(),
                Preset::CpuSmall => Config::cpu_small(),
            };
            if let Some(t) = taps {
                cfg.dpt_taps = t;
            }
            tracing::info!(seed = a.seed, "no --weights: seeded random weights");
            Ok(Vggt::new(
                &cfg,
                r3dp_nn::seeded_var_builder(a.seed, DType::F32, &Device::Cpu),
            )?)
        }
    }
}

fn write_png(path: &Path, depth: &[f32], h: usize, w: usize) -> Result<()> {
    let (lo, hi) = depth
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    let span = (hi - lo).max(1e-12);
    let rgb: Vec<u8> = depth
        .iter()
        .flat_map(|&d| colour((d - lo) / span))
        .collect();
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, w as u32, h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()?.write_image_data(&rgb)?;
    }
    r3dp_telemetry::write_atomic(path, &buf)?;
    Ok(())
}

pub fn run(a: RunArgs) -> Result<()> {
    let taps = dpt_taps(a.taps.as_deref())?;
    let images = read_images(&a.images)?;
    let net = model(&a, taps)?;
    let layers: Vec<usize> = (0..net.config().depth).collect();
    let t0 = std::time::Instant::now();
    let out = net.forward(&images, &layers)?;
    tracing::info!(
        elapsed_ms = t0.elapsed().as_millis() as u64,
        frames = images.dim(0)?,
        "forward done"
    );
    let mut tensors: HashMap<String, Tensor> = out
        .tokens
        .layers
        .into_iter()
        .map(|(i, t)| (format!("layer.{i}"), t))
        .collect();
    tensors.insert(
        "patch_start_idx".into(),
        Tensor::new(&[PATCH_START_IDX as f32], &Device::Cpu)?,
    );
    tensors.insert("dino_patch_tokens".into(), out.tokens.dino_patch_tokens);
    tensors.insert("depth".into(), out.depth.clone());
    tensors.insert("depth_conf".into(), out.depth_conf);
    // Atomic (beside the target, then a rename) and readable by all, as the trainer's files.
    r3dp_train::save_tensors_atomic(&tensors, &a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!("wrote {} ({} tensors)", a.out.display(), tensors.len());
    if let Some(dir) = &a.png {
        let (s, h, w) = out.depth.dims3()?;
        for f in 0..s {
            let d = out.depth.get(f)?.flatten_all()?.to_vec1::<f32>()?;
            let p = dir.join(format!("depth_{f}.png"));
            write_png(&p, &d, h, w)?;
            println!("wrote {}", p.display());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        run: RunArgs,
    }

    fn taps(args: &[&str]) -> std::result::Result<Option<[usize; 4]>, String> {
        let argv = [
            "vggt-run",
            "--images",
            "in.safetensors",
            "--out",
            "out.safetensors",
        ];
        let cli = Cli::try_parse_from(argv.iter().chain(args)).map_err(|e| e.to_string())?;
        dpt_taps(cli.run.taps.as_deref()).map_err(|e| e.to_string())
    }

    #[test]
    fn taps_accept_spaces_and_commas() {
        let want = Ok(Some([4, 11, 17, 23]));
        assert_eq!(taps(&["--taps", "4", "11", "17", "23"]), want);
        assert_eq!(taps(&["--taps", "4,11,17,23"]), want);
        assert_eq!(taps(&["--taps=4,11,17,23"]), want);
        assert_eq!(taps(&["--taps", "4,11", "17,23"]), want);
        // Options after the list still parse.
        assert_eq!(
            taps(&["--taps", "4", "11", "17", "23", "--seed", "3"]),
            want
        );
        assert_eq!(taps(&[]), Ok(None));
    }

    #[test]
    fn taps_must_be_four() {
        for bad in [
            &["--taps", "4,11,17"][..],
            &["--taps", "4", "11"],
            &["--taps", "1,2,3,4,5"],
        ] {
            let e = taps(bad).unwrap_err();
            assert!(
                e.contains("exactly 4") && e.contains("--taps"),
                "{bad:?}: {e}"
            );
        }
        // Five space-separated values: clap stops at four and rejects the fifth.
        assert!(taps(&["--taps", "1", "2", "3", "4", "5"]).is_err());
        assert!(taps(&["--taps", "4,x,17,23"]).is_err());
    }
}
