//! The policies of the paper's ablation table (DP-single, DP-multi, DP+VGGT, DP+VGGT+MVFF, R3DP),
//! trained by behaviour cloning on scripted-expert episodes with Diffusion Policy's recipe, and
//! the one network type every variant is: [`PolicyNet`] (observation encoder + noise-predicting
//! U-Net + DDIM + the min-max normalisers of actions and proprioception).
//!
//! The recipe (R §D.3 and the R3DP hyperparameter table, DP's `compute_loss`): one observation,
//! a horizon of 8 actions, DDIM with 100 training steps, epsilon prediction, MSE; AdamW, cosine
//! schedule with warm-up, global-norm clipping, the power-law EMA (the exported weights are the
//! EMA's). A sample is frame `t` of a demonstration: its images and proprioception, and the
//! actions `t … t+7`, the last action repeated past the episode's end (DP's `pad_after`).
//!
//! Choices where the paper is silent or ambiguous (README § Training, policies):
//! - every variant trains its ResNet-18 (GroupNorm, from scratch, as DP does), its fuser and its
//!   head; the frozen networks are the teacher VGGT and TFPNet, whose features are cached;
//! - the 2-D branch sees the camera images box-filtered by `model.image_scale` (2: 112 × 63 from
//!   the simulator's 224 × 126); the 3-D features are the teacher's / TFPNet's at full resolution;
//! - no crop or colour augmentation (the simulator's cameras and light are fixed per task).
//!
//! Where the 3-D tokens come from is [`crate::features`]'s business: the teacher on every frame
//! for `dp-vggt*`, the key-frame S3DF chained through TFPNet for `r3dp`.

use crate::checkpoint::Sidecar;
use crate::features::{self, FeatureSource};
pub use crate::run::{LogConfig, OptimConfig, Progress, RunOptions, Summary};
use crate::{Error, Result, run, stream, write_atomic};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use r3dp_models::conditional_unet1d;
use r3dp_models::ddim;
use r3dp_models::normalizer::MinMaxNormalizer;
use r3dp_models::policy::{EncoderConfig, HORIZON, ObsEncoder, Policy, Variant};
use r3dp_models::prope::{Camera, Cameras, Prope};
use r3dp_sim::{ACTION_DIM, Episode, PROPRIO_DIM, Task};
use rand::{Rng, RngCore};
use std::ops::Range;
use std::path::{Path, PathBuf};

/// The job name in configs and checkpoints.
pub const JOB: &str = "policy";
/// The training timesteps of the diffusion (the paper: 100).
const TRAIN_TIMESTEPS: usize = 100;

/// `configs/train/policy.toml`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyJob {
    /// Must be "policy".
    pub job: String,
    /// Seeds the initial weights, the shuffling, the noise and the timesteps.
    pub seed: u64,
    /// Threads for the kernels (0 = every core).
    pub threads: usize,
    /// Which row of the ablation table (`r3dp train policy --variant` sets it).
    pub variant: Variant,
    /// The task the demonstrations are of (`--task` sets it).
    pub task: Task,
    pub data: DataConfig,
    pub model: ModelConfig,
    pub features: features::FeatureConfig,
    pub optim: OptimConfig,
    pub log: LogConfig,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Folder of `r3dp record` episodes; `{task}` is replaced by the task's name.
    pub episodes: String,
    /// At most this many episodes (the first by file name; the paper: 100 per task).
    pub max_episodes: usize,
    /// Episodes with `seed % m == 0` form the validation split (0: no validation split).
    pub validation_seed_modulo: u64,
}

/// The network's sizes (the same for every variant, so they differ only by configuration).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// The 2-D branch's image is the camera image box-filtered by this factor.
    pub image_scale: usize,
    /// ResNet-18 stem width (64 is the standard network).
    pub resnet_width: usize,
    /// MVFF's fused width and heads (the 3-D variants).
    pub fuse_dim: usize,
    pub fuse_heads: usize,
    /// ConditionalUnet1D's level widths, step-embedding width, kernel and GroupNorm groups.
    pub down_dims: Vec<usize>,
    pub diffusion_step_embed_dim: usize,
    pub kernel_size: usize,
    pub n_groups: usize,
    /// Spatial-softmax keypoints per view beside the mean-pooled features (0: mean pooling only).
    /// A missing key reads as 0 whatever [`ModelConfig::default`] says — weights written before
    /// the key existed used mean pooling only — and 0 is not written, so their config text (which
    /// `--resume` compares) and `.json` stay as they were.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub keypoints: usize,
}

