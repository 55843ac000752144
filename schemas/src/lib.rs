//! Wire types of the R3DP pipeline: everything that crosses a process boundary.
//!
//! Every message on every stream is one iceoryx2 sample: a `#[repr(C)]` user header from this crate,
//! followed by a `[u8]` payload whose layout the header describes. Three headers exist:
//!
//! - [`FrameHeader`]: multi-view camera frames with intrinsics `K`, extrinsics `T_cw` and proprio;
//! - [`TensorHeader`]: feature tensors (S3DF, R3DF, fused embeddings) with dtype, shape and taps;
//! - [`ActionChunkHeader`]: timestamped action chunks from the policy.
//!
//! Each header starts with a [`MsgMeta`] that the transport stamps on send (schema version, sequence
//! number, payload size, send time), so a receiver can validate a sample and count drops without
//! knowing which header it holds. Stream names and their delivery semantics live in [`streams`].
//!
//! The layout is part of the contract: a Python `ctypes` mirror will read these bytes, so every header
//! derives [`bytemuck::Pod`] (which rejects hidden padding at compile time) and the tests pin sizes,
//! alignments and field offsets. Changing a field means bumping [`SCHEMA_VERSION`], which is also part
//! of every iceoryx2 type name (`r3dp.FrameHeader.v2`), so old and new processes refuse to connect.
//!
//! ```
//! use r3dp_schemas::{FrameHeader, PixelFormat, WireHeader};
//! let mut h = FrameHeader::default();
//! h.num_views = 2;
//! h.height = 168;
//! h.width = 308;
//! h.pixel_format = PixelFormat::Rgb8Planar as u32;
//! h.proprio_len = 14;
//! assert_eq!(h.pixel_bytes(), 2 * 3 * 168 * 308);
//! assert!(h.validate().is_ok());
//! ```
#![warn(missing_docs)]

mod action;
pub mod clock;
mod frame;
mod recorded;
pub mod streams;
mod tensor;

pub use action::ActionChunkHeader;
pub use frame::{
    FrameHeader, GENERATION_ENV, GENERATION_FRAMES, MAX_VIEWS, PixelFormat, REALTIME_ENV,
    first_frame_id, frame_generation,
};
pub use recorded::Recorded;
pub use streams::{DETERMINISTIC_DELIVERY, Delivery, MAX_NAMESPACE_LEN, Namespace, Stream};
pub use tensor::{
    DType, MAX_RANK, MAX_STAGES, MAX_TAPS, NO_FRAME, Stage, TensorHeader, TensorKind,
};

use iceoryx2::prelude::ZeroCopySend;

/// Version of the wire layout. Bump it whenever any header changes; it is embedded in every header's
/// iceoryx2 type name and checked on every received sample.
pub const SCHEMA_VERSION: u32 = 2;

/// Per-message bookkeeping that the transport writes on send. First field of every header.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("r3dp.MsgMeta.v2")]
pub struct MsgMeta {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// `size_of` the whole header as the writer saw it.
    pub header_bytes: u32,
    /// Per-publisher sequence number, starting at 0; a gap means samples were overwritten (dropped).
    pub seq: u64,
    /// Number of payload bytes the writer filled.
    pub payload_bytes: u64,
    /// CLOCK_MONOTONIC time (ns) right before `send()`.
    pub t_send_ns: u64,
}

/// Error of a header whose fields are out of range or disagree with its payload.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SchemaError {
    /// A field holds a value outside its range.
    #[error("{header}.{field} = {value}: {expected}")]
    Field {
        /// Header type, e.g. `FrameHeader`.
        header: &'static str,
        /// Field name.
        field: &'static str,
        /// The value found.
        value: u64,
        /// What was expected, in words.
        expected: &'static str,
    },
    /// The payload is shorter than the header says.
    #[error("{header}: payload has {actual} bytes, header describes {expected}")]
    PayloadSize {
        /// Header type.
        header: &'static str,
        /// Bytes the header describes.
        expected: usize,
        /// Bytes present.
        actual: usize,
    },
    /// A recorded message is shorter than its header.
    #[error("{header}: message has {actual} bytes, shorter than the {expected}-byte header")]
    Short {
        /// Header type.
        header: &'static str,
        /// Bytes of the header.
        expected: usize,
        /// Bytes present.
        actual: usize,
    },
    /// The writer used a different wire layout.
    #[error("{header}: schema version {found}, this build speaks {expected}")]
    Version {
        /// Header type.
        header: &'static str,
        /// [`SCHEMA_VERSION`] of this build.
        expected: u32,
        /// Version found in the sample.
        found: u32,
    },
    /// A stream or namespace name is malformed.
    #[error("invalid name {name:?}: {why}")]
    Name {
        /// The offending name.
        name: String,
        /// What is wrong with it.
        why: &'static str,
    },
}

