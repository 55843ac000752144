//! The fast system: TFPNet distilled from the frozen teacher VGGT (paper §4.2), and its evaluation
//! against the two things a pipeline could serve instead — the key frame's S3DF unchanged (*reuse*)
//! and TFPNet without a key frame, `G(0, I)` (*no key frame*).
//!
//! Training follows the paper's equation: from a key frame `I₀`, `F̂₀ = G(S3DF(I₀), I₀)`, then
//! `F̂ₖ = G(F̂ₖ₋₁, Iₖ)` for the sequence's later frames, the roll-out back-propagated end to end. Each
//! step is supervised by the teacher's S3DF of its frame with `1 − cos`, the cosine taken per patch
//! token (over the 2C channels) and averaged over every tap, view and patch token alike; the loss
//! is the sum over the steps. Choices where the paper is silent or inconsistent (README § Training):
//! - frames of a sequence are a random 1 … `max_gap` control steps apart (§4.2; the supplement says
//!   consecutive frames), each gap drawn independently;
//! - TFPNet's DINOv2 starts from scratch, not from the teacher's: the CPU presets differ in width
//!   (TFPNet 96, the teacher's patch embed 128), so there is nothing of the right shape to copy;
//! - the residual heads start at zero (`model.zero_heads`): the untrained network is *reuse*, the
//!   baseline it has to beat, so no update is spent undoing a random head's noise;
//! - colour jitter (one draw per sequence) on TFPNet's input only; the targets are the teacher's
//!   features of the clean frames.
//!
//! Teacher features are computed once per episode and cached as f16 under
//! `<cache>/<teacher key>/<episode>-<episode crc>.safetensors`: the key is the CRC-32 of the
//! teacher's weights and description, so another teacher (or a re-recorded episode) never reads a
//! stale cache.

use crate::checkpoint::Sidecar;
use crate::data::{self, ColorJitter, GeoFrame, GeoSet, Split};
pub use crate::run::{LogConfig, OptimConfig, Progress, RunOptions, Summary};
use crate::{Error, Result, run, stream, write_atomic};
use candle_core::{DType, Device, Tensor, Var};
use r3dp_models::tfpnet::{Config as TfpnetConfig, Tfpnet};
use r3dp_models::vggt::Vggt;
use rand::Rng;
use std::collections::hash_map::Entry;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// The job name in configs and checkpoints.
pub const JOB: &str = "tfpnet";
/// The longest sequence a config may ask for.
pub const MAX_FRAMES: usize = 8;

/// `configs/train/tfpnet.toml`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TfpnetJob {
    /// Must be "tfpnet".
    pub job: String,
    /// Seeds the initial weights, the sequences and the augmentation.
    pub seed: u64,
    /// Threads for the kernels (0 = every core).
    pub threads: usize,
    pub data: DataConfig,
    pub teacher: TeacherConfig,
    pub model: ModelConfig,
    pub sequence: SequenceConfig,
    pub optim: OptimConfig,
    pub augment: ColorJitter,
    pub log: LogConfig,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Folder of `r3dp record` episodes.
    pub episodes: PathBuf,
    /// Episodes with `seed % m == 0` are the validation split.
    pub validation_seed_modulo: u64,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeacherConfig {
    /// The frozen teacher's exported weights (`r3dp train export`).
    pub weights: PathBuf,
    /// Root of the teacher-feature cache.
    pub cache: PathBuf,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// `cpu-small` (the pipeline's TFPNet) or `tiny` (tests).
    pub preset: String,
    /// Start the per-tap residual heads at zero, so the untrained network serves the previous
    /// feature unchanged (*reuse*) and training starts from the baseline it has to beat; `false`
    /// draws them like every other linear layer. The paper does not say (README § Training).
    pub zero_heads: bool,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SequenceConfig {
    /// Frames per training sequence: the key frame and the roll-out (the paper: 4).
    pub frames: usize,
    /// Consecutive frames are 1 … `max_gap` control steps apart, drawn uniformly (the paper: 8).
    pub max_gap: usize,
}

impl Default for TfpnetJob {
    fn default() -> Self {
        Self {
            job: JOB.into(),
            seed: 0,
            threads: 0,
            data: DataConfig::default(),
            teacher: TeacherConfig::default(),
            model: ModelConfig::default(),
            sequence: SequenceConfig::default(),
            optim: OptimConfig::default(),
            augment: ColorJitter::default(),
            log: LogConfig::default(),
        }
    }
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            episodes: "data/teacher/train".into(),
            validation_seed_modulo: 8,
        }
    }
}

impl Default for TeacherConfig {
    fn default() -> Self {
        Self {
            weights: "checkpoints/teacher-vggt.safetensors".into(),
            cache: "runs/cache/s3df".into(),
        }
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            preset: "cpu-small".into(),
            zero_heads: true,
        }
    }
}

impl Default for SequenceConfig {
    fn default() -> Self {
        Self {
            frames: 4,
            max_gap: 8,
        }
    }
}

