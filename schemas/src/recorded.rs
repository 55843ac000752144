//! Headers as recordings hold them: the current layout, or an older [`crate::SCHEMA_VERSION`]'s.
//!
//! Live processes of different versions refuse to connect (the version is in every iceoryx2 type
//! name), but a recording outlives the binaries that made it: a user's episode files and sessions,
//! the golden sessions. [`Recorded::from_recorded`] reads a header of this version or of version 1
//! and converts the old one, so `r3dp replay` and the replay camera keep reading old files.
//! Version 1 lacked the episode seed (frames and tensors) and the tensor's episode frame; converted
//! headers carry 0 for both (a v1 frame's `episode_frame` is kept).

use crate::{ActionChunkHeader, FrameHeader, MAX_RANK, MAX_STAGES, MAX_TAPS, MAX_VIEWS, MsgMeta};
use crate::{SCHEMA_VERSION, SchemaError, TensorHeader, WireHeader};

/// A header that can be read back from a recording's message bytes.
pub trait Recorded: WireHeader {
    /// The header at the front of `data`, in this version's layout (stamped with
    /// [`SCHEMA_VERSION`] and this layout's size), and the bytes it took: the payload follows.
    fn from_recorded(data: &[u8]) -> Result<(Self, usize), SchemaError>;
}

