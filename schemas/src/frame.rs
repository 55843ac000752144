//! Multi-view camera frames.

use crate::{SchemaError, check_field, wire_header};
use iceoryx2::prelude::ZeroCopySend;

/// Most views one frame can carry (the paper uses two: `head` and `front`).
pub const MAX_VIEWS: usize = 4;

/// Largest accepted image side, in pixels; anything bigger is a corrupt header.
const MAX_SIDE: u32 = 8192;
/// Largest accepted proprioception vector.
const MAX_PROPRIO: u32 = 1024;

/// The environment variable a supervisor sets for every service it starts: how many times it has
/// started that node before (`0` on the first start). A camera started by hand without it counts as
/// a first start.
pub const GENERATION_ENV: &str = "R3DP_GENERATION";

/// Set by the supervisor for a node with `realtime = true`: the SCHED_FIFO priority (1–99) the
/// service runs at, its memory locked (`mlockall`).
pub const REALTIME_ENV: &str = "R3DP_REALTIME_PRIORITY";

/// Frame ids of one camera start (a *generation*) occupy their own block of 2³² ids: the camera's
/// `n`-th start numbers its frames from `n · 2³²`. Every stage keys state on frame ids (the fast
/// encoder's key frame, the fuser's pending frames, the camera's chunks, the recorder and replay
/// checks), and a restarted camera that counted from 0 again would look like old frames to all of
/// them; with generations a restart is a jump forward. The low 32 bits count frames within the
/// start (13 years at 10 Hz).
pub const GENERATION_FRAMES: u64 = 1 << 32;

/// The first frame id of the camera's `generation`-th start (0: the first start).
pub fn first_frame_id(generation: u32) -> u64 {
    u64::from(generation) * GENERATION_FRAMES
}

/// The camera start that numbered `frame_id`.
pub fn frame_generation(frame_id: u64) -> u32 {
    (frame_id / GENERATION_FRAMES) as u32
}

/// How the pixels of one view are laid out in the payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    /// 8-bit RGB, planar `[3, H, W]` per view: the layout the patch models consume, so no transpose.
    Rgb8Planar = 1,
    /// 8-bit RGB, interleaved `[H, W, 3]` per view, as most cameras deliver it.
    Rgb8 = 2,
}

impl PixelFormat {
    /// Parses the wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Rgb8Planar),
            2 => Some(Self::Rgb8),
            _ => None,
        }
    }

    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        3
    }
}

/// Header of a multi-view camera frame.
///
/// Payload: `num_views` images back to back (view-major, each `height × width` in `pixel_format`),
/// zero padding up to a multiple of 8 bytes, then `proprio_len` little-endian `f32`.
/// Geometry is `f64`, row-major: `intrinsics[v]` is `K` (3×3) for *this* resolution and
/// `extrinsics[v]` is `T_cw` (4×4, world → camera, OpenCV axes: x right, y down, z forward).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("r3dp.FrameHeader.v2")]
pub struct FrameHeader {
    /// Transport bookkeeping.
    pub meta: crate::MsgMeta,
    /// Consecutive frame id from the camera, starting at [`first_frame_id`] of its start (0 on a
    /// first start), so ids never go backwards when a supervisor restarts the camera.
    pub frame_id: u64,
    /// CLOCK_MONOTONIC capture time, ns.
    pub t_capture_ns: u64,
    /// Seed of the episode this frame belongs to: the simulator's episode seed, what a recording
    /// carried, 0 for sources without episodes. With `episode_frame` it names the observation
    /// independently of frame ids, so the policy draws its diffusion noise from the same
    /// `(episode seed, observation index)` live as `r3dp eval policy` does in process
    /// (`r3dp_models::policy::noise_seed`); frame ids depend on where a run started.
    pub episode_seed: u64,
    /// Number of views, 1..=[`MAX_VIEWS`].
    pub num_views: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Image width, pixels.
    pub width: u32,
    /// A [`PixelFormat`] as `u32`.
    pub pixel_format: u32,
    /// Number of `f32` proprioception values after the pixels.
    pub proprio_len: u32,
    /// Frames since the current episode began (0: its first frame). The key-frame schedule counts
    /// this, not `frame_id`, so key frames restart at every episode reset and an episode never
    /// starts without one. Sources without episodes set it to the frame id (one long episode).
    pub episode_frame: u32,
    /// Per-view intrinsics `K`, row-major 3×3.
    pub intrinsics: [[f64; 9]; MAX_VIEWS],
    /// Per-view world-to-camera extrinsics `T_cw`, row-major 4×4.
    pub extrinsics: [[f64; 16]; MAX_VIEWS],
}