impl Default for PolicyJob {
    fn default() -> Self {
        Self {
            job: JOB.into(),
            seed: 0,
            threads: 0,
            variant: Variant::R3dp,
            task: Task::PickPlace,
            data: DataConfig::default(),
            model: ModelConfig::default(),
            features: features::FeatureConfig::default(),
            optim: OptimConfig {
                steps: 10000,
                batch: 16,
                peak_lr: 3e-4,
                warmup_steps: 200,
                clip_grad_norm: 1.0,
                adamw: crate::optim::AdamWConfig {
                    beta1: 0.95,
                    beta2: 0.999,
                    eps: 1e-8,
                    weight_decay: 1e-6,
                },
                ema: Default::default(),
            },
            log: LogConfig {
                every: 50,
                validate_every: 500,
                validation_frames: 64,
                checkpoint_every: 500,
                checkpoint_minutes: 5.0,
            },
        }
    }
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            episodes: "data/policy/{task}".into(),
            max_episodes: 100,
            validation_seed_modulo: 0,
        }
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            image_scale: 2,
            resnet_width: 16,
            fuse_dim: 64,
            fuse_heads: 2,
            down_dims: vec![32, 64, 128],
            diffusion_step_embed_dim: 64,
            kernel_size: 5,
            n_groups: 8,
            keypoints: 0,
        }
    }
}

impl PolicyJob {
    /// Parses a job config; unknown keys, a wrong `job` and impossible values are errors naming
    /// the file (and the line, for TOML errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let job: Self = toml::from_str(text).map_err(|e| Error::Config {
            path: path.to_owned(),
            why: e.to_string(),
        })?;
        job.check(path)?;
        Ok(job)
    }

    /// Checks the values a TOML parser cannot (also after command-line overrides).
    pub fn check(&self, path: &Path) -> Result<()> {
        let bad = |why: String| {
            Err(Error::Config {
                path: path.to_owned(),
                why,
            })
        };
        if self.job != JOB {
            return bad(format!("job = {:?}, this is the {JOB:?} trainer", self.job));
        }
        let o = &self.optim;
        if o.steps == 0 || o.batch == 0 || o.peak_lr.is_nan() || o.peak_lr <= 0.0 {
            return bad("optim.steps and optim.batch must be at least 1, optim.peak_lr > 0".into());
        }
        let m = &self.model;
        if m.image_scale == 0 || m.resnet_width == 0 || m.down_dims.is_empty() {
            return bad(
                "model.image_scale, model.resnet_width and model.down_dims must be non-zero".into(),
            );
        }
        if !m.resnet_width.is_multiple_of(16) {
            return bad(format!(
                "model.resnet_width = {}: a multiple of 16 (its GroupNorm has width/16 groups)",
                m.resnet_width
            ));
        }
        if self.data.max_episodes == 0 {
            return bad("data.max_episodes must be at least 1".into());
        }
        if self.features.tau == 0 {
            return bad("features.tau must be at least 1 (policy inferences per key frame)".into());
        }
        Ok(())
    }

    /// The episode folder, `{task}` replaced.
    pub fn episodes(&self) -> PathBuf {
        self.data
            .episodes
            .replace("{task}", self.task.name())
            .into()
    }
}

// ---------------------------------------------------------------------------------------------
// Observations.

/// Box-filters planar RGB8 `[V, 3, H, W]` by `s` (the 2-D branch's input; the last rows / columns
/// that do not fill a box are dropped). Returns `(pixels, h, w)`.
pub fn downsample(
    rgb: &[u8],
    views: usize,
    h: usize,
    w: usize,
    s: usize,
) -> (Vec<u8>, usize, usize) {
    let (oh, ow) = (h / s, w / s);
    let mut out = Vec::with_capacity(views * 3 * oh * ow);
    let n = (s * s) as u32;
    for plane in rgb.chunks_exact(h * w).take(views * 3) {
        for y in 0..oh {
            for x in 0..ow {
                let mut acc = 0u32;
                for dy in 0..s {
                    let row = (y * s + dy) * w + x * s;
                    acc += plane[row..row + s]
                        .iter()
                        .map(|&p| u32::from(p))
                        .sum::<u32>();
                }
                out.push(((acc + n / 2) / n) as u8);
            }
        }
    }
    (out, oh, ow)
}

