//! What every stage shares: models of the CPU presets, frame decoding, tensor (de)serialisation,
//! latency bookkeeping.

use crate::config::{Mode, PipelineArgs};
use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor};
use r3dp_models::policy::{EncoderConfig, HORIZON, ObsEncoder, Policy, Variant};
use r3dp_models::prope::Camera;
use r3dp_models::{conditional_unet1d, ddim, normalizer::MinMaxNormalizer, tfpnet, vggt};
use r3dp_schemas::{FrameHeader, PixelFormat, Stage, TensorHeader, WireHeader, clock};
use r3dp_telemetry::{Histograms, Memory};
use r3dp_transport::{Publisher, Received, SendReport};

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

/// VGGT with seeded weights.
pub fn vggt(a: &PipelineArgs) -> Result<vggt::Vggt> {
    Ok(vggt::Vggt::new(
        &vggt_config(),
        r3dp_nn::seeded_var_builder(a.seed ^ 0x5647, DType::F32, &Device::Cpu),
    )?)
}

/// TFPNet with seeded weights.
pub fn tfpnet(a: &PipelineArgs) -> Result<tfpnet::Tfpnet> {
    let (d, taps) = feature_shape();
    Ok(tfpnet::Tfpnet::new(
        &tfpnet::Config::cpu_small(d, taps),
        r3dp_nn::seeded_var_builder(a.seed ^ 0x5446, DType::F32, &Device::Cpu),
    )?)
}

/// The encoder variant a mode runs by default.
pub fn variant(a: &PipelineArgs) -> Variant {
    match a.mode {
        Mode::Naive => Variant::DpVggt,
        Mode::Realtime | Mode::Lockstep | Mode::Inline => Variant::R3dp,
    }
}

/// The observation encoder with seeded weights.
pub fn encoder(a: &PipelineArgs) -> Result<ObsEncoder> {
    let (d, taps) = feature_shape();
    let cfg = EncoderConfig {
        variant: variant(a),
        views: a.views as usize,
        resnet_width: 16,
        fuse_dim: 64,
        fuse_heads: 2,
        feature_dim: d,
        num_taps: taps.len(),
    };
    Ok(ObsEncoder::new(
        &cfg,
        r3dp_nn::seeded_var_builder(a.seed ^ 0x454e, DType::F32, &Device::Cpu),
    )?)
}

/// The policy head with seeded weights; actions normalised in [−1, 1] per dimension.
pub fn policy(a: &PipelineArgs, embedding_dim: usize) -> Result<Policy> {
    let ad = a.action_dim as usize;
    let unet = conditional_unet1d::Config::cpu_small(ad, embedding_dim + a.proprio_dim as usize);
    let norm = MinMaxNormalizer::from_limits(&vec![-1.0; ad], &vec![1.0; ad])?;
    Ok(Policy::new(
        &unet,
        ddim::Config::default(),
        norm,
        HORIZON,
        r3dp_nn::seeded_var_builder(a.seed ^ 0x504f, DType::F32, &Device::Cpu),
    )?)
}

/// Checks that a frame fits the loaded models: a mismatch is an input error for that frame only.
pub fn check_frame(a: &PipelineArgs, h: &FrameHeader) -> Result<()> {
    ensure!(
        h.num_views == a.views
            && h.height == a.height
            && h.width == a.width
            && h.proprio_len == a.proprio_dim,
        "frame {}: {} views of {}×{} with {} proprio values; the models expect {} views of {}×{} with {}",
        h.frame_id,
        h.num_views,
        h.height,
        h.width,
        h.proprio_len,
        a.views,
        a.height,
        a.width,
        a.proprio_dim
    );
    Ok(())
}

/// The frame's images as `(V, 3, H, W)` f32 in [0, 1]. One copy (u8 → f32 into candle's storage) is
/// unavoidable: candle owns its tensors.
pub fn images(h: &FrameHeader, payload: &[u8]) -> Result<Tensor> {
    let (v, hh, ww) = (h.num_views as usize, h.height as usize, h.width as usize);
    let px = &payload[..h.pixel_bytes()];
    let planar: Vec<f32> = match PixelFormat::from_u32(h.pixel_format) {
        Some(PixelFormat::Rgb8Planar) => px.iter().map(|&b| f32::from(b) / 255.0).collect(),
        Some(PixelFormat::Rgb8) => {
            let mut out = vec![0f32; px.len()];
            for view in 0..v {
                for c in 0..3 {
                    for i in 0..hh * ww {
                        out[(view * 3 + c) * hh * ww + i] =
                            f32::from(px[(view * hh * ww + i) * 3 + c]) / 255.0;
                    }
                }
            }
            out
        }
        None => anyhow::bail!(
            "frame {}: unknown pixel format {}",
            h.frame_id,
            h.pixel_format
        ),
    };
    Ok(Tensor::from_vec(planar, (v, 3, hh, ww), &Device::Cpu)?)
}