wire_header!(FrameHeader);

impl FrameHeader {
    /// Checks every field's range (not the payload).
    pub fn validate(&self) -> Result<(), SchemaError> {
        const H: &str = "FrameHeader";
        check_field(
            (1..=MAX_VIEWS as u32).contains(&self.num_views),
            H,
            "num_views",
            self.num_views.into(),
            "expected 1..=4",
        )?;
        check_field(
            (1..=MAX_SIDE).contains(&self.height),
            H,
            "height",
            self.height.into(),
            "expected 1..=8192",
        )?;
        check_field(
            (1..=MAX_SIDE).contains(&self.width),
            H,
            "width",
            self.width.into(),
            "expected 1..=8192",
        )?;
        check_field(
            PixelFormat::from_u32(self.pixel_format).is_some(),
            H,
            "pixel_format",
            self.pixel_format.into(),
            "expected 1 (Rgb8Planar) or 2 (Rgb8)",
        )?;
        check_field(
            self.proprio_len <= MAX_PROPRIO,
            H,
            "proprio_len",
            self.proprio_len.into(),
            "expected at most 1024",
        )?;
        // PRoPE turns a NaN or infinite camera into NaN features for every token: refuse it here.
        let views = self.num_views as usize;
        check_field(
            self.intrinsics[..views]
                .iter()
                .flatten()
                .all(|x| x.is_finite()),
            H,
            "intrinsics",
            first_non_finite(&self.intrinsics[..views]),
            "view at this index has a NaN or infinite entry; expected finite K",
        )?;
        check_field(
            self.extrinsics[..views]
                .iter()
                .flatten()
                .all(|x| x.is_finite()),
            H,
            "extrinsics",
            first_non_finite(&self.extrinsics[..views]),
            "view at this index has a NaN or infinite entry; expected finite T_cw",
        )
    }

    /// Bytes of one view's image.
    pub fn view_bytes(&self) -> usize {
        let bpp = PixelFormat::from_u32(self.pixel_format).map_or(0, PixelFormat::bytes_per_pixel);
        self.height as usize * self.width as usize * bpp
    }

    /// Bytes of all views' pixels.
    pub fn pixel_bytes(&self) -> usize {
        self.view_bytes() * self.num_views as usize
    }

    /// Offset of the proprio `f32`s in the payload (pixels rounded up to 8 bytes).
    pub fn proprio_offset(&self) -> usize {
        self.pixel_bytes().div_ceil(8) * 8
    }

    fn described_payload_bytes(&self) -> usize {
        self.proprio_offset() + self.proprio_len as usize * 4
    }

    /// `K` of view `v` as rows.
    pub fn k(&self, v: usize) -> [[f64; 3]; 3] {
        let k = &self.intrinsics[v];
        [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]]
    }

    /// `T_cw` of view `v` as rows.
    pub fn t_cw(&self, v: usize) -> [[f64; 4]; 4] {
        let t = &self.extrinsics[v];
        core::array::from_fn(|r| [t[4 * r], t[4 * r + 1], t[4 * r + 2], t[4 * r + 3]])
    }
}

