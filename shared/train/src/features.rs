//! The 3-D tokens a policy is trained and evaluated on, from the frozen networks (R §4.1, §D.3):
//!
//! - `dp-vggt`, `dp-vggt-mvff`: the teacher's S3DF of every observation;
//! - `r3dp`: the asynchronous fast–slow schedule. Observations come every `stride` control steps
//!   (one executed action chunk); every `tau`-th is a key frame. A key frame's feature is
//!   `G(S3DF(I), I)` — TFPNet applied to the teacher's feature of the same images, exactly
//!   TFPNet's first training step and what the fast encoder serves on a rebase without delay —
//!   and every other observation's is `G(F_prev, I)` (the paper's Eq. fastsystem).
//!
//! Training uses the same chains, cached per episode: frame `t` sits on the chain of its residue
//! `r = t mod stride` (frames `r, r + stride, …`), whose key frames are `r` itself (an episode
//! start) and every `stride·tau`-th frame from the offset `o_r = r·(stride + 1) mod stride·tau`.
//! So each frame has exactly one feature, the chain positions 0 … τ−1 all occur, and the
//! whole cache costs one TFPNet pass per frame and one teacher pass per key frame. A training
//! window of the paper (8 observations, one key frame) is one run of a chain between two key
//! frames; with the networks frozen its loss is the sum of its observations' losses, so the trainer
//! draws observations independently (README § Training, policies).

use crate::tfpnet::{self, Teacher};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use r3dp_models::afsc::{self, Afsc, Obs};
use r3dp_models::policy::{N_ACTION_STEPS, Variant};
use r3dp_models::tfpnet::Tfpnet;
use std::path::{Path, PathBuf};

/// `[features]` of a policy job: the frozen networks.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureConfig {
    /// The teacher VGGT (the slow system).
    pub teacher: PathBuf,
    /// TFPNet (the fast system; `r3dp` only).
    pub tfpnet: PathBuf,
    /// Root of the feature cache (the teacher's features are shared with the TFPNet trainer's).
    pub cache: PathBuf,
    /// Policy inferences per key frame (the paper trains at 8).
    pub tau: u64,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            teacher: "checkpoints/teacher-vggt.safetensors".into(),
            tfpnet: "checkpoints/tfpnet.safetensors".into(),
            cache: "runs/cache/s3df".into(),
            tau: 8,
        }
    }
}

/// The frozen networks of a 3-D variant.
pub enum FeatureSource {
    /// The teacher on every observation.
    Teacher(Teacher),
    /// The teacher on key frames, TFPNet chained between them.
    Chained {
        teacher: Teacher,
        /// Boxed: the network is large beside the teacher-only variant.
        tfpnet: Box<Tfpnet>,
        /// CRC-32 of TFPNet's weights and description.
        tfpnet_key: String,
        tau: u64,
    },
}

/// The AFSC schedule of the training chain of residue `r` (frames `r, r + stride, …`, indexed by
/// position on the chain): its key frames are `r` itself and every `stride·tau`-th frame from
/// `o_r = r·(stride + 1) mod stride·tau` (see the module doc).
pub fn chain_schedule(r: usize, stride: usize, tau: u64) -> afsc::Schedule {
    let period = stride * tau as usize;
    let o = (r * (stride + 1)) % period;
    // `o − r` is a multiple of `stride`: `o = 9r − 8τm` at stride 8.
    let phase = ((o as i64 - r as i64) / stride as i64).rem_euclid(tau as i64) as u64;
    afsc::Schedule { tau, phase }
}

/// Whether frame `t` is a key frame of its training chain (observations every `stride` frames,
/// a key frame every `tau` observations; see the module doc).
pub fn is_key_frame(t: usize, stride: usize, tau: u64) -> bool {
    chain_schedule(t % stride, stride, tau).is_key((t / stride) as u64)
}

/// Full-resolution planar RGB8 `[V, 3, H, W]` → `(V, 3, H, W)` in [0, 1].
pub fn full_images(rgb: &[u8], v: usize, h: usize, w: usize) -> Result<Tensor> {
    let x: Vec<f32> = rgb[..v * 3 * h * w]
        .iter()
        .map(|&b| f32::from(b) / 255.0)
        .collect();
    Ok(Tensor::from_vec(x, (v, 3, h, w), &Device::Cpu)?)
}

fn crc_of(files: &[PathBuf]) -> Result<String> {
    let mut h = crc32fast::Hasher::new();
    for p in files {
        h.update(&std::fs::read(p).map_err(crate::io_err(p))?);
    }
    Ok(format!("{:08x}", h.finalize()))
}

