//! MVFF, the multi-view feature fuser (paper §4.3 and its `Fusion` pseudocode): per-view
//! cross-attention from 2-D tokens (ResNet) to 3-D tokens (R3DF/S3DF), then attention across all views'
//! tokens with PRoPE from each camera's `K` and `T_cw` (`geom = true`), or plain dot-product attention
//! (`geom = false`, the paper's geometry-agnostic ablation, DP+VGGT). Output: the mean-pooled tokens of
//! each view, concatenated view-major — the embedding that, with proprio (and, when the encoder uses
//! them, the fused tokens' keypoints: [`Mvff::forward_tokens`]), conditions the policy.
//!
//! Token positions: the fused tokens live on the ResNet grid (stride 32, `h' × w'`, row-major), so
//! PRoPE's RoPE half uses those integer grid indices and the image size `K` refers to. The 3-D tokens
//! sit on the 14-pixel patch grid (`H/14 × W/14`); the per-view cross-attention is position-free (both
//! grids cover the same image, and VGGT's tokens already carry their own RoPE-derived geometry), so
//! the two grids never need to be aligned index by index. The projective half of PRoPE cancels within
//! a view and only acts across views.
//!
//! Keys: `proj2d`, `proj3d`, `norm_q`, `norm_kv`, `cross_attn.*`, `norm_mv`, `mv_attn.{qkv,proj}`,
//! `norm_mlp`, `mlp.*`, `out_norm`.

use crate::block::{CrossAttention, Mlp, linear};
use crate::prope::{Cameras, Prope};
use crate::{Error, Result};
use candle_core::{D, Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use r3dp_nn::ops::{LayerNorm, attention};

/// Architecture.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Fused token width.
    pub dim: usize,
    /// Heads (PRoPE needs `dim / num_heads` to be a multiple of 8).
    pub num_heads: usize,
    /// 2-D token width (512 for ResNet-18).
    pub feat2d_dim: usize,
    /// 3-D token width per tap (2C).
    pub feature_dim: usize,
    /// Taps in the 3-D feature.
    pub num_taps: usize,
    /// PRoPE across views (true, MVFF) or plain attention (false, the ablation).
    pub geom: bool,
}

/// The fuser.
pub struct Mvff {
    cfg: Config,
    proj2d: Linear,
    proj3d: Linear,
    norm_q: LayerNorm,
    norm_kv: LayerNorm,
    cross_attn: CrossAttention,
    norm_mv: LayerNorm,
    mv_qkv: Linear,
    mv_proj: Linear,
    norm_mlp: LayerNorm,
    mlp: Mlp,
    out_norm: LayerNorm,
}

