"""ctypes mirrors of the R3DP wire headers (``schemas/`` in the Rust workspace).

Every stream carries one iceoryx2 sample per message: one of these headers as the *user header*,
and a payload of 64-byte, 64-aligned blocks (``r3dp.Block64``). The layouts here are written by
hand so that they read like the Rust structs; ``tests/test_layout.py`` checks every size,
alignment, type name and field offset against ``schemas/wire.json``, which the Rust side generates
from its own definitions (and checks in its own test), so the two languages cannot drift apart.
"""

import ctypes

#: Version of the wire layout; part of every iceoryx2 type name.
SCHEMA_VERSION = 2
MAX_VIEWS = 4
MAX_STAGES = 8
MAX_RANK = 6
MAX_TAPS = 8
NO_FRAME = (1 << 64) - 1
#: Frame ids of one camera start occupy their own block of 2**32 ids.
GENERATION_FRAMES = 1 << 32
MAX_NAMESPACE_LEN = 32
#: The payload block: every payload is a slice of these.
BLOCK = 64
BLOCK_TYPE_NAME = "r3dp.Block64"

#: The proprio floats start at the pixels rounded up to this many bytes.
FRAME_PROPRIO_ALIGN = 8
#: iceoryx2 settings of every stream's services (``shared/transport/src/context.rs``).
MAX_PUBLISHERS = 1
SUBSCRIBER_MAX_BORROWED_SAMPLES = 2
PUBLISHER_MAX_LOANED_SAMPLES = 2
NOTIFIER_CREATED_EVENT = 1
MAX_NOTIFIERS = 2
#: Longest runtime folder + shared-memory prefix iceoryx2's socket paths allow.
MAX_ROOT_AND_PREFIX = 62

PIXEL_FORMAT = {"rgb8_planar": 1, "rgb8": 2}
DTYPE = {"f32": 1, "f16": 2, "bf16": 3, "u8": 4}
TENSOR_KIND = {"s3df": 1, "r3df": 2, "fused": 3}
#: Index of each stage's slot in ``stage_done_ns``.
STAGE = {"camera": 0, "slow_encoder": 1, "fast_encoder": 2, "fuser": 3, "policy": 4}


class _Header(ctypes.Structure):
    """A wire header: its iceoryx2 type name is the class attribute ``_type_name``."""

    _type_name = ""

    @classmethod
    def type_name(cls):
        # iceoryx2's Python bindings ask a payload or header class for its name this way.
        return cls._type_name


