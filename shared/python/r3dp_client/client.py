"""Zero-copy ports into a running R3DP pipeline: push frames in, take action chunks out.

A pipeline started with ``source = "external"`` (``r3dp up CONFIG``) runs every stage but the camera's
frame production: this module is that camera. It opens the same iceoryx2 services as the Rust
transport (``shared/transport/src/context.rs``; the rules are in ``schemas/wire.json``): service
``r3dp/<namespace>/<stream>``, payload slices of ``r3dp.Block64``, the header as iceoryx2 user
header, the stream's QoS, a twin event service for wake-ups, and the namespace's own root folder
and shared-memory prefix.

Copies: :meth:`FramePublisher.send` writes the images straight into the loaned shared-memory chunk
(one pass over the pixels, the copy from your array; an interleaved ``[V, H, W, 3]`` array is
transposed to planar in that same pass). :class:`Chunk` exposes the actions as a numpy view of the
received sample (no copy) for as long as you hold it.
"""

import ctypes
import os
import stat
import string
import time

import iceoryx2 as iox2
import numpy as np

from . import wire


class R3dpError(Exception):
    """Base of every error of this package."""


class FrameError(R3dpError, ValueError):
    """A frame that does not fit the pipeline: wrong shape, dtype, view count or values."""


class PipelineNotRunning(R3dpError):
    """No pipeline stage is on the other side of a port (or it went away)."""


class WireError(R3dpError):
    """A received sample that breaks the wire contract (schema version, sizes)."""


def monotonic_ns():
    """CLOCK_MONOTONIC in ns: the pipeline's one time base (``time.monotonic_ns`` on Linux)."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def _fnv1a32(data):
    h = 0x811C9DC5
    for b in data:
        h = ((h ^ b) * 0x01000193) & 0xFFFFFFFF
    return h


def shm_prefix(namespace):
    """The namespace's shared-memory prefix: ``r3dp<fnv1a32("<euid>/<namespace>")>_``."""
    return "r3dp%08x_" % _fnv1a32(f"{os.geteuid()}/{namespace}".encode())


def runtime_root():
    """``$R3DP_RUNTIME_DIR``, else ``$TMPDIR/r3dp-<euid>`` (``/tmp`` without ``TMPDIR``), as the
    Rust transport (``std::env::temp_dir``) has it."""
    root = os.environ.get("R3DP_RUNTIME_DIR")
    if root is not None:
        return root
    return os.path.join(os.environ.get("TMPDIR", "/tmp"), f"r3dp-{os.geteuid()}")


def check_namespace(namespace):
    """Raises ``ValueError`` unless ``namespace`` is 1–32 of ``[a-z0-9_-]`` starting alphanumeric."""
    allowed = string.ascii_lowercase + string.digits
    ok = (
        isinstance(namespace, str)
        and 1 <= len(namespace) <= wire.MAX_NAMESPACE_LEN
        and all(c in allowed or c in "_-" for c in namespace)
        and namespace[0] in allowed
    )
    if not ok:
        raise ValueError(
            f"invalid namespace {namespace!r}: 1 to 32 characters of a-z, 0-9, '_' and '-', "
            "starting with a letter or digit"
        )


def _private_dir(path, sticky_ok=False):
    """The checks of ``shared/transport/src/access.rs``: a real folder of this user's, not
    writable by group or others — or, for the folder above the namespace's, a sticky shared one
    like ``/tmp``, where no one else can rename or remove what is ours."""
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
    except OSError as e:
        raise R3dpError(f"cannot create the runtime folder {path}: {e} (set R3DP_RUNTIME_DIR to "
                        "a writable folder)") from e
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise R3dpError(f"{path} is not a real folder; the runtime folder must be one")
    if sticky_ok and st.st_mode & stat.S_ISVTX:
        return
    if st.st_uid != os.geteuid():
        raise R3dpError(f"{path} belongs to uid {st.st_uid}, not to this user")
    if st.st_mode & 0o022:
        raise R3dpError(
            f"{path} is writable by group or others (mode {st.st_mode & 0o777:03o}): they could "
            "replace the pipeline's sockets"
        )


