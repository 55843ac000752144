//! Action chunks from the policy.

use crate::{SchemaError, check_field, tensor::MAX_STAGES, wire_header};
use iceoryx2::prelude::ZeroCopySend;

/// Longest accepted action chunk.
const MAX_HORIZON: u32 = 1024;
/// Largest accepted action vector.
const MAX_ACTION_DIM: u32 = 256;

/// Header of an action chunk.
///
/// Payload: `horizon × action_dim` little-endian `f32`, step-major. Step `k` is due at
/// `t_obs_ns + k · dt_ns` (CLOCK_MONOTONIC); the executor skips steps already in the past when the chunk
/// arrives, as the original Diffusion Policy real-robot code does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("r3dp.ActionChunkHeader.v2")]
pub struct ActionChunkHeader {
    /// Transport bookkeeping.
    pub meta: crate::MsgMeta,
    /// Frame the chunk was computed from.
    pub obs_frame_id: u64,
    /// Capture time of that frame, CLOCK_MONOTONIC ns.
    pub t_obs_ns: u64,
    /// Period between steps, ns.
    pub dt_ns: u64,
    /// Finish time per [`crate::Stage`], CLOCK_MONOTONIC ns; 0 where the stage did not run.
    pub stage_done_ns: [u64; MAX_STAGES],
    /// Steps in the chunk.
    pub horizon: u32,
    /// Values per step.
    pub action_dim: u32,
}

wire_header!(ActionChunkHeader);

impl ActionChunkHeader {
    /// Checks every field's range (not the payload).
    pub fn validate(&self) -> Result<(), SchemaError> {
        const H: &str = "ActionChunkHeader";
        check_field(
            (1..=MAX_HORIZON).contains(&self.horizon),
            H,
            "horizon",
            self.horizon.into(),
            "expected 1..=1024",
        )?;
        check_field(
            (1..=MAX_ACTION_DIM).contains(&self.action_dim),
            H,
            "action_dim",
            self.action_dim.into(),
            "expected 1..=256",
        )
    }

    fn described_payload_bytes(&self) -> usize {
        self.horizon as usize * self.action_dim as usize * 4
    }

    /// Due time of step `k`, CLOCK_MONOTONIC ns.
    pub fn step_time_ns(&self, k: u32) -> u64 {
        // Saturating: the fields come from another process.
        self.t_obs_ns
            .saturating_add(u64::from(k).saturating_mul(self.dt_ns))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn action_chunk_header_layout_is_pinned() {
        assert_eq!(size_of::<ActionChunkHeader>(), 128);
        assert_eq!(align_of::<ActionChunkHeader>(), 8);
        assert_eq!(offset_of!(ActionChunkHeader, obs_frame_id), 32);
        assert_eq!(offset_of!(ActionChunkHeader, t_obs_ns), 40);
        assert_eq!(offset_of!(ActionChunkHeader, dt_ns), 48);
        assert_eq!(offset_of!(ActionChunkHeader, stage_done_ns), 56);
        assert_eq!(offset_of!(ActionChunkHeader, horizon), 120);
        assert_eq!(offset_of!(ActionChunkHeader, action_dim), 124);
    }

    #[test]
    fn step_times_advance_by_dt() {
        let h = ActionChunkHeader {
            t_obs_ns: 1_000,
            dt_ns: 100,
            horizon: 8,
            action_dim: 14,
            ..Default::default()
        };
        assert_eq!(h.step_time_ns(0), 1_000);
        assert_eq!(h.step_time_ns(7), 1_700);
    }
}
