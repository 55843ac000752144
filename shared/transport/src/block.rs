//! The element type of every stream's payload slice.

use iceoryx2::prelude::ZeroCopySend;

/// 64 bytes, 64-aligned: payloads are slices of these, so receivers can view tensors as `&[f32]`
/// (and SIMD-load them) in place.
///
/// Why not `[u8]` with a 64-byte payload alignment: iceoryx2 pads every *element* of a slice to the
/// payload alignment, so that reserved 64 bytes of shared memory per payload byte (a 2 GiB data
/// segment for a 1.2 MB feature stream — sparse on tmpfs, but address space, overcommit and
/// `/dev/shm` limits see the full size). A 64-byte element gives the alignment at no cost.
#[derive(Debug, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[repr(align(64))]
#[type_name("r3dp.Block64")]
pub(crate) struct Block([u8; BLOCK]);

/// Bytes per [`Block`].
pub(crate) const BLOCK: usize = 64;

/// Blocks that hold `bytes` bytes.
pub(crate) fn blocks_for(bytes: usize) -> usize {
    bytes.div_ceil(BLOCK)
}
