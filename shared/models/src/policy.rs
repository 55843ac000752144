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
//! With `keypoints = K > 0`, every view's pooled features are followed by `2K` spatial-softmax
//! keypoint coordinates of the same token grid (the ResNet map, or MVFF's fused tokens): robomimic's
//! `SpatialSoftmax`, the pooling of Diffusion Policy's hybrid image encoder, here concatenated to the
//! mean pooling; `K = 0` is the plain mean pooling of its image workspace. All variants take the same `K`, so they still differ only by their features.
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
use crate::spatial_softmax::SpatialSoftmax;
use crate::{Error, Result};
use candle_core::Tensor;

/// The DDIM noise seed of one observation: the `inference`-th of the episode of seed `episode_seed`.
/// The one definition `r3dp eval policy` (in process) and the policy service (from the frame's
/// `episode_seed` and `episode_frame`) both call, so a lockstep run draws the noise the in-process
/// run draws and the two give the same episodes. Frame ids would not do: they depend on where the
/// camera started and on its restarts.
pub fn noise_seed(episode_seed: u64, inference: u64) -> u64 {
    episode_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ inference
}
use candle_nn::VarBuilder;

/// The paper's policy defaults (R3DP training hyperparameters table): predict 8 steps from 1
/// observation and execute all 8.
pub const HORIZON: usize = 8;
/// Observations per prediction.
pub const N_OBS_STEPS: usize = 1;
/// Steps of each chunk that are executed.
pub const N_ACTION_STEPS: usize = 8;

/// The compared systems, named as the paper's ablation table names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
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
    /// Every variant, in the ablation table's row order.
    pub const ALL: [Variant; 5] = [
        Variant::DpSingle,
        Variant::DpMulti,
        Variant::DpVggt,
        Variant::DpVggtMvff,
        Variant::R3dp,
    ];

    /// The command-line and config name (`dp-single`, …, `r3dp`).
    pub fn name(self) -> &'static str {
        match self {
            Variant::DpSingle => "dp-single",
            Variant::DpMulti => "dp-multi",
            Variant::DpVggt => "dp-vggt",
            Variant::DpVggtMvff => "dp-vggt-mvff",
            Variant::R3dp => "r3dp",
        }
    }

    /// The row name in the paper's ablation table.
    pub fn paper_name(self) -> &'static str {
        match self {
            Variant::DpSingle => "DP-single",
            Variant::DpMulti => "DP-multi",
            Variant::DpVggt => "DP+VGGT",
            Variant::DpVggtMvff => "DP+VGGT+MVFF",
            Variant::R3dp => "R3DP",
        }
    }

    /// Parses [`Variant::name`]; the error lists the names.
    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|v| v.name() == name)
            .ok_or_else(|| Error::Config {
                model: "policy",
                field: "variant",
                value: name.to_owned(),
                expected: Self::ALL.map(Variant::name).join(", "),
            })
    }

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
    /// Spatial-softmax keypoints per view beside the mean pooling (0: mean pooling only).
    pub keypoints: usize,
}

/// 2-D (+ 3-D) features → the embedding that conditions the policy.
pub struct ObsEncoder {
    cfg: EncoderConfig,
    resnet: ResNet18Gn,
    fuser: Option<Mvff>,
    keypoints: Option<SpatialSoftmax>,
}