impl TfpnetJob {
    /// Parses a job config; unknown keys, a wrong `job` and impossible values are errors naming
    /// the file (and the line, for TOML errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let bad = |why: String| Error::Config {
            path: path.to_owned(),
            why,
        };
        let job: Self = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        if job.job != JOB {
            return Err(bad(format!(
                "job = {:?}, this is the {JOB:?} trainer",
                job.job
            )));
        }
        if job.optim.steps == 0
            || job.optim.batch == 0
            || job.optim.peak_lr.is_nan()
            || job.optim.peak_lr <= 0.0
        {
            return Err(bad(
                "optim.steps and optim.batch must be at least 1, optim.peak_lr > 0".into(),
            ));
        }
        if !(2..=MAX_FRAMES).contains(&job.sequence.frames) || job.sequence.max_gap == 0 {
            return Err(bad(format!(
                "sequence.frames = {}, sequence.max_gap = {}: frames must be 2 … {MAX_FRAMES}, \
                 max_gap at least 1",
                job.sequence.frames, job.sequence.max_gap
            )));
        }
        preset(&job.model.preset, 8, vec![0]).map_err(|e| bad(e.to_string()))?;
        Ok(job)
    }
}

/// The architecture of a preset for a teacher of token width `feature_dim` and `taps`.
pub fn preset(name: &str, feature_dim: usize, taps: Vec<u32>) -> Result<TfpnetConfig> {
    match name {
        "cpu-small" => Ok(TfpnetConfig::cpu_small(feature_dim, taps)),
        "tiny" => {
            let mut c = TfpnetConfig::cpu_small(feature_dim, taps);
            c.dino.embed_dim = 16;
            c.dino.depth = 1;
            c.dino.num_heads = 1;
            c.dino.native_grid = 8;
            c.num_heads = 1;
            Ok(c)
        }
        other => Err(Error::Invalid(format!(
            "model.preset = {other:?}; the presets are \"cpu-small\" and \"tiny\""
        ))),
    }
}

/// Builds TFPNet with seeded initial weights (the heads zero when `zero_heads`); its parameters
/// by name.
pub fn build(
    cfg: &TfpnetConfig,
    seed: u64,
    zero_heads: bool,
) -> Result<(Tfpnet, Vec<(String, Var)>)> {
    let (net, params) = run::seeded_params(seed, |vb| Tfpnet::new(cfg, vb))?;
    if zero_heads {
        for (_, v) in params.iter().filter(|(k, _)| k.starts_with("heads.")) {
            v.set(&v.zeros_like()?)?;
        }
    }
    Ok((net, params))
}

// ---------------------------------------------------------------------------------------------
// The teacher and its feature cache.

/// The frozen teacher, with the key its cached features are filed under.
pub struct Teacher {
    pub net: Vggt,
    /// CRC-32 (hex) of the weights file and its description.
    pub key: String,
    /// The S3DF taps (the teacher's DPT taps, ascending).
    pub taps: Vec<usize>,
}

impl Teacher {
    /// Loads exported teacher weights (`r3dp train export`).
    pub fn load(weights: &Path) -> Result<Self> {
        let (net, _) = crate::teacher::load_weights(weights, false)?;
        let mut h = crc32fast::Hasher::new();
        for p in [weights.to_owned(), weights.with_extension("json")] {
            h.update(&std::fs::read(&p).map_err(crate::io_err(&p))?);
        }
        let taps = net.s3df_taps();
        Ok(Self {
            net,
            key: format!("{:08x}", h.finalize()),
            taps,
        })
    }

    /// Token width 2C and taps, as TFPNet's config wants them.
    pub fn feature_shape(&self) -> (usize, Vec<u32>) {
        (
            2 * self.net.config().embed_dim,
            self.taps.iter().map(|&t| t as u32).collect(),
        )
    }

    /// The S3DF `(taps, V, P, 2C)` of one frame's clean images.
    pub fn s3df(&self, images: &Tensor) -> Result<Tensor> {
        Ok(self.net.s3df(images, &self.taps)?)
    }

    /// Depth `[V, H, W]` decoded from an S3DF / R3DF through the teacher's DPT head.
    pub fn depth(&self, feature: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        Ok(self.net.depth_head.forward_s3df(feature, h, w)?.0)
    }
}

/// A frame's images `[V, 3, H, W]` in [0, 1], jittered with `rng` when given.
fn images(
    f: &GeoFrame,
    set: &GeoSet,
    jitter: Option<(&ColorJitter, &mut impl Rng)>,
) -> Result<Tensor> {
    let (v, h, w) = (set.views, set.height, set.width);
    let x = match jitter {
        Some((j, rng)) => j.apply(&f.rgb, v, Some(rng)),
        None => ColorJitter::default().apply(&f.rgb, v, None::<&mut rand_chacha::ChaCha8Rng>),
    };
    data::tensor(x, &[v, 3, h, w])
}

