//! The wire contract as data, for clients in other languages: `schemas/wire.json`.
//!
//! A client that is not written in Rust (the Python package in `shared/python/`) must lay out the
//! headers byte for byte as `r3dp-schemas` does, give iceoryx2 the same type names, sizes and
//! alignments, open each stream's services with the same QoS, and find the namespace's files where
//! [`Transport`](crate::Transport) puts them. [`wire_description`] writes all of that as JSON, read
//! from the Rust definitions themselves (`offset_of!`, `size_of`, each field's type through
//! `WireField`, the QoS constants); a test keeps the committed file equal to it, another that the
//! described fields fill each header, and the Python tests check their `ctypes` mirrors against the
//! same file, so neither side can drift without a failing test.

use crate::block::{BLOCK, Block};
use crate::context::{
    MAX_BORROWED, MAX_NOTIFIERS, MAX_PUBLISHERS, MAX_ROOT_AND_PREFIX, NOTIFIER_CREATED_EVENT, qos,
};
use crate::publisher::MAX_LOANED;
use core::mem::{align_of, offset_of, size_of};
use r3dp_schemas::{
    ActionChunkHeader, DETERMINISTIC_DELIVERY, DType, Delivery, FrameHeader, MsgMeta, PixelFormat,
    SCHEMA_VERSION, Stage, Stream, TensorHeader, TensorKind, WireHeader,
};
use serde_json::{Value, json};

/// Where the committed description lives, relative to the workspace root.
pub const WIRE_JSON: &str = "schemas/wire.json";

/// A header field's element type and array shape, read from its Rust type — so a field whose type
/// changes (even to one of the same size) changes the description.
trait WireField {
    /// The element's name in the description.
    const ELEM: &'static str;
    /// Array dimensions, outermost first (`[]` for a scalar).
    fn shape() -> Vec<usize> {
        Vec::new()
    }
}

impl WireField for u32 {
    const ELEM: &'static str = "u32";
}
impl WireField for u64 {
    const ELEM: &'static str = "u64";
}
impl WireField for f64 {
    const ELEM: &'static str = "f64";
}
impl WireField for MsgMeta {
    const ELEM: &'static str = "MsgMeta";
}
impl<T: WireField, const N: usize> WireField for [T; N] {
    const ELEM: &'static str = T::ELEM;
    fn shape() -> Vec<usize> {
        let mut s = vec![N];
        s.extend(T::shape());
        s
    }
}

/// The element type and shape of the field `get` reads.
fn element_of<S, T: WireField>(_get: fn(&S) -> &T) -> (&'static str, Vec<usize>) {
    (T::ELEM, T::shape())
}

/// One field: name, byte offset, element type and array shape, all from the Rust definition.
macro_rules! field {
    ($ty:ty, $f:ident) => {{
        let (elem, shape) = element_of(|h: &$ty| &h.$f);
        json!({
            "name": stringify!($f),
            "offset": offset_of!($ty, $f),
            "type": elem,
            "shape": shape,
        })
    }};
}

fn header<H: WireHeader>(fields: Vec<Value>) -> Value {
    json!({
        "type_name": H::wire_type_name(),
        "size": size_of::<H>(),
        "align": align_of::<H>(),
        "fields": fields,
    })
}

fn delivery(d: Delivery) -> Value {
    let (buffer, history, safe_overflow) = qos(d);
    let (kind, depth) = match d {
        Delivery::Latest => ("latest", 1),
        Delivery::Queue { depth } => ("queue", depth),
        Delivery::Lossless { depth } => ("lossless", depth),
    };
    json!({
        "kind": kind,
        "depth": depth,
        "subscriber_max_buffer_size": buffer,
        "history_size": history,
        "enable_safe_overflow": safe_overflow,
        "publisher_backpressure": if safe_overflow { "discard" } else { "retry_until_delivered" },
    })
}

