"""Make a Gymnasium env, reset it with a fixed task, step it and save rendered frames.

    python examples/gym_make_and_render.py [--out runs/examples/gym_make_and_render] [--steps 90]

Writes ``first.png``, ``middle.png``, ``last.png`` and ``pouring.mp4`` (a frame every 3rd step) into
``--out`` and prints the last reward and the grams poured. The scene is a coarse Pouring (``spacing: 0.02``
m: 27 particles, so the whole run takes seconds); the default ``spacing`` is 0.01 m (8× the particles).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

import spnets_gym  # noqa: F401  (registers SPNets/Plate-v0, SPNets/Pouring-v0, SPNets/Catching-v0)
from spnets_gym.render import write_video


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/examples/gym_make_and_render"))
    parser.add_argument("--steps", type=int, default=90)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    # Any scene config key can be overridden at make time (merged over Pouring's defaults): a coarse liquid,
    # and a target range the smaller cup can hold. obs_mode="state" gives a float vector; "pixels" (default)
    # gives the paper's 160 x 120 binary camera labels.
    env = gym.make("SPNets/Pouring-v0", render_mode="rgb_array", obs_mode="state", render_size=(320, 240),
                   config={"spacing": 0.02, "target_grams_max": 200.0})
    print(f"{env.spec.id}: {env.unwrapped.scene.particle_count} particles, action space {env.action_space}")

    # options fix the task variation (here the target mass); keys left out are drawn from the env's RNG.
    observation, info = env.reset(seed=0, options={"target_grams": 150.0})
    frames = [env.render()]  # (H, W, 3) uint8 RGB
    reward = 0.0
    for step in range(args.steps):
        # Actions are in [-1, 1] and scaled to the cup's angular velocity limit (±1.5 rad/s): tilt at full
        # speed for 60 steps (1 s, 1.5 rad), then turn back upright.
        action = np.array([1.0 if step < 60 else -1.0], dtype=np.float32)
        observation, reward, terminated, truncated, info = env.step(action)
        if step % 3 == 2:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()

    # OpenCV writes BGR; the frames are RGB. The middle picture is two thirds in (the stream, by default).
    for name, frame in (("first", frames[0]), ("middle", frames[2 * len(frames) // 3]), ("last", frames[-1])):
        cv2.imwrite(str(args.out / f"{name}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    video = write_video(frames, args.out / "pouring.mp4", fps=20.0)
    print(f"steps: {step + 1}, last reward: {float(reward):.4f}, grams_poured: {info['grams_poured']:.1f} "
          f"(target {info['target_grams']:.0f}), sim_unstable: {info['sim_unstable']}")
    print(f"wrote {len(frames)} frames to {video} and first/middle/last.png in {args.out}")


if __name__ == "__main__":
    main()
