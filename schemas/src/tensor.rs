//! Feature tensors: S3DF (slow encoder), R3DF (fast encoder) and fused embeddings (fuser).

use crate::{SchemaError, check_field, wire_header};
use iceoryx2::prelude::ZeroCopySend;

/// Highest tensor rank on the wire.
pub const MAX_RANK: usize = 6;
/// Most tap layers one tensor can carry (VGGT-1B uses four).
pub const MAX_TAPS: usize = 8;
/// Slots in [`TensorHeader::stage_done_ns`], indexed by [`Stage`].
pub const MAX_STAGES: usize = 8;
/// Frame id meaning "none" (e.g. no key frame yet).
pub const NO_FRAME: u64 = u64::MAX;
/// Largest payload a tensor header may describe (the largest real one, an S3DF of four taps at
/// 224 × 126, is about 10 MB).
const MAX_TENSOR_BYTES: u64 = 1 << 30;

/// Element type of a tensor payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DType {
    /// IEEE 754 binary32, little-endian. What every CPU model here produces.
    F32 = 1,
    /// IEEE 754 binary16.
    F16 = 2,
    /// bfloat16.
    Bf16 = 3,
    /// Unsigned byte.
    U8 = 4,
}

impl DType {
    /// Parses the wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::F32),
            2 => Some(Self::F16),
            3 => Some(Self::Bf16),
            4 => Some(Self::U8),
            _ => None,
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F16 | Self::Bf16 => 2,
            Self::U8 => 1,
        }
    }
}

/// What a tensor is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum TensorKind {
    /// Slow 3D-aware feature: VGGT aggregator outputs at the tap layers, `[taps, V, P, 2C]`.
    S3df = 1,
    /// Real-time 3D feature predicted by TFPNet, same shape as S3DF.
    R3df = 2,
    /// Fused observation embedding that conditions the policy.
    Fused = 3,
}

impl TensorKind {
    /// Parses the wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::S3df),
            2 => Some(Self::R3df),
            3 => Some(Self::Fused),
            _ => None,
        }
    }
}

/// Pipeline stages, the index into every `stage_done_ns` array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum Stage {
    /// Frame captured and published.
    Camera = 0,
    /// VGGT finished (S3DF).
    SlowEncoder = 1,
    /// TFPNet finished (R3DF).
    FastEncoder = 2,
    /// ResNet + MVFF finished (fused embedding).
    Fuser = 3,
    /// DDIM finished (action chunk).
    Policy = 4,
}

impl Stage {
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; 5] = [
        Stage::Camera,
        Stage::SlowEncoder,
        Stage::FastEncoder,
        Stage::Fuser,
        Stage::Policy,
    ];

    /// The service's name: its `r3dp` subcommand and its node `path` in a pipeline config.
    pub fn service_name(self) -> &'static str {
        match self {
            Stage::Camera => "camera",
            Stage::SlowEncoder => "slow-encoder",
            Stage::FastEncoder => "fast-encoder",
            Stage::Fuser => "fuser",
            Stage::Policy => "policy",
        }
    }

    /// The prefix of the stage's metrics (`fast_encoder.compute`) and its histogram file's stem.
    pub fn metric_name(self) -> &'static str {
        match self {
            Stage::Camera => "camera",
            Stage::SlowEncoder => "slow_encoder",
            Stage::FastEncoder => "fast_encoder",
            Stage::Fuser => "fuser",
            Stage::Policy => "policy",
        }
    }

    /// The stage whose service is called `name`.
    pub fn from_service_name(name: &str) -> Option<Stage> {
        Self::ALL.into_iter().find(|s| s.service_name() == name)
    }
}

