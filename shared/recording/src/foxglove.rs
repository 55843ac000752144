//! Channels in Foxglove's own schemas, beside the wire channels, so that a recording opened in
//! Foxglove shows the camera views, depth and the action and proprio plots without conversion.
//!
//! The wire channels stay as they are (bit-exact replay reads only them); these are a second view
//! of the same data, in JSON message encoding with `jsonschema` schemas named as Foxglove's
//! built-in types — `foxglove.CompressedImage` (each view as PNG, base64 in the JSON, as Foxglove's
//! JSON encoding carries bytes), `foxglove.RawImage` (depth, `16UC1`), `foxglove.CameraCalibration`
//! (K per view) — and a small `r3dp.Vector` schema for actions and proprio (Foxglove plots any
//! numeric JSON field: `/foxglove/actions.values[0]`). Topics: `/camera/<view>/image`,
//! `/camera/<view>/depth`, `/camera/<view>/calibration`, `/foxglove/proprio`, `/foxglove/actions`.

use crate::{Error, Schema, Writer};
use base64::Engine;
use std::collections::BTreeMap;

/// Foxglove's `CompressedImage` as a JSON schema (the fields Foxglove reads).
pub const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;
/// Foxglove's `RawImage` as a JSON schema.
pub const RAW_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.RawImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"width":{"type":"integer"},"height":{"type":"integer"},"encoding":{"type":"string"},"step":{"type":"integer"},"data":{"type":"string","contentEncoding":"base64"}}}"#;
/// Foxglove's `CameraCalibration` as a JSON schema.
pub const CAMERA_CALIBRATION_SCHEMA: &str = r#"{"title":"foxglove.CameraCalibration","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"width":{"type":"integer"},"height":{"type":"integer"},"distortion_model":{"type":"string"},"D":{"type":"array","items":{"type":"number"}},"K":{"type":"array","items":{"type":"number"}},"R":{"type":"array","items":{"type":"number"}},"P":{"type":"array","items":{"type":"number"}}}}"#;
/// A vector of named values at a time (actions, proprio).
pub const VECTOR_SCHEMA: &str = r#"{"title":"r3dp.Vector","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"names":{"type":"array","items":{"type":"string"}},"values":{"type":"array","items":{"type":"number"}},"steps":{"type":"array","items":{"type":"array","items":{"type":"number"}}}}}"#;

/// The names of the simulator's action and proprio values, per arm.
pub const ARM_VALUES: [&str; 5] = ["x", "y", "z", "yaw", "grip"];