impl ObsEncoder {
    /// Builds the encoder (keys `resnet.*`, `mvff.*`, `keypoints.*`).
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
        let keypoints = if cfg.keypoints > 0 {
            let channels = if fuser.is_some() {
                cfg.fuse_dim
            } else {
                resnet.feature_dim()
            };
            Some(SpatialSoftmax::new(
                channels,
                cfg.keypoints,
                vb.pp("keypoints"),
            )?)
        } else {
            None
        };
        Ok(Self {
            cfg: cfg.clone(),
            resnet,
            fuser,
            keypoints,
        })
    }

    /// Per-view keypoint width (0 without keypoints).
    fn keypoint_dim(&self) -> usize {
        self.keypoints.as_ref().map_or(0, |k| k.output_dim())
    }

    /// The pooled ResNet features of `images` `(n, 3, H, W)`, then their keypoints: `(n, C + 2K)`.
    fn pooled_2d(&self, images: &Tensor) -> Result<Tensor> {
        let map = self.resnet.feature_map(images)?;
        let (_, _, h, w) = map.dims4()?;
        let mean = r3dp_nn::conv::global_avg_pool2d(&map)?;
        match &self.keypoints {
            None => Ok(mean),
            Some(k) => {
                let tokens = map.flatten_from(2)?.transpose(1, 2)?.contiguous()?;
                let xy = k.forward(&tokens, (h, w))?;
                Ok(Tensor::cat(&[&mean, &xy], 1)?)
            }
        }
    }

    /// Length of the embedding.
    pub fn embedding_dim(&self) -> usize {
        match (self.cfg.variant, &self.fuser) {
            (Variant::DpSingle, _) => self.resnet.feature_dim() + self.keypoint_dim(),
            (_, Some(f)) => f.embedding_dim(self.cfg.views) + self.cfg.views * self.keypoint_dim(),
            _ => self.cfg.views * (self.resnet.feature_dim() + self.keypoint_dim()),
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
        let feats: Vec<&Tensor> = feat3d.into_iter().collect();
        let cams: Vec<&Cameras> = geometry.map(|(_, c)| c).into_iter().collect();
        self.encode_batch(
            images,
            feat3d.map(|_| &feats[..]),
            geometry.map(|(p, _)| (p, &cams[..])),
        )
    }

    /// A batch of `B` observations: `images` `(B·V, 3, H, W)` (observation-major), per observation
    /// its `feat3d` and (for the geometric variants) cameras, sharing one PRoPE table. The 2-D
    /// encoder runs once over the whole batch. Returns `(B, embedding_dim)`; row `b` equals
    /// [`ObsEncoder::encode`] of observation `b` alone.
    pub fn encode_batch(
        &self,
        images: &Tensor,
        feat3d: Option<&[&Tensor]>,
        geometry: Option<(&Prope, &[&Cameras])>,
    ) -> Result<Tensor> {
        let n = images.dim(0)?;
        let v = self.cfg.views;
        if n == 0 || !n.is_multiple_of(v) {
            return Err(Error::Shape {
                model: "obs_encoder",
                input: "images",
                actual: images.dims().to_vec(),
                expected: format!("a positive multiple of {v} views"),
            });
        }
        let b = n / v;
        match (&self.fuser, self.cfg.variant) {
            (_, Variant::DpSingle) => {
                let (_, c, h, w) = images.dims4()?;
                let first = images.reshape((b, v, c, h, w))?.narrow(1, 0, 1)?;
                self.pooled_2d(&first.reshape((b, c, h, w))?)
            }
            (None, _) => Ok(self
                .pooled_2d(images)?
                .reshape((b, v * (self.resnet.feature_dim() + self.keypoint_dim())))?),
            (Some(f), _) => {
                let Some(feat3d) = feat3d.filter(|f| f.len() == b) else {
                    return Err(Error::Config {
                        model: "obs_encoder",
                        field: "variant",
                        value: format!("{:?}", self.cfg.variant),
                        expected: format!("3-D tokens for each of the {b} observations"),
                    });
                };
                let (_, _, h, w) = images.dims4()?;
                let grid = ResNet18Gn::grid(h, w);
                let tokens = self.resnet.tokens(images)?;
                let rows = (0..b)
                    .map(|i| {
                        let geo = match geometry {
                            Some((p, cams)) if cams.len() == b => Some((p, cams[i])),
                            Some(_) => {
                                return Err(Error::Config {
                                    model: "obs_encoder",
                                    field: "geometry",
                                    value: "cameras".into(),
                                    expected: format!("one camera set per observation ({b})"),
                                });
                            }
                            None => None,
                        };
                        let (fused, pooled) =
                            f.forward_tokens(&tokens.narrow(0, i * v, v)?, feat3d[i], geo)?;
                        match &self.keypoints {
                            None => Ok(pooled),
                            Some(k) => {
                                let xy = k.forward(&fused, grid)?;
                                let per_view = Tensor::cat(&[&pooled.reshape((v, ()))?, &xy], 1)?;
                                Ok(per_view.reshape((1, ()))?)
                            }
                        }
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(Tensor::cat(&rows, 0)?)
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

    /// The normaliser that maps actions to and from the unit box.
    pub fn normalizer(&self) -> &MinMaxNormalizer {
        &self.normalizer
    }

    /// The scheduler.
    pub fn ddim(&self) -> &Ddim {
        &self.ddim
    }

    /// Diffusion Policy's training loss (`compute_loss`): the normalised action chunks `x0`
    /// `(B, horizon, A)` noised to `timesteps` with `noise`, and the mean squared error of the
    /// U-Net's noise prediction given `cond` `(B, global_cond_dim)` (epsilon prediction).
    pub fn loss(
        &self,
        x0: &Tensor,
        cond: &Tensor,
        noise: &Tensor,
        timesteps: &[usize],
    ) -> Result<Tensor> {
        let noisy = self.ddim.add_noise(x0, noise, timesteps)?;
        let pred = self.unet.forward(&noisy, timesteps, cond)?;
        Ok((pred - noise)?.sqr()?.mean_all()?)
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

    fn enc(variant: Variant, keypoints: usize) -> ObsEncoder {
        let cfg = EncoderConfig {
            variant,
            views: 2,
            resnet_width: 16,
            fuse_dim: 16,
            fuse_heads: 2,
            feature_dim: 8,
            num_taps: 2,
            keypoints,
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
        // With 3 keypoints, each view gains 6 coordinates.
        for (v, kp, dim) in [
            (Variant::DpSingle, 0, 128),
            (Variant::DpMulti, 0, 256),
            (Variant::DpVggt, 0, 32),
            (Variant::DpVggtMvff, 0, 32),
            (Variant::R3dp, 0, 32),
            (Variant::DpSingle, 3, 134),
            (Variant::DpMulti, 3, 268),
            (Variant::DpVggt, 3, 44),
            (Variant::DpVggtMvff, 3, 44),
            (Variant::R3dp, 3, 44),
        ] {
            let e = enc(v, kp);
            assert_eq!(e.embedding_dim(), dim, "{v:?}");
            let prope = e.prope_for(64, 64).unwrap();
            let geo = prope.as_ref().map(|p| (p, &cams));
            let out = e.encode(&images, Some(&feat), geo).unwrap();
            assert_eq!(out.dims(), &[1, dim], "{v:?}");
        }
        assert!(enc(Variant::R3dp, 0).encode(&images, None, None).is_err());
    }

    #[test]
    fn a_batch_encodes_row_by_row_as_single_observations() {
        let cam = |tx: f64| crate::prope::Camera {
            k: [[50.0, 0.0, 32.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]],
            t_cw: [
                [1.0, 0.0, 0.0, tx],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 1.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        };
        let dev = &Device::Cpu;
        let images = Tensor::from_vec(
            r3dp_nn::init::randn_f32(1, 4 * 3 * 64 * 64),
            (4, 3, 64, 64),
            dev,
        )
        .unwrap()
        .affine(0.1, 0.5)
        .unwrap();
        let feats: Vec<Tensor> = (0..2)
            .map(|i| {
                Tensor::from_vec(
                    r3dp_nn::init::randn_f32(10 + i, 2 * 2 * 16 * 8),
                    (2, 2, 16, 8),
                    dev,
                )
                .unwrap()
            })
            .collect();
        let cams: Vec<Cameras> = [0.0, 0.3]
            .iter()
            .map(|&t| Cameras::new(&[vec![cam(0.0), cam(t)]], 64, 64, DType::F32, dev).unwrap())
            .collect();
        for (v, kp) in Variant::ALL.iter().flat_map(|&v| [(v, 0), (v, 4)]) {
            let e = enc(v, kp);
            let prope = e.prope_for(64, 64).unwrap();
            let f: Vec<&Tensor> = feats.iter().collect();
            let c: Vec<&Cameras> = cams.iter().collect();
            let batch = e
                .encode_batch(&images, Some(&f), prope.as_ref().map(|p| (p, &c[..])))
                .unwrap();
            for b in 0..2 {
                let one = e
                    .encode(
                        &images.narrow(0, 2 * b, 2).unwrap(),
                        Some(&feats[b]),
                        prope.as_ref().map(|p| (p, &cams[b])),
                    )
                    .unwrap();
                let diff = (batch.narrow(0, b, 1).unwrap() - one)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(diff < 1e-5, "{v:?} ({kp} keypoints) row {b}: {diff}");
            }
        }
    }

    #[test]
    fn variants_parse_their_names_and_the_error_lists_them() {
        for v in Variant::ALL {
            assert_eq!(Variant::parse(v.name()).unwrap(), v);
        }
        let e = Variant::parse("dp-3d").unwrap_err().to_string();
        assert!(
            e.contains("dp-3d") && e.contains("dp-single, dp-multi, dp-vggt, dp-vggt-mvff, r3dp"),
            "{e}"
        );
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