/// Header of a feature tensor.
///
/// Payload: `shape[..rank]` elements of `dtype`, C-contiguous. For S3DF / R3DF the shape is
/// `[num_taps, V, P, 2C]` and `taps[..num_taps]` are the aggregator layer ids in that order.
/// `stage_done_ns[s]` is the CLOCK_MONOTONIC time stage `s` finished for this frame (0 = not run),
/// so any process can derive stage and end-to-end latency without clock sync on one host.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("r3dp.TensorHeader.v2")]
pub struct TensorHeader {
    /// Transport bookkeeping.
    pub meta: crate::MsgMeta,
    /// Frame this tensor was computed for.
    pub source_frame_id: u64,
    /// Key frame whose S3DF this tensor derives from ([`NO_FRAME`] if none).
    pub keyframe_id: u64,
    /// Capture time of the source frame, CLOCK_MONOTONIC ns.
    pub t_capture_ns: u64,
    /// The source frame's `FrameHeader::episode_seed` (what the policy's noise is drawn from).
    pub episode_seed: u64,
    /// Finish time per [`Stage`], CLOCK_MONOTONIC ns; 0 where the stage did not run.
    pub stage_done_ns: [u64; MAX_STAGES],
    /// A [`TensorKind`] as `u32`.
    pub kind: u32,
    /// A [`DType`] as `u32`.
    pub dtype: u32,
    /// Number of used entries in `shape`, 1..=[`MAX_RANK`].
    pub rank: u32,
    /// Number of used entries in `taps`, 0..=[`MAX_TAPS`].
    pub num_taps: u32,
    /// The source frame's `FrameHeader::episode_frame` (its observation index in the episode).
    pub episode_frame: u32,
    /// Zero: keeps the header free of padding (`bytemuck::Pod`).
    pub reserved: u32,
    /// Dimensions; entries past `rank` are 0.
    pub shape: [u32; MAX_RANK],
    /// Aggregator layer ids of the taps; entries past `num_taps` are 0.
    pub taps: [u32; MAX_TAPS],
}

wire_header!(TensorHeader);

impl TensorHeader {
    /// Sets `rank` and `shape` from a slice. Panics if `dims` is longer than [`MAX_RANK`] or a
    /// dimension exceeds `u32` — both programming errors, not input errors.
    pub fn set_shape(&mut self, dims: &[usize]) {
        assert!(dims.len() <= MAX_RANK, "rank {} > {MAX_RANK}", dims.len());
        self.shape = [0; MAX_RANK];
        for (s, &d) in self.shape.iter_mut().zip(dims) {
            *s = u32::try_from(d).expect("tensor dimension fits in u32");
        }
        self.rank = dims.len() as u32;
    }

    /// The used dimensions.
    pub fn dims(&self) -> &[u32] {
        &self.shape[..(self.rank as usize).min(MAX_RANK)]
    }

    /// Sets `num_taps` and `taps`. Panics past [`MAX_TAPS`] (a programming error).
    pub fn set_taps(&mut self, taps: &[u32]) {
        assert!(taps.len() <= MAX_TAPS, "{} taps > {MAX_TAPS}", taps.len());
        self.taps = [0; MAX_TAPS];
        self.taps[..taps.len()].copy_from_slice(taps);
        self.num_taps = taps.len() as u32;
    }

    /// The used taps.
    pub fn tap_ids(&self) -> &[u32] {
        &self.taps[..(self.num_taps as usize).min(MAX_TAPS)]
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.dims().iter().map(|&d| d as usize).product()
    }

    /// Checks every field's range (not the payload).
    pub fn validate(&self) -> Result<(), SchemaError> {
        const H: &str = "TensorHeader";
        check_field(
            TensorKind::from_u32(self.kind).is_some(),
            H,
            "kind",
            self.kind.into(),
            "expected 1 (S3DF), 2 (R3DF) or 3 (Fused)",
        )?;
        check_field(
            DType::from_u32(self.dtype).is_some(),
            H,
            "dtype",
            self.dtype.into(),
            "expected 1 (f32), 2 (f16), 3 (bf16) or 4 (u8)",
        )?;
        check_field(
            (1..=MAX_RANK as u32).contains(&self.rank),
            H,
            "rank",
            self.rank.into(),
            "expected 1..=6",
        )?;
        check_field(
            self.dims().iter().all(|&d| d > 0),
            H,
            "shape",
            self.dims().iter().position(|&d| d == 0).unwrap_or(0) as u64,
            "dimension at this index is 0; expected every used dimension >= 1",
        )?;
        check_field(
            self.num_taps as usize <= MAX_TAPS,
            H,
            "num_taps",
            self.num_taps.into(),
            "expected at most 8",
        )?;
        check_field(
            self.reserved == 0,
            H,
            "reserved",
            self.reserved.into(),
            "expected 0",
        )?;
        // Six u32 dimensions can multiply past usize: a wrapped product would describe a small
        // payload for a huge shape.
        let bytes = self
            .dims()
            .iter()
            .try_fold(self.elem_bytes() as u64, |n, &d| {
                n.checked_mul(u64::from(d))
            });
        check_field(
            bytes.is_some_and(|b| b <= MAX_TENSOR_BYTES),
            H,
            "shape",
            bytes.unwrap_or(u64::MAX),
            "describes this many bytes; expected at most 1 GiB",
        )
    }