/// Where the teacher `key`'s features of episode `file` are cached under `root`.
pub fn cache_path(root: &Path, key: &str, file: &Path) -> Result<PathBuf> {
    let bytes = std::fs::read(file).map_err(crate::io_err(file))?;
    let stem = file
        .file_stem()
        .map_or_else(|| "episode".into(), |s| s.to_string_lossy().into_owned());
    Ok(root.join(key).join(format!(
        "{stem}-{:08x}.safetensors",
        crc32fast::hash(&bytes)
    )))
}

/// The teacher's S3DF of every frame of every episode of `set`, `[F, taps, V, P, 2C]` f16 per
/// episode (in [`GeoSet::episode_ranges`] order), from the cache or computed and cached.
/// `on_episode(done, total, computed)` reports progress.
pub fn features(
    teacher: &Teacher,
    set: &GeoSet,
    root: &Path,
    on_episode: &mut dyn FnMut(usize, usize, bool),
) -> Result<Vec<Tensor>> {
    let ranges = set.episode_ranges();
    let p = (set.height / 14) * (set.width / 14);
    let (d, taps) = teacher.feature_shape();
    let mut out = Vec::with_capacity(ranges.len());
    for (i, r) in ranges.iter().enumerate() {
        let f0 = &set.frames[r.start];
        let e = set
            .episodes
            .iter()
            .position(|(t, s)| *t == f0.task && *s == f0.episode_seed)
            .expect("every frame's episode is listed");
        let path = cache_path(root, &teacher.key, &set.files[e])?;
        let want = [r.len(), taps.len(), set.views, p, d];
        let cached = candle_core::safetensors::load(&path, &Device::Cpu)
            .ok()
            .and_then(|mut m| m.remove("s3df"))
            .filter(|t| t.dims() == want && t.dtype() == DType::F16);
        let computed = cached.is_none();
        let t = match cached {
            Some(t) => t,
            None => {
                let per_frame = set.frames[r.clone()]
                    .iter()
                    .map(|f| {
                        Ok(teacher
                            .s3df(&images(f, set, None::<(_, &mut rand_chacha::ChaCha8Rng)>)?)?
                            .to_dtype(DType::F16)?)
                    })
                    .collect::<Result<Vec<_>>>()?;
                let t = Tensor::stack(&per_frame, 0)?;
                let mut m = std::collections::HashMap::new();
                m.insert("s3df".to_owned(), t.clone());
                crate::save_tensors_atomic(&m, &path)?;
                t
            }
        };
        out.push(t);
        on_episode(i + 1, ranges.len(), computed);
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// The loss.

/// Per-token cosine similarity `[taps, V, P]` of two features `(taps, V, P, D)`.
pub fn cosine(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dot = (a * b)?.sum(3)?;
    // The 1e-12 keeps the norm's derivative finite at a zero token (G(0, I) inputs).
    let na = (a.sqr()?.sum(3)? + 1e-12)?.sqrt()?;
    let nb = (b.sqr()?.sum(3)? + 1e-12)?.sqrt()?;
    Ok((dot / (na * nb)?)?)
}

/// `mean(1 − cos)` over every tap, view and patch token.
pub fn cosine_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    Ok(cosine(pred, target)?.mean_all()?.affine(-1.0, 1.0)?)
}

/// The paper's roll-out from a key frame: `F̂₀ = G(key, I₀)`, `F̂ₖ = G(F̂ₖ₋₁, Iₖ)`; the loss
/// `Σₖ cosine_loss(F̂ₖ, targets[k])` (differentiable end to end) and each step's term.
pub fn rollout_loss(
    net: &Tfpnet,
    key: &Tensor,
    images: &[Tensor],
    targets: &[Tensor],
) -> Result<(Tensor, Vec<Tensor>)> {
    let mut prev = key.clone();
    let mut steps = Vec::with_capacity(images.len());
    for (img, target) in images.iter().zip(targets) {
        let f = net.forward(&prev, img)?;
        steps.push(cosine_loss(&f, target)?);
        prev = f;
    }
    let total = Tensor::stack(&steps, 0)?.sum_all()?;
    Ok((total, steps))
}

/// Frame indices (into [`GeoSet::frames`]) of one training sequence: a uniformly drawn frame's
/// episode, `frames` frames with independent gaps of 1 … `max_gap`, at a uniform start. Draws
/// again (up to 256 times) when the span does not fit the episode.
fn sample(rng: &mut impl Rng, ranges: &[Range<usize>], seq: &SequenceConfig) -> Result<Vec<usize>> {
    let total = ranges.last().map_or(0, |r| r.end);
    for _ in 0..256 {
        let u = rng.random_range(0..total.max(1));
        let Some(r) = ranges.iter().find(|r| r.contains(&u)) else {
            break;
        };
        let gaps: Vec<usize> = (1..seq.frames)
            .map(|_| rng.random_range(1..=seq.max_gap))
            .collect();
        let span: usize = gaps.iter().sum();
        if span >= r.len() {
            continue;
        }
        let start = r.start + rng.random_range(0..r.len() - span);
        let mut idx = vec![start];
        for g in gaps {
            idx.push(idx.last().expect("non-empty") + g);
        }
        return Ok(idx);
    }
    Err(Error::Invalid(format!(
        "no training sequence of {} frames fits the episodes (longest {} frames)",
        seq.frames,
        ranges.iter().map(|r| r.len()).max().unwrap_or(0)
    )))
}

/// A set with its teacher features.
struct Featured {
    set: GeoSet,
    ranges: Vec<Range<usize>>,
    /// Per episode, `[F, taps, V, P, D]` f16.
    s3df: Vec<Tensor>,
}

impl Featured {
    /// The teacher's S3DF of frame `i` of the set, f32.
    fn target(&self, i: usize) -> Result<Tensor> {
        // The ranges are the episodes in order, contiguous: a binary search.
        let e = self.ranges.partition_point(|r| r.end <= i);
        assert!(self.ranges[e].contains(&i), "frame {i} of the set");
        Ok(self.s3df[e]
            .get(i - self.ranges[e].start)?
            .to_dtype(DType::F32)?)
    }

    /// Inputs and targets of the sequence `idx`, jittered (one draw for the sequence) if asked.
    fn sequence(
        &self,
        idx: &[usize],
        jitter: Option<(&ColorJitter, u64, u64)>,
    ) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let mut imgs = Vec::with_capacity(idx.len());
        for &i in idx {
            let f = &self.set.frames[i];
            imgs.push(match jitter {
                // The same stream for every frame: one colour draw per sequence.
                Some((j, seed, draw)) => {
                    images(f, &self.set, Some((j, &mut stream(seed, "jitter", draw))))?
                }
                None => images(f, &self.set, None::<(_, &mut rand_chacha::ChaCha8Rng)>)?,
            });
        }
        let targets = idx.iter().map(|&i| self.target(i)).collect::<Result<_>>()?;
        Ok((imgs, targets))
    }
}

