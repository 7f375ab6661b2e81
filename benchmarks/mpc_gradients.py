#!/usr/bin/env python
"""Do the planner's gradients point the right way? Autograd against finite differences of the horizon loss.

For each scene, a few mid-episode states (the scripted controller run for some steps) and a few random
directions ``d`` in action space, compare the directional derivative of the MPC horizon loss
``L(a) = Σ_t loss(s_t, a_t · limits)`` (``T`` steps, float64) from autograd, ``∇L·d``, with central
differences ``(L(a + εd) − L(a − εd)) / 2ε`` at several ε. The step is piecewise (the neighbour set, the
neighbour-count relaxation, the correction and speed caps), so at ε = 1e-3 the difference quotient can
average over kinks that autograd does not see. ``--smooth`` runs the same with the smooth variants of
the physics (``SPNetConfig.smooth``): a smooth neighbour count and soft caps.

    python benchmarks/mpc_gradients.py                 # table + results/mpc_gradients.json
    python benchmarks/mpc_gradients.py --smooth both   # hard and smooth side by side
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.harness import add_threads_argument, markdown_table, set_threads, write_results  # noqa: E402
from spnets_gym.scenes import make_scene  # noqa: E402

SCENES = {"plate": {}, "pouring": {}, "catching": {}}
#: Steps of the scripted controller before the probed state (mid-task: liquid moving).
WARMUP = {"plate": 20, "pouring": 70, "catching": 130}
VARIATION = {"plate": {"target_bowl": 2}, "pouring": {"target_grams": 150.0},
             "catching": {"initial_direction": 1, "switch_time": 3.3, "rotation_sense": 1}}


def probe(scene_name: str, *, smooth: bool, horizon: int, states: int, directions: int, epsilons: list[float],
          seed: int) -> list[dict]:
    overrides = {"physics": {"smooth": True}} if smooth else {}
    scene = make_scene(scene_name, overrides, dtype=torch.float64)
    limits = torch.tensor(scene.control_limits, dtype=torch.float64)
    generator = torch.Generator().manual_seed(seed)
    state = scene.initial_state(1, variation=VARIATION[scene_name], generator=generator)
    rows = []
    with torch.no_grad():
        for _ in range(WARMUP[scene_name]):
            state = scene.step(state, scene.scripted_control(state))
    for k in range(states):
        with torch.no_grad():  # the next probed state: 5 more scripted steps
            for _ in range(5 if k else 0):
                state = scene.step(state, scene.scripted_control(state))
        base = (scene.scripted_control(state) / limits).clamp(-0.9, 0.9).expand(horizon, 1, -1).clone()
        actions = base.requires_grad_(True)
        loss, _ = scene.horizon_loss(state, actions * limits)
        (gradient,) = torch.autograd.grad(loss.sum(), actions)
        for _ in range(directions):
            d = torch.randn(actions.shape, generator=generator, dtype=torch.float64)
            d = d / d.norm()
            analytic = float((gradient * d).sum())
            row = {"scene": scene_name, "smooth": smooth, "state": k, "analytic": analytic}
            with torch.no_grad():
                for eps in epsilons:
                    plus = scene.horizon_loss(state, (base.detach() + eps * d) * limits)[0]
                    minus = scene.horizon_loss(state, (base.detach() - eps * d) * limits)[0]
                    numeric = float((plus - minus).sum()) / (2 * eps)
                    row[f"fd_{eps:g}"] = numeric
            rows.append(row)
    return rows


def summarise(rows: list[dict], epsilons: list[float]) -> list[dict]:
    table = []
    for key in sorted({(r["scene"], r["smooth"]) for r in rows}):
        sub = [r for r in rows if (r["scene"], r["smooth"]) == key]
        entry = {"scene": key[0], "physics": "smooth" if key[1] else "hard", "probes": len(sub)}
        for eps in epsilons:
            a = np.array([r["analytic"] for r in sub])
            n = np.array([r[f"fd_{eps:g}"] for r in sub])
            rel = np.abs(a - n) / np.maximum(np.abs(n), 1e-12)
            entry[f"sign_agree_{eps:g}"] = float(np.mean(np.sign(a) == np.sign(n)))
            entry[f"median_rel_err_{eps:g}"] = float(np.median(rel))
        table.append(entry)
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES))
    parser.add_argument("--smooth", choices=["off", "on", "both"], default="off")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--states", type=int, default=3)
    parser.add_argument("--directions", type=int, default=3)
    parser.add_argument("--epsilons", type=float, nargs="+", default=[1e-3, 1e-4, 1e-6])
    parser.add_argument("--seed", type=int, default=0)
    add_threads_argument(parser, 2)
    parser.add_argument("--out", type=Path, default=Path("results/mpc_gradients.json"))
    args = parser.parse_args()
    set_threads(args.threads)
    variants = {"off": [False], "on": [True], "both": [False, True]}[args.smooth]
    rows, start = [], time.perf_counter()
    for scene_name in args.scenes:
        for smooth in variants:
            rows += probe(scene_name, smooth=smooth, horizon=args.horizon, states=args.states,
                          directions=args.directions, epsilons=args.epsilons, seed=args.seed)
    table = summarise(rows, args.epsilons)
    header = ["scene", "physics", "probes"] + [f"{m}_{e:g}" for e in args.epsilons for m in ("sign_agree", "median_rel_err")]
    print(markdown_table(header, [[f"{entry[h]:.3g}" if isinstance(entry[h], float) else entry[h] for h in header]
                                  for entry in table]))
    write_results(args.out, {"args": vars(args) | {"out": str(args.out)}, "table": table, "rows": rows,
                             "seconds": time.perf_counter() - start})
    print(f"wrote {args.out} ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
