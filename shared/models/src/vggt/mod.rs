//! VGGT (Wang et al., CVPR 2025), R3DP's slow system (paper §4.1, `F^S3D = VGGT(I)`), following
//! `facebookresearch/vggt`: the [`Aggregator`] (DINOv2 patch embed, then alternating frame / global
//! attention with per-frame camera and register tokens) and the DPT depth head ([`DptHead`]). Camera,
//! point and track heads are not implemented; their checkpoint keys are skipped.
//!
//! The architecture is inferred from a checkpoint's tensor shapes ([`Config::from_shapes`]); only the
//! DPT tap layers come from configuration. Presets: [`Config::vggt_1b`] (the official model) and
//! [`Config::cpu_small`].

mod aggregator;
mod dpt_head;
pub mod images;

pub use aggregator::{Aggregator, AggregatorOutput, PATCH_START_IDX};
pub use dpt_head::DptHead;

use crate::dinov2;
use crate::{Error, Result};
use candle_core::Tensor;
use candle_nn::VarBuilder;
use std::collections::HashMap;

/// The whole architecture.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Aggregator width C (outputs are 2C).
    pub embed_dim: usize,
    /// Alternating frame/global layers.
    pub depth: usize,
    /// Heads of the aggregator blocks.
    pub num_heads: usize,
    /// The DINOv2 patch embed.
    pub dino: dinov2::Config,
    /// DPT fusion width (`features`).
    pub dpt_features: usize,
    /// DPT per-level widths (`out_channels`).
    pub dpt_out_channels: [usize; 4],
    /// Aggregator layers the DPT head reads.
    pub dpt_taps: [usize; 4],
    /// Whether to build VGGT's point head (`point_head.*`, world points in the first view's camera
    /// frame). The teacher trains it (#15); the services, which read only features and depth, leave
    /// it out.
    pub point_head: bool,
}

impl Config {
    /// VGGT-1B: ViT-L/14-reg4 patch embed, 24 layers of width 1024, DPT taps 4, 11, 17, 23.
    pub fn vggt_1b() -> Self {
        Self {
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            dino: dinov2::Config::vit_large_reg4(),
            dpt_features: 256,
            dpt_out_channels: [256, 512, 1024, 1024],
            dpt_taps: [4, 11, 17, 23],
            point_head: false,
        }
    }

    /// A small model for CPU tests and the CPU pipeline: width 128, 8 layers, a 4-block patch embed.
    pub fn cpu_small() -> Self {
        Self {
            embed_dim: 128,
            depth: 8,
            num_heads: 2,
            dino: dinov2::Config {
                embed_dim: 128,
                depth: 4,
                num_heads: 2,
                num_register_tokens: 4,
                native_grid: 37,
                interpolation: dinov2::Interpolation::Antialias,
                ls_init: 1.0,
            },
            dpt_features: 32,
            dpt_out_channels: [16, 32, 64, 64],
            dpt_taps: [1, 3, 5, 7],
            point_head: false,
        }
    }

