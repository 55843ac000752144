//! Deterministic synthetic frames and a payload checksum, for the transport demo, tests and benchmark.
//!
//! The pattern depends on the frame id so a receiver can tell a stale or torn payload from the right
//! one; the geometry is a plausible two-camera rig whose translation encodes the frame id, so header
//! corruption shows up too.

use r3dp_schemas::{FrameHeader, MAX_VIEWS, PixelFormat};

/// Fills `buf` with the pattern of `frame_id`: byte `i` is `(i · 131 + frame_id · 7919) mod 251`
/// (251 is prime, so the pattern does not repeat on powers of two).
pub fn fill(frame_id: u64, buf: &mut [u8]) {
    let start = (frame_id.wrapping_mul(7919) % 251) as u32;
    let mut v = start;
    for b in buf.iter_mut() {
        *b = v as u8;
        v += 131;
        if v >= 251 {
            v -= 251;
        }
        if v >= 251 {
            v -= 251;
        }
    }
}

/// A 64-bit checksum of `buf` (FNV-style mixing over 8-byte words, then the tail).
pub fn checksum(buf: &[u8]) -> u64 {
    const K: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut h: u64 = 0xCBF2_9CE4_8422_2325 ^ buf.len() as u64;
    let mut words = buf.chunks_exact(8);
    for w in &mut words {
        let x = u64::from_le_bytes(w.try_into().expect("chunk of 8"));
        h = (h ^ x).wrapping_mul(K).rotate_left(29);
    }
    for &b in words.remainder() {
        h = (h ^ u64::from(b)).wrapping_mul(K).rotate_left(29);
    }
    h
}

/// Intrinsics of view `v` of the demo rig at `width × height` (focal length scales with width).
pub fn intrinsics(v: usize, width: u32, height: u32) -> [f64; 9] {
    let f = 0.9 * f64::from(width) * (1.0 + 0.1 * v as f64);
    let (cx, cy) = (f64::from(width) / 2.0, f64::from(height) / 2.0);
    [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0]
}

/// Extrinsics `T_cw` of view `v` for `frame_id`: a fixed rotation about y per view and a
/// translation whose x encodes the frame id.
pub fn extrinsics(v: usize, frame_id: u64) -> [f64; 16] {
    let a = 0.3 * v as f64;
    let (s, c) = a.sin_cos();
    // The frame within its camera start (the id's low 32 bits): a restarted camera's ids are
    // `n · 2³² + k`, which would put the camera kilometres away.
    let tx = f64::from(frame_id as u32) * 1e-3;
    [
        c, 0.0, s, tx, //
        0.0, 1.0, 0.0, 0.5, //
        -s, 0.0, c, 1.2, //
        0.0, 0.0, 0.0, 1.0,
    ]
}

/// A complete demo frame header (planar RGB, `proprio_len` values) for `frame_id`.
pub fn frame_header(
    frame_id: u64,
    views: u32,
    height: u32,
    width: u32,
    proprio_len: u32,
) -> FrameHeader {
    let mut h = FrameHeader {
        frame_id,
        t_capture_ns: r3dp_schemas::clock::monotonic_ns(),
        num_views: views,
        height,
        width,
        pixel_format: PixelFormat::Rgb8Planar as u32,
        proprio_len,
        // One long episode per camera start: its frames within the start (the id's low 32 bits,
        // `r3dp_schemas::GENERATION_FRAMES`), so key frames are ids ≡ 0 (mod τ) on a first start
        // and every restart begins with one.
        episode_frame: frame_id as u32,
        ..Default::default()
    };
    for v in 0..(views as usize).min(MAX_VIEWS) {
        h.intrinsics[v] = intrinsics(v, width, height);
        h.extrinsics[v] = extrinsics(v, frame_id);
    }
    h
}

/// True if `h` carries exactly the geometry [`frame_header`] writes for its frame id.
pub fn geometry_matches(h: &FrameHeader) -> bool {
    (0..h.num_views as usize).all(|v| {
        h.intrinsics[v] == intrinsics(v, h.width, h.height)
            && h.extrinsics[v] == extrinsics(v, h.frame_id)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_differs_between_frames_and_checksum_sees_it() {
        let (mut a, mut b) = (vec![0u8; 1001], vec![0u8; 1001]);
        fill(1, &mut a);
        fill(2, &mut b);
        assert_ne!(a, b);
        assert_ne!(checksum(&a), checksum(&b));
        let mut c = a.clone();
        c[1000] ^= 1;
        assert_ne!(checksum(&a), checksum(&c));
        assert!(a.iter().all(|&x| x < 251));
    }

    #[test]
    fn header_geometry_round_trips() {
        let mut h = frame_header(42, 2, 168, 308, 14);
        assert!(geometry_matches(&h));
        h.extrinsics[1][3] += 1e-9;
        assert!(!geometry_matches(&h));
    }
}
