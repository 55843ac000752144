//! The synthetic source: a deterministic pattern that moves with the frame id, a fixed two-camera rig.

use r3dp_schemas::{FrameHeader, clock};
use r3dp_settings::Pipeline;
use r3dp_transport::pattern;

/// Frame `id`'s header (capture time now) and its pixels and proprio written into `payload`.
pub fn frame(p: &Pipeline, id: u64, payload: &mut [u8]) -> FrameHeader {
    let mut h = pattern::frame_header(id, p.views, p.height, p.width, p.proprio_dim);
    h.t_capture_ns = clock::monotonic_ns();
    fill(&h, id, payload);
    h
}

/// Planar RGB with a pattern that moves with the frame id; proprio `sin(0.1·k + j)`, `k` the frame
/// within the camera start.
fn fill(h: &FrameHeader, id: u64, payload: &mut [u8]) {
    let (hh, ww) = (h.height as usize, h.width as usize);
    let px = h.pixel_bytes();
    for (i, b) in payload[..px].iter_mut().enumerate() {
        let view = i / (3 * hh * ww);
        let c = (i / (hh * ww)) % 3;
        let (y, x) = ((i % (hh * ww)) / ww, i % ww);
        *b = ((x * 3 + y * 5 + id as usize * 7 + c * 50 + view * 30) % 256) as u8;
    }
    payload[px..h.proprio_offset()].fill(0);
    let off = h.proprio_offset();
    for j in 0..h.proprio_len as usize {
        // Within the camera start (low 32 bits): f32 cannot resolve a restarted camera's ids.
        let v = (0.1 * (id as u32) as f32 + j as f32).sin();
        payload[off + 4 * j..off + 4 * j + 4].copy_from_slice(&v.to_le_bytes());
    }
}