class MsgMeta(_Header):
    """Transport bookkeeping, stamped on send; the first field of every header."""

    _type_name = "r3dp.MsgMeta.v2"
    _fields_ = [
        ("schema_version", ctypes.c_uint32),
        ("header_bytes", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("payload_bytes", ctypes.c_uint64),
        ("t_send_ns", ctypes.c_uint64),
    ]


class FrameHeader(_Header):
    """A multi-view camera frame. Payload: ``num_views`` images (view-major), zero padding to a
    multiple of 8 bytes, then ``proprio_len`` little-endian float32. ``intrinsics[v]`` is K (3×3,
    row-major) and ``extrinsics[v]`` is T_cw (4×4, world → camera, OpenCV axes)."""

    _type_name = "r3dp.FrameHeader.v2"
    _fields_ = [
        ("meta", MsgMeta),
        ("frame_id", ctypes.c_uint64),
        ("t_capture_ns", ctypes.c_uint64),
        ("episode_seed", ctypes.c_uint64),
        ("num_views", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint32),
        ("proprio_len", ctypes.c_uint32),
        ("episode_frame", ctypes.c_uint32),
        ("intrinsics", (ctypes.c_double * 9) * MAX_VIEWS),
        ("extrinsics", (ctypes.c_double * 16) * MAX_VIEWS),
    ]


class TensorHeader(_Header):
    """A feature tensor (S3DF, R3DF, fused embedding): ``shape[:rank]`` elements of ``dtype``."""

    _type_name = "r3dp.TensorHeader.v2"
    _fields_ = [
        ("meta", MsgMeta),
        ("source_frame_id", ctypes.c_uint64),
        ("keyframe_id", ctypes.c_uint64),
        ("t_capture_ns", ctypes.c_uint64),
        ("episode_seed", ctypes.c_uint64),
        ("stage_done_ns", ctypes.c_uint64 * MAX_STAGES),
        ("kind", ctypes.c_uint32),
        ("dtype", ctypes.c_uint32),
        ("rank", ctypes.c_uint32),
        ("num_taps", ctypes.c_uint32),
        ("episode_frame", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("shape", ctypes.c_uint32 * MAX_RANK),
        ("taps", ctypes.c_uint32 * MAX_TAPS),
    ]


class ActionChunkHeader(_Header):
    """An action chunk: ``horizon × action_dim`` float32, step-major; step k is due at
    ``t_obs_ns + k·dt_ns`` (CLOCK_MONOTONIC)."""

    _type_name = "r3dp.ActionChunkHeader.v2"
    _fields_ = [
        ("meta", MsgMeta),
        ("obs_frame_id", ctypes.c_uint64),
        ("t_obs_ns", ctypes.c_uint64),
        ("dt_ns", ctypes.c_uint64),
        ("stage_done_ns", ctypes.c_uint64 * MAX_STAGES),
        ("horizon", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
    ]


HEADERS = {h.__name__: h for h in (MsgMeta, FrameHeader, TensorHeader, ActionChunkHeader)}

#: Each stream's header and realtime delivery (``schemas/src/streams.rs``), checked against
#: ``schemas/wire.json`` by the layout test.
STREAMS = {
    "frames": {"header": FrameHeader, "max_subscribers": 5, "realtime": ("queue", 4)},
    "s3df": {"header": TensorHeader, "max_subscribers": 4, "realtime": ("latest", 1)},
    "r3df": {"header": TensorHeader, "max_subscribers": 4, "realtime": ("queue", 4)},
    "fused": {"header": TensorHeader, "max_subscribers": 4, "realtime": ("queue", 4)},
    "actions": {"header": ActionChunkHeader, "max_subscribers": 4, "realtime": ("lossless", 4)},
}
#: Every stream's delivery in the deterministic modes (lockstep, naive).
DETERMINISTIC_DELIVERY = ("lossless", 4)


def qos(delivery):
    """iceoryx2 QoS of a delivery ``(kind, depth)``: (subscriber buffer, history, safe overflow),
    as ``shared/transport/src/context.rs`` sets them."""
    kind, depth = delivery
    if kind == "latest":
        return 1, 1, True
    if kind == "queue":
        return max(depth, 1), 1, True
    if kind == "lossless":
        return max(depth, 1), 0, False
    raise ValueError(f"unknown delivery {kind!r}")


def frame_payload_bytes(views, height, width, proprio_len):
    """Bytes of a planar (or interleaved) RGB8 frame's payload: pixels, pad to 8, proprio f32."""
    return proprio_offset(views, height, width) + 4 * proprio_len


def proprio_offset(views, height, width):
    """Offset of the proprio floats: the pixels rounded up to 8 bytes."""
    pixels = views * height * width * 3
    a = FRAME_PROPRIO_ALIGN
    return (pixels + a - 1) // a * a


def stale_steps(header, now_ns, chunk_steps=None):
    """Steps of a chunk that are stale at ``now_ns`` — already past when it arrives — with the
    rule of the Rust camera (``services/pipeline/src/wire.rs``). Receding execution
    (``chunk_steps=None``): step k is due at ``t_obs + k·dt`` (step 0 always is). Chunk execution
    (``chunk_steps`` = n_action_steps): step k drives the period after its due time, so it is
    stale once ``t_obs + (k+1)·dt`` has passed; only the first ``chunk_steps`` count."""

    def due(k):
        return min(header.t_obs_ns + k * header.dt_ns, (1 << 64) - 1)

    if chunk_steps is None:
        return sum(1 for k in range(header.horizon) if due(k) <= now_ns)
    return sum(1 for k in range(min(chunk_steps, header.horizon)) if due(k + 1) <= now_ns)
