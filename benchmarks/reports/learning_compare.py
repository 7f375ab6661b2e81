#!/usr/bin/env python
"""Report: the evaluation score of training runs against wall-clock seconds and env steps, one plot and one table.

    python benchmarks/reports/learning_compare.py --runs runs/catching_apg runs/catching_ppo runs/catching_sac
                                                  [--metric eval/mean_percent_caught] [--threshold 90]
                                                  [--out results/learning_compare]

Reads each run folder's ``config.yaml`` (the trainer), ``metrics.jsonl`` and ``log.txt`` and puts every
periodic evaluation (``eval/*`` rows: the quick variation set) on two axes:

* **seconds of training**: APG — the start-state pool's recording (from the log) plus the summed
  ``time/iteration_s`` up to that iteration; SB3 — ``timesteps / time/fps`` of the last row before the
  evaluation, minus the evaluations' own ``eval/seconds`` so far (SB3 evaluates inside its clock);
* **env steps**: APG — simulated steps: the pool (episodes × steps) plus iterations × B × T; SB3 — its
  ``timesteps`` (every copy's step counts).

Writes ``<out>.png`` (two panels), ``<out>.json`` (the points) and ``<out>.md`` (first evaluation at or above
``--threshold`` per run, and the ratio of env steps to it against the first run's).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

if not __package__:  # run as a file: run the harness by its path; it puts the repository root on sys.path
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

from benchmarks.harness import RESULTS, markdown_table, write_results  # noqa: E402


def _apg_points(path: Path, rows: list[dict], config: dict, metric: str) -> list[dict]:
    algorithm = config.get("algorithm", {})
    batch, horizon = int(algorithm.get("batch_size", 8)), int(algorithm.get("horizon", 10))
    log = (path / "log.txt").read_text(encoding="utf-8") if (path / "log.txt").is_file() else ""
    pool = re.search(r"start-state pool: (\d+) episodes × (\d+) steps under \w+ \(([\d.]+) s\)", log)
    seconds = float(pool.group(3)) if pool else 0.0
    steps = int(pool.group(1)) * int(pool.group(2)) if pool else 0
    points, done = [], 0
    for row in rows:
        if "time/iteration_s" in row:
            seconds += float(row["time/iteration_s"])
            done = int(row["iteration"]) + 1
        if metric in row:
            points.append({"seconds": seconds, "env_steps": steps + done * batch * horizon, "score": row[metric]})
    return points


def _sb3_points(rows: list[dict], metric: str) -> list[dict]:
    points, elapsed, evaluating = [], 0.0, 0.0
    for row in rows:
        if row.get("time/fps"):
            elapsed = float(row["timesteps"]) / float(row["time/fps"])
        if metric in row:
            points.append({"seconds": max(elapsed - evaluating, 0.0), "env_steps": int(row["timesteps"]),
                           "score": row[metric]})
            evaluating += float(row.get("eval/seconds", 0.0))
    return points


def load_points(path: Path, metric: str) -> tuple[str, list[dict]]:
    """``(trainer, points)`` of one run folder: every evaluation's seconds, env steps and score."""
    from spnets_gym.config import load_yaml_text

    config = load_yaml_text((path / "config.yaml").read_text(encoding="utf-8")) or {}
    trainer = config.get("trainer", "?")
    rows = [json.loads(line) for line in (path / "metrics.jsonl").read_text(encoding="utf-8").splitlines() if line]
    points = _apg_points(path, rows, config, metric) if trainer == "apg" else _sb3_points(rows, metric)
    return trainer, points


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", type=Path, required=True)
    parser.add_argument("--metric", default="eval/mean_percent_caught")
    parser.add_argument("--threshold", type=float, default=90.0)
    parser.add_argument("--out", type=Path, default=RESULTS / "learning_compare")
    args = parser.parse_args()
    curves = {}
    for path in args.runs:
        trainer, points = load_points(path, args.metric)
        curves[f"{trainer} ({path.name})"] = points
    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, points in curves.items():
        for axis, key in zip(axes, ("seconds", "env_steps")):
            axis.plot([p[key] for p in points], [p["score"] for p in points], marker="o", label=label)
    for axis, name in zip(axes, ("training wall-clock [s]", "env steps")):
        axis.set_xlabel(name)
        axis.set_ylabel(args.metric)
        axis.grid(alpha=0.3)
    axes[1].set_xscale("log")
    axes[0].legend()
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out.with_suffix(".png"), dpi=120)
    rows = []
    reference = None
    for label, points in curves.items():
        hit = next((p for p in points if p["score"] >= args.threshold), None)
        best = max((p["score"] for p in points), default=float("nan"))
        if hit is None:
            rows.append([label, len(points), f"{best:.1f}", "not reached", "—", "—"])
            continue
        reference = reference or hit["env_steps"]
        rows.append([label, len(points), f"{best:.1f}", f"{hit['seconds']:.0f}", f"{hit['env_steps']:,}",
                     f"{hit['env_steps'] / reference:.2f}"])
    table = markdown_table(["run", "evaluations", f"best {args.metric}", f"first ≥ {args.threshold:g}: seconds",
                            "env steps", "env steps / the first run reaching it"], rows)
    write_results(args.out.with_suffix(".json"), curves, markdown=table + "\n")
    print(table)
    print(f"wrote {args.out.with_suffix('.png')}, .json, .md")


if __name__ == "__main__":
    main()