/// The frame's proprioception.
pub fn proprio(h: &FrameHeader, payload: &[u8]) -> Vec<f32> {
    let off = h.proprio_offset();
    payload[off..off + 4 * h.proprio_len as usize]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect()
}

/// Each view's camera.
pub fn cameras(h: &FrameHeader) -> Vec<Camera> {
    (0..h.num_views as usize)
        .map(|v| Camera {
            k: h.k(v),
            t_cw: h.t_cw(v),
        })
        .collect()
}

/// The S3DF of one frame: VGGT's aggregator outputs at the `taps`, patch tokens only,
/// `(taps, V, P, 2C)`.
pub fn s3df(model: &vggt::Vggt, images: &Tensor, taps: &[usize]) -> Result<Tensor> {
    let tokens = model.aggregator.forward(images, taps)?.layers;
    let patches = tokens
        .values()
        .map(|t| t.narrow(1, vggt::PATCH_START_IDX, t.dim(1)? - vggt::PATCH_START_IDX))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(Tensor::stack(&patches, 0)?)
}

/// Sends `t` (f32) with `header` (its kind, frame ids and stage times set by the caller).
pub fn send_tensor(
    publisher: &mut Publisher<TensorHeader>,
    mut header: TensorHeader,
    t: &Tensor,
) -> Result<()> {
    header.dtype = r3dp_schemas::DType::F32 as u32;
    header.set_shape(t.dims());
    let data = t.flatten_all()?.to_vec1::<f32>()?;
    let mut loan = publisher.loan(data.len() * 4)?;
    // One copy from candle's storage into shared memory; the consumer reads it in place.
    loan.payload_f32_mut()?.copy_from_slice(&data);
    *loan.header_mut() = header;
    sent(loan.send())
}

/// A send's outcome for a stage loop: a lossless send abandoned because shutdown was requested is
/// not an error — the loop sees the request next and exits through its normal path, so it still
/// writes its histograms and exits 0.
pub fn sent(r: r3dp_transport::Result<SendReport>) -> Result<()> {
    match r {
        Ok(_) => Ok(()),
        Err(r3dp_transport::Error::Interrupted { service }) => {
            tracing::debug!(%service, "send abandoned at shutdown");
            Ok(())
        }
        Err(e) => Err(e.into()),
    }
}

/// A received tensor as a candle tensor (one copy out of shared memory into candle's storage).
pub fn read_tensor(r: &Received<TensorHeader>) -> Result<Tensor> {
    let dims: Vec<usize> = r.header().dims().iter().map(|&d| d as usize).collect();
    Ok(Tensor::from_slice(r.payload_f32()?, dims, &Device::Cpu)?)
}

/// Largest payload of a feature tensor.
pub fn feature_bytes(a: &PipelineArgs) -> usize {
    let (d, taps) = feature_shape();
    taps.len() * a.views as usize * (a.height as usize / 14) * (a.width as usize / 14) * d * 4
}

/// Per-stage latency histograms, written to `<out>/<stage>.json` at the end, and the health
/// heartbeat `<out>/health/<stage>.json`, rewritten (atomically) at least every 500 ms *from the stage's
/// own loop* — so a stage stuck in a computation stops heartbeating, which the supervisor can read.
pub struct Latency {
    stage: &'static str,
    pub hist: Histograms,
    /// Outputs produced.
    pub produced: u64,
    /// Inputs rejected as malformed or not fitting the models.
    pub rejected: u64,
    /// Outputs finished later than one control period after capture.
    pub deadline_misses: u64,
    /// Inputs lost before this stage read them (queue overflow), from the subscriber's sequence gaps.
    pub dropped: u64,
    period_ns: u64,
    crash_after: Option<u64>,
    hang_after: Option<u64>,
    health: std::path::PathBuf,
    last_beat: std::time::Instant,
    started: std::time::Instant,
    shm_prefix: String,
    /// Memory once the stage is ready (models built, ports open) and once warmed up.
    mem_start: Option<Memory>,
    mem_warm: Option<Memory>,
}

/// When the "warm" memory sample is taken: by then every buffer a stage grows on its first frames
/// (candle's scratch tensors, histogram buckets, the loaned chunks touched) has been grown.
const WARMUP: std::time::Duration = std::time::Duration::from_secs(60);

