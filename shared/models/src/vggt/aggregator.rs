//! VGGT's aggregator (`vggt/models/aggregator.py`): per frame the tokens `[camera, 4 registers,
//! patches]` (camera/register index 0 for the first frame, 1 for the others), then `depth` pairs of a
//! frame-attention block (each frame alone) and a global-attention block (all frames' tokens together),
//! both with q/k LayerNorm and 2-D RoPE (base 100) on patch positions shifted by +1, special tokens
//! at (0, 0), the same positions in every frame. Layer `i` outputs `[frame_i ‖ global_i]`,
//! `[S, P, 2C]`.

use super::Config;
use crate::block::{Block, Rope2d};
use crate::dinov2::{self, DinoV2, PATCH};
use crate::{Error, Result};
use candle_core::{D, Tensor};
use candle_nn::{Init, VarBuilder};
use std::collections::BTreeMap;

/// Tokens before the patches in every frame: 1 camera + 4 registers.
pub const PATCH_START_IDX: usize = 5;
const NUM_REGISTERS: usize = 4;

/// Kept layer outputs and the backbone's patch tokens of one forward pass.
pub struct AggregatorOutput {
    /// Layer index → `[S, P, 2C]` (P = 5 + patches).
    pub layers: BTreeMap<usize, Tensor>,
    /// DINOv2's normalised patch tokens `[S, N, C]`.
    pub dino_patch_tokens: Tensor,
    /// Patch grid `(H/14, W/14)`.
    pub grid: (usize, usize),
}

/// The alternating-attention aggregator.
pub struct Aggregator {
    patch_embed: DinoV2,
    camera_token: Tensor,
    register_token: Tensor,
    frame_blocks: Vec<Block>,
    global_blocks: Vec<Block>,
    num_heads: usize,
    embed_dim: usize,
}

impl Aggregator {
    /// Builds the aggregator; `vb` at `aggregator`.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dim;
        let tiny = Init::Randn {
            mean: 0.0,
            stdev: 1e-6,
        };
        let blocks = |kind: &str| -> candle_core::Result<Vec<Block>> {
            (0..cfg.depth)
                .map(|i| Block::new(c, cfg.num_heads, 4.0, true, 1e-5, 0.01, vb.pp(kind).pp(i)))
                .collect()
        };
        Ok(Self {
            patch_embed: DinoV2::new(&cfg.dino, vb.pp("patch_embed"))?,
            camera_token: vb.get_with_hints((1, 2, 1, c), "camera_token", tiny)?,
            register_token: vb.get_with_hints((1, 2, NUM_REGISTERS, c), "register_token", tiny)?,
            frame_blocks: blocks("frame_blocks")?,
            global_blocks: blocks("global_blocks")?,
            num_heads: cfg.num_heads,
            embed_dim: c,
        })
    }

    /// `images` `[S, 3, H, W]` in [0, 1]; keeps the outputs of the layers in `keep` (sorted, unique).
    pub fn forward(&self, images: &Tensor, keep: &[usize]) -> Result<AggregatorOutput> {
        let (s, ch, h, w) = images.dims4()?;
        if ch != 3 || s == 0 || h % PATCH != 0 || w % PATCH != 0 || h == 0 || w == 0 {
            return Err(Error::Shape {
                model: "vggt",
                input: "images",
                actual: images.dims().to_vec(),
                expected: "[S, 3, H, W] with S >= 1 and H, W positive multiples of 14".into(),
            });
        }
        let c = self.embed_dim;
        let (gh, gw) = (h / PATCH, w / PATCH);
        let dino = self
            .patch_embed
            .forward(&dinov2::imagenet_normalize(images)?)?; // [S, N, C]
        // Frame 0 takes index 0 of the special tokens, every other frame index 1.
        let special = |t: &Tensor, n: usize| -> Result<Tensor> {
            let first = t.narrow(1, 0, 1)?.squeeze(1)?; // [1, n, C]
            if s == 1 {
                return Ok(first);
            }
            let rest = t.narrow(1, 1, 1)?.squeeze(1)?.broadcast_as((s - 1, n, c))?;
            Ok(Tensor::cat(&[&first, &rest.contiguous()?], 0)?)
        };
        let mut x = Tensor::cat(
            &[
                &special(&self.camera_token, 1)?,
                &special(&self.register_token, NUM_REGISTERS)?,
                &dino,
            ],
            1,
        )?;
        let p = x.dim(1)?;
        let positions = Rope2d::vggt_positions(PATCH_START_IDX, gh, gw);
        let rope = Rope2d::new(&positions, c / self.num_heads, 100.0, x.dtype(), x.device())?;
        let mut layers = BTreeMap::new();
        let last = keep.iter().max().copied();
        for (i, (fb, gb)) in self
            .frame_blocks
            .iter()
            .zip(&self.global_blocks)
            .enumerate()
        {
            if last.is_none_or(|l| i > l) {
                break; // nothing later is needed
            }
            let frame = fb.forward(&x, Some(&rope))?;
            let global = gb
                .forward(&frame.reshape((1, s * p, c))?, Some(&rope))?
                .reshape((s, p, c))?;
            if keep.contains(&i) {
                layers.insert(i, Tensor::cat(&[&frame, &global], D::Minus1)?);
            }
            x = global;
        }
        Ok(AggregatorOutput {
            layers,
            dino_patch_tokens: dino,
            grid: (gh, gw),
        })
    }
}