struct DistillTask<'a> {
    job: &'a TfpnetJob,
    info: TfpnetInfo,
    net: Tfpnet,
    train: Featured,
    val: Option<(Featured, Vec<Vec<usize>>)>,
}

impl DistillTask<'_> {
    fn loss_of(
        &self,
        data: &Featured,
        idx: &[usize],
        jitter: Option<(&ColorJitter, u64, u64)>,
    ) -> Result<(Tensor, Vec<f64>)> {
        let (imgs, targets) = data.sequence(idx, jitter)?;
        let (loss, steps) = rollout_loss(&self.net, &targets[0], &imgs, &targets)?;
        let terms = steps
            .iter()
            .map(|s| Ok(s.to_dtype(DType::F64)?.to_scalar::<f64>()?))
            .collect::<Result<Vec<_>>>()?;
        Ok((loss, terms))
    }
}

impl run::Task for DistillTask<'_> {
    fn loss(&mut self, draw: u64) -> Result<(Tensor, Vec<f64>)> {
        let job = self.job;
        let idx = sample(
            &mut stream(job.seed, "sequence", draw),
            &self.train.ranges,
            &job.sequence,
        )?;
        self.loss_of(&self.train, &idx, Some((&job.augment, job.seed, draw)))
    }

    fn validate(&mut self) -> Result<Option<(f64, Vec<f64>)>> {
        let Some((data, seqs)) = &self.val else {
            return Ok(None);
        };
        let mut sum = 0.0;
        let mut terms = vec![0.0; self.job.sequence.frames];
        for idx in seqs {
            let (l, t) = self.loss_of(data, idx, None)?;
            sum += l.detach().to_dtype(DType::F64)?.to_scalar::<f64>()? / seqs.len() as f64;
            for (a, x) in terms.iter_mut().zip(t) {
                *a += x / seqs.len() as f64;
            }
        }
        Ok(Some((sum, terms)))
    }

    fn describe(&self, weights: &Path, side: &Sidecar) -> Result<()> {
        let info = TfpnetInfo {
            provenance: crate::run::Provenance::of(side),
            ..self.info.clone()
        };
        write_atomic(
            &weights.with_extension("json"),
            &serde_json::to_vec_pretty(&info).expect("serialises"),
        )
    }
}

/// What exported TFPNet weights are: `<weights>.json` beside them.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TfpnetInfo {
    pub job: String,
    /// The architecture preset (with `feature_dim` and `taps` it is the whole config).
    pub preset: String,
    pub feature_dim: usize,
    pub taps: Vec<u32>,
    /// The teacher it was distilled from, and that teacher's cache key.
    pub teacher: PathBuf,
    pub teacher_key: String,
    /// The run that made it.
    #[serde(flatten)]
    pub provenance: crate::run::Provenance,
}

/// Loads `set`'s teacher features, reporting progress on stderr-free `on_episode`.
fn featured(
    teacher: &Teacher,
    set: GeoSet,
    root: &Path,
    on: &mut dyn FnMut(usize, usize, bool),
) -> Result<Featured> {
    let s3df = features(teacher, &set, root, on)?;
    Ok(Featured {
        ranges: set.episode_ranges(),
        set,
        s3df,
    })
}