/// The wire contract: header layouts, enumerations, streams with their QoS, and the namespace's
/// iceoryx2 configuration rules, as pretty-printed JSON with a trailing newline.
pub fn wire_description() -> String {
    let meta = header_of_meta();
    let frame = header::<FrameHeader>(vec![
        field!(FrameHeader, meta),
        field!(FrameHeader, frame_id),
        field!(FrameHeader, t_capture_ns),
        field!(FrameHeader, episode_seed),
        field!(FrameHeader, num_views),
        field!(FrameHeader, height),
        field!(FrameHeader, width),
        field!(FrameHeader, pixel_format),
        field!(FrameHeader, proprio_len),
        field!(FrameHeader, episode_frame),
        field!(FrameHeader, intrinsics),
        field!(FrameHeader, extrinsics),
    ]);
    let tensor = header::<TensorHeader>(vec![
        field!(TensorHeader, meta),
        field!(TensorHeader, source_frame_id),
        field!(TensorHeader, keyframe_id),
        field!(TensorHeader, t_capture_ns),
        field!(TensorHeader, episode_seed),
        field!(TensorHeader, stage_done_ns),
        field!(TensorHeader, kind),
        field!(TensorHeader, dtype),
        field!(TensorHeader, rank),
        field!(TensorHeader, num_taps),
        field!(TensorHeader, episode_frame),
        field!(TensorHeader, reserved),
        field!(TensorHeader, shape),
        field!(TensorHeader, taps),
    ]);
    let action = header::<ActionChunkHeader>(vec![
        field!(ActionChunkHeader, meta),
        field!(ActionChunkHeader, obs_frame_id),
        field!(ActionChunkHeader, t_obs_ns),
        field!(ActionChunkHeader, dt_ns),
        field!(ActionChunkHeader, stage_done_ns),
        field!(ActionChunkHeader, horizon),
        field!(ActionChunkHeader, action_dim),
    ]);
    let header_name = |s: Stream| match s {
        Stream::Frames => "FrameHeader",
        Stream::Actions => "ActionChunkHeader",
        Stream::S3df | Stream::R3df | Stream::Fused => "TensorHeader",
    };
    let streams: Vec<Value> = Stream::ALL
        .iter()
        .map(|&s| {
            json!({
                "name": s.as_str(),
                "header": header_name(s),
                "max_subscribers": s.max_subscribers(),
                "realtime": delivery(s.realtime_delivery()),
            })
        })
        .collect();
    let stages: serde_json::Map<String, Value> = Stage::ALL
        .iter()
        .map(|s| (s.metric_name().to_owned(), json!(*s as usize)))
        .collect();
    let description = json!({
        "about": "The R3DP wire contract, generated from the Rust definitions by \
                  `R3DP_BLESS=1 cargo test --release -p r3dp-transport wire_json`; do not edit. \
                  shared/transport/src/description.rs says what each entry means.",
        "schema_version": SCHEMA_VERSION,
        "payload_element": {
            "type_name": unsafe_type_name::<Block>(),
            "type_variant": "dynamic",
            "size": BLOCK,
            "align": align_of::<Block>(),
            "note": "payloads are slices of these 64-byte blocks; the header's meta.payload_bytes \
                     says how many bytes are filled",
        },
        "headers": {
            "MsgMeta": meta,
            "FrameHeader": frame,
            "TensorHeader": tensor,
            "ActionChunkHeader": action,
        },
        "constants": {
            "MAX_VIEWS": r3dp_schemas::MAX_VIEWS,
            "MAX_STAGES": r3dp_schemas::MAX_STAGES,
            "MAX_RANK": r3dp_schemas::MAX_RANK,
            "MAX_TAPS": r3dp_schemas::MAX_TAPS,
            "NO_FRAME": r3dp_schemas::NO_FRAME,
            "GENERATION_FRAMES": r3dp_schemas::GENERATION_FRAMES,
            "MAX_NAMESPACE_LEN": r3dp_schemas::MAX_NAMESPACE_LEN,
            "FRAME_PROPRIO_ALIGN": 8,
        },
        "pixel_format": {
            "rgb8_planar": PixelFormat::Rgb8Planar as u32,
            "rgb8": PixelFormat::Rgb8 as u32,
        },
        "dtype": {
            "f32": DType::F32 as u32,
            "f16": DType::F16 as u32,
            "bf16": DType::Bf16 as u32,
            "u8": DType::U8 as u32,
        },
        "tensor_kind": {
            "s3df": TensorKind::S3df as u32,
            "r3df": TensorKind::R3df as u32,
            "fused": TensorKind::Fused as u32,
        },
        "stage": stages,
        "streams": streams,
        "deterministic_delivery": delivery(DETERMINISTIC_DELIVERY),
        "service": {
            "name": "r3dp/{namespace}/{stream}",
            "max_publishers": MAX_PUBLISHERS,
            "subscriber_max_borrowed_samples": MAX_BORROWED,
            "publisher_max_loaned_samples": MAX_LOANED,
            "publisher_allocation_strategy": "static",
            "event": {
                "same_name_as_the_stream": true,
                "sample_event_id": 0,
                "notifier_created_event": NOTIFIER_CREATED_EVENT,
                "max_notifiers": MAX_NOTIFIERS,
                "max_listeners": "max_subscribers + 1",
            },
        },
        "runtime": {
            "root_path": "$R3DP_RUNTIME_DIR/{namespace}/, else ${TMPDIR:-/tmp}/r3dp-{euid}/{namespace}/ \
                          (folders mode 0700)",
            "max_root_and_prefix_bytes": MAX_ROOT_AND_PREFIX,
            "prefix": "r3dp{fnv1a32 of \"{euid}/{namespace}\" as 8 lowercase hex digits}_",
            "fnv1a32": { "offset_basis": 0x811c_9dc5_u32, "prime": 0x0100_0193_u32 },
            "cleanup_dead_nodes_on_creation": true,
            "cleanup_dead_nodes_on_destruction": true,
            "cleanup_dead_nodes_on_open": true,
        },
    });
    let mut text = serde_json::to_string_pretty(&description).expect("JSON values serialise");
    text.push('\n');
    text
}

