#!/usr/bin/env python
"""What each scene computes, and the speed-up of leaving out what it does not need.

Per scene (default config, B = 1, scripted controls): the active terms, the objects, the collision
projections per step (sweep sub-steps + one per solver pass), the calls per step of the ConvSP pair
primitives (``pair_scatter``, ``pair_scatter_scaled``, ``pair_convolve``, ``pair_sum``: the PyTorch path),
of the compiled passes that replace them (``FusedSolverPass``, ``fused_viscosity``) and of the scene-SDF
evaluation (PyTorch or compiled), and the ms per step of the lean step against *everything on* (every term and the
walls' density computed, with λ = 0 for the terms the scene leaves out, so both give the same state —
checked in float64, ``max |Δp|``).

Writes ``results/scene_terms.json`` and ``results/scene_terms.md``.

    python benchmarks/scene_terms.py [--steps 20] [--warmup 5]
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, ROOT, markdown_table, set_threads, write_results  # noqa: E402

ALL_TERMS = frozenset({"pressure", "cohesion", "surface_tension", "viscosity", "collisions", "boundary_density"})
PAIR_OPS = ("pair_scatter", "pair_scatter_scaled", "pair_convolve", "pair_sum")
#: The compiled pair passes that replace them (one call per solver pass, one for the viscosity).
FUSED_PASSES = ("fused_pass", "fused_viscosity")


@contextlib.contextmanager
def counting():
    """Count calls of the pair primitives and compiled passes (as SPNet calls them) and of the scene SDF
    (PyTorch or compiled)."""
    from spnets_gym.physics import convsdf, pbf
    from spnets_gym.physics.fused_pass import FusedSolverPass
    from spnets_gym.physics.fused_sdf import FusedSceneSDF

    calls = dict.fromkeys(PAIR_OPS + FUSED_PASSES + ("scene_sdf",), 0)
    saved = []

    def wrap(owner, name, key=None):
        original = getattr(owner, name)

        def counted(*args, **kwargs):
            calls[key or name] += 1
            return original(*args, **kwargs)
        saved.append((owner, name, original))
        setattr(owner, name, counted)

    for name in PAIR_OPS + ("fused_viscosity",):
        wrap(pbf, name)
    wrap(FusedSolverPass, "__call__", "fused_pass")
    wrap(convsdf, "scene_sdf")
    for name in ("__call__", "surface", "collide"):
        wrap(FusedSceneSDF, name, "scene_sdf")
    try:
        yield calls
    finally:
        for module, name, original in saved:
            setattr(module, name, original)


@contextlib.contextmanager
def everything_on(spnet):
    """Force every term on; the λ of each term the scene leaves out is set to 0 (same result)."""
    import torch

    lean = spnet.active_terms
    saved = {name: getattr(spnet.params, name).detach().clone() for name in ("cohesion", "surface_tension",
                                                                           "viscosity", "pressure")}
    with torch.no_grad():
        for name in saved:
            if name not in lean:
                getattr(spnet.params, name).zero_()
    spnet.active_terms = ALL_TERMS  # the compiled pass follows (SPNet.active_terms)
    try:
        yield
    finally:
        spnet.active_terms = lean
        with torch.no_grad():
            for name, value in saved.items():
                getattr(spnet.params, name).copy_(value)


def time_interleaved(scene, state, steps, warmup):
    """Median ms per step, lean and everything on, timed alternately from the same states.

    Interleaving (and alternating which goes first) makes both medians see the same machine load; timed
    one after the other on a shared machine, the two differed by up to ±30 % from load alone.
    """
    import torch

    lean, full = [], []
    with torch.no_grad():
        for k in range(warmup + steps):
            control = scene.scripted_control(state)
            pair = []
            for mode in (("lean", "full") if k % 2 == 0 else ("full", "lean")):
                if mode == "full":
                    with everything_on(scene.spnet):
                        started = time.perf_counter()
                        scene.step(state, control)
                        pair.append((mode, time.perf_counter() - started))
                else:
                    started = time.perf_counter()
                    following = scene.step(state, control)
                    pair.append((mode, time.perf_counter() - started))
            if k >= warmup:
                for mode, seconds in pair:
                    (lean if mode == "lean" else full).append(seconds)
            state = following
    return 1000 * statistics.median(lean), 1000 * statistics.median(full)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=["plate", "pouring", "catching", "ladle"])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--check-steps", type=int, default=5, help="float64 steps of the equality check")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()

    import torch

    from spnets_gym.scenes import make_scene

    set_threads(1)
    records = []
    for name in args.scenes:
        scene = make_scene(name, ROOT / "configs" / "scenes" / f"{name}.yaml")
        cfg = scene.spnet.config
        state = scene.initial_state(1, generator=torch.Generator().manual_seed(0))
        lean_ms, full_ms = time_interleaved(scene, state, args.steps, args.warmup)
        with counting() as lean_calls, torch.no_grad():
            scene.step(state, scene.scripted_control(state))
        lean_calls = dict(lean_calls)
        with everything_on(scene.spnet), counting() as full_calls, torch.no_grad():
            scene.step(state, scene.scripted_control(state))
        full_calls = dict(full_calls)
        # Equality in float64 over a few steps.
        scene64 = make_scene(name, ROOT / "configs" / "scenes" / f"{name}.yaml", dtype=torch.float64)
        s_lean = s_full = scene64.initial_state(1, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            for _ in range(args.check_steps):
                s_lean = scene64.step(s_lean, scene64.scripted_control(s_lean))
            with everything_on(scene64.spnet):
                for _ in range(args.check_steps):
                    s_full = scene64.step(s_full, scene64.scripted_control(s_full))
        diff = float((s_lean.positions - s_full.positions).abs().max())
        records.append({
            "scene": name, "particles": state.positions.shape[1], "objects": [o.name for o in scene.objects],
            "active_terms": sorted(scene.spnet.active_terms), "iterations": cfg.iterations,
            "collision_substeps": cfg.collision_substeps,
            "projections_per_step": (cfg.collision_substeps + cfg.iterations) if scene.spnet.collision else 0,
            "lean_calls": lean_calls, "full_calls": full_calls, "lean_ms": lean_ms, "full_ms": full_ms,
            "speedup": full_ms / lean_ms, "max_position_difference_m": diff})
        print(f"{name}: lean {lean_ms:.1f} ms, everything on {full_ms:.1f} ms, x{full_ms / lean_ms:.2f}, "
              f"max |Δp| {diff:.1e}", flush=True)

    def calls(c):
        return f"{sum(c[k] for k in PAIR_OPS)} / {sum(c[k] for k in FUSED_PASSES)} / {c['scene_sdf']}"

    header = ["scene", "N", "objects", "active terms", "off", "projections/step",
              "pair primitive / compiled pass / scene-SDF calls per step (lean → all on)", "ms/step lean",
              "ms/step all on", "speed-up", "max Δp all-on vs lean (float64) [m]"]
    rows = []
    for r in records:
        off = sorted(ALL_TERMS - set(r["active_terms"]))
        rows.append([r["scene"], r["particles"], ", ".join(r["objects"]), ", ".join(r["active_terms"]),
                     ", ".join(off) or "–",
                     f"{r['projections_per_step']} ({r['collision_substeps']} sweep + {r['iterations']} passes)",
                     f"{calls(r['lean_calls'])} → {calls(r['full_calls'])}", f"{r['lean_ms']:.1f}",
                     f"{r['full_ms']:.1f}", f"×{r['speedup']:.2f}", f"{r['max_position_difference_m']:.1e}"])
    table = markdown_table(header, rows)
    write_results(args.out / "scene_terms.json", records, markdown=table + "\n", indent=1)
    print(table)
    print(f"wrote {args.out / 'scene_terms.json'}, scene_terms.md")


if __name__ == "__main__":
    main()