/// One observation as the policy sees it.
#[derive(Debug, Clone)]
pub struct Observation {
    /// The 2-D branch's planar RGB8 `[V, 3, h, w]` (already [`downsample`]d).
    pub image: Vec<u8>,
    /// Proprioception (raw; the policy normalises it).
    pub proprio: Vec<f32>,
    /// Each view's camera, `K` for the full-resolution image.
    pub cameras: Vec<Camera>,
}

/// What exported policy weights are: `<weights>.json` beside them.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PolicyInfo {
    pub job: String,
    pub variant: Variant,
    pub task: Task,
    pub model: ModelConfig,
    pub views: usize,
    /// The cameras' full resolution (what `K` refers to) and the 2-D branch's image.
    pub camera_size: (usize, usize),
    pub image_size: (usize, usize),
    /// 3-D token width and taps (0 / empty for the 2-D variants).
    pub feature_dim: usize,
    pub num_taps: usize,
    pub action_normalizer: MinMaxNormalizer,
    pub proprio_normalizer: MinMaxNormalizer,
    /// The frozen networks and τ the features were made with.
    pub features: features::FeatureConfig,
    /// Seeds of the training episodes (evaluation refuses them).
    pub train_seeds: Vec<u64>,
    /// The run that made it.
    #[serde(flatten)]
    pub provenance: crate::run::Provenance,
}

/// A policy of any variant: encoder, head and normalisers.
pub struct PolicyNet {
    pub info: PolicyInfo,
    encoder: ObsEncoder,
    head: Policy,
    prope: Option<Prope>,
}

impl PolicyNet {
    /// Builds the network `info` describes from `vb` (keys `obs_encoder.*`, `model.*`, as
    /// diffusion_policy names them).
    pub fn new(info: PolicyInfo, vb: VarBuilder) -> r3dp_models::Result<Self> {
        let m = &info.model;
        let cfg = EncoderConfig {
            variant: info.variant,
            views: info.views,
            resnet_width: m.resnet_width,
            fuse_dim: m.fuse_dim,
            fuse_heads: m.fuse_heads,
            feature_dim: info.feature_dim.max(1),
            num_taps: info.num_taps.max(1),
            keypoints: m.keypoints,
        };
        let encoder = ObsEncoder::new(&cfg, vb.pp("obs_encoder"))?;
        let unet = conditional_unet1d::Config {
            input_dim: ACTION_DIM,
            global_cond_dim: encoder.embedding_dim() + PROPRIO_DIM,
            diffusion_step_embed_dim: m.diffusion_step_embed_dim,
            down_dims: m.down_dims.clone(),
            kernel_size: m.kernel_size,
            n_groups: m.n_groups,
            cond_predict_scale: true,
        };
        let ddim_cfg = ddim::Config {
            num_train_timesteps: TRAIN_TIMESTEPS,
            ..Default::default()
        };
        let head = Policy::new(
            &unet,
            ddim_cfg,
            info.action_normalizer.clone(),
            HORIZON,
            vb.pp("model"),
        )?;
        let prope = encoder.prope_for(info.image_size.0, info.image_size.1)?;
        Ok(Self {
            info,
            encoder,
            head,
            prope,
        })
    }

    /// Loads exported weights (architecture and normalisers from the `.json` beside them).
    pub fn load(weights: &Path) -> Result<Self> {
        let info: PolicyInfo = run::read_description(weights, "policy")?;
        if info.job != JOB {
            return Err(Error::Checkpoint {
                path: weights.to_owned(),
                why: format!("holds a {:?} network, not a policy", info.job),
            });
        }
        let (st, _) = r3dp_models::checkpoint::shapes(weights)?;
        let (net, _) = r3dp_models::checkpoint::load(
            weights,
            st,
            &["obs_encoder.", "model."],
            &[],
            DType::F32,
            |vb| Self::new(info, vb),
        )?;
        Ok(net)
    }

