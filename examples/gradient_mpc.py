"""Gradient MPC from Python on a scene: plan, scale the actions to the control limits, step, repeat.

    python examples/gradient_mpc.py [--out runs/examples/gradient_mpc] [--steps 30] [--horizon 6]

Two copies of a coarse Plate scene (``resolution: 0.5``: 8 particles) with targets bowl 0 and bowl 3 are
driven for ``--steps`` real steps, once with zero controls (the baseline) and once with
:class:`~spnets_gym.policies.mpc.GradientMPC`, which at every step rolls the differentiable scene
``--horizon`` steps ahead, backpropagates the summed task loss into the planned actions and takes one
normalised gradient step on them (paper §5.2). Prints the task loss (mean distance [m] of the liquid to the
target bowl's opening) at the start and, with the fraction of the liquid in the target bowl, after both runs,
and writes them to ``mpc.json`` in ``--out``.

**Actions versus controls.** ``GradientMPC.plan(state)`` returns *actions* ``(B, C)`` in ``[-1, 1]``, the
units of the envs' ``Box(-1, 1)`` action space. ``Scene.step(state, controls)`` takes *controls*: physical
velocities in the scene's units per second (plate: tilt rates in rad/s). Multiply by the scene's limits
before stepping::

    limits = torch.tensor(scene.control_limits, dtype=scene.dtype, device=scene.device)   # (C,)
    controls = planner.plan(state) * limits                                               # (B, C)
    state = scene.step(state, controls)

This is what the planner itself does inside its rollouts (``horizon_loss(state, actions * limits)``), what
the envs do (``SceneTask.action_to_control``) and what the APG trainer's MPC behaviour does. Forgetting it
raises no error: ``Scene.step`` takes an action ``a`` as the velocity ``a`` (not ``a · limit``) and clamps it
to ``±control_limits``, so the plan runs at ``1 / limit`` of its speed where the limit is above 1 (plate:
half) and clipped where it is below (catching: 0.5 m/s), and what is executed is not what was planned.
Over an env it is the other way round: ``env.step`` takes the actions as they are and scales them itself
(``MPCPolicy(env.unwrapped.scene).act(observation, env.unwrapped.state)`` gives them, one row per copy).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from spnets_gym.policies.mpc import GradientMPC, MPCConfig
from spnets_gym.scenes import make_scene


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/examples/gradient_mpc"))
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--horizon", type=int, default=6)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    scene = make_scene("plate", {"resolution": 0.5})  # any config key merges over the scene's defaults
    variation = {"target_bowl": torch.tensor([0, 3])}  # B = 2 copies, planned in one batched rollout
    limits = torch.tensor(scene.control_limits, dtype=scene.dtype, device=scene.device)  # (C,) = 2 rad/s, 2 rad/s
    print(f"plate: {scene.particle_count} particles, controls {scene.control_names} limited to "
          f"+/-{scene.control_limits} (per second)")

    def run(controller: str) -> dict[str, list[float]]:
        planner = GradientMPC(scene, MPCConfig(horizon=args.horizon, iterations=1, step_size=0.5))
        state = scene.initial_state(2, variation=variation)
        controls = torch.zeros(2, scene.control_dim, dtype=scene.dtype, device=scene.device)
        for _ in range(args.steps):
            if controller == "mpc":
                actions = planner.plan(state)  # (B, C) in [-1, 1]; plan() takes its own gradients
                controls = actions * limits     # -> (B, C) rad/s: the scaling Scene.step expects
            with torch.no_grad():               # the real step needs no graph
                state = scene.step(state, controls)
        metrics = scene.metrics(state)
        return {"loss_m": scene.loss(state, controls).tolist(),
                "fraction_in_target": metrics["fraction_in_target"].tolist()}

    start = scene.initial_state(2, variation=variation)
    zeros = torch.zeros(2, scene.control_dim, dtype=scene.dtype, device=scene.device)
    print(f"{'at the start':>14}: loss [m] {', '.join(f'{v:.3f}' for v in scene.loss(start, zeros).tolist())}")
    started = time.perf_counter()
    before = run("zero")
    after = run("mpc")
    seconds = time.perf_counter() - started
    for name, result in (("zero controls", before), ("gradient MPC", after)):
        print(f"{name:>14} after {args.steps} steps: loss [m] "
              f"{', '.join(f'{v:.3f}' for v in result['loss_m'])}; fraction in target bowl "
              f"{', '.join(f'{v:.2f}' for v in result['fraction_in_target'])}")
    (args.out / "mpc.json").write_text(json.dumps({"steps": args.steps, "horizon": args.horizon,
                                                   "target_bowl": [0, 3], "before": before, "after": after,
                                                   "seconds": seconds}, indent=2))
    print(f"wrote {args.out / 'mpc.json'} ({seconds:.1f} s)")


if __name__ == "__main__":
    main()