impl Mvff {
    /// Builds the fuser.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.dim;
        if cfg.num_heads == 0
            || !d.is_multiple_of(cfg.num_heads)
            || (cfg.geom && !(d / cfg.num_heads).is_multiple_of(8))
        {
            return Err(Error::Config {
                model: "mvff",
                field: "num_heads",
                value: cfg.num_heads.to_string(),
                expected: format!(
                    "a divisor of dim {d} leaving a head width that is a multiple of 8 (PRoPE)"
                ),
            });
        }
        Ok(Self {
            proj2d: linear(cfg.feat2d_dim, d, true, vb.pp("proj2d"))?,
            proj3d: linear(cfg.num_taps * cfg.feature_dim, d, true, vb.pp("proj3d"))?,
            norm_q: LayerNorm::new(d, 1e-5, vb.pp("norm_q"))?,
            norm_kv: LayerNorm::new(d, 1e-5, vb.pp("norm_kv"))?,
            cross_attn: CrossAttention::new(d, d, cfg.num_heads, vb.pp("cross_attn"))?,
            norm_mv: LayerNorm::new(d, 1e-5, vb.pp("norm_mv"))?,
            mv_qkv: linear(d, 3 * d, true, vb.pp("mv_attn").pp("qkv"))?,
            mv_proj: linear(d, d, true, vb.pp("mv_attn").pp("proj"))?,
            norm_mlp: LayerNorm::new(d, 1e-5, vb.pp("norm_mlp"))?,
            mlp: Mlp::new(d, 4 * d, vb.pp("mlp"))?,
            out_norm: LayerNorm::new(d, 1e-5, vb.pp("out_norm"))?,
            cfg: cfg.clone(),
        })
    }

    /// Length of the output embedding for `views` views.
    pub fn embedding_dim(&self, views: usize) -> usize {
        views * self.cfg.dim
    }

    /// The architecture.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// `tokens2d` `(V, h'·w', feat2d_dim)` on a `grid2d = (h', w')` grid; `feat3d` `(taps, V, P, D)`;
    /// `geometry`: the PRoPE tables for the 2-D grid and the cameras (required when `geom`).
    /// Returns the embedding `(1, V·dim)`.
    pub fn forward(
        &self,
        tokens2d: &Tensor,
        feat3d: &Tensor,
        geometry: Option<(&Prope, &Cameras)>,
    ) -> Result<Tensor> {
        Ok(self.forward_tokens(tokens2d, feat3d, geometry)?.1)
    }

    /// As [`Mvff::forward`], also returning the fused tokens `(V, h'·w', dim)` before pooling (for
    /// poolings that need positions, such as spatial-softmax keypoints).
    pub fn forward_tokens(
        &self,
        tokens2d: &Tensor,
        feat3d: &Tensor,
        geometry: Option<(&Prope, &Cameras)>,
    ) -> Result<(Tensor, Tensor)> {
        let (v, n, _) = tokens2d.dims3()?;
        let (taps, v3, p, fd) = feat3d.dims4()?;
        if v3 != v || taps != self.cfg.num_taps || fd != self.cfg.feature_dim {
            return Err(Error::Shape {
                model: "mvff",
                input: "feat3d",
                actual: feat3d.dims().to_vec(),
                expected: format!("[{}, {v}, P, {}]", self.cfg.num_taps, self.cfg.feature_dim),
            });
        }
        let d = self.cfg.dim;
        let q = self.proj2d.forward(tokens2d)?;
        let kv = self
            .proj3d
            .forward(&feat3d.permute((1, 2, 0, 3))?.reshape((v, p, taps * fd))?)?;
        let x = (&q
            + self
                .cross_attn
                .forward(&self.norm_q.forward(&q)?, &self.norm_kv.forward(&kv)?)?)?;

        // Across views: one sequence of V·n tokens, camera-major.
        let h = self.cfg.num_heads;
        let y = self.norm_mv.forward(&x)?.reshape((1, v * n, d))?;
        let qkv = self
            .mv_qkv
            .forward(&y)?
            .reshape((1, v * n, 3, h, d / h))?
            .permute((2, 0, 3, 1, 4))?;
        let (qh, kh, vh) = (qkv.get(0)?, qkv.get(1)?, qkv.get(2)?);
        let a = if self.cfg.geom {
            let Some((prope, cams)) = geometry else {
                return Err(Error::Config {
                    model: "mvff",
                    field: "geom",
                    value: "true".into(),
                    expected: "camera geometry (K, T_cw) for every view".into(),
                });
            };
            prope.attention(&qh, &kh, &vh, cams)?
        } else {
            attention(&qh, &kh, &vh)?
        };
        let a = self
            .mv_proj
            .forward(&a.transpose(1, 2)?.reshape((1, v * n, d))?)?
            .reshape((v, n, d))?;
        let x = (x + a)?;
        let x = (&x + self.mlp.forward(&self.norm_mlp.forward(&x)?)?)?;
        let pooled = self.out_norm.forward(&x.mean(D::Minus2)?)?; // (V, d)
        Ok((x, pooled.reshape((1, v * d))?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prope::Camera;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    fn cfg(geom: bool) -> Config {
        Config {
            dim: 16,
            num_heads: 2,
            feat2d_dim: 12,
            feature_dim: 6,
            num_taps: 2,
            geom,
        }
    }

    fn rand64(seed: u64, shape: &[usize]) -> Tensor {
        r3dp_nn::gradcheck::randn_f64(seed, shape)
    }

    fn rig(dt: DType) -> Cameras {
        let cam = |a: f64, tx: f64| {
            let (s, c) = a.sin_cos();
            Camera {
                k: [[60.0, 0.0, 32.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]],
                t_cw: [
                    [c, 0.0, s, tx],
                    [0.0, 1.0, 0.0, 0.0],
                    [-s, 0.0, c, 1.0],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            }
        };
        Cameras::new(
            &[vec![cam(0.0, 0.0), cam(0.6, -0.3)]],
            64,
            64,
            dt,
            &Device::Cpu,
        )
        .unwrap()
    }

    #[test]
    fn geometry_changes_the_fusion_and_is_required_when_enabled() {
        let vb = r3dp_nn::seeded_var_builder(0, DType::F64, &Device::Cpu);
        let with = Mvff::new(&cfg(true), vb.clone()).unwrap();
        let without = Mvff::new(&cfg(false), vb).unwrap();
        let (t2, t3) = (rand64(1, &[2, 4, 12]), rand64(2, &[2, 2, 6, 6]));
        let prope = Prope::new(8, 2, 2, DType::F64, &Device::Cpu).unwrap();
        let cams = rig(DType::F64);
        let a = with.forward(&t2, &t3, Some((&prope, &cams))).unwrap();
        let b = without.forward(&t2, &t3, None).unwrap();
        assert_eq!(a.dims(), &[1, 32]);
        let diff = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(diff > 1e-6, "PRoPE had no effect");
        assert!(
            with.forward(&t2, &t3, None)
                .unwrap_err()
                .to_string()
                .contains("camera geometry")
        );
        let e = Mvff::new(
            &Config {
                num_heads: 4,
                ..cfg(true)
            },
            r3dp_nn::seeded_var_builder(0, DType::F64, &Device::Cpu),
        )
        .err()
        .expect("head width 4 rejected");
        assert!(e.to_string().contains("multiple of 8"), "{e}");
    }

    #[test]
    fn gradients_match_finite_differences_with_and_without_geometry() {
        for geom in [true, false] {
            let vm = VarMap::new();
            let net = Mvff::new(
                &cfg(geom),
                r3dp_nn::seeded_vars(3, &vm, DType::F64, &Device::Cpu),
            )
            .unwrap();
            let prope = Prope::new(8, 2, 2, DType::F64, &Device::Cpu).unwrap();
            let cams = rig(DType::F64);
            let mut vars = vec![
                Var::from_tensor(&rand64(4, &[2, 4, 12])).unwrap(),
                Var::from_tensor(&rand64(5, &[2, 2, 6, 6])).unwrap(),
            ];
            vars.extend(vm.all_vars());
            let r = r3dp_nn::gradcheck::check(
                |t| {
                    net.forward(&t[0], &t[1], Some((&prope, &cams)))
                        .map_err(candle_core::Error::wrap)
                },
                &vars,
                4,
            )
            .unwrap();
            assert!(r.max_rel_err < 1e-4, "geom {geom}: {r:?}");
        }
    }
}
