"""Connect your robot: the pipeline's camera is this script.

    target/release/r3dp up configs/external.toml &      # every stage but the camera
    target/pyenv/bin/python shared/python/examples/connect_robot.py [--episodes 2]

Replace ToyRobot with your robot's driver: observe() returns the two views, K, T_cw and the
proprio vector; apply() executes one step of a chunk.
"""

import argparse
import tomllib

from r3dp_client import ActionSubscriber, FramePublisher
from r3dp_client.env import PipelineEnv, ToyRobot

ap = argparse.ArgumentParser()
ap.add_argument("--resolved", default="runs/external/resolved.toml",
                help="the resolved config `r3dp up` wrote (namespace, mode, geometry)")
ap.add_argument("--episodes", type=int, default=2)
ap.add_argument("--steps", type=int, default=80, help="control steps per episode")
args = ap.parse_args()

frames = FramePublisher.from_config(args.resolved)
actions = ActionSubscriber.from_config(args.resolved)
frames.wait_for_pipeline()  # slow encoder, fast encoder, fuser, the camera node's watcher
with open(args.resolved, "rb") as f:
    n_action_steps = tomllib.load(f)["pipeline"]["n_action_steps"]
robot = ToyRobot(frames.height, frames.width, frames.views)
env = PipelineEnv(robot, frames, actions, n_action_steps=n_action_steps, max_steps=args.steps)
for episode in range(args.episodes):
    obs, info = env.reset(seed=episode)
    truncated = False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step()
    print(f"episode {episode}: {robot.steps} steps, last chunk {info['latency_ms']:.1f} ms after "
          f"its frame, {info['stale_steps']} stale")
print(f"{env.executed} steps executed, {env.stale} stale steps skipped")
