//! The observation encoder and action head of each variant the paper compares (§5, ablations), built
//! from the same modules so that they differ only by configuration:
//!
//! | variant | 2-D | 3-D tokens | fusion | embedding |
//! |---|---|---|---|---|
//! | `dp-single` | ResNet, view 0 | — | — | pooled 2-D features |
//! | `dp-multi` | ResNet, all views | — | concatenation | pooled 2-D features, view-major |
//! | `dp-vggt` | ResNet | VGGT every frame | attention, no geometry | MVFF output (`geom = false`) |
//! | `dp-vggt-mvff` | ResNet | VGGT every frame | MVFF with PRoPE | MVFF output |
//! | `r3dp` | ResNet | TFPNet (VGGT on key frames) | MVFF with PRoPE | MVFF output |
//!
//! Where the 3-D tokens come from (VGGT on every frame, or TFPNet between key frames) is decided by the
//! pipeline, not here: the encoder takes them as an input. The policy is the same for all variants:
//! ConditionalUnet1D on `[embedding, proprio]`, sampled with DDIM from seeded noise, then mapped back
//! from [−1, 1] by the action normaliser.

use crate::conditional_unet1d::{self, ConditionalUnet1d};
use crate::ddim::{self, Ddim};
use crate::mvff::{self, Mvff};
use crate::normalizer::MinMaxNormalizer;
use crate::prope::{Cameras, Prope};
use crate::resnet::{Normalization, ResNet18Gn};
use crate::{Error, Result};
use candle_core::Tensor;
use candle_nn::VarBuilder;

/// The paper's policy defaults (R3DP training hyperparameters table): predict 8 steps from 1
/// observation and execute all 8.
pub const HORIZON: usize = 8;
/// Observations per prediction.
pub const N_OBS_STEPS: usize = 1;
/// Steps of each chunk that are executed.
pub const N_ACTION_STEPS: usize = 8;

/// The compared systems.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Diffusion Policy, head camera only.
    DpSingle,
    /// Diffusion Policy, all cameras concatenated.
    DpMulti,
    /// DP + VGGT features on every frame, geometry-agnostic attention fusion.
    DpVggt,
    /// DP + VGGT on every frame + MVFF.
    DpVggtMvff,
    /// R3DP: TFPNet between key frames + MVFF.
    R3dp,
}

impl Variant {
    /// Whether the encoder needs 3-D tokens.
    pub fn uses_3d(self) -> bool {
        matches!(self, Variant::DpVggt | Variant::DpVggtMvff | Variant::R3dp)
    }
    /// Whether the fusion uses camera geometry.
    pub fn uses_geometry(self) -> bool {
        matches!(self, Variant::DpVggtMvff | Variant::R3dp)
    }
}

/// Observation-encoder settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderConfig {
    /// Which system.
    pub variant: Variant,
    /// Views in a frame.
    pub views: usize,
    /// ResNet stem width (64 standard, 32 CPU preset).
    pub resnet_width: usize,
    /// Fused width and heads (ignored without 3-D tokens).
    pub fuse_dim: usize,
    /// Heads of the fuser.
    pub fuse_heads: usize,
    /// 3-D token width per tap (2C) and number of taps.
    pub feature_dim: usize,
    /// Taps in the 3-D feature.
    pub num_taps: usize,
}

/// 2-D (+ 3-D) features → the embedding that conditions the policy.
pub struct ObsEncoder {
    cfg: EncoderConfig,
    resnet: ResNet18Gn,
    fuser: Option<Mvff>,
}

impl ObsEncoder {
    /// Builds the encoder (keys `resnet.*`, `mvff.*`).
    pub fn new(cfg: &EncoderConfig, vb: VarBuilder) -> Result<Self> {
        let resnet = ResNet18Gn::new(Normalization::ImageNet, cfg.resnet_width, vb.pp("resnet"))?;
        let fuser = if cfg.variant.uses_3d() {
            let m = mvff::Config {
                dim: cfg.fuse_dim,
                num_heads: cfg.fuse_heads,
                feat2d_dim: resnet.feature_dim(),
                feature_dim: cfg.feature_dim,
                num_taps: cfg.num_taps,
                geom: cfg.variant.uses_geometry(),
            };
            Some(Mvff::new(&m, vb.pp("mvff"))?)
        } else {
            None
        };
        Ok(Self {
            cfg: cfg.clone(),
            resnet,
            fuser,
        })
    }

    /// Length of the embedding.
    pub fn embedding_dim(&self) -> usize {
        match (self.cfg.variant, &self.fuser) {
            (Variant::DpSingle, _) => self.resnet.feature_dim(),
            (_, Some(f)) => f.embedding_dim(self.cfg.views),
            _ => self.cfg.views * self.resnet.feature_dim(),
        }
    }

    /// PRoPE tables for the ResNet grid of an `h × w` image (needed by the geometric variants).
    pub fn prope_for(&self, h: usize, w: usize) -> Result<Option<Prope>> {
        if !self.cfg.variant.uses_geometry() {
            return Ok(None);
        }
        let (gh, gw) = ResNet18Gn::grid(h, w);
        Ok(Some(Prope::new(
            self.cfg.fuse_dim / self.cfg.fuse_heads,
            gw,
            gh,
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )?))
    }

