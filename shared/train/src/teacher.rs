//! The slow system's teacher: VGGT (aggregator, DPT depth head, DPT point head) trained on the
//! simulator's rendered depth and point maps, with VGGT's confidence-weighted regression losses;
//! and its evaluation (depth AbsRel, δ < 1.25, point error) against two baselines.
//!
//! Choices where VGGT's recipe does not fit one static, calibrated rig (README § Training):
//! - no GT scale normalisation: the rig is metric and fixed, so depth and points are in metres
//!   (VGGT divides by the mean point distance, ≈ 0.8 m here, nearly constant across frames);
//! - no 98 % quantile filter and no ±100 clamps: rendered ground truth has no outliers;
//! - the point head uses the same unweighted 4-scale gradient term as depth (VGGT's code leaves the
//!   point loss disabled; its commented alternative is the "normal" term);
//! - colour jitter only, no crops: a crop would change the intrinsics the services run with.

use crate::checkpoint::Sidecar;
use crate::data::{self, ColorJitter, GeoFrame, GeoSet, Shuffler, Split};
pub use crate::run::{LogConfig, OptimConfig, Progress, RunOptions, Summary};
use crate::{Error, Result, run, stream, write_atomic};
use candle_core::{DType, Device, Tensor, Var};
use r3dp_models::vggt::{Config as VggtConfig, Vggt};
use std::path::{Path, PathBuf};

/// The job name in configs and checkpoints.
pub const JOB: &str = "vggt";

/// `configs/train/vggt.toml`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VggtJob {
    /// Must be "vggt".
    pub job: String,
    /// Seeds the initial weights, the shuffling and the augmentation.
    pub seed: u64,
    /// Threads for the kernels (0 = every core).
    pub threads: usize,
    pub data: DataConfig,
    pub model: ModelConfig,
    pub optim: OptimConfig,
    pub loss: LossConfig,
    pub augment: ColorJitter,
    pub log: LogConfig,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Folder of `r3dp record` episodes (relative paths: to the working directory).
    pub episodes: PathBuf,
    /// Episodes with `seed % m == 0` are the validation split.
    pub validation_seed_modulo: u64,
    /// Every n-th frame of each episode.
    pub frame_stride: usize,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// `cpu-small` (the pipeline's VGGT) or `tiny` (tests).
    pub preset: String,
    /// Start from these exported teacher weights (`r3dp train export`, or a run's
    /// `teacher.safetensors`) instead of seeded random ones: every parameter must be there with its
    /// shape. The optimizer moments and the EMA start fresh.
    pub init: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// α of the −α·log(confidence) term (VGGT's code: 0.2).
    pub alpha: f64,
    /// Scales of the gradient term (strides 1, 2, 4, …).
    pub gradient_scales: usize,
    /// Weight of the point-map loss next to the depth loss.
    pub point_weight: f64,
    /// Weight of object pixels (blocks and grippers, from the id mask) in the confidence and
    /// regression terms, table and background 1; the terms are means under these weights. 1 is
    /// VGGT's loss. Objects are ~4 % of the valid pixels, and under the confidence term a pixel's
    /// gradient falls as its residual grows, so with 1 the table drowns them out (#15).
    pub object_weight: f64,
}

impl Default for VggtJob {
    fn default() -> Self {
        Self {
            job: JOB.into(),
            seed: 0,
            threads: 0,
            data: DataConfig::default(),
            model: ModelConfig::default(),
            optim: OptimConfig::default(),
            loss: LossConfig::default(),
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
            frame_stride: 1,
        }
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            preset: "cpu-small".into(),
            init: None,
        }
    }
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            alpha: 0.2,
            gradient_scales: 4,
            point_weight: 1.0,
            object_weight: 1.0,
        }
    }
}