    /// The conditioning `(B, embedding + proprio)` of a batch of observations; `feats[b]`
    /// `(taps, V, P, D)` for the 3-D variants.
    fn cond(&self, obs: &[&Observation], feats: Option<&[&Tensor]>) -> Result<Tensor> {
        let (h, w) = self.info.image_size;
        let v = self.info.views;
        let mut px = Vec::with_capacity(obs.len() * v * 3 * h * w);
        let mut prop = Vec::with_capacity(obs.len() * PROPRIO_DIM);
        for o in obs {
            if o.image.len() != v * 3 * h * w || o.proprio.len() != PROPRIO_DIM {
                return Err(Error::Invalid(format!(
                    "observation of {} pixel bytes and {} proprio values; the policy expects \
                     {v} views of 3 × {h} × {w} and {PROPRIO_DIM}",
                    o.image.len(),
                    o.proprio.len()
                )));
            }
            px.extend(o.image.iter().map(|&p| f32::from(p) / 255.0));
            prop.extend_from_slice(&o.proprio);
        }
        self.info.proprio_normalizer.normalize(&mut prop);
        let images = Tensor::from_vec(px, (obs.len() * v, 3, h, w), &Device::Cpu)?;
        let cams = match &self.prope {
            Some(_) => Some(
                obs.iter()
                    .map(|o| {
                        let (cw, ch) = self.info.camera_size;
                        Cameras::new(
                            std::slice::from_ref(&o.cameras),
                            cw,
                            ch,
                            DType::F32,
                            &Device::Cpu,
                        )
                    })
                    .collect::<std::result::Result<Vec<_>, _>>()?,
            ),
            None => None,
        };
        let cam_refs: Option<Vec<&Cameras>> = cams.as_ref().map(|c| c.iter().collect());
        let geometry = match (&self.prope, &cam_refs) {
            (Some(p), Some(c)) => Some((p, &c[..])),
            _ => None,
        };
        let emb = self.encoder.encode_batch(&images, feats, geometry)?;
        let prop = Tensor::from_vec(prop, (obs.len(), PROPRIO_DIM), &Device::Cpu)?;
        Ok(Tensor::cat(&[&emb, &prop], 1)?)
    }

    /// Diffusion loss of a batch: `chunks` the raw action chunks (`horizon × A` each), `noise_seed`
    /// and `timesteps` (one per sample) the forward process's draws.
    pub fn loss(
        &self,
        obs: &[&Observation],
        feats: Option<&[&Tensor]>,
        chunks: &[Vec<f32>],
        noise_seed: u64,
        timesteps: &[usize],
    ) -> Result<Tensor> {
        let b = obs.len();
        let mut x0: Vec<f32> = chunks.iter().flatten().copied().collect();
        if x0.len() != b * HORIZON * ACTION_DIM {
            return Err(Error::Invalid(format!(
                "{} action values for {b} samples of {HORIZON} × {ACTION_DIM}",
                x0.len()
            )));
        }
        self.head.normalizer().normalize(&mut x0);
        let x0 = Tensor::from_vec(x0, (b, HORIZON, ACTION_DIM), &Device::Cpu)?;
        let noise = Tensor::from_vec(
            r3dp_nn::init::randn_f32(noise_seed, b * HORIZON * ACTION_DIM),
            (b, HORIZON, ACTION_DIM),
            &Device::Cpu,
        )?;
        let cond = self.cond(obs, feats)?;
        Ok(self.head.loss(&x0, &cond, &noise, timesteps)?)
    }

    /// The action chunk (`horizon × A`, raw units) for one observation, from the noise of `seed`:
    /// [`Self::condition`] then [`Self::sample`].
    pub fn act(&self, obs: &Observation, feat: Option<&Tensor>, seed: u64) -> Result<Vec<f32>> {
        let cond = self.condition(obs, feat)?;
        self.sample(&cond, seed)
    }

    /// One observation's conditioning `(1, embedding + proprio)`: the encoder's half of [`Self::act`]
    /// (the pipeline's fuser); `feat` `(taps, V, P, D)` for the 3-D variants.
    pub fn condition(&self, obs: &Observation, feat: Option<&Tensor>) -> Result<Tensor> {
        let feats: Vec<&Tensor> = feat.into_iter().collect();
        self.cond(&[obs], feat.map(|_| &feats[..]))
    }

