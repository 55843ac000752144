"""End to end: this client as the camera of a real ``r3dp up`` with ``source = "external"``.

Lockstep mode (lossless streams, key frames fixed by the frame count), random weights, so the
test is exact on any machine: 200 frames in, one action chunk per frame (one per inference) out,
each naming its frame, carrying its capture time, the control period and stage times in pipeline
order; then the example loop (``PipelineEnv`` with the toy robot) for a few chunks. Needs the ``r3dp`` binary: ``$R3DP_BIN``, else ``target/release/r3dp``.
"""

import os
import re
import signal
import subprocess
import tempfile
import time
import unittest

import numpy as np

from r3dp_client import (ActionSubscriber, FrameError, FramePublisher, PipelineNotRunning,
                         R3dpError)
from r3dp_client.env import PipelineEnv, ToyRobot

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
BIN = os.environ.get("R3DP_BIN", os.path.join(ROOT, "target", "release", "r3dp"))
FRAMES = 200
#: Steps of the example loop (examples/connect_robot.py's PipelineEnv) run after the 200 frames.
ENV_STEPS = 6
#: Frames the pipeline gets in all: the 200, then the loop's reset and one per step.
TOTAL = FRAMES + 1 + ENV_STEPS

CONFIG = """
[pipeline]
namespace = "{ns}"
mode = "lockstep"
tau = 4
views = 2
height = 56
width = 84
rate_hz = 10.0
execution = "receding"
seed = 3
duration = 0.0
out = "{out}"
ready_timeout = 300.0

[pipeline.camera]
source = "external"
external_timeout = 2.0

[pipeline.models]
preset = "cpu"
"""


def rig(views, h, w, k):
    """A fixed two-camera rig and a pattern image that moves with ``k``."""
    K = np.tile(np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]]), (views, 1, 1))
    T = np.tile(np.eye(4), (views, 1, 1))
    T[:, 2, 3] = 1.2
    T[1, 0, 3] = 0.3
    y, x = np.mgrid[0:h, 0:w]
    img = np.empty((views, h, w, 3), np.uint8)  # interleaved, as cameras deliver it
    for v in range(views):
        for c in range(3):
            img[v, :, :, c] = (x * 3 + y * 5 + k * 7 + c * 50 + v * 30) % 256
    return img, K, T