impl VggtJob {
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
        if job.optim.steps == 0 || job.optim.batch == 0 {
            return Err(bad("optim.steps and optim.batch must be at least 1".into()));
        }
        if (job.optim.peak_lr.is_nan() || job.optim.peak_lr <= 0.0)
            || job.loss.gradient_scales > 8
            || job.loss.alpha < 0.0
            || (job.loss.object_weight.is_nan() || job.loss.object_weight <= 0.0)
        {
            return Err(bad(
                "optim.peak_lr must be > 0, loss.gradient_scales ≤ 8, loss.alpha ≥ 0, \
                 loss.object_weight > 0"
                    .into(),
            ));
        }
        preset(&job.model.preset).map_err(|e| bad(e.to_string()))?;
        Ok(job)
    }
}

/// The architecture of a preset, with the point head.
pub fn preset(name: &str) -> Result<VggtConfig> {
    let mut cfg = match name {
        "cpu-small" => VggtConfig::cpu_small(),
        "tiny" => {
            let mut c = VggtConfig::cpu_small();
            c.embed_dim = 32;
            c.depth = 2;
            c.num_heads = 1;
            c.dino.embed_dim = 32;
            c.dino.depth = 1;
            c.dino.num_heads = 1;
            c.dino.native_grid = 8;
            c.dpt_features = 8;
            c.dpt_out_channels = [4, 8, 8, 8];
            c.dpt_taps = [0, 0, 1, 1];
            c
        }
        other => {
            return Err(Error::Invalid(format!(
                "model.preset = {other:?}; the presets are \"cpu-small\" and \"tiny\""
            )));
        }
    };
    cfg.point_head = true;
    Ok(cfg)
}

/// One frame as the network's input and targets.
struct Batch {
    images: Tensor,
    depth: Tensor,
    points: Tensor,
    /// 1 where the depth is valid.
    mask: Tensor,
    /// `mask`, with object pixels at `object_weight`.
    weight: Tensor,
    /// 1 on valid object pixels.
    objects: Tensor,
}

fn batch(
    f: &GeoFrame,
    set: &GeoSet,
    jitter: Option<(&ColorJitter, u64, u64)>,
    object_weight: f64,
) -> Result<Batch> {
    let (v, h, w) = (set.views, set.height, set.width);
    let rgb = match jitter {
        Some((j, seed, draw)) => j.apply(&f.rgb, v, Some(&mut stream(seed, "jitter", draw))),
        None => ColorJitter::default().apply(&f.rgb, v, None::<&mut rand_chacha::ChaCha8Rng>),
    };
    let mask: Vec<f32> = f.depth.iter().map(|&d| f32::from(d > 0.0)).collect();
    let objects: Vec<f32> = (mask.iter().zip(&f.ids))
        .map(|(&m, &id)| if is_object(id) { m } else { 0.0 })
        .collect();
    let weight: Vec<f32> = (mask.iter().zip(&objects))
        .map(|(&m, &o)| if o > 0.0 { object_weight as f32 } else { m })
        .collect();
    Ok(Batch {
        images: data::tensor(rgb, &[v, 3, h, w])?,
        depth: data::tensor(f.depth.clone(), &[v, h, w])?,
        points: data::tensor(f.points_in_view0(h, w), &[v, h, w, 3])?,
        mask: data::tensor(mask, &[v, h, w])?,
        weight: data::tensor(weight, &[v, h, w])?,
        objects: data::tensor(objects, &[v, h, w])?,
    })
}

/// The loss terms of one frame.
#[derive(Debug, Clone, Copy, Default)]
pub struct Terms {
    pub depth_conf: f64,
    pub depth_reg: f64,
    pub depth_grad: f64,
    pub point_conf: f64,
    pub point_reg: f64,
    pub point_grad: f64,
    /// Depth AbsRel over the frame's valid pixels (a diagnostic, not a loss term).
    pub abs_rel: f64,
    /// Depth AbsRel over its object pixels (0 when it has none).
    pub object_abs_rel: f64,
}

const TERMS: [&str; 8] = [
    "depth_conf",
    "depth_reg",
    "depth_grad",
    "point_conf",
    "point_reg",
    "point_grad",
    "abs_rel",
    "object_abs_rel",
];

