#!/usr/bin/env python
"""Report: learners compared over seeds — score against seconds and env steps with the seeds' spread, and the
env steps and seconds each needs to reach a score, with bootstrap intervals.

    python benchmarks/reports/seeds_compare.py --groups apg=runs/cmp_apg ppo=runs/cmp_ppo \\
        [--metric eval/mean_percent_caught] [--threshold 90] [--out results/seeds_compare]

Each group is a multi-seed folder (``train.py train <algo> --seeds 0-4 --out DIR``: ``DIR/seed_<k>/``). For every
seed, the periodic evaluations (``eval/*`` rows, the quick variation set) are put on seconds and env steps as
``learning_compare.py`` does (:func:`learning_compare.load_points`), and the first evaluation at or above
``--threshold`` gives the seed's seconds and env steps to the score (a seed that never reaches it counts as
not reached: the medians then cover the seeds that did, and the table says how many). The final scores come
from each group's ``seeds.json`` (the train job's final evaluation).

Writes ``<out>.png`` (per group: every seed's curve, the median over seeds at each evaluation and the min–max
band, against seconds and env steps), ``<out>.json`` (the points and the figures) and ``<out>.md`` (per group:
final score median / IQM [95 % CI] / worst; seeds reaching the threshold; median seconds and env steps to it
[95 % CI]; and the ratio of the median env steps to the first group's, with a bootstrap interval over seeds).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

if not __package__:  # run as a file: run the harness by its path; it puts the repository root on sys.path
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

from benchmarks.harness import RESULTS, markdown_table, write_results  # noqa: E402
from benchmarks.reports.learning_compare import load_points  # noqa: E402
from spnets_gym.jobs.seeds import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, bootstrap_interval, median  # noqa: E402


def seed_folders(folder: Path) -> dict[int, Path]:
    """``{seed: DIR/seed_<seed>}`` of a multi-seed folder, in seed order."""
    found = {int(p.name.removeprefix("seed_")): p for p in folder.glob("seed_*")
             if p.is_dir() and p.name.removeprefix("seed_").isdigit()}
    if not found:
        raise SystemExit(f"{folder} holds no seed_<k>/ run folders (train.py train ... --seeds ... --out {folder})")
    return dict(sorted(found.items()))


def first_reaching(points: list[dict], threshold: float) -> dict | None:
    """The first evaluation point whose score is at least ``threshold`` (``None``: never)."""
    return next((p for p in points if p["score"] >= threshold), None)


def ratio_interval(numerator: list[float], denominator: list[float]) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of ``median(numerator) / median(denominator)``, the two groups' seeds
    resampled independently (:data:`BOOTSTRAP_RESAMPLES` resamples from :data:`BOOTSTRAP_SEED`)."""
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    a, b = np.asarray(numerator, dtype=float), np.asarray(denominator, dtype=float)
    ratios = [np.median(rng.choice(a, a.size)) / np.median(rng.choice(b, b.size)) for _ in range(BOOTSTRAP_RESAMPLES)]
    low, high = np.percentile(ratios, [2.5, 97.5])
    return float(low), float(high)


def _interval_text(values: list[float], fmt: str) -> str:
    if not values:
        return "—"
    low, high = bootstrap_interval(values, median)
    return f"{format(median(values), fmt)} [{format(low, fmt)}, {format(high, fmt)}]"


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--groups", nargs="+", required=True, metavar="NAME=DIR")
    parser.add_argument("--metric", default="eval/mean_percent_caught")
    parser.add_argument("--threshold", type=float, default=90.0)
    parser.add_argument("--out", type=Path, default=RESULTS / "seeds_compare")
    args = parser.parse_args()
    groups: dict[str, dict] = {}
    for spec in args.groups:
        name, _, folder = spec.partition("=")
        if not folder:
            raise SystemExit(f"--groups takes NAME=DIR, got {spec!r}")
        curves = {seed: load_points(path, args.metric)[1] for seed, path in seed_folders(Path(folder)).items()}
        summary = json.loads((Path(folder) / "seeds.json").read_text(encoding="utf-8"))
        hits = {seed: first_reaching(points, args.threshold) for seed, points in curves.items()}
        groups[name] = {"folder": folder, "curves": curves, "summary": summary,
                        "reached": {seed: hit for seed, hit in hits.items() if hit is not None}}

    figure, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for (name, group), colour in zip(groups.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        curves = list(group["curves"].values())
        for axis, key in zip(axes, ("seconds", "env_steps")):
            for points in curves:
                axis.plot([p[key] for p in points], [p["score"] for p in points], color=colour, alpha=0.25, lw=1)
            count = min(len(points) for points in curves)
            if count:
                xs = [np.median([points[i][key] for points in curves]) for i in range(count)]
                scores = np.array([[points[i]["score"] for points in curves] for i in range(count)])
                axis.plot(xs, np.median(scores, axis=1), color=colour, lw=2.5, marker="o",
                          label=f"{name}: median of {len(curves)} seeds")
                axis.fill_between(xs, scores.min(axis=1), scores.max(axis=1), color=colour, alpha=0.12)
    for axis, label in zip(axes, ("seconds of training (as learning_compare.py: evaluations not counted)", "env steps")):
        axis.set_xlabel(label)
        axis.set_ylabel(f"{args.metric} (quick set)")
        axis.axhline(args.threshold, color="grey", ls=":", lw=1)
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out.with_suffix(".png"), dpi=120)
    plt.close(figure)

    rows, record = [], {}
    reference = next(iter(groups.values()))
    for name, group in groups.items():
        scores = next(iter(group["summary"]["scores"].values()))
        reached = group["reached"]
        steps = [hit["env_steps"] for hit in reached.values()]
        seconds = [hit["seconds"] for hit in reached.values()]
        ratio = "—"
        ref_steps = [hit["env_steps"] for hit in reference["reached"].values()]
        if steps and ref_steps and group is not reference:
            low, high = ratio_interval(steps, ref_steps)
            ratio = f"{median(steps) / median(ref_steps):.2f} [{low:.2f}, {high:.2f}]"
        iqm = scores.get("iqm")
        interval = scores.get("iqm_ci95") or [None, None]
        final = ("—" if iqm is None else
                 f"{scores['median']:.1f} / {iqm:.1f} [{interval[0]:.1f}, {interval[1]:.1f}] / {scores['worst']['value']:.1f}")
        rows.append([name, str(len(group["curves"])), final, f"{len(reached)} of {len(group['curves'])}",
                     _interval_text(seconds, ".0f"), _interval_text(steps, ",.0f"), ratio])
        record[name] = {"folder": group["folder"], "final": scores, "reached": reached, "curves": group["curves"]}
    table = markdown_table(["learner", "seeds", "final score: median / IQM [95 % CI] / worst",
                            f"seeds reaching {args.threshold:g} (quick set)", "seconds to it: median [95 % CI]",
                            "env steps to it: median [95 % CI]", f"env steps / {next(iter(groups))}'s [95 % CI]"],
                           rows)
    write_results(args.out.with_suffix(".json"), record, markdown=table + "\n")
    print(table)
    print(f"wrote {args.out.with_suffix('.png')}, .json, .md")


if __name__ == "__main__":
    main()