class Connection:
    """One process's iceoryx2 node in a pipeline namespace, configured as the Rust transport's."""

    def __init__(self, namespace, node_name="python-client"):
        check_namespace(namespace)
        self.namespace = namespace
        base = runtime_root()
        root = os.path.join(base, namespace)
        if len(root) + 1 + len(shm_prefix(namespace)) > wire.MAX_ROOT_AND_PREFIX:
            raise R3dpError(
                f"runtime folder {root!r} is too long: iceoryx2's socket paths allow "
                f"{wire.MAX_ROOT_AND_PREFIX - len(shm_prefix(namespace))} bytes of folder (set "
                "R3DP_RUNTIME_DIR to a shorter path)"
            )
        _private_dir(base, sticky_ok=True)
        _private_dir(root)
        cfg = iox2.config.default()
        g = cfg.global_cfg
        g.prefix = iox2.FileName.new(shm_prefix(namespace))
        g.root_path = iox2.Path.new(root + "/")
        g.node.cleanup_dead_nodes_on_creation = True
        g.node.cleanup_dead_nodes_on_destruction = True
        g.service.cleanup_dead_nodes_on_open = True
        self.config = cfg
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(node_name))
            .config(cfg)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )

    def services(self, stream, delivery):
        """The pub/sub service of ``stream`` (with the stream's header and QoS) and its event twin."""
        spec = wire.STREAMS[stream]
        header = spec["header"]
        subscribers = spec["max_subscribers"]
        buffer, history, safe_overflow = wire.qos(delivery)
        name = iox2.ServiceName.new(f"r3dp/{self.namespace}/{stream}")
        # The payload is a slice of 64-byte, 64-aligned blocks; ctypes (Python 3.11) cannot express
        # a 64-byte alignment, so the type detail is set by hand, as the bindings' own
        # `publish_subscribe` does for a slice type.
        builder = getattr(self.node.service_builder(name), "__publish_subscribe")()
        getattr(builder, "__set_payload_type")(iox2.Slice[ctypes.c_uint8])
        detail = (
            iox2.TypeDetail.new()
            .type_variant(iox2.TypeVariant.Dynamic)
            .type_name(iox2.TypeName.new(wire.BLOCK_TYPE_NAME))
            .size(wire.BLOCK)
            .alignment(wire.BLOCK)
        )
        builder = getattr(builder, "__payload_type_details")(detail).user_header(header)
        try:
            pubsub = (
                builder.enable_safe_overflow(safe_overflow)
                .subscriber_max_buffer_size(buffer)
                .history_size(history)
                .subscriber_max_borrowed_samples(wire.SUBSCRIBER_MAX_BORROWED_SAMPLES)
                .max_subscribers(subscribers)
                .max_publishers(wire.MAX_PUBLISHERS)
                .open_or_create()
            )
        except Exception as e:  # iceoryx2 raises its own exception types
            raise R3dpError(
                f"cannot open stream r3dp/{self.namespace}/{stream} ({e!r}): another schema "
                "version, or a pipeline of another mode (realtime vs lockstep QoS)?"
            ) from e
        event = (
            self.node.service_builder(name)
            .event()
            .notifier_created_event(iox2.EventId.new(wire.NOTIFIER_CREATED_EVENT))
            .max_notifiers(wire.MAX_NOTIFIERS)
            .max_listeners(subscribers + 1)
            .open_or_create()
        )
        return pubsub, event


def delivery_for(stream, mode):
    """The delivery of ``stream`` in pipeline ``mode`` (``realtime``, ``inline``, ``lockstep``,
    ``naive``)."""
    if mode in ("lockstep", "naive"):
        return wire.DETERMINISTIC_DELIVERY
    if mode in ("realtime", "inline"):
        return wire.STREAMS[stream]["realtime"]
    raise ValueError(f"unknown mode {mode!r}: expected realtime, inline, lockstep or naive")


