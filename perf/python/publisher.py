"""The Python side of `r3dp-perf python-client`: publishes frames at a fixed rate through
r3dp_client into a running pipeline (source = "external") and writes how long each
`FramePublisher.send` took (loan, copy of the pixels into shared memory, header, send, wake-up),
and how long until the sample was handed over (its `t_send_ns`: checks, loan, copy, header).

    python perf/python/publisher.py --namespace NS --seconds 15 --out send-times.json
"""

import argparse
import json
import time

import numpy as np

from r3dp_client import FramePublisher, PipelineNotRunning, monotonic_ns

ap = argparse.ArgumentParser()
ap.add_argument("--namespace", required=True)
ap.add_argument("--mode", default="realtime")
ap.add_argument("--views", type=int, default=2)
ap.add_argument("--height", type=int, default=126)
ap.add_argument("--width", type=int, default=224)
ap.add_argument("--proprio", type=int, default=10)
ap.add_argument("--rate", type=float, default=10.0)
ap.add_argument("--seconds", type=float, default=15.0)
ap.add_argument("--out", required=True)
a = ap.parse_args()

frames = FramePublisher(a.namespace, views=a.views, height=a.height, width=a.width,
                        proprio_dim=a.proprio, mode=a.mode)
frames.wait_for_pipeline(timeout=300)
V, H, W = a.views, a.height, a.width
K = np.tile(np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1.0]]), (V, 1, 1))
T = np.tile(np.eye(4), (V, 1, 1))
T[:, 2, 3] = 1.2
y, x = np.mgrid[0:H, 0:W]
base = ((x * 3 + y * 5)[None, None] + np.arange(3)[None, :, None, None] * 50
        + np.arange(V)[:, None, None, None] * 30)
proprio = np.zeros(a.proprio, np.float32)
send_ns = []
prepare_ns = []
period = 1.0 / a.rate
start = time.monotonic()
k = 0
while time.monotonic() - start < a.seconds:
    due = start + k * period
    wait = due - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    img = ((base + 7 * k) % 256).astype(np.uint8)  # [V, 3, H, W], made before the clock starts
    t0 = monotonic_ns()
    try:
        frames.send(img, K, T, proprio, t_capture_ns=t0)
    except PipelineNotRunning:
        break
    send_ns.append(monotonic_ns() - t0)
    prepare_ns.append(frames.last_t_send_ns - t0)
    k += 1
with open(a.out, "w") as f:
    json.dump({"frames": k, "send_ns": send_ns, "prepare_ns": prepare_ns}, f)
