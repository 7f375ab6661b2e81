#!/usr/bin/env python
"""Error against run time: a sweep of solver iterations × Δt × particle resolution per case.

For every case (``benchmarks/cases.py``: a block settling in a box, a dam break, each scene under its
scripted controller) a converged reference is run per resolution (``--ref-iterations`` solver passes,
Δt / ``--ref-divisor`` of the smallest swept Δt... by default 16 passes at 1/240 s, float64), then every
(iterations, Δt, resolution) of the sweep (``--dtype``, float32 by default: what the envs run). At the
end time each run is scored against its reference:

* ``pos_mean_mm`` / ``pos_max_mm`` — particle position error (particle i against particle i);
* ``iou`` — particle-set IOU at ε = 2.5 cm (paper App. C) against the same-resolution reference, and
  ``iou_finest`` against the finest resolution's reference (the resolution error);
* ``compression_avg`` / ``compression_max`` — the run's own (ρ − ρ₀)/ρ₀ over compressed particles;
* ``front_err`` — dam break only: mean relative surge-front error against Martin & Moyce, T ∈ [0.8, 3];
* ``task_err`` — scenes: largest |metric − reference| over the scene's gram metrics [g] (fraction metrics
  are reported as percentage points in the JSON);
* ``ms_step`` — wall time per step of the run (the steps only; shared CPU, so ±20 %).

Writes ``results/accuracy.json``, ``results/accuracy.md`` and ``results/accuracy_pareto.png``.

    python benchmarks/accuracy.py --quick            # ~10 min on one core (what docs/accuracy.md shows)
    python benchmarks/accuracy.py                    # the full sweep (resolution 1-2, longer runs)
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, markdown_table, set_threads, write_results  # noqa: E402

DEFAULT_CASES = ["settling_block", "dam_break", "scene:plate", "scene:pouring", "scene:catching", "scene:ladle"]


def _front_sampler(world):
    from spnets_gym.validation import surge_front

    return {"front_m": float(surge_front(world.positions, spacing=world.spacing)[0])}


def simulate(case: str, *, resolution: float, iterations: int, timestep: float, duration: float, dtype):
    """Run one configuration; returns ``(world, record)``."""
    from benchmarks.cases import make_world, run_world

    world = make_world(case, resolution=resolution, dtype=dtype, iterations=iterations, timestep=timestep)
    sampler = _front_sampler if case == "dam_break" else None
    record = run_world(world, duration, sample_every=timestep if sampler else None, sample=sampler)
    return world, record


def summarise(world, record) -> dict:
    """Final positions, density statistics, task metrics, front error of one run."""
    import torch

    from spnets_gym.validation import compression_error, martin_moyce_error

    positions = world.positions.detach().to(torch.float64).clone()
    rho = world.density_ratio().to(torch.float64)
    average, maximum = compression_error(rho, 1.0)
    out = {"positions": positions, "compression_avg": float(average[0]), "compression_max": float(maximum[0]),
           "finite": bool(torch.isfinite(positions).all()), "metrics": world.metrics(),
           "ms_step": record.ms_per_step, "steps": record.steps, "particles": positions.shape[1]}
    if record.samples:
        times = [s["time_s"] for s in record.samples]
        fronts = [s["front_m"] for s in record.samples]
        out["front_err"] = martin_moyce_error(times, fronts, column_width=world.extra["column_width"]).mean_relative_error
    return out


def score(run: dict, reference: dict, finest: dict) -> dict:
    """Errors of ``run`` against its same-resolution ``reference`` and the ``finest`` reference."""
    from spnets_gym.validation import particle_set_iou, position_error

    p, r = run["positions"], reference["positions"]
    if run["finite"]:
        mean, maximum = position_error(p, r)
        pos_mean, pos_max = 1000 * float(mean[0]), 1000 * float(maximum[0])
        iou = float(particle_set_iou(p, r)[0])
        iou_finest = float(particle_set_iou(p, finest["positions"])[0])
    else:
        pos_mean = pos_max = math.inf
        iou = iou_finest = 0.0
    task = {}
    for key, value in run["metrics"].items():
        if key.startswith("target"):
            continue
        diff = abs(value - reference["metrics"][key])
        task[key] = diff if "gram" in key else 100.0 * diff  # grams, or percentage points
    gram_errors = [v for k, v in task.items() if "gram" in k]
    return {"pos_mean_mm": pos_mean, "pos_max_mm": pos_max, "iou": iou, "iou_finest": iou_finest,
            "task_err": max(gram_errors) if gram_errors else None, "task": task}


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points not dominated in (cost, error), sorted by cost."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(r["case"] for r in records))
    fig, axes = plt.subplots(2, len(cases), figsize=(3.6 * len(cases), 6.4), squeeze=False)
    colors = {120: "tab:blue", 60: "tab:green", 30: "tab:red"}
    markers = {1: "o", 2: "s"}
    for col, case in enumerate(cases):
        rows = [r for r in records if r["case"] == case and r["finite"]]
        for row, (key, label) in enumerate((("pos_mean_mm", "mean position error [mm]"), ("iou", "1 − IOU"))):
            ax = axes[row][col]
            pts = []
            for r in rows:
                y = r[key] if key != "iou" else max(1.0 - r["iou"], 1e-4)
                pts.append((r["ms_step"], y))
                ax.scatter(r["ms_step"], y, c=colors.get(r["steps_per_s"], "k"),
                           marker=markers.get(int(r["resolution"]), "^"), s=12 + 4 * r["iterations"], alpha=0.8)
            for r, (x, y) in zip(rows, pts):
                ax.annotate(str(r["iterations"]), (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
            front = pareto(pts)
            ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=0.8)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("ms per step")
            ax.set_ylabel(label)
            if row == 0:
                ax.set_title(case, fontsize=9)
    handles = [plt.Line2D([], [], ls="", marker="o", c=c, label=f"Δt = 1/{k} s") for k, c in colors.items()]
    handles += [plt.Line2D([], [], ls="", marker=m, c="gray", label=f"resolution {k}") for k, m in markers.items()]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.suptitle("Error against the converged reference vs wall time (labels: solver iterations; dashed: Pareto front)",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(records: list[dict], references: dict) -> str:
    lines = []
    for case in dict.fromkeys(r["case"] for r in records):
        rows = [r for r in records if r["case"] == case]
        lines.append(f"#### {case}\n")
        refs = [v for (c, _), v in references.items() if c == case]
        for ref in refs:
            lines.append(f"reference (resolution {ref['resolution']}, {ref['particles']} particles, {ref['iterations']} "
                         f"iterations, Δt = 1/{ref['steps_per_s']} s, {ref['steps']} steps, float64): "
                         f"compression avg {ref['compression_avg']:.4f} / max {ref['compression_max']:.3f}"
                         + (f", front error {ref['front_err']:.3f}" if "front_err" in ref else "")
                         + (f", metrics {json.dumps({k: round(v, 2) for k, v in ref['metrics'].items()})}"
                            if ref["metrics"] else "") + "  ")
        extra = ["front_err"] if case == "dam_break" else (["task_err [g]"] if case.startswith("scene") else [])
        lines.append("")
        header = ["res", "N", "iters", "Δt", "ms/step", "pos mean [mm]", "pos max [mm]", "IOU", "IOU finest",
                  "compr. avg", "compr. max"] + extra
        front = set()
        for res in dict.fromkeys(r["resolution"] for r in rows):
            sub = [r for r in rows if r["resolution"] == res and r["finite"]]
            idx = pareto([(r["ms_step"], r["pos_mean_mm"]) for r in sub])
            front |= {id(sub[i]) for i in idx}
        cells_of_rows = []
        for r in rows:
            star = " *" if id(r) in front else ""
            cells = [f"{r['resolution']:g}", str(r["particles"]), str(r["iterations"]), f"1/{r['steps_per_s']}",
                     f"{r['ms_step']:.1f}{star}", f"{r['pos_mean_mm']:.1f}", f"{r['pos_max_mm']:.1f}",
                     f"{r['iou']:.3f}", f"{r['iou_finest']:.3f}", f"{r['compression_avg']:.4f}",
                     f"{r['compression_max']:.3f}"]
            if case == "dam_break":
                cells.append(f"{r.get('front_err', float('nan')):.3f}")
            elif case.startswith("scene"):
                cells.append("–" if r["task_err"] is None else f"{r['task_err']:.1f}")
            cells_of_rows.append(cells)
        lines.append(markdown_table(header, cells_of_rows))
        lines.append("")
    lines.append("`*` = on the Pareto front of (ms/step, mean position error) at that resolution.")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="+", default=DEFAULT_CASES)
    parser.add_argument("--iterations", nargs="+", type=int, default=[1, 2, 3, 4, 8, 16])
    parser.add_argument("--rates", nargs="+", type=int, default=[120, 60, 30], help="steps per second (1/Δt)")
    parser.add_argument("--resolutions", nargs="+", type=float, default=[1, 2], help="box cases")
    parser.add_argument("--scene-resolutions", nargs="+", type=float, default=[1.0, 1.5])
    parser.add_argument("--box-duration", type=float, default=1.0, help="[s] settling block")
    parser.add_argument("--dam-duration", type=float, default=0.36, help="[s] dam break (T ≈ 3.4)")
    parser.add_argument("--scene-duration", type=float, default=2.0, help="[s] scripted scene runs")
    parser.add_argument("--ref-iterations", type=int, default=16)
    parser.add_argument("--ref-divisor", type=int, default=4, help="reference Δt = 1/(60 · divisor)")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    parser.add_argument("--quick", action="store_true",
                        help="box resolutions 1 2, scene resolution 1, settling 0.5 s, scenes 1 s")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.quick:
        args.scene_resolutions = [1.0]
        args.box_duration, args.scene_duration = 0.5, 1.0

    import torch
    from tqdm.auto import tqdm

    set_threads(1)
    dtype = getattr(torch, args.dtype)
    # Warm the JIT-compiled neighbour search and pair kernels so the first timed run is not charged for it.
    simulate("settling_block", resolution=1, iterations=1, timestep=1 / 60, duration=0.05, dtype=dtype)
    simulate("settling_block", resolution=1, iterations=1, timestep=1 / 60, duration=0.05, dtype=torch.float64)

    ref_rate = 60 * args.ref_divisor
    records, references, json_refs = [], {}, []
    started = time.perf_counter()
    for case in args.cases:
        resolutions = args.scene_resolutions if case.startswith("scene") else args.resolutions
        duration = (args.dam_duration if case == "dam_break" else
                    args.scene_duration if case.startswith("scene") else args.box_duration)
        for res in resolutions:
            world, record = simulate(case, resolution=res, iterations=args.ref_iterations, timestep=1 / ref_rate,
                                     duration=duration, dtype=torch.float64)
            ref = summarise(world, record)
            ref.update(case=case, resolution=res, iterations=args.ref_iterations, steps_per_s=ref_rate)
            references[(case, res)] = ref
            json_refs.append({k: v for k, v in ref.items() if k != "positions"})
            print(f"reference {case} res {res:g}: {ref['particles']} particles, {record.ms_per_step:.1f} ms/step",
                  flush=True)
        finest = references[(case, max(resolutions))]
        grid = [(res, it, rate) for res in resolutions for rate in args.rates for it in args.iterations]
        for res, it, rate in tqdm(grid, desc=case, unit="run"):
            world, record = simulate(case, resolution=res, iterations=it, timestep=1 / rate, duration=duration,
                                     dtype=dtype)
            run = summarise(world, record)
            row = {"case": case, "resolution": res, "iterations": it, "steps_per_s": rate,
                   "particles": run["particles"], "steps": run["steps"], "ms_step": run["ms_step"],
                   "finite": run["finite"], "compression_avg": run["compression_avg"],
                   "compression_max": run["compression_max"], "metrics": run["metrics"],
                   **score(run, references[(case, res)], finest)}
            if "front_err" in run:
                row["front_err"] = run["front_err"]
            records.append(row)
        # partial results survive a crash in a later case
        write_results(args.out / "accuracy.partial.json", records, indent=1, default=float)
    meta = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "wall_s": time.perf_counter() - started, "torch": torch.__version__}
    table = markdown(records, references)
    write_results(args.out / "accuracy.json", {"meta": meta, "references": json_refs, "runs": records},
                  markdown=table + "\n", indent=1, default=float)
    plot(records, args.out / "accuracy_pareto.png")
    print(table)
    print(f"wrote {args.out / 'accuracy.json'}, accuracy.md, accuracy_pareto.png ({meta['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