class ExternalSourceTest(unittest.TestCase):
    def test_python_frames_in_one_chunk_per_frame_out(self):
        self.assertTrue(os.access(BIN, os.X_OK), f"{BIN} missing: cargo build --release")
        ns = f"py-{os.getpid()}-{int(time.time()) % 100000}"
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "run")
            cfg = os.path.join(tmp, "external.toml")
            # The nodes of the shipped external config; the pipeline settings of this test.
            with open(os.path.join(ROOT, "configs", "external.toml")) as f:
                nodes = f.read().split("[[nodes]]", 1)[1]
            with open(cfg, "w") as f:
                f.write(CONFIG.format(ns=ns, out=out) + "\n[[nodes]]" + nodes)
            log = open(os.path.join(tmp, "up.log"), "w+")
            up = subprocess.Popen([BIN, "up", cfg], stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True)
            try:
                self.run_client(out, up)
            except BaseException:
                log.seek(0)
                print(log.read()[-4000:])
                raise
            finally:
                if up.poll() is None:
                    os.killpg(up.pid, signal.SIGINT)
                try:
                    up.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    os.killpg(up.pid, signal.SIGKILL)
                    up.wait()
            log.seek(0)
            text = log.read()
            log.close()
            self.assertEqual(up.returncode, 0, text[-4000:])
            # The supervisor's table: the policy made one chunk per frame, nothing was dropped,
            # rejected or restarted; the camera node watched every frame.
            for service in ("policy", "fuser", "fast-encoder", "camera"):
                m = re.search(rf"^{service}\s+(\d+)\s+(\d+)\s+(\d+)\s+\d+\s+(\d+)$", text, re.M)
                self.assertIsNotNone(m, f"{service} row missing:\n{text[-4000:]}")
                self.assertEqual(tuple(int(g) for g in m.groups()), (0, TOTAL, 0, 0), service)
            with open(os.path.join(out, "camera", "camera.log")) as f:
                camera_log = f.read()
            self.assertIn(f"external source: received {TOTAL} frames", camera_log)
            self.assertIn(f"{TOTAL} chunks, 0 frames without a chunk", camera_log)
            self.assertIn("external source: no frames for", camera_log)
            m = re.search(r"(\d+) silences", camera_log)
            self.assertTrue(m and int(m.group(1)) >= 1, camera_log[-2000:])

    def run_example_loop(self, frames, actions):
        """The example loop on the same pipeline: the toy robot observed once per chunk, 4 steps
        of each executed (or skipped as stale by the camera's rule), every chunk answering the
        frame the loop sent last."""
        robot = ToyRobot(frames.height, frames.width, frames.views)
        self.assertEqual(robot.proprio_dim, frames.proprio_dim)
        env = PipelineEnv(robot, frames, actions, n_action_steps=4, chunk_timeout=120)
        obs, info = env.reset(seed=0)
        self.assertEqual(info["frame_id"], env.last_frame)
        for _ in range(ENV_STEPS):
            sent = env.last_frame
            obs, reward, terminated, truncated, info = env.step()
            self.assertEqual(info["obs_frame_id"], sent)
            self.assertGreater(env.last_frame, sent)
            self.assertEqual(len(obs), 4)  # images, K, T_cw, proprio
        # The chunk of the loop's last observation, so that none is left in flight.
        c = actions.next(timeout=120)
        self.assertIsNotNone(c, f"no chunk for frame {env.last_frame}")
        self.assertEqual(c.obs_frame_id, env.last_frame)
        c.release()
        self.assertEqual(env.executed + env.stale, 4 * ENV_STEPS)
        self.assertEqual(robot.steps, env.executed)
        self.assertGreater(env.executed, 0)
        self.assertTrue(np.isfinite(robot.state).all())

    def run_client(self, out, up):
        resolved = os.path.join(out, "resolved.toml")
        deadline = time.monotonic() + 60
        while not os.path.exists(resolved):
            self.assertIsNone(up.poll(), "r3dp up exited before writing resolved.toml")
            self.assertLess(time.monotonic(), deadline, "no resolved.toml after 60 s")
            time.sleep(0.05)
        frames = FramePublisher.from_config(resolved)
        actions = ActionSubscriber.from_config(resolved)
        # slow encoder, fast encoder, fuser and the camera node's watcher
        frames.wait_for_pipeline(timeout=300)
        V, H, W = frames.views, frames.height, frames.width
        img, K, T = rig(V, H, W, 0)
        with self.assertRaises(FrameError):
            frames.send(img[:1], K, T)
        with self.assertRaises(FrameError):
            frames.send(img.astype(np.float32), K, T)
        with self.assertRaises(FrameError):
            frames.send(img, K[:, :2], T)
        with self.assertRaises(FrameError):
            frames.send(img[:, :-1], K, T)  # one row short
        with self.assertRaises(FrameError):
            frames.send(img[:, :, :-1], K, T)  # one column short
        with self.assertRaises(FrameError):
            frames.send(img, K, T, np.zeros(frames.proprio_dim + 1, np.float32))
        bad = K.copy()
        bad[1, 0, 0] = np.nan
        with self.assertRaises(FrameError):
            frames.send(img, bad, T)
        sent = {}
        first = None
        kept = None
        for k in range(FRAMES):
            if k % 50 == 0:
                frames.new_episode()
            img, K, T = rig(V, H, W, k)
            t = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
            fid = frames.send(img, K, T, np.full(frames.proprio_dim, 0.01 * k, np.float32),
                              t_capture_ns=t)
            first = fid if first is None else first
            sent[fid] = t
            # Lockstep: the pipeline answers each frame before the next one is needed.
            c = actions.next(timeout=120)
            self.assertIsNotNone(c, f"no chunk for frame {fid}")
            self.assertEqual(c.obs_frame_id, fid)
            self.assertEqual(c.t_obs_ns, t)
            self.assertEqual(c.dt_ns, 100_000_000)
            self.assertEqual((c.horizon, c.action_dim), c.actions.shape)
            self.assertTrue(np.isfinite(c.actions).all())
            st = c.stage_done_ns
            self.assertTrue(t <= st["fast_encoder"] <= st["fuser"] <= st["policy"] <= c.t_send_ns
                            <= c.t_received_ns, st)
            if kept is None:
                # A view kept past release() holds its sample: the pipeline cannot reuse it.
                kept, kept_copy = c.actions, c.actions.copy()
                with self.assertRaises(ValueError):
                    kept[0, 0] = 1.0  # read-only: the chunk belongs to every reader
            c.release()
        self.assertEqual(len(sent), FRAMES)
        self.assertEqual(first + FRAMES - 1, max(sent))
        self.assertEqual(actions.received, FRAMES)
        self.assertEqual(actions.dropped, 0)
        self.assertEqual(frames.unreached, 0)
        # 199 chunks later, the kept view still reads its own chunk.
        self.assertTrue(np.array_equal(kept, kept_copy))
        self.run_example_loop(frames, actions)
        frames.close()
        with self.assertRaises(R3dpError):
            frames.send(img, K, T)
        # No frames now: the pipeline is idle, not hung (no chunk, no restart), and the camera node
        # reports the silence once external_timeout (2 s) has passed.
        self.assertIsNone(actions.next(timeout=0.5))
        time.sleep(3.0)
        self.assertIsNone(up.poll(), "the pipeline stopped while its source was silent")


class NoPipelineTest(unittest.TestCase):
    def test_clear_errors_without_a_pipeline(self):
        ns = f"py-none-{os.getpid()}"
        frames = FramePublisher(ns, views=2, height=56, width=84, proprio_dim=10)
        img, K, T = rig(2, 56, 84, 0)
        with self.assertRaises(PipelineNotRunning):
            frames.send(img, K, T)
        with self.assertRaises(PipelineNotRunning):
            frames.wait_for_subscribers(1, timeout=0.2)
        with self.assertRaises(PipelineNotRunning):
            ActionSubscriber(ns).next(timeout=0.1)
        with self.assertRaises(ValueError):
            FramePublisher("Bad/Name", views=2, height=56, width=84, proprio_dim=10)


if __name__ == "__main__":
    unittest.main()