impl Latency {
    /// Bookkeeping of `stage` for the pipeline `a`; writes the first heartbeat.
    pub fn new(stage: &'static str, a: &PipelineArgs) -> Self {
        let mut l = Self {
            stage,
            hist: Histograms::new(),
            produced: 0,
            rejected: 0,
            deadline_misses: 0,
            dropped: 0,
            period_ns: (1e9 / a.rate_hz) as u64,
            crash_after: a.fault_crash_after,
            hang_after: a.fault_hang_after,
            health: a.out.join("health").join(format!("{stage}.json")),
            last_beat: std::time::Instant::now(),
            started: std::time::Instant::now(),
            shm_prefix: a
                .ns()
                .map(|ns| r3dp_transport::Transport::shm_prefix(&ns))
                .unwrap_or_default(),
            mem_start: None,
            mem_warm: None,
        };
        l.mem_start = Memory::sample(&l.shm_prefix);
        l.beat();
        l
    }

    fn beat(&mut self) {
        let mut json = format!(
            "{{\"stage\":\"{}\",\"pid\":{},\"t_ns\":{},\"uptime_s\":{:.1},\"produced\":{},\"rejected\":{},\"deadline_misses\":{},\"dropped\":{}",
            self.stage,
            std::process::id(),
            clock::monotonic_ns(),
            self.started.elapsed().as_secs_f64(),
            self.produced,
            self.rejected,
            self.deadline_misses,
            self.dropped
        );
        // ~0.1 ms for status + smaps, twice a second: negligible beside a frame.
        let now = Memory::sample(&self.shm_prefix);
        if self.mem_warm.is_none() && self.started.elapsed() >= WARMUP {
            self.mem_warm = now;
        }
        for (prefix, m) in [
            ("", now),
            ("start_", self.mem_start),
            ("warm_", self.mem_warm),
        ] {
            if let Some(m) = m {
                json.push(',');
                json += &m.json_fields(prefix);
            }
        }
        json.push('}');
        if let Err(e) = r3dp_telemetry::write_atomic(&self.health, json.as_bytes()) {
            tracing::warn!(error = %e, "heartbeat not written");
        }
        self.last_beat = std::time::Instant::now();
    }

    /// Call once per loop iteration: heartbeats when 500 ms have passed (and applies injected faults).
    pub fn tick(&mut self) {
        if self.crash_after.is_some_and(|n| self.produced >= n) {
            tracing::error!(produced = self.produced, "fault injection: crashing");
            std::process::exit(3);
        }
        if self.hang_after.is_some_and(|n| self.produced >= n) {
            tracing::error!(produced = self.produced, "fault injection: hanging");
            loop {
                std::thread::sleep(std::time::Duration::from_secs(3600));
            }
        }
        if self.last_beat.elapsed() >= std::time::Duration::from_millis(500) {
            self.beat();
        }
    }

    /// Records queue wait (send → receive) for a received header.
    pub fn received<H: WireHeader>(&mut self, h: &H) {
        self.hist.record_ns(
            &format!("{}.queue_wait", self.stage),
            clock::monotonic_ns().saturating_sub(h.meta().t_send_ns),
        );
    }

    /// Records compute time since `t0_ns` and end-to-end since `capture_ns`, counts a deadline miss
    /// when end-to-end exceeds the control period; returns now.
    pub fn done(&mut self, t0_ns: u64, capture_ns: u64) -> u64 {
        let now = clock::monotonic_ns();
        let e2e = now.saturating_sub(capture_ns);
        self.hist.record_ns(
            &format!("{}.compute", self.stage),
            now.saturating_sub(t0_ns),
        );
        self.hist
            .record_ns(&format!("{}.end_to_end", self.stage), e2e);
        self.produced += 1;
        if e2e > self.period_ns {
            self.deadline_misses += 1;
        }
        now
    }

    /// Counts a rejected input and logs why.
    pub fn reject(&mut self, e: &anyhow::Error) {
        self.rejected += 1;
        tracing::error!(error = %e, rejected = self.rejected, "rejected frame");
    }

    /// Writes the histograms and a last heartbeat; prints the counters.
    pub fn finish(&mut self, a: &PipelineArgs) -> Result<()> {
        self.beat();
        println!(
            "{}: produced {}, rejected {}, deadline misses {}, dropped {}",
            self.stage, self.produced, self.rejected, self.deadline_misses, self.dropped
        );
        let p = a.out.join(format!("{}.json", self.stage));
        r3dp_telemetry::write_atomic(&p, self.hist.to_json().as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        Ok(())
    }
}

/// Marks stage `s` done now in a tensor header.
pub fn stamp(h: &mut TensorHeader, s: Stage, now: u64) {
    h.stage_done_ns[s as usize] = now;
}