impl Terms {
    fn to_vec(self) -> Vec<f64> {
        vec![
            self.depth_conf,
            self.depth_reg,
            self.depth_grad,
            self.point_conf,
            self.point_reg,
            self.point_grad,
            self.abs_rel,
            self.object_abs_rel,
        ]
    }

    fn add(&mut self, o: &Terms, k: f64) {
        self.depth_conf += k * o.depth_conf;
        self.depth_reg += k * o.depth_reg;
        self.depth_grad += k * o.depth_grad;
        self.point_conf += k * o.point_conf;
        self.point_reg += k * o.point_reg;
        self.point_grad += k * o.point_grad;
        self.abs_rel += k * o.abs_rel;
        self.object_abs_rel += k * o.object_abs_rel;
    }
}

/// A scalar tensor's value as f64, whatever its float type.
fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// Every `stride`-th index of `n`, as a tensor for `index_select`.
fn strided(n: usize, stride: usize) -> Result<Tensor> {
    let idx: Vec<u32> = (0..n).step_by(stride).map(|i| i as u32).collect();
    Ok(Tensor::new(idx, &Device::Cpu)?)
}

/// VGGT's gradient term ("grad", not confidence-weighted) at `scales` strides: the mean absolute
/// difference of neighbouring residuals along W and H over valid pairs, divided by the valid
/// elements (× channels), averaged over scales. `diff` `[S, H, W, C]`, `mask` `[S, H, W]`.
fn gradient_loss(diff: &Tensor, mask: &Tensor, scales: usize) -> Result<Tensor> {
    let (_, h, w, c) = diff.dims4()?;
    let mut total: Option<Tensor> = None;
    let mut n = 0usize;
    for s in 0..scales {
        let st = 1usize << s;
        if h.div_ceil(st) < 2 || w.div_ceil(st) < 2 {
            break;
        }
        let (ih, iw) = (strided(h, st)?, strided(w, st)?);
        let d = diff.index_select(&ih, 1)?.index_select(&iw, 2)?;
        let m = mask.index_select(&ih, 1)?.index_select(&iw, 2)?;
        let md = m.unsqueeze(3)?;
        let d = d.broadcast_mul(&md)?;
        let (hh, ww) = (d.dim(1)?, d.dim(2)?);
        let mx = (m.narrow(2, 1, ww - 1)? * m.narrow(2, 0, ww - 1)?)?.unsqueeze(3)?;
        let my = (m.narrow(1, 1, hh - 1)? * m.narrow(1, 0, hh - 1)?)?.unsqueeze(3)?;
        let gx = (d.narrow(2, 1, ww - 1)? - d.narrow(2, 0, ww - 1)?)?
            .abs()?
            .broadcast_mul(&mx)?;
        let gy = (d.narrow(1, 1, hh - 1)? - d.narrow(1, 0, hh - 1)?)?
            .abs()?
            .broadcast_mul(&my)?;
        let count = scalar(&m.sum_all()?)? * c as f64;
        if count == 0.0 {
            continue;
        }
        let term = ((gx.sum_all()? + gy.sum_all()?)? / count)?;
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
        n += 1;
    }
    match total {
        Some(t) => Ok((t / n as f64)?),
        None => Ok(diff.sum_all()?.zeros_like()?),
    }
}

/// The confidence-weighted regression loss of one output: `mean(r·C − α·log C)`,
/// `mean(r)` and the gradient term; `r` the per-pixel L2 residual. The means are over valid
/// pixels under `weight` (the mask, or the mask with objects up-weighted); the gradient term
/// reads the plain `mask`.
fn regression(
    pred: &Tensor,
    gt: &Tensor,
    conf: &Tensor,
    mask: &Tensor,
    weight: &Tensor,
    cfg: &LossConfig,
) -> Result<(Tensor, Tensor, Tensor)> {
    let n = scalar(&weight.sum_all()?)?.max(1.0);
    let diff = (pred - gt)?;
    // ‖·‖₂ over channels; the 1e-12 keeps the derivative finite at a zero residual.
    let r = (diff.sqr()?.sum(3)? + 1e-12)?.sqrt()?;
    let conf_term = ((r.mul(conf)? - (conf.log()? * cfg.alpha)?)? * weight)?.sum_all()?;
    let loss_conf = (conf_term / n)?;
    let loss_reg = ((r * weight)?.sum_all()? / n)?;
    let loss_grad = gradient_loss(&diff, mask, cfg.gradient_scales)?;
    Ok((loss_conf, loss_reg, loss_grad))
}