class FramePublisher:
    """Publishes multi-view frames into a pipeline, as its camera.

    ``views``, ``height``, ``width`` and ``proprio_dim`` must be the pipeline's (``[pipeline]`` of
    its config; :meth:`from_config` reads them). Frame ids continue across restarts of the
    client: the first id is ``generation · 2**32`` with ``generation`` the CLOCK_MONOTONIC time in
    units of 2**26 ns (67 ms), so a client restarted later never numbers its frames below its
    predecessor's (the fast encoder keys its state on frame ids).

    Lossless streams (lockstep, naive): ``send`` waits while a reader's buffer (4 frames) is full,
    as the Rust camera does — inside iceoryx2, where Ctrl-C is not seen. Send a frame, then wait
    for its chunk (what :class:`r3dp_client.env.PipelineEnv` does), and the buffers never fill.
    """

    def __init__(self, namespace, *, views, height, width, proprio_dim, mode="realtime",
                 first_frame_id=None, connection=None):
        for name, v, lo, hi in (("views", views, 1, wire.MAX_VIEWS), ("height", height, 1, 8192),
                                ("width", width, 1, 8192), ("proprio_dim", proprio_dim, 0, 1024)):
            if not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{name} = {v!r}: expected an integer in {lo}..={hi}")
        self.conn = connection or Connection(namespace, "python-camera")
        self.views, self.height, self.width, self.proprio_dim = views, height, width, proprio_dim
        self.mode = mode
        delivery = delivery_for("frames", mode)
        self.lossless = delivery[0] == "lossless"
        self._pubsub, event = self.conn.services("frames", delivery)
        self.payload_bytes = wire.frame_payload_bytes(views, height, width, proprio_dim)
        self._blocks = -(-self.payload_bytes // wire.BLOCK)
        builder = (
            self._pubsub.publisher_builder()
            .initial_max_slice_len(self._blocks)
            .allocation_strategy(iox2.AllocationStrategy.Static)
            .max_loaned_samples(wire.PUBLISHER_MAX_LOANED_SAMPLES)
        )
        if self.lossless:
            builder = builder.backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered)
        try:
            self._publisher = builder.create()
        except Exception as e:
            raise R3dpError(
                f"cannot publish frames in namespace {namespace!r} ({e!r}): is another camera "
                "(or client) publishing there? A pipeline with source = \"external\" has none."
            ) from e
        self._notifier = event.notifier_builder().create()
        self._event = event
        if first_frame_id is None:
            first_frame_id = ((monotonic_ns() >> 26) & 0xFFFFFFFF) * wire.GENERATION_FRAMES
        self.next_frame_id = first_frame_id
        self.episode_frame = 0
        #: The frames' ``episode_seed`` (the policy draws its diffusion noise from it and the
        #: frame's index in the episode); set by :meth:`new_episode`.
        self.episode_seed = 0
        #: CLOCK_MONOTONIC time the last frame was handed over (its ``meta.t_send_ns``).
        self.last_t_send_ns = None
        self._seq = 0
        #: Samples that missed a reader which existed but had not connected yet (as the Rust
        #: publisher's ``unreached``).
        self.unreached = 0
        self._pixels = views * 3 * height * width
        self._proprio_at = wire.proprio_offset(views, height, width)

    @classmethod
    def from_config(cls, resolved_toml, **kw):
        """A publisher for the pipeline that ``r3dp up`` runs from ``<out>/resolved.toml``."""
        import tomllib

        with open(resolved_toml, "rb") as f:
            p = tomllib.load(f)["pipeline"]
        return cls(p["namespace"], views=p["views"], height=p["height"], width=p["width"],
                   proprio_dim=p["proprio_dim"], mode=p["mode"], **kw)

    def subscriber_count(self):
        """Frame readers the stream has now."""
        return self._pubsub.dynamic_config.number_of_subscribers

    def wait_for_pipeline(self, timeout=120.0):
        """Waits until the pipeline's frame readers are there: 4 (slow encoder, fast encoder, fuser,
        the camera node's watcher), 3 in inline mode. The supervisor starts readers before
        writers and the camera node last, so with a recorder (which subscribes first) the count
        is reached once every encoder has subscribed."""
        self.wait_for_subscribers(3 if self.mode == "inline" else 4, timeout)

    def wait_for_subscribers(self, n, timeout=120.0):
        """Waits until the stream has ``n`` readers — realtime and lockstep: 4 (slow encoder, fast
        encoder, fuser, the camera node's watcher), inline: 3, one more when recording — then
        gives them 150 ms to connect. Raises :class:`PipelineNotRunning` after ``timeout`` s.
        :meth:`wait_for_pipeline` knows ``n``."""
        deadline = time.monotonic() + timeout
        while self.subscriber_count() < n:
            if time.monotonic() > deadline:
                raise PipelineNotRunning(
                    f"only {self.subscriber_count()} of {n} frame readers in namespace "
                    f"{self.conn.namespace!r} after {timeout:.0f} s: is `r3dp up` running with "
                    "source = \"external\" and this namespace?"
                )
            time.sleep(0.005)
        self._publisher.update_connections()
        time.sleep(0.15)

    def new_episode(self, seed=0):
        """The next frame starts an episode (the key-frame schedule restarts; the pipeline waits
        for the slow encoder's feature of that frame). ``seed`` names the episode: the policy's
        diffusion noise is drawn from it and each frame's index in the episode, as
        ``r3dp eval policy`` draws it for a simulator episode of that seed."""
        if not isinstance(seed, int) or not 0 <= seed < 1 << 64:
            raise FrameError(f"episode seed {seed!r}: expected an int in 0..2**64")
        self.episode_frame = 0
        self.episode_seed = seed

    def _check(self, name, a, shape, kinds):
        if not isinstance(a, np.ndarray):
            raise FrameError(f"{name}: expected a numpy array, got {type(a).__name__}")
        if a.dtype.kind not in kinds:
            raise FrameError(f"{name}: dtype {a.dtype}, expected {kinds_text(kinds)}")
        if a.shape != shape:
            raise FrameError(f"{name}: shape {a.shape}, expected {shape}")

    def send(self, images, K, T_cw, proprio=None, t_capture_ns=None):
        """Publishes one frame; returns its frame id.

        ``images``: uint8 ``[V, 3, H, W]`` (planar) or ``[V, H, W, 3]`` (interleaved, transposed
        while it is written); ``K``: ``[V, 3, 3]`` intrinsics at this resolution; ``T_cw``:
        ``[V, 4, 4]`` world → camera (OpenCV axes); ``proprio``: ``[proprio_dim]`` floats;
        ``t_capture_ns``: CLOCK_MONOTONIC capture time (default: the call's start). Raises :class:`FrameError`
        for a wrong shape, dtype or non-finite geometry, :class:`PipelineNotRunning` when no
        pipeline stage reads the stream.
        """
        t_call = monotonic_ns()
        if self._publisher is None:
            raise R3dpError("this FramePublisher is closed")
        V, H, W = self.views, self.height, self.width
        if not isinstance(images, np.ndarray):
            raise FrameError(f"images: expected a numpy array, got {type(images).__name__}")
        if images.dtype != np.uint8:
            raise FrameError(f"images: dtype {images.dtype}, expected uint8")
        if images.ndim != 4 or images.shape[0] != V:
            raise FrameError(
                f"images: shape {images.shape}, expected {V} views as [{V}, 3, {H}, {W}] or "
                f"[{V}, {H}, {W}, 3] (the pipeline has {V} views of {W}×{H})"
            )
        if images.shape == (V, 3, H, W):
            planar = images
        elif images.shape == (V, H, W, 3):
            planar = images.transpose(0, 3, 1, 2)
        else:
            raise FrameError(
                f"images: shape {images.shape}, expected [{V}, 3, {H}, {W}] or [{V}, {H}, {W}, 3]"
            )
        self._check("K", K, (V, 3, 3), "fiu")
        self._check("T_cw", T_cw, (V, 4, 4), "fiu")
        K = np.ascontiguousarray(K, dtype=np.float64)
        T_cw = np.ascontiguousarray(T_cw, dtype=np.float64)
        if not (np.isfinite(K).all() and np.isfinite(T_cw).all()):
            raise FrameError("K and T_cw must be finite (PRoPE turns a NaN camera into NaN features)")
        if proprio is None:
            proprio = np.zeros(self.proprio_dim, np.float32)
        self._check("proprio", proprio, (self.proprio_dim,), "fiu")
        if t_capture_ns is not None and not 0 <= int(t_capture_ns) < 1 << 64:
            raise FrameError(f"t_capture_ns = {t_capture_ns}: expected CLOCK_MONOTONIC ns (0..2**64)")
        readers = self.subscriber_count()
        if readers == 0:
            raise PipelineNotRunning(
                f"no frame reader in namespace {self.conn.namespace!r}: start the pipeline "
                "(`r3dp up CONFIG` with source = \"external\")"
            )
        frame_id = self.next_frame_id
        sample = self._publisher.loan_slice_uninit(self._blocks)
        base = sample.payload_ptr
        # The loaned chunk as numpy arrays: the only copy of the pixels is this assignment.
        dst = np.ctypeslib.as_array((ctypes.c_uint8 * self._pixels).from_address(base))
        dst.shape = (V, 3, H, W)
        dst[...] = planar
        pad = self._proprio_at - self._pixels
        if pad:
            ctypes.memset(base + self._pixels, 0, pad)
        if self.proprio_dim:
            pro = np.ctypeslib.as_array(
                (ctypes.c_float * self.proprio_dim).from_address(base + self._proprio_at)
            )
            pro[...] = proprio
        h = sample.user_header().contents
        ctypes.memset(ctypes.addressof(h), 0, ctypes.sizeof(h))
        h.frame_id = frame_id
        h.t_capture_ns = t_call if t_capture_ns is None else int(t_capture_ns)
        h.num_views, h.height, h.width = V, H, W
        h.pixel_format = wire.PIXEL_FORMAT["rgb8_planar"]
        h.proprio_len = self.proprio_dim
        h.episode_frame = self.episode_frame
        h.episode_seed = self.episode_seed
        # Geometry as one memmove per matrix block (row-major float64, as the header holds it).
        ctypes.memmove(ctypes.addressof(h.intrinsics), K.ctypes.data, K.nbytes)
        ctypes.memmove(ctypes.addressof(h.extrinsics), T_cw.ctypes.data, T_cw.nbytes)
        m = h.meta
        m.schema_version = wire.SCHEMA_VERSION
        m.header_bytes = ctypes.sizeof(wire.FrameHeader)
        m.seq = self._seq
        m.payload_bytes = self.payload_bytes
        m.t_send_ns = self.last_t_send_ns = monotonic_ns()
        reached = sample.assume_init().send()
        if isinstance(reached, int) and self.lossless and reached < readers:
            self.unreached += 1
        self._notifier.notify()
        self._seq += 1
        self.next_frame_id += 1
        self.episode_frame += 1
        return frame_id

    def close(self):
        """Releases the ports (also done when the object is collected)."""
        for port in ("_publisher", "_notifier"):
            p = getattr(self, port, None)
            if p is not None:
                p.delete()
                setattr(self, port, None)