impl FeatureSource {
    /// The networks `variant` needs (none for the 2-D variants).
    pub fn for_variant(variant: Variant, cfg: &FeatureConfig) -> Result<Option<Self>> {
        if !variant.uses_3d() {
            return Ok(None);
        }
        let teacher = Teacher::load(&cfg.teacher)?;
        if variant != Variant::R3dp {
            return Ok(Some(Self::Teacher(teacher)));
        }
        let (tfpnet, info) = tfpnet::load_weights(&cfg.tfpnet)?;
        if info.teacher_key != teacher.key {
            return Err(Error::Config {
                path: cfg.tfpnet.clone(),
                why: format!(
                    "was distilled from the teacher with key {}, but features.teacher ({}) has \
                     key {}: use the TFPNet of this teacher",
                    info.teacher_key,
                    cfg.teacher.display(),
                    teacher.key
                ),
            });
        }
        let tfpnet_key = crc_of(&[cfg.tfpnet.clone(), cfg.tfpnet.with_extension("json")])?;
        Ok(Some(Self::Chained {
            teacher,
            tfpnet: Box::new(tfpnet),
            tfpnet_key,
            tau: cfg.tau,
        }))
    }

    fn teacher(&self) -> &Teacher {
        match self {
            Self::Teacher(t) | Self::Chained { teacher: t, .. } => t,
        }
    }

    /// What the cached features depend on (the cache folder's name; part of the data hash).
    pub fn key(&self) -> String {
        match self {
            Self::Teacher(t) => t.key.clone(),
            Self::Chained {
                teacher,
                tfpnet_key,
                tau,
                ..
            } => format!("r3dp-{}-{tfpnet_key}-tau{tau}", teacher.key),
        }
    }

    /// Token width and number of taps.
    pub fn feature_shape(&self) -> (usize, usize) {
        let (d, taps) = self.teacher().feature_shape();
        (d, taps.len())
    }

    /// Every frame's feature `(taps, V, P, D)` (f16) of the episode at `file` whose full-resolution
    /// frames are `frames`, from the cache under `root` or computed and cached; and whether it was
    /// computed.
    pub fn episode(
        &self,
        file: &Path,
        frames: &[&[u8]],
        (v, h, w): (usize, usize, usize),
        root: &Path,
    ) -> Result<(Vec<Tensor>, bool)> {
        let path = tfpnet::cache_path(root, &self.key(), file)?;
        let (d, taps) = self.feature_shape();
        let want = [frames.len(), taps, v, (h / 14) * (w / 14), d];
        // The TFPNet trainer's teacher cache holds `s3df`; the chained one `r3df`.
        let name = match self {
            Self::Teacher(_) => "s3df",
            Self::Chained { .. } => "r3df",
        };
        if let Some(t) = candle_core::safetensors::load(&path, &Device::Cpu)
            .ok()
            .and_then(|mut m| m.remove(name))
            .filter(|t| t.dims() == want && t.dtype() == DType::F16)
        {
            return Ok((
                (0..frames.len())
                    .map(|i| t.get(i))
                    .collect::<candle_core::Result<_>>()?,
                false,
            ));
        }
        let mut out: Vec<Option<Tensor>> = vec![None; frames.len()];
        match self {
            Self::Teacher(t) => {
                for (i, f) in frames.iter().enumerate() {
                    out[i] = Some(t.s3df(&full_images(f, v, h, w)?)?);
                }
            }
            Self::Chained {
                teacher,
                tfpnet,
                tau,
                ..
            } => {
                // Each residue's chain is one AFSC episode whose S3DFs are always on time.
                let g = afsc::Fast::Tfpnet(tfpnet);
                for r in 0..N_ACTION_STEPS.min(frames.len()) {
                    let cfg = afsc::Config {
                        schedule: chain_schedule(r, N_ACTION_STEPS, *tau),
                        max_age: 0,
                        rebase: afsc::Rebase::Replay,
                    };
                    let mut chain = Afsc::new(cfg, unused_zero()?);
                    for (n, t) in (r..frames.len()).step_by(N_ACTION_STEPS).enumerate() {
                        let img = full_images(frames[t], v, h, w)?;
                        let o = Obs {
                            id: n as u64,
                            episode_start: 0,
                        };
                        if chain.wants(&o) {
                            chain.s3df(o.id, teacher.s3df(&img)?);
                        }
                        out[t] = Some(chain.observe(o, img, &g)?.feature);
                    }
                }
            }
        }
        let out: Vec<Tensor> = out
            .into_iter()
            .map(|t| {
                Ok(t.expect("every frame is on one chain")
                    .to_dtype(DType::F16)?)
            })
            .collect::<Result<_>>()?;
        let mut m = std::collections::HashMap::new();
        m.insert(name.to_owned(), Tensor::stack(&out, 0)?);
        crate::save_tensors_atomic(&m, &path)?;
        Ok((out, true))
    }

