//! The models each service builds: the CPU presets, with a bundle's trained weights
//! ([`crate::bundle`]) or seeded ones. Each model draws from its own
//! stream, `pipeline.seed ^ <model's seed>`, so changing one model's size leaves the others' weights
//! alone.

use crate::bundle::Bundle;
use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use r3dp_models::policy::{EncoderConfig, HORIZON, ObsEncoder, Policy, Variant};
use r3dp_models::{conditional_unet1d, ddim, normalizer::MinMaxNormalizer, tfpnet, vggt};
use r3dp_settings::{Mode, Pipeline};

/// VGGT's weight stream ("VG").
pub const VGGT_SEED: u64 = 0x5647;
/// TFPNet's weight stream ("TF").
pub const TFPNET_SEED: u64 = 0x5446;
/// The observation encoder's (ResNet + MVFF) weight stream ("EN").
pub const ENCODER_SEED: u64 = 0x454e;
/// The policy head's weight stream ("PO").
pub const POLICY_SEED: u64 = 0x504f;

/// The CPU VGGT preset: its taps are the S3DF taps.
pub fn vggt_config() -> vggt::Config {
    vggt::Config::cpu_small()
}

/// S3DF/R3DF token width (2C) and taps of the CPU preset.
pub fn feature_shape() -> (usize, Vec<u32>) {
    let c = vggt_config();
    (
        2 * c.embed_dim,
        c.dpt_taps.iter().map(|&t| t as u32).collect(),
    )
}

/// Largest payload of a feature tensor (`taps × V × P × 2C` f32).
pub fn feature_bytes(p: &Pipeline) -> usize {
    let (d, taps) = feature_shape();
    taps.len() * p.views as usize * (p.height as usize / 14) * (p.width as usize / 14) * d * 4
}

fn weights(p: &Pipeline, model_seed: u64) -> candle_nn::VarBuilder<'static> {
    r3dp_nn::seeded_var_builder(p.seed ^ model_seed, DType::F32, &Device::Cpu)
}

/// VGGT: the bundle's teacher or the trained weights `[pipeline.models] vggt` names (the
/// `cpu-small` architecture; its point head, which the services do not use, is skipped), or seeded
/// weights.
pub fn vggt(p: &Pipeline, bundle: Option<&Bundle>) -> Result<vggt::Vggt> {
    match bundle.map(|b| &b.teacher).or(p.models.vggt.as_ref()) {
        Some(path) => {
            let (m, skipped) = vggt::Vggt::load(path, &vggt_config())?;
            tracing::info!(skipped, "VGGT weights from {}", path.display());
            Ok(m)
        }
        None => Ok(vggt::Vggt::new(&vggt_config(), weights(p, VGGT_SEED))?),
    }
}

/// TFPNet: the bundle's or the trained weights `[pipeline.models] tfpnet` names (the `cpu-small`
/// architecture for the CPU VGGT's features), or seeded weights.
pub fn tfpnet(p: &Pipeline, bundle: Option<&Bundle>) -> Result<tfpnet::Tfpnet> {
    let (d, taps) = feature_shape();
    let cfg = tfpnet::Config::cpu_small(d, taps);
    match bundle
        .and_then(|b| b.tfpnet.as_ref())
        .or(p.models.tfpnet.as_ref())
    {
        Some(path) => {
            let m = tfpnet::Tfpnet::load(path, &cfg)?;
            tracing::info!("TFPNet weights from {}", path.display());
            Ok(m)
        }
        None => Ok(tfpnet::Tfpnet::new(&cfg, weights(p, TFPNET_SEED))?),
    }
}

/// The encoder variant a pipeline runs. When every frame gets its own S3DF (naive mode; lockstep or
/// inline at τ = 1) no TFPNet step ever runs: that is DP+VGGT+MVFF — VGGT on every frame into the
/// same MVFF-with-PRoPE fusion R3DP uses — in its own process (naive) and in line (`inline` at τ = 1)
/// alike, so the naive baseline differs from R3DP only by where its 3-D tokens come from. Realtime
/// at τ = 1 stays R3DP: it never waits, so TFPNet carries the frames whose S3DF is late.
pub fn variant(p: &Pipeline) -> Variant {
    if p.key_period() == 1 && p.mode != Mode::Realtime {
        Variant::DpVggtMvff
    } else {
        Variant::R3dp
    }
}

/// Whether the fast encoder runs TFPNet between key frames (only R3DP does).
pub fn runs_tfpnet(p: &Pipeline) -> bool {
    variant(p) == Variant::R3dp
}