def kinds_text(kinds):
    names = {"f": "float", "i": "int", "u": "unsigned int"}
    return " or ".join(names[k] for k in kinds)


class Chunk:
    """One received action chunk. ``actions`` is a read-only ``[horizon, action_dim]`` float32
    view of the sample in shared memory (no copy). The view keeps the sample borrowed for as long
    as it (or any array derived from it without a copy) lives, and a subscriber may borrow 2
    samples at once: :meth:`release` drops the chunk's own references; ``actions.copy()`` keeps
    the values without holding the sample."""

    __slots__ = ("obs_frame_id", "t_obs_ns", "dt_ns", "horizon", "action_dim", "stage_done_ns",
                 "seq", "t_send_ns", "t_received_ns", "actions", "_header", "_sample")

    def __init__(self, sample, header, actions, t_received_ns):
        self._sample = sample
        # A copy (128 bytes): a view of the header would keep the sample borrowed.
        self._header = header
        self.obs_frame_id = header.obs_frame_id
        self.t_obs_ns = header.t_obs_ns
        self.dt_ns = header.dt_ns
        self.horizon = header.horizon
        self.action_dim = header.action_dim
        self.stage_done_ns = {name: header.stage_done_ns[i] for name, i in wire.STAGE.items()}
        self.seq = header.meta.seq
        self.t_send_ns = header.meta.t_send_ns
        self.t_received_ns = t_received_ns
        self.actions = actions

    def step_time_ns(self, k):
        """Due time of step ``k`` (CLOCK_MONOTONIC ns)."""
        return self.t_obs_ns + k * self.dt_ns

    def stale_steps(self, now_ns=None, chunk_steps=None):
        """Steps already past at ``now_ns`` (default: now), with the Rust camera's rule
        (:func:`r3dp_client.wire.stale_steps`)."""
        return wire.stale_steps(self._header, monotonic_ns() if now_ns is None else now_ns,
                                chunk_steps)

    def step_due(self, now_ns=None):
        """Receding execution: the index of the step due now (the newest whose time has come; 0
        before the observation time), or ``None`` once the whole chunk is past."""
        now_ns = monotonic_ns() if now_ns is None else now_ns
        if self.step_time_ns(self.horizon) <= now_ns:
            return None
        return max(self.stale_steps(now_ns) - 1, 0)

    def release(self):
        """Drops this chunk's references to the sample (its header stays readable): the sample
        goes back to the pipeline once no array made from ``actions`` without a copy is alive."""
        self.actions = None
        self._sample = None