    /// The action chunk (`horizon × A`, raw units) from a conditioning, with the noise of `seed`:
    /// the head's half of [`Self::act`] (the pipeline's policy service).
    pub fn sample(&self, cond: &Tensor, seed: u64) -> Result<Vec<f32>> {
        Ok(self.head.act(cond, seed)?)
    }

    /// Width of the conditioning [`Self::condition`] returns.
    pub fn cond_dim(&self) -> usize {
        self.encoder.embedding_dim() + PROPRIO_DIM
    }
}

// ---------------------------------------------------------------------------------------------
// Demonstrations.

/// One recorded episode, as the policy trains on it.
struct Demo {
    seed: u64,
    obs: Vec<Observation>,
    actions: Vec<[f32; ACTION_DIM]>,
    /// Per frame `(taps, V, P, D)` f16 (3-D variants).
    feats: Option<Vec<Tensor>>,
}

impl Demo {
    /// The chunk of frame `t`: actions `t … t+horizon−1`, the last repeated past the end.
    fn chunk(&self, t: usize) -> Vec<f32> {
        let last = self.actions.len() - 1;
        (0..HORIZON)
            .flat_map(|k| self.actions[(t + k).min(last)])
            .collect()
    }
}

/// The demonstrations of one split: every frame with an action is a sample.
struct Demos {
    demos: Vec<Demo>,
    /// `(demo, frame)` of every sample.
    samples: Vec<(usize, usize)>,
}

/// The episodes read, with the camera size `(w, h)`, the 2-D branch's image `(h, w)` and the views.
struct Read {
    demos: Vec<Demo>,
    camera_size: (usize, usize),
    image_size: (usize, usize),
    views: usize,
}

/// Reads the episodes into observations (downsampled once), actions and — with `source` — the
/// frozen networks' features (`on(done, total, computed)` per episode).
fn read_demos(
    files: &[PathBuf],
    task: Task,
    scale: usize,
    source: Option<(&FeatureSource, &Path)>,
    on: &mut dyn FnMut(usize, usize, bool),
) -> Result<Read> {
    let mut demos = Vec::new();
    let mut shape = None;
    for (i, path) in files.iter().enumerate() {
        let ep = Episode::read(path)?;
        if ep.meta.task != task {
            return Err(Error::Data {
                path: path.clone(),
                why: format!("is a {} episode; this policy is of {task}", ep.meta.task),
            });
        }
        if !ep.meta.success {
            return Err(Error::Data {
                path: path.clone(),
                why: "is a failed demonstration (the expert did not solve it); record it again \
                      or remove it"
                    .into(),
            });
        }
        let (v, h, w) = (
            ep.meta.views.len(),
            ep.meta.height as usize,
            ep.meta.width as usize,
        );
        let s = *shape.get_or_insert((v, h, w));
        if s != (v, h, w) {
            return Err(Error::Data {
                path: path.clone(),
                why: format!(
                    "{v} views of {w}×{h}; the other episodes have {} views of {}×{}",
                    s.0, s.2, s.1
                ),
            });
        }
        if h / scale < 32 || w / scale < 32 {
            return Err(Error::Data {
                path: path.clone(),
                why: format!(
                    "{w}×{h} images scaled by 1/{scale} are below ResNet's 32 × 32; lower \
                     model.image_scale"
                ),
            });
        }
        let px = v * 3 * h * w;
        let obs = ep
            .frames
            .iter()
            .map(|(_, hdr, payload)| {
                let off = hdr.proprio_offset();
                let proprio = payload[off..off + 4 * PROPRIO_DIM]
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                Observation {
                    image: downsample(&payload[..px], v, h, w, scale).0,
                    proprio,
                    cameras: cameras(hdr),
                }
            })
            .collect();
        let feats = match source {
            Some((src, root)) => {
                let frames: Vec<&[u8]> = ep.frames.iter().map(|(_, _, p)| &p[..px]).collect();
                let (f, computed) = src.episode(path, &frames, (v, h, w), root)?;
                on(i + 1, files.len(), computed);
                Some(f)
            }
            None => None,
        };
        demos.push(Demo {
            seed: ep.meta.seed,
            obs,
            actions: ep.actions,
            feats,
        });
    }
    let (v, h, w) = shape.ok_or_else(|| Error::Invalid("no episodes".into()))?;
    Ok(Read {
        demos,
        camera_size: (w, h),
        image_size: (h / scale, w / scale),
        views: v,
    })
}