    fn elem_bytes(&self) -> usize {
        DType::from_u32(self.dtype).map_or(0, DType::size)
    }

    fn described_payload_bytes(&self) -> usize {
        self.numel() * self.elem_bytes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::WireHeader;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn tensor_header_layout_is_pinned() {
        assert_eq!(size_of::<TensorHeader>(), 208);
        assert_eq!(align_of::<TensorHeader>(), 8);
        assert_eq!(offset_of!(TensorHeader, source_frame_id), 32);
        assert_eq!(offset_of!(TensorHeader, keyframe_id), 40);
        assert_eq!(offset_of!(TensorHeader, t_capture_ns), 48);
        assert_eq!(offset_of!(TensorHeader, episode_seed), 56);
        assert_eq!(offset_of!(TensorHeader, stage_done_ns), 64);
        assert_eq!(offset_of!(TensorHeader, kind), 128);
        assert_eq!(offset_of!(TensorHeader, dtype), 132);
        assert_eq!(offset_of!(TensorHeader, rank), 136);
        assert_eq!(offset_of!(TensorHeader, num_taps), 140);
        assert_eq!(offset_of!(TensorHeader, episode_frame), 144);
        assert_eq!(offset_of!(TensorHeader, reserved), 148);
        assert_eq!(offset_of!(TensorHeader, shape), 152);
        assert_eq!(offset_of!(TensorHeader, taps), 176);
    }

    #[test]
    fn a_shape_whose_size_overflows_or_exceeds_a_gibibyte_is_refused() {
        let mut h = TensorHeader {
            kind: TensorKind::R3df as u32,
            dtype: DType::F32 as u32,
            ..Default::default()
        };
        // 2^32^6 elements would wrap usize to a small byte count.
        h.rank = MAX_RANK as u32;
        h.shape = [u32::MAX; MAX_RANK];
        let e = h.validate().unwrap_err().to_string();
        assert!(
            e.contains("TensorHeader.shape") && e.contains("1 GiB"),
            "{e}"
        );
        h.set_shape(&[2, 1 << 14, 1 << 14]); // 2 GiB of f32
        assert!(h.validate().is_err());
        h.set_shape(&[1 << 14, 1 << 14]); // 1 GiB: the limit itself
        assert!(h.validate().is_ok());
    }

    #[test]
    fn s3df_payload_size_follows_shape_and_dtype() {
        let mut h = TensorHeader {
            kind: TensorKind::S3df as u32,
            dtype: DType::F32 as u32,
            ..Default::default()
        };
        h.set_shape(&[4, 2, 145, 2048]);
        h.set_taps(&[4, 11, 17, 23]);
        assert_eq!(h.payload_bytes().unwrap(), 4 * 2 * 145 * 2048 * 4);
        assert_eq!(h.tap_ids(), &[4, 11, 17, 23]);
        h.dtype = DType::Bf16 as u32;
        assert_eq!(h.payload_bytes().unwrap(), 4 * 2 * 145 * 2048 * 2);
    }

    #[test]
    fn zero_dimension_and_unknown_dtype_are_rejected() {
        let mut h = TensorHeader {
            kind: TensorKind::R3df as u32,
            dtype: DType::F32 as u32,
            ..Default::default()
        };
        h.set_shape(&[2, 0, 3]);
        assert!(h.validate().unwrap_err().to_string().contains("shape"));
        h.set_shape(&[2, 3]);
        h.dtype = 77;
        assert!(h.validate().unwrap_err().to_string().contains("dtype = 77"));
    }
}