class ActionSubscriber:
    """Receives the policy's action chunks, in order, without copying them."""

    def __init__(self, namespace, *, mode="realtime", connection=None):
        self.conn = connection or Connection(namespace, "python-actions")
        delivery = delivery_for("actions", mode)
        buffer, _, _ = wire.qos(delivery)
        self._pubsub, event = self.conn.services("actions", delivery)
        self._subscriber = self._pubsub.subscriber_builder().buffer_size(buffer).create()
        self._listener = event.listener_builder().create()
        self.received = 0
        self.dropped = 0
        self._last_seq = None

    @classmethod
    def from_config(cls, resolved_toml, **kw):
        """A subscriber for the pipeline that ``r3dp up`` runs from ``<out>/resolved.toml``."""
        import tomllib

        with open(resolved_toml, "rb") as f:
            p = tomllib.load(f)["pipeline"]
        return cls(p["namespace"], mode=p["mode"], **kw)

    def publisher_count(self):
        return self._pubsub.dynamic_config.number_of_publishers

    def try_next(self):
        """The next chunk, or ``None`` if none has arrived."""
        sample = self._subscriber.receive()
        if sample is None:
            return None
        now = monotonic_ns()
        h = wire.ActionChunkHeader.from_buffer_copy(sample.user_header().contents)
        m = h.meta
        # A sequence number at or below the last one is a new publisher (a restarted policy).
        if self._last_seq is not None and m.seq > self._last_seq + 1:
            self.dropped += m.seq - self._last_seq - 1
        self._last_seq = m.seq
        if m.schema_version != wire.SCHEMA_VERSION:
            raise WireError(
                f"ActionChunkHeader: schema version {m.schema_version}, this client speaks "
                f"{wire.SCHEMA_VERSION}"
            )
        if not (1 <= h.horizon <= 1024 and 1 <= h.action_dim <= 256):
            raise WireError(f"ActionChunkHeader: horizon {h.horizon}, action_dim {h.action_dim}")
        need = h.horizon * h.action_dim * 4
        have = sample.header.number_of_elements * wire.BLOCK
        if m.payload_bytes < need or have < need:
            raise WireError(
                f"ActionChunkHeader: payload has {min(have, m.payload_bytes)} bytes, header "
                f"describes {need}"
            )
        # The array's base is this ctypes view, which holds the sample: the numpy view cannot
        # outlive the shared-memory chunk it reads.
        view = (ctypes.c_float * (h.horizon * h.action_dim)).from_address(sample.payload_ptr)
        view._r3dp_sample = sample
        actions = np.ctypeslib.as_array(view).reshape(h.horizon, h.action_dim)
        actions.flags.writeable = False
        self.received += 1
        return Chunk(sample, h, actions, now)

    def next(self, timeout=10.0):
        """Waits up to ``timeout`` s for the next chunk. Returns ``None`` on a timeout while the
        policy is up; raises :class:`PipelineNotRunning` if no policy publishes actions."""
        deadline = time.monotonic() + timeout
        while True:
            c = self.try_next()
            if c is not None:
                return c
            left = deadline - time.monotonic()
            if left <= 0:
                if self.publisher_count() == 0:
                    raise PipelineNotRunning(
                        f"no policy publishes actions in namespace {self.conn.namespace!r}"
                    )
                return None
            self._listener.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.05)))

    def __iter__(self):
        while True:
            c = self.next()
            if c is not None:
                yield c

    def close(self):
        for port in ("_subscriber", "_listener"):
            p = getattr(self, port, None)
            if p is not None:
                p.delete()
                setattr(self, port, None)
