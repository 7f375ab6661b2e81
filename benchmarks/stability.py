#!/usr/bin/env python
"""Stiff and extreme cases: a stability map of the SPNet step.

Every case rolls a small world forward and applies :func:`spnets_gym.validation.stability_check`:
**pass** = finite state, finite gradients through 10 steps (loss Σ|p|² + Σ|v|² w.r.t. the initial
positions and every λ), no particle through a wall, max speed < 10 m/s (+ the container's speed).
``settled`` (reported, not part of pass) = mean speed < 0.2 m/s after the rollout.

Base world: the settling block of ``benchmarks/cases.py`` (512 particles, spacing 5 cm, h = 10 cm,
dropped 10 cm into a 0.4 × 0.8 × 0.4 m box), 1.5 s of simulated time, float64, default physics
(λ_ω = 4, λ_c = 0.1, λ_v = 60, 3 iterations, Δt = 1/60 s). Sweeps:

* ``pressure`` — λ_ω ∈ {1 … 64}, default vs the paper's uncapped correction (``correction_limit=None``);
* ``viscosity_cohesion`` — λ_v ∈ {0.001, 10, 120} × λ_c ∈ {0.01, 0.1, 0.2}, default (viscosity blend
  capped at 1) vs the paper's explicit viscosity (``viscosity_limit=None``);
* ``timestep_iterations`` — Δt ∈ {1/120, 1/60, 1/30} × iterations {1, 3, 10}, default vs paper form;
* ``moving_container`` — a closed container with 2 cm walls (0.2 h) shaken along x by 0.25, 0.5, 1.0 h
  per step, 1 collision sub-step (paper) vs sub-steps sized to 1/4 of the wall;
* ``extreme`` — coincident particles (8 at one point; every particle of the block doubled), 27 particles
  spawned 5–10 cm deep inside a solid cube, 0 and 1 particle, 1,000-step rollouts, float32 vs float64.

Writes ``results/stability.json``, ``results/stability.md``, ``results/stability.png``.

    python benchmarks/stability.py            # all sweeps (~4 min on one core)
    python benchmarks/stability.py --quick    # 0.5 s rollouts, 200-step "long" rollouts
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, markdown_table, set_threads, write_results  # noqa: E402

LAMBDA_OMEGA = [1, 2, 4, 6, 7, 8, 10, 12, 16, 24, 32, 64]
VISCOSITY = [0.001, 10.0, 120.0]
COHESION = [0.01, 0.1, 0.2]
RATES = [120, 60, 30]
ITERATIONS = [1, 3, 10]
SHAKE = [0.25, 0.5, 1.0]
SPEED_BOUND = 10.0  # [m/s]
SLOSH_SPEED = 2.0  # [m/s] liquid speed beyond the shaken container's
SETTLED_SPEED = 0.2  # [m/s]


def _box_inside(box, tolerance=1e-5):
    import torch

    upper = torch.tensor(box)

    def inside(p, t):
        return bool(((p >= -tolerance) & (p <= upper.to(p.dtype) + tolerance)).all())
    return inside


def block_case(duration: float, *, dtype_name: str = "float64", fluid=None, physics=None, doubled=False):
    """The settling block with overrides; returns the kwargs of ``stability_check``."""
    import torch

    from benchmarks.cases import make_world

    dtype = getattr(torch, dtype_name)
    world = make_world("settling_block", dtype=dtype, fluid=fluid, **(physics or {}))
    p, v = world.state
    if doubled:
        p = torch.cat([p, p], dim=1)
        v = torch.zeros_like(p)
    pose = world.poses_of(world.state)
    return {"net": world.net, "positions": p, "velocities": v, "steps": round(duration / world.timestep),
            "poses": lambda t: pose, "inside": _box_inside(world.box)}


def container_case(duration: float, shake: float, substeps: int, *, wall: float = 0.02):
    """A closed thin-walled container (inner 0.4 × 0.4 × 0.4 m) shaken along x by ``shake``·h per step."""
    import torch

    from benchmarks.cases import IDENTITY, block_lattice
    from spnets_gym.physics import BoxShellSDF, FluidParams, SPNet, SPNetConfig

    dtype = torch.float64
    inner, s, h = 0.2, 0.05, 0.1  # inner half-size, spacing, kernel radius [m]
    # One exact SDF for the whole shell: inside a wall it is the depth to the nearest face, so particles
    # pushed into a corner go back into the cavity (a union of six slabs pushes them out there).
    shell = BoxShellSDF((inner, inner, inner), wall)
    net = SPNet(SPNetConfig(smoothing_radius=h, particle_spacing=s, collision_substeps=substeps),
                FluidParams(dtype=dtype), sdfs=[shell.to(dtype=dtype)])
    centre0 = torch.tensor([0.6, inner, inner], dtype=dtype)
    positions = block_lattice((8, 4, 8), s, (0.4, 0.0, 0.0), dtype=dtype)
    rotation = torch.tensor(IDENTITY, dtype=dtype).reshape(1, 1, 4)
    travel, amplitude = shake * h, 0.2  # [m per step], [m]
    leg = max(1, round(amplitude / travel))

    def centre(t):
        phase = (t + 1) % (2 * leg)
        x = phase if phase <= leg else 2 * leg - phase
        return centre0 + torch.tensor([x * travel, 0.0, 0.0], dtype=dtype)

    def poses(t):
        return centre(t).reshape(1, 1, 3), rotation

    def inside(p, t):  # not out through the far side of a wall (a particle may sit inside a wall's corner)
        local = (p[0] - centre(t)).abs()
        return bool((local <= inner + wall).all())

    speed = travel / net.config.timestep
    return {"net": net, "positions": positions, "velocities": torch.zeros_like(positions),
            "steps": round(duration / net.config.timestep), "poses": poses, "inside": inside,
            "speed_bound": SPEED_BOUND + speed}


def deep_case(duration: float):
    """27 particles spawned 5–10 cm deep inside a solid 0.2 m cube hanging in the middle of a box."""
    import torch

    from benchmarks.cases import IDENTITY, block_lattice
    from spnets_gym.physics import BoxSDF, FluidParams, SPNet, SPNetConfig

    dtype = torch.float64
    box = (0.6, 0.6, 0.6)
    net = SPNet(SPNetConfig(), FluidParams(dtype=dtype),
                sdfs=[BoxSDF([0.3, 0.3, 0.3], inside_out=True), BoxSDF([0.1, 0.1, 0.1])])
    translation = torch.tensor([[[0.3, 0.3, 0.3], [0.3, 0.3, 0.3]]], dtype=dtype)
    rotation = torch.tensor([IDENTITY, IDENTITY], dtype=dtype).reshape(1, 2, 4)
    positions = block_lattice((3, 3, 3), 0.05, (0.225, 0.225, 0.225), dtype=dtype)  # cube spans 0.2..0.4
    box_inside = _box_inside(box)

    def inside(p, t):  # in the box, and (after the first step) out of the cube
        if not box_inside(p, t):
            return False
        local = (p[0] - translation[0, 1]).abs()
        return t < 2 or not bool((local < 0.1 - 1e-4).all(dim=-1).any())

    return {"net": net, "positions": positions, "velocities": torch.zeros_like(positions),
            "steps": round(duration * 60), "poses": lambda t: (translation, rotation), "inside": inside}


def count_case(duration: float, count: int):
    """0 or 1 particle in the box, or 8 particles at one point (``count = -8``)."""
    import torch

    case = block_case(duration)
    dtype = case["positions"].dtype
    if count >= 0:
        p = torch.full((1, count, 3), 0.2, dtype=dtype)
    else:
        p = torch.full((1, -count, 3), 0.2, dtype=dtype)
    case.update(positions=p, velocities=torch.zeros_like(p), gradient_steps=10 if count else 0)
    return case


def run_case(sweep: str, label: dict, kwargs: dict) -> dict:
    from spnets_gym.validation import stability_check

    kwargs = dict(kwargs)
    kwargs.setdefault("speed_bound", SPEED_BOUND)
    started = time.perf_counter()
    report = stability_check(**kwargs)
    record = {"sweep": sweep, **label, **asdict(report),
              "settled": bool(report.final_mean_speed < SETTLED_SPEED),
              "particles": int(kwargs["positions"].shape[1]), "steps": kwargs["steps"],
              "seconds": time.perf_counter() - started}
    return record


def build_cases(args) -> list[tuple[str, dict, callable]]:
    d = args.duration
    cases = []
    for variant, physics in (("default", {}), ("paper: correction_limit=None", {"correction_limit": None})):
        for lam in LAMBDA_OMEGA:
            cases.append(("pressure", {"variant": variant, "lambda_omega": lam},
                          lambda lam=lam, physics=physics: block_case(d, fluid={"pressure": lam}, physics=physics)))
    for variant, physics in (("default", {}), ("paper: viscosity_limit=None", {"viscosity_limit": None})):
        for lv in VISCOSITY:
            for lc in COHESION:
                cases.append(("viscosity_cohesion", {"variant": variant, "lambda_v": lv, "lambda_c": lc},
                              lambda lv=lv, lc=lc, physics=physics: block_case(
                                  d, fluid={"viscosity": lv, "cohesion": lc}, physics=physics)))
    paper = {"viscosity_limit": None, "correction_limit": None, "tension_timestep": None,
             "tension_iterations": None}
    for variant, physics in (("default", {}), ("paper form", paper)):
        for rate in RATES:
            for it in ITERATIONS:
                cases.append(("timestep_iterations", {"variant": variant, "steps_per_s": rate, "iterations": it},
                              lambda rate=rate, it=it, physics=physics: block_case(
                                  d, physics={**physics, "timestep": 1 / rate, "iterations": it})))
    for shake in SHAKE:
        # The sweep needs sub-steps whose *relative* travel stays under half the 2 cm wall. The liquid moves
        # up to the wall's speed plus SLOSH_SPEED, against the wall: relative ≤ 2 × wall + slosh. Sizing by
        # the wall's travel alone lets fast particles cross more than half the wall in one sub-step and
        # leave through the far face.
        relative = 2.0 * shake * 0.1 + SLOSH_SPEED / 60.0
        sized = max(1, math.ceil(relative / (0.02 / 2)))
        for substeps in (1, sized):
            cases.append(("moving_container", {"shake_h_per_step": shake, "collision_substeps": substeps},
                          lambda shake=shake, substeps=substeps: container_case(d, shake, substeps)))
    extreme = [
        ({"case": "8 coincident particles"}, lambda: count_case(d, -8)),
        ({"case": "block with every particle doubled"}, lambda: block_case(d, doubled=True)),
        ({"case": "27 particles 5-10 cm deep in a solid cube"}, lambda: deep_case(d)),
        ({"case": "0 particles"}, lambda: count_case(d, 0)),
        ({"case": "1 particle"}, lambda: count_case(d, 1)),
    ]
    for dtype_name in ("float32", "float64"):
        extreme.append(({"case": f"settling block, {dtype_name}"}, lambda n=dtype_name: block_case(d, dtype_name=n)))
        extreme.append(({"case": f"{args.long_steps}-step rollout, {dtype_name}"},
                        lambda n=dtype_name: {**block_case(d, dtype_name=n), "steps": args.long_steps}))
    for label, make in extreme:
        cases.append(("extreme", label, make))
    return cases


def _mark(r: dict) -> str:
    if r.get("error"):
        return "error"
    return ("pass" if r["passed"] else "FAIL") + ("" if r["settled"] else " (unsettled)")


def _why(r: dict) -> str:
    reasons = [name for name, key in (("non-finite", "finite"), ("gradient", "finite_gradients"),
                                      ("through wall", "contained"), ("speed", "speed_bounded")) if not r[key]]
    return ", ".join(reasons) if reasons else ""


def markdown(records: list[dict]) -> str:
    out = []
    keys = {"pressure": ["variant", "lambda_omega"],
            "viscosity_cohesion": ["variant", "lambda_v", "lambda_c"],
            "timestep_iterations": ["variant", "steps_per_s", "iterations"],
            "moving_container": ["shake_h_per_step", "collision_substeps"],
            "extreme": ["case"]}
    for sweep, cols in keys.items():
        rows = [r for r in records if r["sweep"] == sweep]
        if not rows:
            continue
        out.append(f"#### {sweep}\n")
        head = cols + ["N", "steps", "result", "failed on", "max speed [m/s]", "final mean speed [m/s]",
                       "max ρ/ρ₀", "|grad| (10 steps)"]
        cells_of_rows = []
        for r in rows:
            cells = [f"1/{r[c]}" if c == "steps_per_s" else str(r[c]) for c in cols]
            cells += [str(r["particles"]), str(r["steps"]), _mark(r), _why(r) or (r.get("error") or ""),
                      f"{r['max_speed']:.3g}", f"{r['final_mean_speed']:.3g}", f"{r['max_density_ratio']:.3g}",
                      f"{r['gradient_norm']:.3g}"]
            cells_of_rows.append(cells)
        out.append(markdown_table(head, cells_of_rows))
        out.append("")
    return "\n".join(out)


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    def cell(r):  # 2 = pass and settled, 1 = pass unsettled, 0 = fail
        return 0 if not r["passed"] else (2 if r["settled"] else 1)

    def table(rows, row_key, row_values, column_key, column_values):
        """The pass/fail cells and the max speeds of a two-parameter sweep, rows × columns."""
        found = [[next(r for r in rows if r[row_key] == a and r[column_key] == b) for b in column_values]
                 for a in row_values]
        return [[cell(r) for r in line] for line in found], [[r["max_speed"] for r in line] for line in found]

    panels = []
    for variant in ("default", "paper: correction_limit=None"):
        rows = [r for r in records if r["sweep"] == "pressure" and r["variant"] == variant]
        if rows:
            panels.append((f"λ_ω ({variant})", [[cell(r) for r in rows]], [str(r["lambda_omega"]) for r in rows], [""],
                           [[r["max_speed"] for r in rows]]))
    for variant in ("default", "paper: viscosity_limit=None"):
        rows = [r for r in records if r["sweep"] == "viscosity_cohesion" and r["variant"] == variant]
        if rows:
            grid, speed = table(rows, "lambda_v", VISCOSITY, "lambda_c", COHESION)
            panels.append((f"λ_v × λ_c ({variant})", grid, [str(c) for c in COHESION], [str(v) for v in VISCOSITY],
                           speed))
    for variant in ("default", "paper form"):
        rows = [r for r in records if r["sweep"] == "timestep_iterations" and r["variant"] == variant]
        if rows:
            grid, speed = table(rows, "steps_per_s", RATES, "iterations", ITERATIONS)
            panels.append((f"Δt × iterations ({variant})", grid, [str(i) for i in ITERATIONS],
                           [f"1/{k}" for k in RATES], speed))
    rows = [r for r in records if r["sweep"] == "moving_container"]
    if rows:
        grid = [[cell(r) for r in rows if r["shake_h_per_step"] == k] for k in SHAKE]
        speed = [[r["max_speed"] for r in rows if r["shake_h_per_step"] == k] for k in SHAKE]
        panels.append(("moving container (columns: 1 sub-step, sized sub-steps)", grid, ["1", "sized"],
                       [f"{k} h/step" for k in SHAKE], speed))
    if not panels:
        return
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 1.6 * len(panels) + 1))
    cmap = matplotlib.colors.ListedColormap(["#d9534f", "#f0ad4e", "#5cb85c"])
    for ax, (title, grid, xt, yt, speed) in zip(np.atleast_1d(axes), panels):
        ax.imshow(np.array(grid), cmap=cmap, vmin=0, vmax=2, aspect="auto")
        for i, row in enumerate(speed):
            for j, value in enumerate(row):
                ax.text(j, i, f"{value:.2g}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(xt)), xt, fontsize=7)
        ax.set_yticks(range(len(yt)), yt, fontsize=7)
        ax.set_title(title + "   (green pass, orange pass but unsettled, red fail; numbers: max speed m/s)",
                     fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=1.5, help="[s] simulated per case")
    parser.add_argument("--long-steps", type=int, default=1000)
    parser.add_argument("--sweeps", nargs="+", default=["pressure", "viscosity_cohesion", "timestep_iterations",
                                                         "moving_container", "extreme"])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.quick:
        args.duration, args.long_steps = 0.5, 200

    from tqdm.auto import tqdm

    set_threads(1)
    started = time.perf_counter()
    cases = [c for c in build_cases(args) if c[0] in args.sweeps]
    records = []
    for sweep, label, make in tqdm(cases, desc="stability", unit="case"):
        records.append(run_case(sweep, label, make()))
    meta = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "wall_s": time.perf_counter() - started, "speed_bound": SPEED_BOUND, "settled_speed": SETTLED_SPEED}
    table = markdown(records)
    write_results(args.out / "stability.json", {"meta": meta, "cases": records}, markdown=table + "\n", indent=1,
                  default=float)
    print(table)
    plot(records, args.out / "stability.png")
    print(f"wrote {args.out / 'stability.json'}, stability.md, stability.png ({meta['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