/// A header that can travel on an R3DP stream.
///
/// Implemented by the three headers of this crate; the transport is generic over it.
pub trait WireHeader:
    ZeroCopySend + bytemuck::Pod + Default + core::fmt::Debug + Send + 'static
{
    /// Short name used in errors, e.g. `FrameHeader`.
    const NAME: &'static str;

    /// The iceoryx2 type name, e.g. `r3dp.FrameHeader.v1`.
    fn wire_type_name() -> &'static str {
        // SAFETY: `type_name` is only `unsafe` because implementors promise a stable layout; reading
        // it has no preconditions.
        unsafe { <Self as ZeroCopySend>::type_name() }
    }

    /// The transport bookkeeping.
    fn meta(&self) -> &MsgMeta;

    /// The transport bookkeeping, for the sender to stamp.
    fn meta_mut(&mut self) -> &mut MsgMeta;

    /// Number of payload bytes this header describes, or an error if its fields are out of range.
    fn payload_bytes(&self) -> Result<usize, SchemaError>;

    /// Checks the fields and that `actual_payload` bytes are enough for what the header describes.
    fn validate_with_payload(&self, actual_payload: usize) -> Result<(), SchemaError> {
        let meta = self.meta();
        if meta.schema_version != SCHEMA_VERSION {
            return Err(SchemaError::Version {
                header: Self::NAME,
                expected: SCHEMA_VERSION,
                found: meta.schema_version,
            });
        }
        let expected = self.payload_bytes()?;
        if actual_payload < expected || (meta.payload_bytes as usize) < expected {
            return Err(SchemaError::PayloadSize {
                header: Self::NAME,
                expected,
                actual: actual_payload.min(meta.payload_bytes as usize),
            });
        }
        Ok(())
    }
}

/// Returns a `SchemaError::Field` unless `ok`.
pub(crate) fn check_field(
    ok: bool,
    header: &'static str,
    field: &'static str,
    value: u64,
    expected: &'static str,
) -> Result<(), SchemaError> {
    if ok {
        Ok(())
    } else {
        Err(SchemaError::Field {
            header,
            field,
            value,
            expected,
        })
    }
}

/// Implements `Default` as all-zero (arrays longer than 32 have no `Default`), and `WireHeader`.
macro_rules! wire_header {
    ($ty:ident) => {
        impl Default for $ty {
            fn default() -> Self {
                bytemuck::Zeroable::zeroed()
            }
        }
        impl $crate::WireHeader for $ty {
            const NAME: &'static str = stringify!($ty);
            fn meta(&self) -> &$crate::MsgMeta {
                &self.meta
            }
            fn meta_mut(&mut self) -> &mut $crate::MsgMeta {
                &mut self.meta
            }
            fn payload_bytes(&self) -> Result<usize, $crate::SchemaError> {
                self.validate()?;
                Ok(self.described_payload_bytes())
            }
        }
    };
}
pub(crate) use wire_header;

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn msg_meta_layout_is_pinned() {
        assert_eq!(size_of::<MsgMeta>(), 32);
        assert_eq!(align_of::<MsgMeta>(), 8);
        assert_eq!(offset_of!(MsgMeta, schema_version), 0);
        assert_eq!(offset_of!(MsgMeta, header_bytes), 4);
        assert_eq!(offset_of!(MsgMeta, seq), 8);
        assert_eq!(offset_of!(MsgMeta, payload_bytes), 16);
        assert_eq!(offset_of!(MsgMeta, t_send_ns), 24);
    }

    #[test]
    fn every_type_name_carries_the_schema_version() {
        let suffix = format!(".v{SCHEMA_VERSION}");
        for name in [
            FrameHeader::wire_type_name(),
            TensorHeader::wire_type_name(),
            ActionChunkHeader::wire_type_name(),
        ] {
            assert!(name.starts_with("r3dp."), "{name}");
            assert!(name.ends_with(&suffix), "{name} lacks {suffix}");
        }
    }

    #[test]
    fn wrong_schema_version_is_rejected_with_both_versions() {
        let mut h = ActionChunkHeader {
            horizon: 8,
            action_dim: 14,
            ..Default::default()
        };
        h.meta.schema_version = SCHEMA_VERSION + 1;
        h.meta.payload_bytes = 8 * 14 * 4;
        let err = h.validate_with_payload(8 * 14 * 4).unwrap_err();
        assert_eq!(
            err,
            SchemaError::Version {
                header: "ActionChunkHeader",
                expected: SCHEMA_VERSION,
                found: SCHEMA_VERSION + 1
            }
        );
    }
}