/// Mean `|d̂ − d| / d` over the pixels where `mask` is 1 (0 when there are none); not tracked.
fn abs_rel(pred: &Tensor, gt: &Tensor, mask: &Tensor) -> Result<f64> {
    let n = scalar(&mask.sum_all()?)?;
    if n == 0.0 {
        return Ok(0.0);
    }
    let pred = pred.detach().reshape(gt.shape())?;
    // Invalid pixels have d = 0: divide by 1 there; the mask zeroes them.
    let safe = (gt + mask.affine(-1.0, 1.0)?)?;
    let rel = ((pred - gt)?.abs()? / safe)?;
    Ok(scalar(&(rel * mask)?.sum_all()?)? / n)
}

/// The teacher's loss on one frame: depth (conf + reg + grad) + point_weight · points (the same).
fn frame_loss(net: &Vggt, b: &Batch, cfg: &LossConfig) -> Result<(Tensor, Terms)> {
    let out = net.forward_with_points(&b.images, &[])?;
    let (pts, pconf) = out.points.expect("a teacher has a point head");
    let (dc, dr, dg) = regression(
        &out.depth.unsqueeze(3)?,
        &b.depth.unsqueeze(3)?,
        &out.depth_conf,
        &b.mask,
        &b.weight,
        cfg,
    )?;
    let (pc, pr, pg) = regression(&pts, &b.points, &pconf, &b.mask, &b.weight, cfg)?;
    let depth = ((&dc + &dr)? + &dg)?;
    let point = ((&pc + &pr)? + &pg)?;
    let loss = (depth + (point * cfg.point_weight)?)?;
    let s = scalar;
    let terms = Terms {
        depth_conf: s(&dc)?,
        depth_reg: s(&dr)?,
        depth_grad: s(&dg)?,
        point_conf: s(&pc)?,
        point_reg: s(&pr)?,
        point_grad: s(&pg)?,
        abs_rel: abs_rel(&out.depth, &b.depth, &b.mask)?,
        object_abs_rel: abs_rel(&out.depth, &b.depth, &b.objects)?,
    };
    Ok((loss, terms))
}

/// Builds the teacher with seeded initial weights; its parameters by name.
pub fn build(cfg: &VggtConfig, seed: u64) -> Result<(Vggt, Vec<(String, Var)>)> {
    run::seeded_params(seed, |vb| Vggt::new(cfg, vb))
}

/// The teacher's half of the loop: one two-view frame per sample.
struct TeacherTask<'a> {
    job: &'a VggtJob,
    cfg: VggtConfig,
    net: Vggt,
    train: GeoSet,
    val: Option<GeoSet>,
    shuffler: Shuffler,
}

impl run::Task for TeacherTask<'_> {
    fn loss(&mut self, draw: u64) -> Result<(Tensor, Vec<f64>)> {
        let f = &self.train.frames[self.shuffler.get(draw)];
        let job = self.job;
        let b = batch(
            f,
            &self.train,
            Some((&job.augment, job.seed, draw)),
            job.loss.object_weight,
        )?;
        let (l, t) = frame_loss(&self.net, &b, &job.loss)?;
        Ok((l, t.to_vec()))
    }

    fn validate(&mut self) -> Result<Option<(f64, Vec<f64>)>> {
        match &self.val {
            None => Ok(None),
            Some(vs) => {
                let (l, t) = validation_loss(&self.net, vs, self.job)?;
                Ok(Some((l, t.to_vec())))
            }
        }
    }

    fn describe(&self, weights: &Path, side: &Sidecar) -> Result<()> {
        write_weights_sidecar(weights, &self.cfg, side)
    }
}

