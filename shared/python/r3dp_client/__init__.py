"""Python client of the R3DP pipeline: push camera frames in, take action chunks out, zero-copy
over the pipeline's own iceoryx2 shared memory.

    from r3dp_client import FramePublisher, ActionSubscriber
    frames = FramePublisher.from_config("runs/external/resolved.toml")
    actions = ActionSubscriber.from_config("runs/external/resolved.toml")
    frames.wait_for_pipeline()
    frame_id = frames.send(images, K, T_cw, proprio)
    chunk = actions.next()          # chunk.obs_frame_id == frame_id, chunk.actions [8, 10]
"""

from .client import (
    ActionSubscriber,
    Chunk,
    Connection,
    FrameError,
    FramePublisher,
    PipelineNotRunning,
    R3dpError,
    WireError,
    monotonic_ns,
    shm_prefix,
)

__all__ = [
    "ActionSubscriber",
    "Chunk",
    "Connection",
    "FrameError",
    "FramePublisher",
    "PipelineNotRunning",
    "R3dpError",
    "WireError",
    "monotonic_ns",
    "shm_prefix",
]