/// The schema version a message's bytes start with.
fn version_of(data: &[u8]) -> Option<u32> {
    data.get(..4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// `T` read from the front of `data`, or the error of a message too short for it.
fn read<T: bytemuck::Pod>(data: &[u8], header: &'static str) -> Result<T, SchemaError> {
    let n = size_of::<T>();
    data.get(..n)
        .map(bytemuck::pod_read_unaligned)
        .ok_or(SchemaError::Short {
            header,
            expected: n,
            actual: data.len(),
        })
}

/// Reads the current layout, or converts version 1 with `old`.
fn decode<H: WireHeader, Old: bytemuck::Pod>(
    data: &[u8],
    old: impl FnOnce(Old) -> H,
) -> Result<(H, usize), SchemaError> {
    let mut h = match version_of(data) {
        Some(SCHEMA_VERSION) => return Ok((read::<H>(data, H::NAME)?, size_of::<H>())),
        Some(1) => old(read::<Old>(data, H::NAME)?),
        found => {
            return Err(SchemaError::Version {
                header: H::NAME,
                expected: SCHEMA_VERSION,
                found: found.unwrap_or(0),
            });
        }
    };
    let m = h.meta_mut();
    m.schema_version = SCHEMA_VERSION;
    m.header_bytes = size_of::<H>() as u32;
    Ok((h, size_of::<Old>()))
}

/// `FrameHeader` of schema version 1.
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
struct FrameHeaderV1 {
    meta: MsgMeta,
    frame_id: u64,
    t_capture_ns: u64,
    num_views: u32,
    height: u32,
    width: u32,
    pixel_format: u32,
    proprio_len: u32,
    episode_frame: u32,
    intrinsics: [[f64; 9]; MAX_VIEWS],
    extrinsics: [[f64; 16]; MAX_VIEWS],
}

/// `TensorHeader` of schema version 1.
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
struct TensorHeaderV1 {
    meta: MsgMeta,
    source_frame_id: u64,
    keyframe_id: u64,
    t_capture_ns: u64,
    stage_done_ns: [u64; MAX_STAGES],
    kind: u32,
    dtype: u32,
    rank: u32,
    num_taps: u32,
    shape: [u32; MAX_RANK],
    taps: [u32; MAX_TAPS],
}

impl Recorded for FrameHeader {
    fn from_recorded(data: &[u8]) -> Result<(Self, usize), SchemaError> {
        decode(data, |o: FrameHeaderV1| FrameHeader {
            meta: o.meta,
            frame_id: o.frame_id,
            t_capture_ns: o.t_capture_ns,
            episode_seed: 0,
            num_views: o.num_views,
            height: o.height,
            width: o.width,
            pixel_format: o.pixel_format,
            proprio_len: o.proprio_len,
            episode_frame: o.episode_frame,
            intrinsics: o.intrinsics,
            extrinsics: o.extrinsics,
        })
    }
}

impl Recorded for TensorHeader {
    fn from_recorded(data: &[u8]) -> Result<(Self, usize), SchemaError> {
        decode(data, |o: TensorHeaderV1| TensorHeader {
            meta: o.meta,
            source_frame_id: o.source_frame_id,
            keyframe_id: o.keyframe_id,
            t_capture_ns: o.t_capture_ns,
            episode_seed: 0,
            stage_done_ns: o.stage_done_ns,
            kind: o.kind,
            dtype: o.dtype,
            rank: o.rank,
            num_taps: o.num_taps,
            episode_frame: 0,
            reserved: 0,
            shape: o.shape,
            taps: o.taps,
        })
    }
}

impl Recorded for ActionChunkHeader {
    fn from_recorded(data: &[u8]) -> Result<(Self, usize), SchemaError> {
        // Version 2 left the action chunk's layout as it was.
        decode(data, |o: ActionChunkHeader| o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{PixelFormat, TensorKind};

    fn bytes_with_payload<T: bytemuck::Pod>(h: &T, payload: &[u8]) -> Vec<u8> {
        let mut v = bytemuck::bytes_of(h).to_vec();
        v.extend_from_slice(payload);
        v
    }

    #[test]
    fn a_current_header_reads_back_as_written() {
        let mut h = FrameHeader {
            frame_id: 9,
            episode_seed: 918_000,
            episode_frame: 3,
            num_views: 1,
            height: 2,
            width: 2,
            pixel_format: PixelFormat::Rgb8Planar as u32,
            ..Default::default()
        };
        h.meta.schema_version = SCHEMA_VERSION;
        let data = bytes_with_payload(&h, &[7; 16]);
        let (back, n) = FrameHeader::from_recorded(&data).unwrap();
        assert_eq!((back, n), (h, size_of::<FrameHeader>()));
        assert_eq!(&data[n..], &[7; 16]);
    }

    #[test]
    fn a_version_1_frame_keeps_every_field_and_gets_episode_seed_0() {
        let mut old = FrameHeaderV1 {
            meta: MsgMeta {
                schema_version: 1,
                header_bytes: size_of::<FrameHeaderV1>() as u32,
                seq: 4,
                payload_bytes: 76,
                t_send_ns: 77,
            },
            frame_id: 5,
            t_capture_ns: 66,
            num_views: 2,
            height: 3,
            width: 4,
            pixel_format: PixelFormat::Rgb8 as u32,
            proprio_len: 1,
            episode_frame: 2,
            intrinsics: [[0.0; 9]; MAX_VIEWS],
            extrinsics: [[0.0; 16]; MAX_VIEWS],
        };
        old.intrinsics[1][4] = 1.5;
        old.extrinsics[1][15] = 1.0;
        assert_eq!(
            size_of::<FrameHeaderV1>(),
            872,
            "the v1 layout as it was pinned"
        );
        let data = bytes_with_payload(&old, &[1, 2, 3]);
        let (h, n) = FrameHeader::from_recorded(&data).unwrap();
        assert_eq!(n, 872);
        assert_eq!(&data[n..], &[1, 2, 3]);
        assert_eq!(h.meta.schema_version, SCHEMA_VERSION);
        assert_eq!(h.meta.header_bytes as usize, size_of::<FrameHeader>());
        assert_eq!(
            (h.meta.seq, h.meta.payload_bytes, h.meta.t_send_ns),
            (4, 76, 77)
        );
        assert_eq!((h.frame_id, h.t_capture_ns, h.episode_seed), (5, 66, 0));
        assert_eq!(
            (
                h.num_views,
                h.height,
                h.width,
                h.pixel_format,
                h.proprio_len,
                h.episode_frame
            ),
            (2, 3, 4, PixelFormat::Rgb8 as u32, 1, 2)
        );
        assert_eq!((h.intrinsics[1][4], h.extrinsics[1][15]), (1.5, 1.0));
        // Two 3×4 RGB8 views (72 bytes, already a multiple of 8) and one proprio f32.
        assert_eq!(h.payload_bytes().unwrap(), 76);
        assert!(h.validate_with_payload(76).is_ok());
    }

    #[test]
    fn a_version_1_tensor_keeps_every_field() {
        let mut old: TensorHeaderV1 = bytemuck::Zeroable::zeroed();
        old.meta.schema_version = 1;
        old.meta.payload_bytes = 60;
        old.source_frame_id = 12;
        old.keyframe_id = 8;
        old.t_capture_ns = 3;
        old.stage_done_ns[2] = 99;
        old.kind = TensorKind::R3df as u32;
        old.dtype = 1;
        old.rank = 2;
        old.num_taps = 1;
        old.shape[..2].copy_from_slice(&[3, 5]);
        old.taps[0] = 4;
        assert_eq!(
            size_of::<TensorHeaderV1>(),
            192,
            "the v1 layout as it was pinned"
        );
        let (h, n) = TensorHeader::from_recorded(&bytes_with_payload(&old, &[0; 60])).unwrap();
        assert_eq!(n, 192);
        assert_eq!(
            (h.source_frame_id, h.keyframe_id, h.t_capture_ns),
            (12, 8, 3)
        );
        assert_eq!(
            (h.stage_done_ns[2], h.dims(), h.tap_ids()),
            (99, &[3, 5][..], &[4][..])
        );
        assert_eq!((h.episode_seed, h.episode_frame), (0, 0));
        assert!(h.validate_with_payload(60).is_ok());
    }

    #[test]
    fn unknown_versions_and_short_messages_are_errors() {
        let mut h = ActionChunkHeader::default();
        h.meta.schema_version = 9;
        let e = ActionChunkHeader::from_recorded(bytemuck::bytes_of(&h)).unwrap_err();
        assert_eq!(
            e,
            SchemaError::Version {
                header: "ActionChunkHeader",
                expected: SCHEMA_VERSION,
                found: 9
            }
        );
        h.meta.schema_version = 1;
        let (back, _) = ActionChunkHeader::from_recorded(bytemuck::bytes_of(&h)).unwrap();
        assert_eq!(back.meta.schema_version, SCHEMA_VERSION);
        let short = &bytemuck::bytes_of(&h)[..40];
        assert!(matches!(
            ActionChunkHeader::from_recorded(short),
            Err(SchemaError::Short { .. })
        ));
        assert!(TensorHeader::from_recorded(&[]).is_err());
    }
}