/// Trains (or resumes) TFPNet as `job` describes into `out`; `on_cache(done, total, computed)`
/// reports the teacher-feature pass.
pub fn train(
    job: &TfpnetJob,
    out: &Path,
    opts: &RunOptions,
    on_cache: &mut dyn FnMut(usize, usize, bool),
    progress: &mut dyn FnMut(Progress),
) -> Result<Summary> {
    let files = data::list_episodes(&job.data.episodes)?;
    let m = job.data.validation_seed_modulo;
    let teacher = Teacher::load(&job.teacher.weights)?;
    // The data hash covers the teacher too: its features are the targets.
    let data_hash = format!("{}-{}", data::hash_files(&files)?, teacher.key);
    let train_set = data::load_geo(&files, Split::Train, m, 1)?;
    let train = featured(&teacher, train_set, &job.teacher.cache, on_cache)?;
    let val = match data::load_geo(&files, Split::Validation, m, 1) {
        Ok(vs) => {
            let f = featured(&teacher, vs, &job.teacher.cache, on_cache)?;
            let n = job.log.validation_frames.max(1) as u64;
            let seqs = (0..n)
                .map(|i| {
                    sample(
                        &mut stream(job.seed, "validation", i),
                        &f.ranges,
                        &job.sequence,
                    )
                })
                .collect::<Result<Vec<_>>>()?;
            Some((f, seqs))
        }
        Err(_) => None,
    };
    let (d, taps) = teacher.feature_shape();
    let cfg = preset(&job.model.preset, d, taps.clone())?;
    let (net, params) = build(&cfg, job.seed, job.model.zero_heads)?;
    let terms: Vec<String> = (0..job.sequence.frames)
        .map(|k| format!("step_{k}"))
        .collect();
    let term_refs: Vec<&str> = terms.iter().map(String::as_str).collect();
    let spec = run::Spec::new(
        JOB, job, job.seed, data_hash, &job.optim, &job.log, &term_refs,
    );
    let info = TfpnetInfo {
        job: JOB.into(),
        preset: job.model.preset.clone(),
        feature_dim: d,
        taps,
        teacher: job.teacher.weights.clone(),
        teacher_key: teacher.key.clone(),
        provenance: crate::run::Provenance {
            seed: job.seed,
            ..Default::default()
        },
    };
    let mut task = DistillTask {
        job,
        info,
        net,
        train,
        val,
    };
    run::train(&spec, params, &mut task, out, opts, progress)
}

/// Loads exported TFPNet weights (architecture from the `.json` beside them).
pub fn load_weights(weights: &Path) -> Result<(Tfpnet, TfpnetInfo)> {
    let info: TfpnetInfo = run::read_description(weights, "TFPNet")?;
    let cfg = preset(&info.preset, info.feature_dim, info.taps.clone())?;
    let net = Tfpnet::load(weights, &cfg)?;
    Ok((net, info))
}

// ---------------------------------------------------------------------------------------------
// Evaluation.

/// Per-token cosine to the teacher of one method at one gap or roll-out length.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct CosStats {
    pub mean: f64,
    /// 10th percentile over tokens.
    pub p10: f64,
    /// Tokens (taps × views × patches × frame pairs).
    pub tokens: usize,
}

fn stats(v: &mut [f32]) -> CosStats {
    if v.is_empty() {
        return CosStats::default();
    }
    v.sort_unstable_by(f32::total_cmp);
    CosStats {
        mean: v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64,
        p10: f64::from(v[(v.len() - 1) / 10]),
        tokens: v.len(),
    }
}

/// Depth decoded through the teacher's DPT head at one gap: AbsRel against the rendered depth.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct DepthRow {
    pub gap: usize,
    /// The teacher's own depth of the target frame (its S3DF decoded).
    pub teacher: f64,
    /// TFPNet's one-hop feature `G(S3DF(t), I(t+gap))` decoded.
    pub tfpnet: f64,
    /// The key frame's S3DF decoded (what reuse serves).
    pub reuse: f64,
    /// TFPNet's decoded depth against the teacher's, AbsRel.
    pub tfpnet_vs_teacher: f64,
    pub frames: usize,
}

/// `r3dp eval tfpnet`'s numbers.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TfpnetReport {
    /// The teacher evaluated against, and the one TFPNet was distilled from (cache keys).
    pub teacher_key: String,
    pub distilled_from: String,
    pub episodes: Vec<(String, u64)>,
    pub frames: usize,
    /// Per gap g: [TFPNet one hop `G(S3DF(t), I(t+g))`, reuse `S3DF(t)`, no key frame `G(0, I(t+g))`].
    pub gaps: Vec<(usize, [CosStats; 3])>,
    /// Per roll-out length n (chained R3DFs one control step apart, no rebase): [TFPNet, reuse].
    pub rollout: Vec<(usize, [CosStats; 2])>,
    pub depth: Vec<DepthRow>,
}