fn stamp(ns: u64) -> serde_json::Value {
    serde_json::json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// The Foxglove channels of one recording.
pub struct Channels {
    views: Vec<String>,
    images: Vec<u16>,
    calibration: Vec<u16>,
    depth: Vec<u16>,
    proprio: u16,
    actions: u16,
    value_names: Vec<String>,
}

impl Channels {
    /// Adds the channels for cameras named `views` (Foxglove's `frame_id` of each image),
    /// with depth channels if `depth`, to `w`.
    pub fn add(w: &mut Writer, views: &[String], depth: bool) -> Result<Self, Error> {
        let json = |name, data: &'static str| Schema {
            name,
            encoding: "jsonschema",
            data: data.as_bytes(),
        };
        let none = BTreeMap::new();
        let mut c = Self {
            views: views.to_vec(),
            images: Vec::new(),
            calibration: Vec::new(),
            depth: Vec::new(),
            proprio: 0,
            actions: 0,
            value_names: (0..2)
                .flat_map(|arm| ARM_VALUES.iter().map(move |v| format!("arm{arm}.{v}")))
                .collect(),
        };
        for v in views {
            c.images.push(w.channel(
                &format!("/camera/{v}/image"),
                json("foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA),
                "json",
                &none,
            )?);
            c.calibration.push(w.channel(
                &format!("/camera/{v}/calibration"),
                json("foxglove.CameraCalibration", CAMERA_CALIBRATION_SCHEMA),
                "json",
                &none,
            )?);
            if depth {
                c.depth.push(w.channel(
                    &format!("/camera/{v}/depth"),
                    json("foxglove.RawImage", RAW_IMAGE_SCHEMA),
                    "json",
                    &none,
                )?);
            }
        }
        c.proprio = w.channel(
            "/foxglove/proprio",
            json("r3dp.Vector", VECTOR_SCHEMA),
            "json",
            &none,
        )?;
        c.actions = w.channel(
            "/foxglove/actions",
            json("r3dp.Vector", VECTOR_SCHEMA),
            "json",
            &none,
        )?;
        Ok(c)
    }

    fn names(&self, n: usize) -> Vec<String> {
        if n == self.value_names.len() {
            self.value_names.clone()
        } else {
            (0..n).map(|i| format!("v{i}")).collect()
        }
    }

    /// One frame, logged at `log_time` and stamped with its capture time `stamp_ns`: every view's
    /// planar RGB8 (`[3, H, W]` each, view-major in `planar`) as a PNG, its calibration `k`
    /// (row-major 3×3 per view), and the proprio values. `frame_id` is written as a string (a
    /// restarted camera's ids pass 2⁵³, past what a JSON reader's doubles hold exactly).
    #[allow(clippy::too_many_arguments)]
    pub fn write_frame(
        &self,
        w: &mut Writer,
        log_time: u64,
        stamp_ns: u64,
        frame_id: u64,
        width: u32,
        height: u32,
        planar: &[u8],
        k: &[[f64; 9]],
        proprio: &[f32],
    ) -> Result<(), Error> {
        let plane = width as usize * height as usize;
        for (v, name) in self.views.iter().enumerate() {
            let Some(rgb) = planar.get(v * 3 * plane..(v + 1) * 3 * plane) else {
                break;
            };
            let png = encode_png_rgb(width, height, rgb)?;
            let msg = serde_json::json!({
                "timestamp": stamp(stamp_ns),
                "frame_id": name,
                "format": "png",
                "data": b64(&png),
            });
            w.write(self.images[v], log_time, msg.to_string().as_bytes())?;
            if let Some(k) = k.get(v) {
                let msg = serde_json::json!({
                    "timestamp": stamp(stamp_ns),
                    "frame_id": name,
                    "width": width,
                    "height": height,
                    "distortion_model": "plumb_bob",
                    "D": [0.0, 0.0, 0.0, 0.0, 0.0],
                    "K": k,
                    "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    "P": [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0],
                });
                w.write(self.calibration[v], log_time, msg.to_string().as_bytes())?;
            }
        }
        let msg = serde_json::json!({
            "timestamp": stamp(stamp_ns),
            "frame_id": frame_id.to_string(),
            "names": self.names(proprio.len()),
            "values": proprio,
        });
        w.write(self.proprio, log_time, msg.to_string().as_bytes())
    }

    /// Depth of one frame, `[V, H, W]` little-endian `u16` (the episode's `/depth` unit, 0.1 mm), as
    /// `16UC1`.
    pub fn write_depth(
        &self,
        w: &mut Writer,
        log_time: u64,
        width: u32,
        height: u32,
        depth_le: &[u8],
    ) -> Result<(), Error> {
        let plane = 2 * width as usize * height as usize;
        for (v, name) in self.views.iter().enumerate() {
            let (Some(&ch), Some(d)) =
                (self.depth.get(v), depth_le.get(v * plane..(v + 1) * plane))
            else {
                break;
            };
            let msg = serde_json::json!({
                "timestamp": stamp(log_time),
                "frame_id": name,
                "width": width,
                "height": height,
                "encoding": "16UC1",
                "step": 2 * width,
                "data": b64(d),
            });
            w.write(ch, log_time, msg.to_string().as_bytes())?;
        }
        Ok(())
    }

    /// An action stamped `stamp_ns` (its observation's time): one step (`values`), or a chunk
    /// (`steps`, step-major `dim` values each; its first step is also `values`, the one due at the
    /// observation).
    pub fn write_actions(
        &self,
        w: &mut Writer,
        log_time: u64,
        stamp_ns: u64,
        frame_id: u64,
        dim: usize,
        steps: &[f32],
    ) -> Result<(), Error> {
        let dim = dim.max(1);
        let rows: Vec<&[f32]> = steps.chunks_exact(dim).collect();
        let mut msg = serde_json::json!({
            "timestamp": stamp(stamp_ns),
            "frame_id": frame_id.to_string(),
            "names": self.names(dim),
            "values": rows.first().copied().unwrap_or(&[]),
        });
        if rows.len() > 1 {
            msg["steps"] = serde_json::json!(rows);
        }
        w.write(self.actions, log_time, msg.to_string().as_bytes())
    }
}

/// PNG of planar RGB8 (`[3, H, W]`).
pub fn encode_png_rgb(width: u32, height: u32, planar: &[u8]) -> Result<Vec<u8>, Error> {
    let plane = width as usize * height as usize;
    let mut interleaved = vec![0u8; 3 * plane];
    for i in 0..plane {
        for c in 0..3 {
            interleaved[3 * i + c] = planar[c * plane + i];
        }
    }
    let mut buf = Vec::new();
    let fail = |e: png::EncodingError| Error::Encode {
        what: format!("PNG of a {width}×{height} view: {e}"),
    };
    let mut enc = png::Encoder::new(&mut buf, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc.write_header().map_err(fail)?;
    writer.write_image_data(&interleaved).map_err(fail)?;
    writer.finish().map_err(fail)?;
    Ok(buf)
}