    /// Infers the architecture from checkpoint tensor shapes (official key names): C from
    /// `aggregator.camera_token`, layers from the `frame_blocks` present, heads from the q-norm width,
    /// the patch embed's width, depth, registers and native grid from its tensors (its heads from the
    /// DINOv2 variant of that width), and the DPT widths from `projects.*` and `scratch.layer1_rn`.
    pub fn from_shapes(shapes: &HashMap<String, Vec<usize>>, dpt_taps: [usize; 4]) -> Result<Self> {
        let get = |k: &str| -> Result<&Vec<usize>> {
            shapes.get(k).ok_or_else(|| Error::Config {
                model: "vggt",
                field: "checkpoint",
                value: format!("no tensor {k}"),
                expected: "official VGGT key names (aggregator.*, depth_head.*)".into(),
            })
        };
        let dim = |k: &str, i: usize| -> Result<usize> {
            get(k)?.get(i).copied().ok_or_else(|| Error::Config {
                model: "vggt",
                field: "checkpoint",
                value: format!("{k} has shape {:?}", shapes[k]),
                expected: format!("at least {} dimensions", i + 1),
            })
        };
        let count = |prefix: &str| {
            (0..)
                .take_while(|i| shapes.contains_key(&format!("{prefix}.{i}.norm1.weight")))
                .count()
        };
        let embed_dim = dim("aggregator.camera_token", 3)?;
        let depth = count("aggregator.frame_blocks");
        let head_dim = dim("aggregator.frame_blocks.0.attn.q_norm.weight", 0)?;
        let dino_dim = dim("aggregator.patch_embed.cls_token", 2)?;
        let n0 = dim("aggregator.patch_embed.pos_embed", 1)? - 1;
        let native_grid = (n0 as f64).sqrt().round() as usize;
        let dino_heads = match dino_dim {
            384 => 6,
            768 => 12,
            1024 => 16,
            1536 => 24,
            d => (d / 64).max(1),
        };
        let regs = shapes
            .get("aggregator.patch_embed.register_tokens")
            .map_or(0, |s| s[1]);
        if native_grid * native_grid != n0
            || head_dim == 0
            || embed_dim % head_dim != 0
            || depth == 0
        {
            return Err(Error::Config {
                model: "vggt",
                field: "checkpoint",
                value: format!(
                    "pos_embed tokens {n0}, q_norm width {head_dim}, width {embed_dim}, {depth} layers"
                ),
                expected: "a square positional grid, heads dividing the width, at least one layer"
                    .into(),
            });
        }
        let oc = |k: usize| dim(&format!("depth_head.projects.{k}.weight"), 0);
        let cfg = Self {
            embed_dim,
            depth,
            num_heads: embed_dim / head_dim,
            dino: dinov2::Config {
                embed_dim: dino_dim,
                depth: count("aggregator.patch_embed.blocks"),
                num_heads: dino_heads,
                num_register_tokens: regs,
                native_grid,
                interpolation: dinov2::Interpolation::Antialias,
                ls_init: 1.0,
            },
            dpt_features: dim("depth_head.scratch.layer1_rn.weight", 0)?,
            dpt_out_channels: [oc(0)?, oc(1)?, oc(2)?, oc(3)?],
            dpt_taps,
            // Inference never needs it; the teacher's trainer and evaluation switch it on.
            point_head: false,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks that the taps exist and widths agree.
    pub fn validate(&self) -> Result<()> {
        if let Some(&t) = self.dpt_taps.iter().find(|&&t| t >= self.depth) {
            return Err(Error::Config {
                model: "vggt",
                field: "dpt_taps",
                value: format!("{:?}", self.dpt_taps),
                expected: format!(
                    "layer indices below the model's {} layers (tap {t} is out of range)",
                    self.depth
                ),
            });
        }
        if self.dino.embed_dim != self.embed_dim {
            return Err(Error::Config {
                model: "vggt",
                field: "patch_embed",
                value: self.dino.embed_dim.to_string(),
                expected: format!("the aggregator width {}", self.embed_dim),
            });
        }
        Ok(())
    }
}

/// Aggregator + depth head.
pub struct Vggt {
    /// The aggregator.
    pub aggregator: Aggregator,
    /// The DPT depth head.
    pub depth_head: DptHead,
    /// The DPT point head, when [`Config::point_head`].
    pub point_head: Option<DptHead>,
    cfg: Config,
}

/// What a forward pass returns.
pub struct VggtOutput {
    /// The aggregator's outputs (layers kept, `[S, P, 2C]`) and the DINO patch tokens.
    pub tokens: AggregatorOutput,
    /// Depth `[S, H, W]`.
    pub depth: Tensor,
    /// Confidence `[S, H, W]`, ≥ 1.
    pub depth_conf: Tensor,
    /// Points `[S, H, W, 3]` in the first view's camera frame and their confidence `[S, H, W]`, when
    /// asked for ([`Vggt::forward_with_points`]).
    pub points: Option<(Tensor, Tensor)>,
}

impl Vggt {
    /// Builds the model; `vb` at the checkpoint root (keys `aggregator.*`, `depth_head.*`).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            aggregator: Aggregator::new(cfg, vb.pp("aggregator"))?,
            depth_head: DptHead::new(cfg, vb.pp("depth_head"))?,
            point_head: if cfg.point_head {
                Some(DptHead::new_point(cfg, vb.pp("point_head"))?)
            } else {
                None
            },
            cfg: cfg.clone(),
        })
    }

    /// Loads a checkpoint in the official key layout into the architecture `cfg`: `aggregator.*`,
    /// `depth_head.*` and, when `cfg.point_head`, `point_head.*`, each tensor present with its shape
    /// and none under them unused except `aggregator.patch_embed.mask_token` (DINOv2's masked
    /// pre-training token). Other keys (camera and track heads) are skipped; returns their number.
    pub fn load(path: &std::path::Path, cfg: &Config) -> Result<(Self, usize)> {
        let (st, _) = crate::checkpoint::shapes(path)?;
        let mut prefixes = vec!["aggregator.", "depth_head."];
        if cfg.point_head {
            prefixes.push("point_head.");
        }
        crate::checkpoint::load(
            path,
            st,
            &prefixes,
            &["aggregator.patch_embed.mask_token"],
            candle_core::DType::F32,
            |vb| Self::new(cfg, vb),
        )
    }

    /// The architecture.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// `images` `[S, 3, H, W]` in [0, 1]; keeps the aggregator layers in `keep` (the DPT taps are always
    /// computed and kept).
    pub fn forward(&self, images: &Tensor, keep: &[usize]) -> Result<VggtOutput> {
        self.run(images, keep, false)
    }

    /// [`Self::forward`] plus the point head's output (an error without a point head).
    pub fn forward_with_points(&self, images: &Tensor, keep: &[usize]) -> Result<VggtOutput> {
        self.run(images, keep, true)
    }

    /// The S3DF of one frame: the aggregator's outputs at `taps`, patch tokens only (camera and
    /// register tokens dropped), `(taps, S, P, 2C)` — the feature contract of TFPNet, the fuser and
    /// [`DptHead::forward_s3df`]. `taps` ascending (the services and the trainer pass the DPT taps).
    pub fn s3df(&self, images: &Tensor, taps: &[usize]) -> Result<Tensor> {
        let tokens = self.aggregator.forward(images, taps)?.layers;
        let patches = taps
            .iter()
            .map(|tap| {
                let t = tokens.get(tap).ok_or_else(|| Error::Config {
                    model: "vggt",
                    field: "taps",
                    value: tap.to_string(),
                    expected: format!("layers below {}", self.cfg.depth),
                })?;
                Ok(t.narrow(1, PATCH_START_IDX, t.dim(1)? - PATCH_START_IDX)?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&patches, 0)?)
    }

    /// The DPT taps as `usize` layer indices, ascending (the S3DF taps).
    pub fn s3df_taps(&self) -> Vec<usize> {
        let mut t = self.cfg.dpt_taps.to_vec();
        t.sort_unstable();
        t
    }

    fn run(&self, images: &Tensor, keep: &[usize], points: bool) -> Result<VggtOutput> {
        let mut layers: Vec<usize> = keep.iter().chain(&self.cfg.dpt_taps).copied().collect();
        layers.sort_unstable();
        layers.dedup();
        let tokens = self.aggregator.forward(images, &layers)?;
        let (_, _, h, w) = images.dims4()?;
        let (depth, depth_conf) = self.depth_head.forward(&tokens, h, w)?;
        let points = match (points, &self.point_head) {
            (false, _) => None,
            (true, Some(head)) => Some(head.forward_points(&tokens, h, w)?),
            (true, None) => {
                return Err(Error::Config {
                    model: "vggt",
                    field: "point_head",
                    value: "false".into(),
                    expected: "a model built with a point head for forward_with_points".into(),
                });
            }
        };
        Ok(VggtOutput {
            tokens,
            depth,
            depth_conf,
            points,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn tiny() -> Config {
        Config {
            embed_dim: 64,
            depth: 3,
            num_heads: 2,
            dino: dinov2::Config {
                embed_dim: 64,
                depth: 1,
                num_heads: 1,
                num_register_tokens: 4,
                native_grid: 4,
                interpolation: dinov2::Interpolation::Antialias,
                ls_init: 1.0,
            },
            dpt_features: 16,
            dpt_out_channels: [8, 16, 32, 32],
            dpt_taps: [0, 1, 2, 2],
            point_head: false,
        }
    }

    fn write_checkpoint(cfg: &Config, dir: &std::path::Path) -> std::path::PathBuf {
        let vm = VarMap::new();
        Vggt::new(cfg, r3dp_nn::seeded_vars(9, &vm, DType::F32, &Device::Cpu)).unwrap();
        std::fs::create_dir_all(dir).unwrap();
        let p = dir.join("vggt-tiny.safetensors");
        vm.save(&p).unwrap();
        p
    }

    fn tmp(tag: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("r3dp-vggt-{tag}-{}", std::process::id()))
    }

    #[test]
    fn official_key_names_load_with_the_architecture_inferred_from_shapes() {
        let dir = tmp("load");
        let path = write_checkpoint(&tiny(), &dir);
        let (st, shapes) = checkpoint::shapes(&path).unwrap();
        let cfg = Config::from_shapes(&shapes, tiny().dpt_taps).unwrap();
        assert_eq!(cfg, tiny());
        let (model, skipped) = checkpoint::load(
            &path,
            st,
            &["aggregator.", "depth_head."],
            &[],
            DType::F32,
            |vb| Vggt::new(&cfg, vb),
        )
        .unwrap();
        assert_eq!(skipped, 0);
        let images = Tensor::full(0.5f32, (2, 3, 28, 42), &Device::Cpu).unwrap();
        let out = model.forward(&images, &[0, 1, 2]).unwrap();
        assert_eq!(out.tokens.layers[&2].dims(), &[2, 5 + 6, 128]);
        assert_eq!(out.tokens.dino_patch_tokens.dims(), &[2, 6, 64]);
        assert_eq!(out.depth.dims(), &[2, 28, 42]);
        let min_conf = out
            .depth_conf
            .min_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(min_conf >= 1.0);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn missing_unexpected_and_misshaped_tensors_are_all_listed() {
        let dir = tmp("bad");
        let path = write_checkpoint(&tiny(), &dir);
        let mut t = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        t.remove("depth_head.scratch.output_conv1.bias");
        t.insert(
            "aggregator.bogus".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        );
        t.insert(
            "aggregator.frame_blocks.0.ls1.gamma".into(),
            Tensor::zeros(63, DType::F32, &Device::Cpu).unwrap(),
        );
        t.insert(
            "camera_head.trunk.0.norm1.weight".into(),
            Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap(),
        );
        let bad = dir.join("bad.safetensors");
        candle_core::safetensors::save(&t, &bad).unwrap();
        let (st, _) = checkpoint::shapes(&bad).unwrap();
        let e = match checkpoint::load(
            &bad,
            st,
            &["aggregator.", "depth_head."],
            &[],
            DType::F32,
            |vb| Vggt::new(&tiny(), vb),
        ) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("a broken checkpoint loaded"),
        };
        assert!(
            e.contains("missing depth_head.scratch.output_conv1.bias: expected [8]"),
            "{e}"
        );
        assert!(e.contains("unexpected aggregator.bogus: found [3]"), "{e}");
        assert!(
            e.contains("aggregator.frame_blocks.0.ls1.gamma: expected [64], found [63]"),
            "{e}"
        );
        assert!(!e.contains("camera_head"), "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// The weights of tests/data/REFERENCE.md §D, from a formula of the key name (not shipped).
    struct FormulaWeights;

    impl candle_nn::var_builder::SimpleBackend for FormulaWeights {
        fn get(
            &self,
            s: candle_core::Shape,
            name: &str,
            _: candle_nn::Init,
            dtype: DType,
            dev: &Device,
        ) -> candle_core::Result<Tensor> {
            let phase = (name.bytes().map(u64::from).sum::<u64>() % 1000) as f64 / 100.0;
            let big = [
                "aggregator.camera_token",
                "aggregator.register_token",
                "aggregator.patch_embed.cls_token",
                "aggregator.patch_embed.register_tokens",
                "aggregator.patch_embed.pos_embed",
            ];
            let (offset, amp) = if [
                "norm.weight",
                "norm1.weight",
                "norm2.weight",
                "q_norm.weight",
                "k_norm.weight",
            ]
            .iter()
            .any(|e| name.ends_with(e))
            {
                (1.0, 0.05)
            } else if name.ends_with(".gamma") {
                (0.1, 0.05)
            } else if big.contains(&name) {
                (0.0, 0.5)
            } else {
                (0.0, 0.05)
            };
            let v: Vec<f32> = (0..s.elem_count())
                .map(|i| (offset + amp * (phase + 0.7 * i as f64).sin()) as f32)
                .collect();
            Tensor::from_vec(v, s, dev)?.to_dtype(dtype)
        }
        fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
            candle_core::bail!("{name}: shape needed")
        }
        fn contains_tensor(&self, _: &str) -> bool {
            true
        }
    }

    fn reference_config() -> Config {
        Config {
            embed_dim: 384,
            depth: 2,
            num_heads: 6,
            dino: dinov2::Config {
                depth: 2,
                ..dinov2::Config::vit_small_reg4()
            },
            dpt_features: 32,
            dpt_out_channels: [16, 32, 64, 64],
            dpt_taps: [0, 0, 1, 1],
            point_head: false,
        }
    }

    #[test]
    fn matches_the_official_pytorch_vggt_on_non_square_inputs() {
        let path = format!(
            "{}/../../tests/data/vggt_tiny_reference.safetensors",
            env!("CARGO_MANIFEST_DIR")
        );
        let f = candle_core::safetensors::load(&path, &Device::Cpu)
            .unwrap_or_else(|e| panic!("{path}: {e}"));
        let vb = VarBuilder::from_backend(Box::new(FormulaWeights), DType::F32, Device::Cpu);
        let model = Vggt::new(&reference_config(), vb).unwrap();
        for (tag, h, w) in [
            ("s28x42", 28, 42),
            ("s126x224", 126, 224),
            ("s168x308", 168, 308),
        ] {
            let n = 2 * 3 * h * w;
            let img: Vec<f32> = (0..n)
                .map(|i| (0.5 + 0.45 * (0.013 * i as f64 + 0.3).sin()) as f32)
                .collect();
            let images = Tensor::from_vec(img, (2, 3, h, w), &Device::Cpu).unwrap();
            let out = model.forward(&images, &[0, 1]).unwrap();
            let stride = f
                .get(&format!("{tag}.stride"))
                .map_or(1, |t| t.to_vec1::<f32>().unwrap()[0] as usize);
            let sub = |t: &Tensor| -> Vec<f32> {
                t.flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .into_iter()
                    .step_by(stride)
                    .collect()
            };
            // The reference stores the larger sizes already subsampled (`flat[::stride]`).
            let refv = |k: &str| -> Vec<f32> {
                f[&format!("{tag}.{k}")]
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            let ln = |v: Vec<f32>, off: f32| -> Vec<f32> {
                v.into_iter().map(|x| (x - off).ln()).collect()
            };
            let checks: [(&str, Vec<f32>, Vec<f32>); 5] = [
                ("layer.0", sub(&out.tokens.layers[&0]), refv("layer.0")),
                ("layer.1", sub(&out.tokens.layers[&1]), refv("layer.1")),
                (
                    "dino_patch_tokens",
                    sub(&out.tokens.dino_patch_tokens),
                    refv("dino_patch_tokens"),
                ),
                // depth and confidence hardly vary with these weights: compare their logarithms.
                ("ln depth", ln(sub(&out.depth), 0.0), ln(refv("depth"), 0.0)),
                (
                    "ln(conf - 1)",
                    ln(sub(&out.depth_conf), 1.0),
                    ln(refv("depth_conf"), 1.0),
                ),
            ];
            for (name, ours, theirs) in checks {
                assert_eq!(ours.len(), theirs.len(), "{tag} {name}: element count");
                let max_ref = theirs.iter().fold(0f32, |m, v| m.max(v.abs()));
                let max_d = ours
                    .iter()
                    .zip(&theirs)
                    .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                eprintln!(
                    "{tag} {name}: max |Δ| / max |ref| = {:.2e}",
                    max_d / max_ref
                );
                assert!(
                    max_d / max_ref <= 1e-4,
                    "{tag} {name}: max |Δ| / max |ref| = {}",
                    max_d / max_ref
                );
            }
        }
    }

    /// The DPT head's stride-2 path starts from the patch grid, so odd grids (9×16 → 5×8 and 9×15
    /// → 5×8 alike) must train: candle's conv2d backward failed on them.
    #[test]
    fn backward_reaches_every_parameter_on_odd_patch_grids() {
        let cfg = tiny();
        let vm = VarMap::new();
        let net = Vggt::new(&cfg, r3dp_nn::seeded_vars(3, &vm, DType::F32, &Device::Cpu)).unwrap();
        for (gh, gw) in [(9, 16), (9, 15), (3, 5), (4, 4)] {
            let (h, w) = (gh * 14, gw * 14);
            let x = Tensor::from_vec(
                r3dp_nn::init::randn_f32(7, 2 * 3 * h * w),
                (2, 3, h, w),
                &Device::Cpu,
            )
            .unwrap()
            .affine(0.2, 0.5)
            .unwrap();
            let out = net.forward(&x, &[]).unwrap();
            assert_eq!(out.depth.dims(), &[2, h, w]);
            let g = out
                .depth
                .sqr()
                .and_then(|d| d.sum_all()?.backward())
                .unwrap_or_else(|e| panic!("grid {gh}×{gw}: {e}"));
            let missing = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .filter(|(_, v)| g.get(v).is_none())
                .map(|(k, _)| k.clone())
                .collect::<Vec<_>>();
            // Only what the depth output does not depend on may lack a gradient.
            assert!(
                missing.iter().all(|k| !k.starts_with("depth_head")),
                "grid {gh}×{gw}: no gradient for {missing:?}"
            );
        }
    }

    /// The point head (VGGT's `inv_log` points, `expp1` confidence) against central differences
    /// in f64, through the whole network to the images, at an odd and an even patch grid; and
    /// every point-head parameter gets a gradient.
    #[test]
    fn point_head_gradients_match_finite_differences() {
        let cfg = Config {
            point_head: true,
            ..tiny()
        };
        let vm = VarMap::new();
        let net = Vggt::new(&cfg, r3dp_nn::seeded_vars(5, &vm, DType::F64, &Device::Cpu)).unwrap();
        let msg = |e: crate::Error| candle_core::Error::Msg(e.to_string());
        for (gh, gw) in [(3, 5), (2, 2)] {
            let (h, w) = (gh * 14, gw * 14);
            let x = r3dp_nn::gradcheck::randn_var_f64(8, &[2, 3, h, w]);
            let f = |t: &[Tensor]| -> candle_core::Result<Tensor> {
                let out = net.forward_with_points(&t[0], &[]).map_err(msg)?;
                let (p, c) = out.points.expect("point head");
                Tensor::cat(&[p.flatten_all()?, c.flatten_all()?], 0)
            };
            let rep = r3dp_nn::gradcheck::check(f, std::slice::from_ref(&x), 10).unwrap();
            // Positions whose difference quotient straddles a ReLU kink of the DPT's residual
            // units are retried with smaller steps or left out (`rep.kinks`); a wrong backward
            // is off by O(1). (This was 2e-3 before the check handled kinks.)
            assert!(rep.max_rel_err < 1e-4, "grid {gh}×{gw}: {rep:?}");
            assert!(rep.kinks * 5 <= rep.checked, "grid {gh}×{gw}: {rep:?}");
            let out = net.forward_with_points(x.as_tensor(), &[]).unwrap();
            let g = out
                .points
                .unwrap()
                .0
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let missing: Vec<String> = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .filter(|(k, v)| k.starts_with("point_head") && g.get(v).is_none())
                .map(|(k, _)| k.clone())
                .collect();
            assert!(
                missing.is_empty(),
                "grid {gh}×{gw}: no gradient for {missing:?}"
            );
        }
        // Without a point head, asking for points is a clear error.
        let plain = Vggt::new(
            &tiny(),
            r3dp_nn::seeded_var_builder(1, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let x = Tensor::zeros((1, 3, 28, 28), DType::F32, &Device::Cpu).unwrap();
        let e = plain
            .forward_with_points(&x, &[])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("point_head"), "{e}");
    }

    #[test]
    fn taps_beyond_the_model_are_rejected() {
        let cfg = Config {
            dpt_taps: [0, 1, 2, 3],
            point_head: false,
            ..tiny()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("tap 3 is out of range"), "{e}");
    }
}