/// Trains (or resumes) the teacher described by `job` into `out`.
pub fn train(
    job: &VggtJob,
    out: &Path,
    opts: &RunOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<Summary> {
    let files = data::list_episodes(&job.data.episodes)?;
    let data_hash = data::hash_files(&files)?;
    let m = job.data.validation_seed_modulo;
    let train = data::load_geo(&files, Split::Train, m, job.data.frame_stride)?;
    let val = data::load_geo(&files, Split::Validation, m, job.data.frame_stride).ok();
    let cfg = preset(&job.model.preset)?;
    let (net, params) = build(&cfg, job.seed)?;
    if let Some(init) = &job.model.init {
        run::init_from(&params, init)?;
    }
    let spec = run::Spec::new(JOB, job, job.seed, data_hash, &job.optim, &job.log, &TERMS);
    let shuffler = Shuffler::new(job.seed, train.frames.len());
    let mut task = TeacherTask {
        job,
        cfg,
        net,
        train,
        val,
        shuffler,
    };
    run::train(&spec, params, &mut task, out, opts, progress)
}

/// The mean loss over the first `log.validation_frames` validation frames (raw weights, as
/// Diffusion Policy validates; no augmentation, no gradient).
fn validation_loss(net: &Vggt, set: &GeoSet, job: &VggtJob) -> Result<(f64, Terms)> {
    let n = job.log.validation_frames.min(set.frames.len()).max(1);
    let mut sum = 0.0;
    let mut terms = Terms::default();
    // Spread the frames over the split rather than taking one episode's first frames.
    let step = (set.frames.len() / n).max(1);
    for f in set.frames.iter().step_by(step).take(n) {
        let b = batch(f, set, None, job.loss.object_weight)?;
        let (l, t) = frame_loss(net, &b, &job.loss)?;
        sum += scalar(&l.detach())?;
        terms.add(&t, 1.0 / n as f64);
    }
    Ok((sum / n as f64, terms))
}

/// What the exported weights are: `<weights>.json` beside them.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct WeightsInfo {
    pub job: String,
    pub dpt_taps: [usize; 4],
    /// The run that made it.
    #[serde(flatten)]
    pub provenance: crate::run::Provenance,
}

fn info_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

fn write_weights_sidecar(weights: &Path, cfg: &VggtConfig, side: &Sidecar) -> Result<()> {
    let info = WeightsInfo {
        job: side.job.clone(),
        dpt_taps: cfg.dpt_taps,
        provenance: crate::run::Provenance::of(side),
    };
    write_atomic(
        &info_path(weights),
        &serde_json::to_vec_pretty(&info).expect("serialises"),
    )
}

/// Loads exported teacher weights (architecture from the shapes, DPT taps from the `.json` beside
/// them), with the point head when `points` and the file has one.
pub fn load_weights(weights: &Path, points: bool) -> Result<(Vggt, WeightsInfo)> {
    let info: WeightsInfo = run::read_description(weights, "teacher")?;
    let (_, shapes) = r3dp_models::checkpoint::shapes(weights)?;
    let mut cfg = VggtConfig::from_shapes(&shapes, info.dpt_taps)?;
    cfg.point_head = points && shapes.contains_key("point_head.projects.0.weight");
    let (net, _) = Vggt::load(weights, &cfg)?;
    Ok((net, info))
}

// ---------------------------------------------------------------------------------------------
// Evaluation.

/// Accumulated metrics over a set of pixels.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Metrics {
    pub pixels: u64,
    pub abs_rel: f64,
    pub delta_1_25: f64,
    /// Mean point error, mm.
    pub point_mm: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    n: u64,
    abs_rel: f64,
    delta: u64,
    point: f64,
}