/// Each view's camera from a frame header.
pub fn cameras(hdr: &r3dp_schemas::FrameHeader) -> Vec<Camera> {
    (0..hdr.num_views as usize)
        .map(|i| Camera {
            k: hdr.k(i),
            t_cw: hdr.t_cw(i),
        })
        .collect()
}

impl Demos {
    fn new(demos: Vec<Demo>) -> Self {
        let samples = demos
            .iter()
            .enumerate()
            .flat_map(|(d, demo)| (0..demo.actions.len()).map(move |t| (d, t)))
            .collect();
        Self { demos, samples }
    }
}

struct PolicyTask<'a> {
    job: &'a PolicyJob,
    net: PolicyNet,
    train: Demos,
    shuffler: crate::data::Shuffler,
    val: Option<(Demos, Vec<usize>)>,
}

impl PolicyTask<'_> {
    /// The loss of the samples `idx` of `data` with the diffusion draws of `key`.
    fn loss_of(&self, data: &Demos, idx: &[usize], purpose: &str, key: u64) -> Result<Tensor> {
        let mut rng = stream(self.job.seed, purpose, key);
        let timesteps: Vec<usize> = idx
            .iter()
            .map(|_| rng.random_range(0..TRAIN_TIMESTEPS))
            .collect();
        let noise_seed = rng.next_u64();
        let picked: Vec<(usize, usize)> = idx.iter().map(|&i| data.samples[i]).collect();
        let obs: Vec<&Observation> = picked.iter().map(|&(d, t)| &data.demos[d].obs[t]).collect();
        let chunks: Vec<Vec<f32>> = picked
            .iter()
            .map(|&(d, t)| data.demos[d].chunk(t))
            .collect();
        let feats: Option<Vec<Tensor>> = if self.job.variant.uses_3d() {
            Some(
                picked
                    .iter()
                    .map(|&(d, t)| {
                        let f = data.demos[d]
                            .feats
                            .as_ref()
                            .expect("3-D variants load features");
                        Ok(f[t].to_dtype(DType::F32)?)
                    })
                    .collect::<Result<_>>()?,
            )
        } else {
            None
        };
        let refs: Option<Vec<&Tensor>> = feats.as_ref().map(|f| f.iter().collect());
        self.net
            .loss(&obs, refs.as_deref(), &chunks, noise_seed, &timesteps)
    }
}

impl run::Task for PolicyTask<'_> {
    fn loss(&mut self, draw: u64) -> Result<(Tensor, Vec<f64>)> {
        self.batch_loss(draw..draw + 1)
    }

    fn batch_loss(&mut self, draws: Range<u64>) -> Result<(Tensor, Vec<f64>)> {
        let idx: Vec<usize> = draws.clone().map(|d| self.shuffler.get(d)).collect();
        let loss = self.loss_of(&self.train, &idx, "diffusion", draws.start)?;
        Ok((loss, vec![]))
    }

    fn validate(&mut self) -> Result<Option<(f64, Vec<f64>)>> {
        let Some((data, idx)) = &self.val else {
            return Ok(None);
        };
        let mut sum = 0.0;
        let chunks: Vec<&[usize]> = idx.chunks(self.job.optim.batch.max(1)).collect();
        for (k, c) in chunks.iter().enumerate() {
            let l = self.loss_of(data, c, "validation", k as u64)?;
            sum += l.to_dtype(DType::F64)?.to_scalar::<f64>()? * c.len() as f64;
        }
        Ok(Some((sum / idx.len().max(1) as f64, vec![])))
    }

    fn describe(&self, weights: &Path, side: &Sidecar) -> Result<()> {
        let info = PolicyInfo {
            provenance: crate::run::Provenance::of(side),
            ..self.net.info.clone()
        };
        write_atomic(
            &weights.with_extension("json"),
            &serde_json::to_vec_pretty(&info).expect("serialises"),
        )
    }
}

