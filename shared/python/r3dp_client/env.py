"""A gymnasium-style loop on the pipeline's action chunks, and a toy robot to run it with.

:class:`PipelineEnv` is the executor the Rust camera is for the built-in simulator: it publishes the
robot's observation, takes the chunk computed from it, skips the steps that are already past (the
camera's stale-step rule) and applies the others one per control period, then observes again —
one observation per chunk, ``n_action_steps`` steps of each, as the policies were trained. It has
gymnasium's ``reset`` / ``step`` signatures without depending on gymnasium: the *policy* is the
pipeline, so ``step`` takes no action argument.

:class:`ToyRobot` stands in for a real robot: two pinhole cameras over a table and one gripper dot
per arm that moves as the actions say. It is not the built-in simulator (that one is Rust; a
policy trained on it will not solve this toy) — it exists so the loop runs anywhere.
"""

import time

import numpy as np

from .client import ActionSubscriber, FramePublisher, monotonic_ns


class ToyRobot:
    """Two arms as coloured dots on a grey table, seen by a head and a front camera."""

    def __init__(self, height=126, width=224, views=2, seed=0):
        self.views, self.height, self.width = views, height, width
        self.proprio_dim = self.action_dim = 10  # x, y, z, yaw, grip per arm
        self.rng = np.random.default_rng(seed)
        self.steps = 0
        self.reset()

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.state = np.zeros(10, np.float32)
        self.state[[0, 5]] = self.rng.uniform(-0.2, 0.2, 2)
        self.state[[1, 6]] = self.rng.uniform(-0.1, 0.1, 2)
        self.state[[2, 7]] = 0.1
        self.steps = 0

    def cameras(self):
        w, h = self.width, self.height
        K = np.tile(np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]]),
                    (self.views, 1, 1))
        T = np.tile(np.eye(4), (self.views, 1, 1))
        T[:, 2, 3] = 1.0
        for v in range(1, self.views):
            T[v, 0, 3] = -0.3 * v
        return K, T

    def observe(self):
        """(images ``[V, H, W, 3]`` uint8, K, T_cw, proprio)."""
        K, T = self.cameras()
        img = np.full((self.views, self.height, self.width, 3), 90, np.uint8)
        for v in range(self.views):
            for arm, colour in ((0, (220, 40, 40)), (1, (40, 40, 220))):
                x, y, z = self.state[5 * arm:5 * arm + 3]
                p = T[v] @ np.array([x, y, z, 1.0])
                u, w_ = (K[v] @ p[:3])[:2] / max(p[2], 1e-3)
                u, w_ = int(np.clip(u, 2, self.width - 3)), int(np.clip(w_, 2, self.height - 3))
                img[v, w_ - 2:w_ + 3, u - 2:u + 3] = colour
        return img, K, T, self.state.copy()

    def apply(self, action):
        """One control period: the arms move toward the commanded pose."""
        a = np.nan_to_num(np.asarray(action, np.float32)[:10])
        self.state += 0.5 * (np.clip(a, -1, 1) - self.state)
        self.steps += 1


class PipelineEnv:
    """``reset()`` → (observation, info); ``step()`` → (observation, reward, terminated,
    truncated, info), driven by the pipeline's chunks."""

    def __init__(self, robot, frames: FramePublisher, actions: ActionSubscriber, *,
                 n_action_steps=8, max_steps=400, chunk_timeout=30.0):
        self.robot, self.frames, self.actions = robot, frames, actions
        self.n_action_steps = n_action_steps
        self.max_steps = max_steps
        self.chunk_timeout = chunk_timeout
        self.last_frame = None
        self.executed = self.stale = 0

    def _observe_and_send(self):
        obs = self.robot.observe()
        self.last_frame = self.frames.send(*obs)
        return obs

    def reset(self, seed=None):
        self.robot.reset(seed)
        # The episode's seed names its frames (the policy's noise is drawn from it).
        self.frames.new_episode(0 if seed is None else seed)
        obs = self._observe_and_send()
        return obs, {"frame_id": self.last_frame}

    def step(self):
        # The chunk of the last observation (older ones, if any, are superseded).
        while True:
            chunk = self.actions.next(timeout=self.chunk_timeout)
            if chunk is None:
                raise TimeoutError(f"no action chunk for frame {self.last_frame} in "
                                   f"{self.chunk_timeout} s")
            if chunk.obs_frame_id >= self.last_frame:
                break
            chunk.release()
        n = min(self.n_action_steps, chunk.horizon)
        skipped = chunk.stale_steps(chunk_steps=n)
        for k in range(skipped, n):
            # Step k drives the period [t_obs + k·dt, t_obs + (k+1)·dt).
            wait = (chunk.step_time_ns(k) - monotonic_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            self.robot.apply(chunk.actions[k])
        info = {"obs_frame_id": chunk.obs_frame_id, "stale_steps": skipped,
                "latency_ms": (chunk.t_received_ns - chunk.t_obs_ns) / 1e6}
        self.executed += n - skipped
        self.stale += skipped
        chunk.release()
        # The rest of the last period, then the next observation.
        wait = (chunk.step_time_ns(n) - monotonic_ns()) / 1e9
        if wait > 0:
            time.sleep(wait)
        obs = self._observe_and_send()
        truncated = self.robot.steps >= self.max_steps
        return obs, 0.0, False, truncated, info