impl Acc {
    fn add(&mut self, d_pred: f32, d_gt: f32, p_err: f64) {
        let (p, g) = (f64::from(d_pred.max(1e-6)), f64::from(d_gt));
        self.n += 1;
        self.abs_rel += (p - g).abs() / g;
        self.delta += u64::from((p / g).max(g / p) < 1.25);
        self.point += p_err;
    }

    fn finish(&self) -> Metrics {
        let n = self.n.max(1) as f64;
        Metrics {
            pixels: self.n,
            abs_rel: self.abs_rel / n,
            delta_1_25: self.delta as f64 / n,
            point_mm: 1000.0 * self.point / n,
        }
    }
}

/// One method's metrics over all valid pixels and over object pixels (blocks and grippers).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct MethodMetrics {
    pub all: Metrics,
    pub objects: Metrics,
}

/// The evaluation table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalReport {
    pub frames: usize,
    pub episodes: Vec<(String, u64)>,
    /// (method, metrics): the trained teacher, the per-pixel-mean baseline, random weights.
    pub methods: Vec<(String, MethodMetrics)>,
}

/// Object pixels: blocks and grippers.
fn is_object(id: u8) -> bool {
    id >= r3dp_sim::render::ids::BLOCK
}

/// Per-pixel mean depth of the training frames (`[V, H, W]`, 0 where never valid).
pub fn mean_depth(set: &GeoSet) -> Vec<f32> {
    let n = set.views * set.height * set.width;
    let (mut sum, mut cnt) = (vec![0.0f64; n], vec![0u32; n]);
    for f in &set.frames {
        for (i, &d) in f.depth.iter().enumerate() {
            if d > 0.0 {
                sum[i] += f64::from(d);
                cnt[i] += 1;
            }
        }
    }
    sum.iter()
        .zip(&cnt)
        .map(|(&s, &c)| {
            if c > 0 {
                (s / f64::from(c)) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// A method's depth `[V·H·W]` and points `[V·H·W·3]` for one frame.
type Prediction = (Vec<f32>, Vec<f32>);

fn predict(net: &Vggt, f: &GeoFrame, set: &GeoSet) -> Result<Prediction> {
    let b = batch(f, set, None, 1.0)?;
    let out = net.forward_with_points(&b.images, &[])?;
    let depth = out.depth.flatten_all()?.to_vec1::<f32>()?;
    let pts = out
        .points
        .expect("built with a point head")
        .0
        .flatten_all()?
        .to_vec1::<f32>()?;
    Ok((depth, pts))
}

/// Evaluates `weights` on the frames of `eval_files`, next to the per-pixel mean depth of
/// `train_files` (its points unprojected through the true cameras) and the same architecture with
/// seeded random weights. Writes depth pictures of `pictures` frames to `png` if given.
pub fn evaluate(
    weights: &Path,
    train_files: &[PathBuf],
    eval_files: &[PathBuf],
    stride: usize,
    png: Option<(&Path, usize)>,
) -> Result<EvalReport> {
    let (net, info) = load_weights(weights, true)?;
    if net.point_head.is_none() {
        return Err(Error::Checkpoint {
            path: weights.to_owned(),
            why: "has no point_head.* tensors; the evaluation needs the point head".into(),
        });
    }
    let mut rcfg = net.config().clone();
    rcfg.point_head = true;
    let (random, _) = build(&rcfg, 0)?;
    let train = data::load_geo(train_files, Split::All, 0, 1)?;
    let mean = mean_depth(&train);
    let eval = data::load_geo(eval_files, Split::All, 0, stride)?;
    if (eval.views, eval.height, eval.width) != (train.views, train.height, train.width) {
        return Err(Error::Data {
            path: eval_files[0].clone(),
            why: "the evaluation episodes' views or resolution differ from the training ones"
                .into(),
        });
    }
    let _ = info;
    let names = [
        "trained teacher",
        "per-pixel mean depth (train set)",
        "random weights",
    ];
    let mut acc = [[Acc::default(); 2]; 3];
    let (v, h, w) = (eval.views, eval.height, eval.width);
    let mut pictures = 0usize;
    // Pictures: spread over the evaluation set.
    let pic_every = png.map_or(usize::MAX, |(_, n)| (eval.frames.len() / n.max(1)).max(1));
    for (fi, f) in eval.frames.iter().enumerate() {
        let gt_pts = f.points_in_view0(h, w);
        let mut base = f.clone();
        base.depth = mean.clone();
        let base_pts = base.points_in_view0(h, w);
        let preds = [
            predict(&net, f, &eval)?,
            (mean.clone(), base_pts),
            predict(&random, f, &eval)?,
        ];
        for (m, (d, p)) in preds.iter().enumerate() {
            for i in 0..v * h * w {
                let g = f.depth[i];
                if g <= 0.0 {
                    continue;
                }
                let e = (0..3)
                    .map(|c| f64::from(p[3 * i + c] - gt_pts[3 * i + c]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                acc[m][0].add(d[i], g, e);
                if is_object(f.ids[i]) {
                    acc[m][1].add(d[i], g, e);
                }
            }
        }
        if let Some((dir, n)) = png
            && pictures < n
            && fi % pic_every == 0
        {
            let path = dir.join(format!(
                "{}-{:04}-f{:03}.png",
                f.task, f.episode_seed, f.frame
            ));
            depth_strip(&path, f, &[&f.depth, &preds[0].0, &mean], v, h, w)?;
            pictures += 1;
        }
    }
    Ok(EvalReport {
        frames: eval.frames.len(),
        episodes: eval.episodes.clone(),
        methods: names
            .iter()
            .zip(acc)
            .map(|(n, a)| {
                (
                    n.to_string(),
                    MethodMetrics {
                        all: a[0].finish(),
                        objects: a[1].finish(),
                    },
                )
            })
            .collect(),
    })
}

/// A perceptual colour ramp (a compact approximation of "turbo"), `t` in [0, 1].
pub fn colour(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = 0.135 + t * (4.6 - t * (42.3 - t * (130.6 - t * (150.6 - t * 59.3))));
    let g = 0.091 + t * (2.19 + t * (4.8 - t * (14.0 - t * (4.2 + t * 2.8))));
    let b = 0.107 + t * (12.6 - t * (60.6 - t * (110.4 - t * (89.9 - t * 27.3))));
    [r, g, b].map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// One PNG per frame: a row per view of [RGB | each of `maps`] (`[V·H·W]` depths: the teacher's
/// evaluation passes rendered | predicted | per-pixel mean), on the rendered depth's colour scale
/// (near = warm), black where the rendering has no depth.
pub(crate) fn depth_strip(
    path: &Path,
    f: &GeoFrame,
    maps: &[&[f32]],
    v: usize,
    h: usize,
    w: usize,
) -> Result<()> {
    let valid: Vec<f32> = f.depth.iter().copied().filter(|&d| d > 0.0).collect();
    let lo = valid.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = valid.iter().copied().fold(0.0f32, f32::max);
    let (ow, oh) = ((1 + maps.len()) * w, v * h);
    let mut img = vec![0u8; ow * oh * 3];
    let plane = h * w;
    for view in 0..v {
        for y in 0..h {
            for x in 0..w {
                let i = view * plane + y * w + x;
                let row = (view * h + y) * ow;
                for c in 0..3 {
                    img[(row + x) * 3 + c] = f.rgb[(view * 3 + c) * plane + y * w + x];
                }
                let gt_valid = f.depth[i] > 0.0;
                for (k, m) in maps.iter().enumerate() {
                    let px = if gt_valid {
                        colour(1.0 - (m[i] - lo) / (hi - lo).max(1e-6))
                    } else {
                        [0, 0, 0]
                    };
                    let o = (row + (k + 1) * w + x) * 3;
                    img[o..o + 3].copy_from_slice(&px);
                }
            }
        }
    }
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, ow as u32, oh as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc
            .write_header()
            .map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
        wr.write_image_data(&img)
            .map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
    }
    write_atomic(path, &buf)
}

/// The report as a Markdown table.
pub fn markdown(r: &EvalReport) -> String {
    let mut s = String::from(
        "| method | AbsRel (all) | δ<1.25 (all) | points mm (all) | AbsRel (objects) | δ<1.25 (objects) | points mm (objects) |\n|---|---|---|---|---|---|---|\n",
    );
    for (name, m) in &r.methods {
        s.push_str(&format!(
            "| {name} | {:.4} | {:.3} | {:.1} | {:.4} | {:.3} | {:.1} |\n",
            m.all.abs_rel,
            m.all.delta_1_25,
            m.all.point_mm,
            m.objects.abs_rel,
            m.objects.delta_1_25,
            m.objects.point_mm
        ));
    }
    let (all, obj) = r
        .methods
        .first()
        .map_or((0, 0), |(_, m)| (m.all.pixels, m.objects.pixels));
    s.push_str(&format!(
        "\n{} frames of {} episodes; {all} valid pixels, {obj} object pixels (blocks and grippers).\n",
        r.frames,
        r.episodes.len()
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use r3dp_nn::gradcheck::{check, randn_f64, randn_var_f64};

    /// The depth (C = 1) and point (C = 3) losses against central differences in f64, with a
    /// partly invalid mask, at odd and even sizes; gradients w.r.t. prediction and confidence.
    #[test]
    fn regression_loss_gradients_match_finite_differences() {
        let cfg = LossConfig::default();
        for (s, h, w) in [(2usize, 5usize, 7usize), (1, 8, 6)] {
            for c in [1usize, 3] {
                let pred = randn_var_f64(1, &[s, h, w, c]);
                let raw_conf = randn_var_f64(2, &[s, h, w]);
                let gt = randn_f64(3, &[s, h, w, c]);
                let mask: Vec<f64> = (0..s * h * w).map(|i| f64::from(i % 5 != 2)).collect();
                // Up-weighted "object" pixels, as `loss.object_weight` makes them.
                let weight: Vec<f64> = (mask.iter().enumerate())
                    .map(|(i, &m)| if i % 7 == 3 { 4.0 * m } else { m })
                    .collect();
                let mask = Tensor::from_vec(mask, (s, h, w), &Device::Cpu).unwrap();
                let weight = Tensor::from_vec(weight, (s, h, w), &Device::Cpu).unwrap();
                let f = |t: &[Tensor]| -> candle_core::Result<Tensor> {
                    let conf = (t[1].exp()? + 1.0)?;
                    let (a, b, g) = regression(&t[0], &gt, &conf, &mask, &weight, &cfg)
                        .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                    Tensor::stack(&[a, b, g], 0)
                };
                let rep = check(f, &[pred.clone(), raw_conf.clone()], 40).unwrap();
                assert!(rep.max_rel_err < 1e-5, "{s}×{h}×{w}×{c}: {rep:?}");
            }
        }
    }

    /// The gradient term by hand on a 1×2×3 depth map: |Δ| along W and H over valid pairs,
    /// divided by the valid pixels, at one scale.
    #[test]
    fn gradient_term_by_hand() {
        let d = Tensor::new(
            &[[[0.0f64], [1.0], [3.0]], [[2.0], [2.0], [7.0]]],
            &Device::Cpu,
        )
        .unwrap()
        .unsqueeze(0)
        .unwrap();
        let m = Tensor::new(&[[1.0f64, 1.0, 1.0], [1.0, 1.0, 0.0]], &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let g = scalar(&gradient_loss(&d, &m, 1).unwrap()).unwrap();
        // W: |1−0| + |3−1| + |2−2| (the pair with the invalid pixel is dropped) = 3;
        // H: |2−0| + |2−1| (the invalid column is dropped) = 3; 5 valid pixels.
        assert!((g - 6.0 / 5.0).abs() < 1e-12, "{g}");
    }
}
