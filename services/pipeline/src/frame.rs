//! Reading a camera frame out of shared memory: the checks against the loaded models, the images as
//! a tensor, the proprioception and each view's camera.

use anyhow::{Result, bail, ensure};
use candle_core::{Device, Tensor};
use r3dp_models::prope::Camera;
use r3dp_schemas::{FrameHeader, PixelFormat};
use r3dp_settings::Pipeline;

/// Checks that a frame fits the loaded models: a mismatch is an input error for that frame only.
pub fn check(p: &Pipeline, h: &FrameHeader) -> Result<()> {
    ensure!(
        (h.num_views, h.height, h.width, h.proprio_len)
            == (p.views, p.height, p.width, p.proprio_dim),
        "frame {}: {} views of {}×{} with {} proprio values; the models expect {} views of {}×{} with {}",
        h.frame_id,
        h.num_views,
        h.height,
        h.width,
        h.proprio_len,
        p.views,
        p.height,
        p.width,
        p.proprio_dim
    );
    ensure!(
        PixelFormat::from_u32(h.pixel_format).is_some(),
        "frame {}: unknown pixel format {}",
        h.frame_id,
        h.pixel_format
    );
    Ok(())
}

/// Whether `h` is a key frame: every τ-th frame of its episode (`episode_frame ≡ 0 mod τ`), so each
/// episode's first frame is one. In chunk execution a frame is one policy observation, so τ counts
/// inferences, as the paper's τ table does.
pub fn is_key(p: &Pipeline, h: &FrameHeader) -> bool {
    u64::from(h.episode_frame).is_multiple_of(p.key_period())
}

/// The frame's pixels as planar RGB8 `[V, 3, H, W]` (what the trained 2-D branch downsamples).
pub fn rgb_planar(h: &FrameHeader, payload: &[u8]) -> Result<Vec<u8>> {
    Ok(planar(h, payload)?.into_owned())
}

/// The frame's pixels planar: borrowed from shared memory when they already are, made planar
/// otherwise.
fn planar<'a>(h: &FrameHeader, payload: &'a [u8]) -> Result<std::borrow::Cow<'a, [u8]>> {
    let (v, hh, ww) = (h.num_views as usize, h.height as usize, h.width as usize);
    ensure!(
        payload.len() >= h.pixel_bytes(),
        "frame {}: payload of {} bytes, its pixels need {}",
        h.frame_id,
        payload.len(),
        h.pixel_bytes()
    );
    let px = &payload[..h.pixel_bytes()];
    Ok(match PixelFormat::from_u32(h.pixel_format) {
        Some(PixelFormat::Rgb8Planar) => std::borrow::Cow::Borrowed(px),
        Some(PixelFormat::Rgb8) => {
            let mut out = vec![0u8; px.len()];
            for view in 0..v {
                for c in 0..3 {
                    for i in 0..hh * ww {
                        out[(view * 3 + c) * hh * ww + i] = px[(view * hh * ww + i) * 3 + c];
                    }
                }
            }
            std::borrow::Cow::Owned(out)
        }
        None => bail!(
            "frame {}: unknown pixel format {}",
            h.frame_id,
            h.pixel_format
        ),
    })
}

/// The frame's images as `(V, 3, H, W)` f32 in [0, 1]. One copy (u8 → f32 into candle's storage) is
/// unavoidable: candle owns its tensors.
pub fn images(h: &FrameHeader, payload: &[u8]) -> Result<Tensor> {
    let (v, hh, ww) = (h.num_views as usize, h.height as usize, h.width as usize);
    let planar: Vec<f32> = planar(h, payload)?
        .iter()
        .map(|&b| f32::from(b) / 255.0)
        .collect();
    Ok(Tensor::from_vec(planar, (v, 3, hh, ww), &Device::Cpu)?)
}

/// The frame's proprioception (little-endian f32 after the pixels); a NaN or infinite value is an
/// error (it would make every action of the chunk NaN).
pub fn proprio(h: &FrameHeader, payload: &[u8]) -> Result<Vec<f32>> {
    let off = h.proprio_offset();
    let end = off + 4 * h.proprio_len as usize;
    let Some(bytes) = payload.get(off..end) else {
        bail!(
            "frame {}: payload of {} bytes, its proprio ends at byte {end}",
            h.frame_id,
            payload.len()
        );
    };
    let v: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(j) = v.iter().position(|x| !x.is_finite()) {
        bail!(
            "frame {}: proprio value {j} is {}; expected finite values",
            h.frame_id,
            v[j]
        );
    }
    Ok(v)
}

