#!/usr/bin/env python
"""Physical validation: the dam break against Martin & Moyce (1952), and liquid at rest in a box.

    python benchmarks/physical_validation.py [--out results] [--dtype float32]

* Dam break (``benchmarks/cases.py``: a column a × 2a, a = 0.2 m, 4 layers thick between two walls)
  at Δt = 1/60 s for resolution {1, 2} × fluid {default (λ_v = 60, λ_c = 0.1), inviscid (λ_v = λ_c = 0)}
  × passes {3, 16}: the mean relative error of Z = front/a over T = t√(2g/a) ∈ [0.8, 3.0]
  (``spnets_gym.validation.martin_moyce_error``) and Z at three reference times.
* Liquid at rest (``resting_liquid``: 8 × 6 × 8 particles on the floor of a 0.4 × 0.6 × 0.4 m box,
  float64, 0.8 s) for (passes, Δt) ∈ {(3, 1/60), (16, 1/60), (3, 1/240), (16, 1/120), (16, 1/240)}: mean
  ρ/ρ₀ (walls' share included), mean speed and mean height at the end, and the mean speed over time
  (the kinetic-energy decay, plotted).

Writes ``physical_validation.json``, ``physical_validation.md`` and ``resting_speed.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, markdown_table, set_threads, write_results  # noqa: E402

DAM_TIMES = (0.84, 1.98, 2.98)  # reference T of Martin & Moyce shown in the table
REST_RUNS = ((3, 60), (16, 60), (3, 240), (16, 120), (16, 240))  # (passes, steps per second)
FLUIDS = {"default": None, "inviscid": {"viscosity": 0.0, "cohesion": 0.0}}


def dam_break(resolution: int, fluid: str, iterations: int, dtype) -> dict:
    from benchmarks.cases import make_world, run_world
    from spnets_gym.validation import martin_moyce_error, surge_front

    world = make_world("dam_break", resolution=resolution, dtype=dtype, fluid=FLUIDS[fluid], iterations=iterations)
    record = run_world(world, 0.36, sample_every=world.timestep,
                       sample=lambda w: {"front_m": float(surge_front(w.positions, spacing=w.spacing)[0])})
    times = [s["time_s"] for s in record.samples]
    fronts = [s["front_m"] for s in record.samples]
    result = martin_moyce_error(times, fronts, column_width=world.extra["column_width"])
    points = {t: (z_sim, z_ref) for t, z_ref, z_sim in result.points}
    shown = {f"{t:.2f}": points.get(t, (None, None)) for t in DAM_TIMES}
    return {"resolution": resolution, "particles": world.positions.shape[1], "fluid": fluid,
            "iterations": iterations, "mean_rel_error": result.mean_relative_error, "z_at": shown}


def resting(iterations: int, rate: int, dtype) -> dict:
    import torch

    from benchmarks.cases import make_world, run_world

    world = make_world("resting_liquid", dtype=dtype, iterations=iterations, timestep=1.0 / rate)
    record = run_world(world, 0.8, sample_every=0.05,
                       sample=lambda w: {"mean_speed": float(w.velocities.norm(dim=-1).mean())})
    rho = world.density_ratio()
    return {"iterations": iterations, "timestep": f"1/{rate}", "mean_density_ratio": float(rho.mean()),
            "mean_speed": float(world.velocities.norm(dim=-1).mean()),
            "mean_height": float(world.positions[..., 1].mean()), "finite": bool(torch.isfinite(world.positions).all()),
            "speed_over_time": [(s["time_s"], s["mean_speed"]) for s in record.samples]}


def markdown(dams: list[dict], rests: list[dict]) -> str:
    dam_rows = []
    for d in dams:
        z = " / ".join(f"{v[0]:.2f}" if v[0] is not None else "—" for v in d["z_at"].values())
        ref = " / ".join(f"{v[1]:.2f}" if v[1] is not None else "—" for v in d["z_at"].values())
        dam_rows.append([d["resolution"], d["particles"], d["fluid"], d["iterations"], f"{d['mean_rel_error']:.3f}",
                         f"{z} ({ref})"])
    rest_rows = []
    for r in rests:
        at = dict(r["speed_over_time"]).get(0.2, float("nan"))
        rest_rows.append([r["iterations"], r["timestep"], f"{r['mean_density_ratio']:.3f}", f"{r['mean_speed']:.3f}",
                          f"{r['mean_height']:.3f}", f"{at:.3f}"])
    lines = ["#### Dam break against Martin & Moyce (Δt = 1/60 s)", "",
             markdown_table(["resolution", "particles", "fluid", "passes", "mean rel. error",
                             "Z at T = " + " / ".join(f"{t:.2f}" for t in DAM_TIMES) + " (reference)"], dam_rows),
             "", "#### Liquid at rest in a box (0.8 s, float64; lattice mean height 0.150 m)", "",
             markdown_table(["passes", "Δt", "mean ρ/ρ₀", "mean speed [m/s]", "mean height [m]", "mean speed at 0.2 s"],
                            rest_rows)]
    return "\n".join(lines) + "\n"


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from tqdm import tqdm

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64"], help="of the dam break runs")
    args = parser.parse_args()
    set_threads(1)
    dtype = getattr(torch, args.dtype)
    jobs = [("dam", (r, f, k)) for r in (1, 2) for f in FLUIDS for k in (3, 16)] + [("rest", run) for run in REST_RUNS]
    dams, rests = [], []
    for kind, spec in tqdm(jobs, desc="physical validation", unit="run"):
        if kind == "dam":
            dams.append(dam_break(*spec, dtype))
        else:
            rests.append(resting(*spec, torch.float64))
    table = markdown(dams, rests)
    write_results(args.out / "physical_validation.json", {"dam_break": dams, "resting": rests}, markdown=table)
    figure, axis = plt.subplots(figsize=(6, 4))
    for r in rests:
        t, v = zip(*r["speed_over_time"])
        axis.plot(t, v, label=f"{r['iterations']} passes, Δt = {r['timestep']} s")
    axis.set(xlabel="time [s]", ylabel="mean speed [m/s]", yscale="log", title="liquid at rest: kinetic energy decay")
    axis.legend()
    figure.tight_layout()
    figure.savefig(args.out / "resting_speed.png", dpi=120)
    print(table)
    print(f"wrote {args.out / 'physical_validation.json'}, physical_validation.md, resting_speed.png")


if __name__ == "__main__":
    main()