    /// The online schedule for one closed-loop episode; `tau` overrides the trained τ (the paper
    /// evaluates one policy at several τ without retraining).
    pub fn online(&self, tau: Option<u64>) -> Result<Online<'_>> {
        let (teacher, fast, trained) = match self {
            Self::Chained {
                teacher,
                tfpnet,
                tau,
                ..
            } => (teacher, afsc::Fast::Tfpnet(tfpnet), *tau),
            Self::Teacher(t) => (t, afsc::Fast::Identity, 1),
        };
        let tau = tau.unwrap_or(trained).max(1);
        Ok(Online {
            teacher,
            fast,
            // In process every S3DF is on time: nothing is ever late or kept.
            chain: Afsc::new(afsc::Config::deploy(tau, 0), unused_zero()?),
            inferences: 0,
        })
    }
}

/// The first base of a chain whose first observation always has its S3DF (never used: a feature
/// of the wrong shape, so a use would be an error, not a silent zero feature).
fn unused_zero() -> Result<Tensor> {
    Ok(Tensor::zeros(1, DType::F32, &Device::Cpu)?)
}

/// The feature of each observation as a deployment computes it, in order: the [`Afsc`] core with
/// every S3DF on time (lockstep's and inline's schedule).
pub struct Online<'a> {
    teacher: &'a Teacher,
    fast: afsc::Fast<'a>,
    chain: Afsc<Tensor, Tensor>,
    inferences: u64,
}

impl Online<'_> {
    /// The feature `(taps, V, P, D)` of the next observation's full-resolution images, as served
    /// (rounded as the trainer's cache stores it, the chain kept in f32 as there).
    pub fn next(&mut self, images: &Tensor) -> Result<Tensor> {
        let o = Obs {
            id: self.inferences,
            episode_start: 0,
        };
        self.inferences += 1;
        if self.chain.wants(&o) {
            self.chain.s3df(o.id, self.teacher.s3df(images)?);
        }
        Ok(self.chain.observe(o, images.clone(), &self.fast)?.feature)
    }

    /// How many observations were key frames so far (teacher passes).
    pub fn key_frames(&self) -> u64 {
        self.chain.counts().rebases
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each frame's position on its chain: observations since the last key frame.
    fn positions(frames: usize, stride: usize, tau: u64) -> Vec<usize> {
        let mut pos = vec![usize::MAX; frames];
        for r in 0..stride.min(frames) {
            let mut k = 0;
            for t in (r..frames).step_by(stride) {
                k = if is_key_frame(t, stride, tau) {
                    0
                } else {
                    k + 1
                };
                pos[t] = k;
            }
        }
        pos
    }

    #[test]
    fn every_chain_starts_at_a_key_frame_and_every_position_occurs() {
        for (stride, tau) in [(8, 8), (8, 2), (4, 3), (1, 5)] {
            let frames = 300;
            let pos = positions(frames, stride, tau);
            // Each residue's first frame is a key frame (an episode start).
            for r in 0..stride {
                assert!(
                    is_key_frame(r, stride, tau),
                    "stride {stride} τ {tau} r {r}"
                );
            }
            // No chain runs longer than τ observations from its key frame, and every position
            // 0 … τ−1 occurs.
            assert!(
                pos.iter().all(|&p| p < tau as usize),
                "stride {stride} τ {tau}"
            );
            for p in 0..tau as usize {
                assert!(pos.contains(&p), "stride {stride} τ {tau}: position {p}");
            }
        }
        // The chain schedules are the closed form the caches were built with.
        for (stride, tau) in [(8, 8), (8, 2), (8, 3), (4, 3), (1, 5), (8, 1)] {
            let period = stride * tau as usize;
            for t in 0..400 {
                let r = t % stride;
                let o = (r * (stride + 1)) % period;
                let closed = t == r || (t >= o && (t - o).is_multiple_of(period));
                assert_eq!(
                    is_key_frame(t, stride, tau),
                    closed,
                    "stride {stride} τ {tau} t {t}"
                );
            }
        }
        // τ = 8 at stride 8: residue 0 is the deployment schedule (key frames at 0, 64, 128, …)
        // and residue 1's key frames are 1 and 9 + 64k.
        let keys: Vec<usize> = (0..200).filter(|&t| is_key_frame(t, 8, 8)).collect();
        assert!(
            keys.starts_with(&[0, 1, 2, 3, 4, 5, 6, 7, 9, 18, 27, 36, 45, 54, 63, 64]),
            "{keys:?}"
        );
    }
}