/// Each view's camera (`K`, `T_cw`) for PRoPE, or why PRoPE cannot use one (a bad camera is that
/// frame's error, not the fuser's).
pub fn cameras(h: &FrameHeader) -> Result<Vec<Camera>> {
    (0..h.num_views as usize)
        .map(|v| {
            let c = Camera {
                k: h.k(v),
                t_cw: h.t_cw(v),
            };
            c.check(h.width as usize, h.height as usize)
                .map_err(|e| anyhow::anyhow!("frame {}: view {v}: {e}", h.frame_id))?;
            Ok(c)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use r3dp_transport::pattern;

    fn frame(format: PixelFormat) -> (FrameHeader, Vec<u8>) {
        let mut h = pattern::frame_header(7, 2, 2, 3, 2);
        h.pixel_format = format as u32;
        let mut payload = vec![0u8; h.proprio_offset() + 8];
        for (i, b) in payload[..h.pixel_bytes()].iter_mut().enumerate() {
            *b = i as u8;
        }
        let off = h.proprio_offset();
        payload[off..off + 4].copy_from_slice(&1.5f32.to_le_bytes());
        payload[off + 4..off + 8].copy_from_slice(&(-2.0f32).to_le_bytes());
        (h, payload)
    }

    #[test]
    fn planar_pixels_scale_to_unit_range_in_place() {
        let (h, payload) = frame(PixelFormat::Rgb8Planar);
        let t = images(&h, &payload).unwrap();
        assert_eq!(t.dims(), [2, 3, 2, 3]);
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (i, x) in v.iter().enumerate() {
            assert_eq!(*x, i as f32 / 255.0, "element {i}");
        }
    }

    #[test]
    fn interleaved_pixels_are_made_planar() {
        let (h, payload) = frame(PixelFormat::Rgb8);
        let t = images(&h, &payload).unwrap();
        // view 1, channel 2, pixel (1, 0): interleaved byte ((1·6) + 3)·3 + 2 = 29.
        let x = t
            .get(1)
            .and_then(|t| t.get(2))
            .and_then(|t| t.get(1))
            .and_then(|t| t.get(0))
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(x, 29.0 / 255.0);
    }

    #[test]
    fn proprio_cameras_and_checks() {
        let (h, payload) = frame(PixelFormat::Rgb8Planar);
        assert_eq!(proprio(&h, &payload).unwrap(), [1.5, -2.0]);
        let mut nan = payload.clone();
        let off = h.proprio_offset();
        nan[off + 4..off + 8].copy_from_slice(&f32::NAN.to_le_bytes());
        let e = proprio(&h, &nan).unwrap_err().to_string();
        assert!(e.contains("proprio value 1 is NaN"), "{e}");
        assert!(proprio(&h, &payload[..off + 4]).is_err());
        let cams = cameras(&h).unwrap();
        assert_eq!(cams.len(), 2);
        let mut far = h;
        far.intrinsics[1][0] = 1e-300; // fx: P⁻¹ overflows f32
        let e = cameras(&far).unwrap_err().to_string();
        assert!(e.contains("frame 7: view 1"), "{e}");
        assert_eq!(cams[1].k, h.k(1));
        let p = Pipeline {
            views: 2,
            height: 2,
            width: 3,
            proprio_dim: 2,
            ..Pipeline::default()
        };
        check(&p, &h).unwrap();
        let e = check(&Pipeline::default(), &h).unwrap_err().to_string();
        assert!(
            e.contains("frame 7") && e.contains("the models expect 2 views of 126×224"),
            "{e}"
        );
        let mut odd = h;
        odd.pixel_format = 99;
        assert!(
            check(&p, &odd)
                .unwrap_err()
                .to_string()
                .contains("pixel format 99")
        );
        assert!(images(&h, &payload[..10]).is_err());
    }
}