/// The observation encoder with seeded weights.
pub fn encoder(p: &Pipeline) -> Result<ObsEncoder> {
    let (d, taps) = feature_shape();
    let cfg = EncoderConfig {
        variant: variant(p),
        views: p.views as usize,
        resnet_width: 16,
        fuse_dim: 64,
        fuse_heads: 2,
        feature_dim: d,
        num_taps: taps.len(),
        keypoints: 0,
    };
    Ok(ObsEncoder::new(&cfg, weights(p, ENCODER_SEED))?)
}

/// The policy head with seeded weights; actions normalised in [−1, 1] per dimension.
pub fn policy(p: &Pipeline, embedding_dim: usize) -> Result<Policy> {
    let ad = p.action_dim as usize;
    let unet = conditional_unet1d::Config::cpu_small(ad, embedding_dim + p.proprio_dim as usize);
    let norm = MinMaxNormalizer::from_limits(&vec![-1.0; ad], &vec![1.0; ad])?;
    Ok(Policy::new(
        &unet,
        ddim::Config::default(),
        norm,
        HORIZON,
        weights(p, POLICY_SEED),
    )?)
}

/// The S3DF of one frame ([`vggt::Vggt::s3df`]): `(taps, V, P, 2C)`, patch tokens only.
pub fn s3df(model: &vggt::Vggt, images: &Tensor, taps: &[usize]) -> Result<Tensor> {
    Ok(model.s3df(images, taps)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pipeline(mode: Mode, tau: u64) -> Pipeline {
        Pipeline {
            mode,
            tau,
            ..Pipeline::default()
        }
    }

    #[test]
    fn every_frame_its_own_s3df_is_dp_vggt_mvff_in_both_placements() {
        for (mode, tau) in [(Mode::Naive, 8), (Mode::Inline, 1), (Mode::Lockstep, 1)] {
            let p = pipeline(mode, tau);
            assert_eq!(variant(&p), Variant::DpVggtMvff, "{mode:?} τ = {tau}");
            assert!(!runs_tfpnet(&p), "{mode:?} τ = {tau}");
        }
        for (mode, tau) in [(Mode::Realtime, 1), (Mode::Inline, 2), (Mode::Lockstep, 8)] {
            let p = pipeline(mode, tau);
            assert_eq!(variant(&p), Variant::R3dp, "{mode:?} τ = {tau}");
            assert!(runs_tfpnet(&p), "{mode:?} τ = {tau}");
        }
    }

    /// Weights named by `[pipeline.models] vggt` are the ones the services run; a file of another
    /// architecture is refused, naming the tensors.
    #[test]
    fn trained_vggt_weights_are_loaded_when_named() {
        let dir = tempfile::tempdir().unwrap();
        let vm = candle_nn::VarMap::new();
        let mut cfg = vggt_config();
        cfg.point_head = true;
        let trained = vggt::Vggt::new(
            &cfg,
            r3dp_nn::seeded_vars(99, &vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let path = dir.path().join("teacher.safetensors");
        vm.save(&path).unwrap();
        let mut p = Pipeline::default();
        let x = Tensor::from_vec(
            r3dp_nn::init::randn_f32(1, 2 * 3 * 28 * 42),
            (2, 3, 28, 42),
            &Device::Cpu,
        )
        .unwrap()
        .affine(0.2, 0.5)
        .unwrap();
        let seeded = vggt(&p, None).unwrap().forward(&x, &[]).unwrap().depth;
        p.models.vggt = Some(path.clone());
        let loaded = vggt(&p, None).unwrap().forward(&x, &[]).unwrap().depth;
        let want = trained.forward(&x, &[]).unwrap().depth;
        let diff = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        // `trained` holds tracked weights, so it runs the training kernels: equal up to rounding.
        assert!(diff(&loaded, &want) < 1e-5, "{}", diff(&loaded, &want));
        assert!(diff(&loaded, &seeded) > 1e-3);
        // Another width is refused, naming the tensors.
        let vm2 = candle_nn::VarMap::new();
        let mut small = vggt_config();
        small.dpt_features = 16;
        vggt::Vggt::new(
            &small,
            r3dp_nn::seeded_vars(1, &vm2, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let bad = dir.path().join("other.safetensors");
        vm2.save(&bad).unwrap();
        p.models.vggt = Some(bad);
        let e = format!("{:#}", vggt(&p, None).err().unwrap());
        assert!(
            e.contains("depth_head.scratch") && e.contains("other.safetensors"),
            "{e}"
        );
    }
}