    /// `images` `(V, 3, H, W)` in [0, 1]; `feat3d` `(taps, V, P, D)` for the 3-D variants; `geometry`
    /// for the geometric ones. Returns `(1, embedding_dim)`.
    pub fn encode(
        &self,
        images: &Tensor,
        feat3d: Option<&Tensor>,
        geometry: Option<(&Prope, &Cameras)>,
    ) -> Result<Tensor> {
        let v = images.dim(0)?;
        if v != self.cfg.views {
            return Err(Error::Shape {
                model: "obs_encoder",
                input: "images",
                actual: images.dims().to_vec(),
                expected: format!("{} views", self.cfg.views),
            });
        }
        match (&self.fuser, self.cfg.variant) {
            (_, Variant::DpSingle) => Ok(self.resnet.pooled(&images.narrow(0, 0, 1)?)?),
            (None, _) => Ok(self
                .resnet
                .pooled(images)?
                .reshape((1, v * self.resnet.feature_dim()))?),
            (Some(f), _) => {
                let Some(feat3d) = feat3d else {
                    return Err(Error::Config {
                        model: "obs_encoder",
                        field: "variant",
                        value: format!("{:?}", self.cfg.variant),
                        expected: "3-D tokens for this variant".into(),
                    });
                };
                f.forward(&self.resnet.tokens(images)?, feat3d, geometry)
            }
        }
    }
}

/// The action head: noise-predicting U-Net + DDIM + normaliser.
pub struct Policy {
    unet: ConditionalUnet1d,
    ddim: Ddim,
    normalizer: MinMaxNormalizer,
    horizon: usize,
}

impl Policy {
    /// `unet` keys under `vb` (diffusion_policy names, e.g. `model.` stripped by the caller).
    pub fn new(
        unet: &conditional_unet1d::Config,
        ddim: ddim::Config,
        normalizer: MinMaxNormalizer,
        horizon: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if normalizer.scale.len() != unet.input_dim {
            return Err(Error::Config {
                model: "policy",
                field: "normalizer",
                value: format!("{} dims", normalizer.scale.len()),
                expected: format!("{} (the action dim)", unet.input_dim),
            });
        }
        if horizon == 0 || !horizon.is_multiple_of(unet.horizon_multiple()) {
            return Err(Error::Config {
                model: "policy",
                field: "horizon",
                value: horizon.to_string(),
                expected: format!("a positive multiple of {}", unet.horizon_multiple()),
            });
        }
        Ok(Self {
            unet: ConditionalUnet1d::new(unet, vb)?,
            ddim: Ddim::new(ddim)?,
            normalizer,
            horizon,
        })
    }

    /// Samples an action chunk `(horizon, action_dim)` for `cond` `(1, global_cond_dim)` from the noise of
    /// `seed` — the same seed gives the same chunk.
    pub fn act(&self, cond: &Tensor, seed: u64) -> Result<Vec<f32>> {
        let a = self.unet.config().input_dim;
        let x = Tensor::from_vec(
            r3dp_nn::init::randn_f32(seed, self.horizon * a),
            (1, self.horizon, a),
            cond.device(),
        )?;
        let x = self
            .ddim
            .sample(x, |x, t| self.unet.forward(x, &[t], cond))?;
        let mut v = x.flatten_all()?.to_vec1::<f32>()?;
        self.normalizer.unnormalize(&mut v);
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn enc(variant: Variant) -> ObsEncoder {
        let cfg = EncoderConfig {
            variant,
            views: 2,
            resnet_width: 16,
            fuse_dim: 16,
            fuse_heads: 2,
            feature_dim: 8,
            num_taps: 2,
        };
        ObsEncoder::new(
            &cfg,
            r3dp_nn::seeded_var_builder(0, DType::F32, &Device::Cpu),
        )
        .unwrap()
    }

    #[test]
    fn every_variant_encodes_with_its_embedding_size() {
        let images = Tensor::full(0.5f32, (2, 3, 64, 64), &Device::Cpu).unwrap();
        let feat = Tensor::zeros((2, 2, 16, 8), DType::F32, &Device::Cpu).unwrap();
        let cam = crate::prope::Camera {
            k: [[50.0, 0.0, 32.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]],
            t_cw: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 1.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        };
        let cams = Cameras::new(&[vec![cam, cam]], 64, 64, DType::F32, &Device::Cpu).unwrap();
        for (v, dim) in [
            (Variant::DpSingle, 128),
            (Variant::DpMulti, 256),
            (Variant::DpVggt, 32),
            (Variant::DpVggtMvff, 32),
            (Variant::R3dp, 32),
        ] {
            let e = enc(v);
            assert_eq!(e.embedding_dim(), dim, "{v:?}");
            let prope = e.prope_for(64, 64).unwrap();
            let geo = prope.as_ref().map(|p| (p, &cams));
            let out = e.encode(&images, Some(&feat), geo).unwrap();
            assert_eq!(out.dims(), &[1, dim], "{v:?}");
        }
        assert!(enc(Variant::R3dp).encode(&images, None, None).is_err());
    }

    #[test]
    fn the_same_seed_gives_the_same_chunk() {
        let ucfg = conditional_unet1d::Config {
            input_dim: 2,
            global_cond_dim: 4,
            diffusion_step_embed_dim: 8,
            down_dims: vec![8, 16],
            kernel_size: 3,
            n_groups: 2,
            cond_predict_scale: true,
        };
        let norm = MinMaxNormalizer::from_limits(&[-1.0, 0.0], &[1.0, 2.0]).unwrap();
        let p = Policy::new(
            &ucfg,
            ddim::Config::default(),
            norm,
            8,
            r3dp_nn::seeded_var_builder(0, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let cond = Tensor::ones((1, 4), DType::F32, &Device::Cpu).unwrap();
        let (a, b, c) = (
            p.act(&cond, 5).unwrap(),
            p.act(&cond, 5).unwrap(),
            p.act(&cond, 6).unwrap(),
        );
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.len(), 16);
        // Actions stay inside the normaliser's limits (DDIM clips x̂0 to [−1, 1]).
        assert!(
            a.chunks(2)
                .all(|s| (-1.0..=1.0).contains(&s[0]) && (0.0..=2.0).contains(&s[1])),
            "{a:?}"
        );
    }
}