/// Trains (or resumes) the policy `job` describes into `out`; `on_features(done, total, computed)`
/// reports the frozen networks' feature pass (3-D variants).
pub fn train(
    job: &PolicyJob,
    out: &Path,
    opts: &RunOptions,
    on_features: &mut dyn FnMut(usize, usize, bool),
    progress: &mut dyn FnMut(Progress),
) -> Result<Summary> {
    let files = crate::data::list_episodes(&job.episodes())?;
    let source = FeatureSource::for_variant(job.variant, &job.features)?;
    let src = source.as_ref().map(|s| (s, job.features.cache.as_path()));
    let read = read_demos(&files, job.task, job.model.image_scale, src, on_features)?;
    let m = job.data.validation_seed_modulo;
    let (mut train_demos, mut val_demos, mut train_files) = (Vec::new(), Vec::new(), Vec::new());
    for (demo, file) in read.demos.into_iter().zip(&files) {
        if m > 0 && demo.seed.is_multiple_of(m) {
            val_demos.push(demo);
        } else if train_demos.len() < job.data.max_episodes {
            train_demos.push(demo);
            train_files.push(file.clone());
        }
    }
    if train_demos.is_empty() {
        return Err(Error::Data {
            path: job.episodes(),
            why: format!(
                "no training episodes (every seed is in the validation split, seed % {m} == 0)"
            ),
        });
    }
    let mut data_hash = crate::data::hash_files(&train_files)?;
    let (feature_dim, num_taps) = match &source {
        Some(s) => {
            data_hash = format!("{data_hash}-{}", s.key());
            s.feature_shape()
        }
        None => (0, 0),
    };
    let actions: Vec<f32> = train_demos
        .iter()
        .flat_map(|d| d.actions.iter().flatten().copied())
        .collect();
    let proprio: Vec<f32> = train_demos
        .iter()
        .flat_map(|d| d.obs.iter().flat_map(|o| o.proprio.iter().copied()))
        .collect();
    let info = PolicyInfo {
        job: JOB.into(),
        variant: job.variant,
        task: job.task,
        model: job.model.clone(),
        views: read.views,
        camera_size: read.camera_size,
        image_size: read.image_size,
        feature_dim,
        num_taps,
        action_normalizer: MinMaxNormalizer::fit(&actions, ACTION_DIM)?,
        proprio_normalizer: MinMaxNormalizer::fit(&proprio, PROPRIO_DIM)?,
        features: job.features.clone(),
        train_seeds: train_demos.iter().map(|d| d.seed).collect(),
        provenance: crate::run::Provenance {
            seed: job.seed,
            ..Default::default()
        },
    };
    let (net, params) = run::seeded_params(job.seed, |vb| PolicyNet::new(info, vb))?;
    let train = Demos::new(train_demos);
    let val = (!val_demos.is_empty()).then(|| {
        let d = Demos::new(val_demos);
        let n = job.log.validation_frames.min(d.samples.len()).max(1);
        // Evenly spread over the split, the same samples every time.
        let idx = (0..n).map(|i| i * d.samples.len() / n).collect();
        (d, idx)
    });
    let spec = run::Spec::new(JOB, job, job.seed, data_hash, &job.optim, &job.log, &[]);
    let mut task = PolicyTask {
        job,
        shuffler: crate::data::Shuffler::new(job.seed, train.samples.len()),
        net,
        train,
        val,
    };
    run::train(&spec, params, &mut task, out, opts, progress)
}

/// The expert's chunk and the policy's for frame `t` of the episode `file` (tests and checks of
/// what a policy learnt).
pub fn replay_chunk(
    net: &PolicyNet,
    file: &Path,
    t: usize,
    seed: u64,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let info = &net.info;
    let source = FeatureSource::for_variant(info.variant, &info.features)?;
    let src = source.as_ref().map(|s| (s, info.features.cache.as_path()));
    let read = read_demos(
        &[file.to_owned()],
        info.task,
        info.model.image_scale,
        src,
        &mut |_, _, _| {},
    )?;
    let demo = &read.demos[0];
    if t >= demo.actions.len() {
        return Err(Error::Invalid(format!(
            "frame {t} of {}: the episode has {} actions",
            file.display(),
            demo.actions.len()
        )));
    }
    let feat = match &demo.feats {
        Some(f) => Some(f[t].to_dtype(DType::F32)?),
        None => None,
    };
    Ok((demo.chunk(t), net.act(&demo.obs[t], feat.as_ref(), seed)?))
}