/// Options of [`evaluate`].
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub max_gap: usize,
    pub max_rollout: usize,
    /// Depth is decoded for every `depth_stride`-th key frame (the DPT head dominates the cost).
    pub depth_stride: usize,
    /// Gaps at which depth is decoded (the paper's Fig. 4: 1, 4, 8).
    pub depth_gaps: Vec<usize>,
    /// Pictures: folder and how many episodes get one (per depth gap).
    pub png: Option<(PathBuf, usize)>,
}

fn cos_vec(a: &Tensor, b: &Tensor) -> Result<Vec<f32>> {
    Ok(cosine(a, b)?.flatten_all()?.to_vec1::<f32>()?)
}

#[derive(Default)]
struct AbsRel {
    sum: f64,
    n: f64,
}

impl AbsRel {
    fn add(&mut self, pred: &[f32], gt: &[f32]) {
        for (&p, &g) in pred.iter().zip(gt) {
            if g > 0.0 {
                self.sum += f64::from((p - g).abs() / g);
                self.n += 1.0;
            }
        }
    }
    fn get(&self) -> f64 {
        if self.n == 0.0 {
            f64::NAN
        } else {
            self.sum / self.n
        }
    }
}

/// Evaluates TFPNet `weights` against its teacher `teacher` on the episodes `files` (every frame).
pub fn evaluate(
    weights: &Path,
    teacher_weights: &Path,
    files: &[PathBuf],
    cache: &Path,
    opts: &EvalOptions,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<TfpnetReport> {
    let (net, info) = load_weights(weights)?;
    let teacher = Teacher::load(teacher_weights)?;
    let set = data::load_geo(files, Split::All, 0, 1)?;
    let data = featured(&teacher, set, cache, &mut |_, _, _| {})?;
    let (v, h, w) = (data.set.views, data.set.height, data.set.width);
    let mut gap_cos: Vec<[Vec<f32>; 3]> = (0..opts.max_gap).map(|_| Default::default()).collect();
    let mut roll_cos: Vec<[Vec<f32>; 2]> =
        (0..opts.max_rollout).map(|_| Default::default()).collect();
    let mut depth: Vec<(usize, [AbsRel; 4], usize)> = opts
        .depth_gaps
        .iter()
        .map(|&g| (g, Default::default(), 0))
        .collect();
    let zero = data.target(0)?.zeros_like()?;
    let mut pictures = 0usize;
    for (e, r) in data.ranges.iter().enumerate() {
        let n = r.len();
        let imgs = (r.clone())
            .map(|i| {
                images(
                    &data.set.frames[i],
                    &data.set,
                    None::<(_, &mut rand_chacha::ChaCha8Rng)>,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let s3df: Vec<Tensor> = (r.clone()).map(|i| data.target(i)).collect::<Result<_>>()?;
        // No key frame: G(0, I), once per frame.
        let none: Vec<Vec<f32>> = (0..n)
            .map(|u| cos_vec(&net.forward(&zero, &imgs[u])?, &s3df[u]))
            .collect::<Result<_>>()?;
        for g in 1..=opts.max_gap {
            for t in 0..n.saturating_sub(g) {
                let u = t + g;
                let pred = net.forward(&s3df[t], &imgs[u])?;
                let c = &mut gap_cos[g - 1];
                c[0].extend(cos_vec(&pred, &s3df[u])?);
                c[1].extend(cos_vec(&s3df[t], &s3df[u])?);
                c[2].extend_from_slice(&none[u]);
            }
        }
        for t in 0..n {
            let mut prev = net.forward(&s3df[t], &imgs[t])?;
            for k in 1..=opts.max_rollout.min(n - 1 - t) {
                prev = net.forward(&prev, &imgs[t + k])?;
                let c = &mut roll_cos[k - 1];
                c[0].extend(cos_vec(&prev, &s3df[t + k])?);
                c[1].extend(cos_vec(&s3df[t], &s3df[t + k])?);
            }
        }
        let mut teacher_depth: std::collections::HashMap<usize, Vec<f32>> = Default::default();
        let decode = |f: &Tensor| -> Result<Vec<f32>> {
            Ok(teacher.depth(f, h, w)?.flatten_all()?.to_vec1::<f32>()?)
        };
        for (g, acc, count) in depth.iter_mut() {
            let g = *g;
            let picture_t = (pictures < opts.png.as_ref().map_or(0, |p| p.1) && n > 8)
                .then(|| 8usize.saturating_sub(g));
            for t in (0..n.saturating_sub(g))
                .filter(|t| t % opts.depth_stride.max(1) == 0 || Some(*t) == picture_t)
            {
                let u = t + g;
                let gt = &data.set.frames[r.start + u].depth;
                if let Entry::Vacant(e) = teacher_depth.entry(u) {
                    e.insert(decode(&s3df[u])?);
                }
                if let Entry::Vacant(e) = teacher_depth.entry(t) {
                    e.insert(decode(&s3df[t])?);
                }
                let td = &teacher_depth[&u];
                let fd = decode(&net.forward(&s3df[t], &imgs[u])?)?;
                acc[0].add(td, gt);
                acc[1].add(&fd, gt);
                acc[2].add(&teacher_depth[&t], gt);
                acc[3].add(&fd, td);
                *count += 1;
                if Some(t) == picture_t
                    && let Some((dir, _)) = &opts.png
                {
                    let f = &data.set.frames[r.start + u];
                    let path = dir.join(format!(
                        "{}-{}-f{:03}-gap{g}.png",
                        f.task, f.episode_seed, u
                    ));
                    crate::teacher::depth_strip(&path, f, &[td, &fd, gt], v, h, w)?;
                }
            }
        }
        if n > 8 && opts.png.is_some() {
            pictures += 1;
        }
        on_episode(e + 1, data.ranges.len());
    }
    Ok(TfpnetReport {
        teacher_key: teacher.key.clone(),
        distilled_from: info.teacher_key.clone(),
        episodes: data.set.episodes.clone(),
        frames: data.set.frames.len(),
        gaps: gap_cos
            .iter_mut()
            .enumerate()
            .map(|(i, c)| {
                (
                    i + 1,
                    [stats(&mut c[0]), stats(&mut c[1]), stats(&mut c[2])],
                )
            })
            .collect(),
        rollout: roll_cos
            .iter_mut()
            .enumerate()
            .filter(|(_, c)| !c[0].is_empty())
            .map(|(i, c)| (i + 1, [stats(&mut c[0]), stats(&mut c[1])]))
            .collect(),
        depth: depth
            .iter()
            .map(|(g, a, n)| DepthRow {
                gap: *g,
                teacher: a[0].get(),
                tfpnet: a[1].get(),
                reuse: a[2].get(),
                tfpnet_vs_teacher: a[3].get(),
                frames: *n,
            })
            .collect(),
    })
}

/// The report as Markdown tables.
pub fn markdown(r: &TfpnetReport) -> String {
    let mut s = String::from(
        "Cosine to the teacher's S3DF versus gap g (one hop from a true S3DF): mean / p10 over tokens.\n\n\
         | gap | TFPNet `G(S3DF(t), I(t+g))` | reuse `S3DF(t)` | no key frame `G(0, I(t+g))` | tokens |\n|---|---|---|---|---|\n",
    );
    for (g, m) in &r.gaps {
        s.push_str(&format!(
            "| {g} | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} / {:.3} | {} |\n",
            m[0].mean, m[0].p10, m[1].mean, m[1].p10, m[2].mean, m[2].p10, m[0].tokens
        ));
    }
    s.push_str(
        "\nVersus roll-out length n (chained R3DFs one control step apart from a key frame, no rebase):\n\n\
         | n | TFPNet | reuse | tokens |\n|---|---|---|---|\n",
    );
    for (n, m) in &r.rollout {
        s.push_str(&format!(
            "| {n} | {:.3} / {:.3} | {:.3} / {:.3} | {} |\n",
            m[0].mean, m[0].p10, m[1].mean, m[1].p10, m[0].tokens
        ));
    }
    s.push_str(
        "\nDepth decoded through the teacher's DPT head, AbsRel against the rendered depth (valid pixels):\n\n\
         | gap | teacher (own S3DF) | TFPNet (one hop) | reuse (key frame's S3DF) | TFPNet vs teacher depth | frames |\n|---|---|---|---|---|---|\n",
    );
    for d in &r.depth {
        s.push_str(&format!(
            "| {} | {:.4} | {:.4} | {:.4} | {:.4} | {} |\n",
            d.gap, d.teacher, d.tfpnet, d.reuse, d.tfpnet_vs_teacher, d.frames
        ));
    }
    s.push_str(&format!(
        "\n{} frames of {} episodes; teacher {}{}.\n",
        r.frames,
        r.episodes.len(),
        r.teacher_key,
        if r.teacher_key == r.distilled_from {
            String::new()
        } else {
            format!(
                " (**TFPNet was distilled from another teacher, {}**)",
                r.distilled_from
            )
        }
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;
    use r3dp_nn::gradcheck::{check, max_abs_diff, randn_f64, randn_var_f64};

    fn tiny(feature_dim: usize) -> TfpnetConfig {
        let mut c = preset("tiny", feature_dim, vec![1, 3]).unwrap();
        c.dino.native_grid = 4;
        c
    }

    /// The loss of a 3-step roll-out against central differences in f64, w.r.t. the key frame's
    /// feature, every frame's images and every parameter: the gradient flows through the chain
    /// `F̂ₖ = G(F̂ₖ₋₁, Iₖ)`. Odd (2×3) and even (2×2) patch grids.
    #[test]
    fn rollout_loss_gradients_match_finite_differences() {
        for (h, w) in [(28usize, 42usize), (28, 28)] {
            let p = (h / 14) * (w / 14);
            let vm = VarMap::new();
            let net = Tfpnet::new(
                &tiny(8),
                r3dp_nn::seeded_vars(4, &vm, DType::F64, &Device::Cpu),
            )
            .unwrap();
            let key = randn_var_f64(5, &[2, 2, p, 8]);
            let imgs: Vec<Var> = (0..3)
                .map(|k| {
                    Var::from_tensor(&randn_f64(6 + k, &[2, 3, h, w]).affine(0.1, 0.5).unwrap())
                        .unwrap()
                })
                .collect();
            let targets: Vec<Tensor> = (0..3).map(|k| randn_f64(10 + k, &[2, 2, p, 8])).collect();
            let mut vars = vec![key];
            vars.extend(imgs);
            vars.extend(vm.all_vars());
            let r = check(
                |t| {
                    let imgs: Vec<Tensor> = t[1..4].to_vec();
                    rollout_loss(&net, &t[0], &imgs, &targets)
                        .map(|(l, _)| l)
                        .map_err(|e| candle_core::Error::Msg(e.to_string()))
                },
                &vars,
                3,
            )
            .unwrap();
            assert!(r.max_rel_err < 1e-4, "{h}×{w}: {r:?}");
        }
    }

    /// With `zero_heads` the untrained network is exactly *reuse* (its output is the previous
    /// feature, bit for bit), yet the heads get a gradient, so the first update leaves it.
    #[test]
    fn zero_heads_start_at_reuse_and_can_leave_it() {
        let (net, params) = build(&tiny(8), 3, true).unwrap();
        let prev = Tensor::randn(0f32, 1.0, (2, 2, 6, 8), &Device::Cpu).unwrap();
        let img = Tensor::rand(0f32, 1.0, (2, 3, 28, 42), &Device::Cpu).unwrap();
        let out = net.forward(&prev, &img).unwrap();
        let diff = |a: &Tensor, b: &Tensor| {
            let f64 = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
            max_abs_diff(&f64(a), &f64(b)).unwrap()
        };
        assert_eq!(diff(&out, &prev), 0.0);
        let target = Tensor::randn(0f32, 1.0, (2, 2, 6, 8), &Device::Cpu).unwrap();
        let grads = cosine_loss(&out, &target).unwrap().backward().unwrap();
        let head = params
            .iter()
            .find(|(k, _)| k.starts_with("heads.") && k.ends_with("weight"))
            .unwrap();
        let g = grads.get(head.1.as_tensor()).unwrap();
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0, "{}: no gradient", head.0);
        // Without zero heads the untrained network moves the feature.
        let (drawn, _) = build(&tiny(8), 3, false).unwrap();
        assert!(diff(&drawn.forward(&prev, &img).unwrap(), &prev) > 0.0);
    }

    #[test]
    fn cosine_by_hand() {
        // Two tokens: parallel (cos 1) and orthogonal (cos 0); the loss is mean(1 − cos) = 0.5.
        let a = Tensor::new(&[[[[1.0f32, 2.0], [1.0, 0.0]]]], &Device::Cpu).unwrap();
        let b = Tensor::new(&[[[[2.0f32, 4.0], [0.0, 3.0]]]], &Device::Cpu).unwrap();
        let c = cosine(&a, &b)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!((c[0] - 1.0).abs() < 1e-6 && c[1].abs() < 1e-6, "{c:?}");
        let l = cosine_loss(&a, &b).unwrap().to_scalar::<f32>().unwrap();
        assert!((l - 0.5).abs() < 1e-6, "{l}");
    }

    #[test]
    fn sequences_stay_in_one_episode_with_gaps_in_range() {
        let ranges = vec![0..5, 5..40, 40..43];
        let seq = SequenceConfig {
            frames: 4,
            max_gap: 8,
        };
        for draw in 0..200 {
            let idx = sample(&mut stream(1, "sequence", draw), &ranges, &seq).unwrap();
            assert_eq!(idx.len(), 4);
            let r = ranges.iter().find(|r| r.contains(&idx[0])).unwrap();
            for pair in idx.windows(2) {
                assert!((1..=8).contains(&(pair[1] - pair[0])), "{idx:?}");
            }
            assert!(r.contains(idx.last().unwrap()), "{idx:?} leaves {r:?}");
        }
        let e = sample(
            &mut stream(1, "sequence", 0),
            std::slice::from_ref(&(0..3)),
            &seq,
        )
        .unwrap_err();
        assert!(e.to_string().contains("longest 3 frames"), "{e}");
    }

    #[test]
    fn configs_are_checked() {
        let bad = TfpnetJob::parse(Path::new("t.toml"), "job = \"vggt\"").unwrap_err();
        assert!(bad.to_string().contains("tfpnet"), "{bad}");
        let bad = TfpnetJob::parse(Path::new("t.toml"), "[sequence]\nframes = 1").unwrap_err();
        assert!(bad.to_string().contains("frames must be 2"), "{bad}");
        let bad = TfpnetJob::parse(Path::new("t.toml"), "[sequence]\nfrmes = 4").unwrap_err();
        assert!(bad.to_string().contains("frmes"), "{bad}");
        TfpnetJob::parse(Path::new("t.toml"), "").unwrap();
    }
}