/// Index of the first view with a non-finite entry (0 if none).
fn first_non_finite<const N: usize>(views: &[[f64; N]]) -> u64 {
    views
        .iter()
        .position(|m| m.iter().any(|x| !x.is_finite()))
        .unwrap_or(0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::WireHeader;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn frame_header_layout_is_pinned() {
        assert_eq!(size_of::<FrameHeader>(), 880);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(offset_of!(FrameHeader, meta), 0);
        assert_eq!(offset_of!(FrameHeader, frame_id), 32);
        assert_eq!(offset_of!(FrameHeader, t_capture_ns), 40);
        assert_eq!(offset_of!(FrameHeader, episode_seed), 48);
        assert_eq!(offset_of!(FrameHeader, num_views), 56);
        assert_eq!(offset_of!(FrameHeader, height), 60);
        assert_eq!(offset_of!(FrameHeader, width), 64);
        assert_eq!(offset_of!(FrameHeader, pixel_format), 68);
        assert_eq!(offset_of!(FrameHeader, proprio_len), 72);
        assert_eq!(offset_of!(FrameHeader, episode_frame), 76);
        assert_eq!(offset_of!(FrameHeader, intrinsics), 80);
        assert_eq!(offset_of!(FrameHeader, extrinsics), 368);
    }

    fn two_view_header() -> FrameHeader {
        FrameHeader {
            num_views: 2,
            height: 168,
            width: 308,
            pixel_format: PixelFormat::Rgb8Planar as u32,
            proprio_len: 3,
            ..Default::default()
        }
    }

    #[test]
    fn payload_layout_pads_pixels_to_eight_bytes() {
        let mut h = two_view_header();
        h.height = 1;
        h.width = 3;
        h.num_views = 1;
        assert_eq!(h.pixel_bytes(), 9);
        assert_eq!(h.proprio_offset(), 16);
        assert_eq!(h.payload_bytes().unwrap(), 16 + 12);
    }

    #[test]
    fn out_of_range_fields_are_named() {
        let mut h = two_view_header();
        h.num_views = 5;
        let e = h.validate().unwrap_err().to_string();
        assert!(e.contains("FrameHeader.num_views = 5"), "{e}");
        let mut h = two_view_header();
        h.extrinsics[1][3] = f64::NAN;
        let e = h.validate().unwrap_err().to_string();
        assert!(e.contains("FrameHeader.extrinsics = 1"), "{e}");
        // Views past num_views are not read, whatever they hold.
        let mut h = two_view_header();
        h.intrinsics[3][0] = f64::INFINITY;
        assert!(h.validate().is_ok());
        h.intrinsics[0][8] = f64::NEG_INFINITY;
        assert!(
            h.validate()
                .unwrap_err()
                .to_string()
                .contains("intrinsics = 0")
        );
        let mut h = two_view_header();
        h.pixel_format = 9;
        assert!(
            h.validate()
                .unwrap_err()
                .to_string()
                .contains("pixel_format")
        );
    }

    #[test]
    fn short_payload_is_rejected() {
        let mut h = two_view_header();
        h.meta.schema_version = crate::SCHEMA_VERSION;
        let need = h.payload_bytes().unwrap();
        h.meta.payload_bytes = need as u64;
        assert!(h.validate_with_payload(need).is_ok());
        let e = h.validate_with_payload(need - 1).unwrap_err();
        assert!(
            matches!(e, SchemaError::PayloadSize { expected, actual, .. } if expected == need && actual == need - 1)
        );
    }

    #[test]
    fn a_restarted_camera_numbers_its_frames_after_every_earlier_start() {
        assert_eq!(first_frame_id(0), 0);
        // Frame 10⁹ of a long first start still precedes the second start's first frame.
        let long_first = first_frame_id(0) + 1_000_000_000;
        assert!(first_frame_id(1) > long_first);
        assert_eq!(frame_generation(long_first), 0);
        assert_eq!(frame_generation(first_frame_id(1)), 1);
        assert_eq!(frame_generation(first_frame_id(7) + 5), 7);
        assert_eq!(frame_generation(first_frame_id(u32::MAX) + 5), u32::MAX);
        // Within a start, the low bits are the frame count (what the synthetic source's
        // `episode_frame` is).
        assert_eq!((first_frame_id(3) + 17) as u32, 17);
    }

    #[test]
    fn geometry_accessors_are_row_major() {
        let mut h = two_view_header();
        h.intrinsics[1] = [1., 2., 3., 4., 5., 6., 7., 8., 9.];
        h.extrinsics[1][7] = 42.0;
        assert_eq!(h.k(1)[1], [4., 5., 6.]);
        assert_eq!(h.t_cw(1)[1][3], 42.0);
    }
}