fn header_of_meta() -> Value {
    json!({
        "type_name": unsafe_type_name::<MsgMeta>(),
        "size": size_of::<MsgMeta>(),
        "align": align_of::<MsgMeta>(),
        "fields": [
            field!(MsgMeta, schema_version),
            field!(MsgMeta, header_bytes),
            field!(MsgMeta, seq),
            field!(MsgMeta, payload_bytes),
            field!(MsgMeta, t_send_ns),
        ],
    })
}

fn unsafe_type_name<T: iceoryx2::prelude::ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` is `unsafe` only because implementors promise a stable layout; reading it
    // has no preconditions.
    unsafe { <T as iceoryx2::prelude::ZeroCopySend>::type_name() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn committed() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(WIRE_JSON)
    }

    /// The committed `schemas/wire.json` is what the Rust definitions say. `R3DP_BLESS=1` rewrites
    /// it (then review the diff: a changed layout also needs a new `SCHEMA_VERSION`).
    #[test]
    fn wire_json_matches_the_rust_definitions() {
        let now = wire_description();
        let path = committed();
        if std::env::var_os("R3DP_BLESS").is_some() {
            std::fs::write(&path, &now).expect("write schemas/wire.json");
            return;
        }
        let file = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{}: {e} (R3DP_BLESS=1 writes it)", path.display()));
        assert!(
            file == now,
            "{} is out of date with the Rust definitions: run `R3DP_BLESS=1 cargo test --release \
             -p r3dp-transport wire_json` and review the diff",
            path.display()
        );
    }

    /// The headers are `Pod` (no padding), so the described fields, end to end, must fill each
    /// header exactly: a field added to a struct but not to the description fails here.
    #[test]
    fn the_described_fields_tile_each_header_without_gaps() {
        let v: Value = serde_json::from_str(&wire_description()).unwrap();
        let headers = v["headers"].as_object().unwrap();
        let elem_size = |t: &str| match t {
            "u32" => 4,
            "u64" | "f64" => 8,
            other => headers[other]["size"].as_u64().unwrap(),
        };
        assert_eq!(headers.len(), 4);
        for (name, h) in headers {
            let mut end = 0;
            for f in h["fields"].as_array().unwrap() {
                assert_eq!(f["offset"].as_u64().unwrap(), end, "{name}.{}", f["name"]);
                let count: u64 = f["shape"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|d| d.as_u64().unwrap())
                    .product();
                end += elem_size(f["type"].as_str().unwrap()) * count;
            }
            assert_eq!(
                end,
                h["size"].as_u64().unwrap(),
                "{name}: fields end before the header"
            );
        }
    }

    #[test]
    fn the_description_carries_every_field_at_its_pinned_offset() {
        let v: Value = serde_json::from_str(&wire_description()).unwrap();
        let frame = &v["headers"]["FrameHeader"];
        assert_eq!(frame["size"], 880);
        assert_eq!(frame["type_name"], "r3dp.FrameHeader.v2");
        let fields = frame["fields"].as_array().unwrap();
        assert_eq!(fields.len(), 12);
        let ext = fields.iter().find(|f| f["name"] == "extrinsics").unwrap();
        assert_eq!(ext["offset"], 368);
        assert_eq!(ext["shape"], json!([4, 16]));
        assert_eq!(v["payload_element"]["align"], 64);
        assert_eq!(v["streams"][0]["name"], "frames");
        assert_eq!(v["streams"][0]["max_subscribers"], 5);
        assert_eq!(v["streams"][4]["realtime"]["kind"], "lossless");
        assert_eq!(v["streams"][4]["realtime"]["history_size"], 0);
        assert_eq!(v["stage"]["policy"], 4);
    }

    #[test]
    fn the_documented_prefix_rule_is_the_transport_s() {
        // The rule as the description states it, computed here by hand for one namespace.
        let ns = r3dp_schemas::Namespace::new("demo").unwrap();
        // SAFETY: geteuid has no preconditions.
        let uid = unsafe { libc::geteuid() };
        let key = format!("{uid}/demo");
        let mut h: u32 = 0x811c_9dc5;
        for b in key.bytes() {
            h = (h ^ u32::from(b)).wrapping_mul(0x0100_0193);
        }
        assert_eq!(crate::Transport::shm_prefix(&ns), format!("r3dp{h:08x}_"));
    }
}
