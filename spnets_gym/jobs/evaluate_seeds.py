"""An evaluation over seeds of the liquid's start jitter: ``train.py evaluate ... --seeds 0-2 --out DIR``.

An MPC or evaluation figure says which jitter seeds it covers: float32 round-off alone moves a plate
evaluation's mean by points. :func:`run_evaluate_seeds` runs the evaluate job (:func:`spnets_gym.jobs.evaluate.run`)
once per seed, with ``evaluation.seed`` set to it, each into its own run folder, one after another or as Ray
tasks (``--engine ray``, the optional extra), and merges what they found::

    DIR/
        config.yaml        the resolved config (``seeds:`` first; each run's evaluation.seed is its seed)
        seed_<k>/          seed k's evaluate run folder: everything ``train.py evaluate`` writes
        seeds.json/.md     per set and per scalar figure of its summary: every seed's value and, over the seeds,
                           median, IQM, mean, min, max and the worst seed, with 95 % bootstrap intervals
                           (:func:`spnets_gym.jobs.seeds.estimators`)
        results.json       the medians over the seeds, with the estimators of the scene's headline scores
        log.txt

Each seed's run is deterministic, so the merged figures are the same whichever engine ran the seeds (tested), but
for the wall-clock ``seconds``.
A seed that fails is recorded as such; the job then exits 1 after the others ran. A Ctrl-C stops the seeds not yet
finished (one after another: the current one and those after it; on Ray: the unfinished tasks), writes the merged
files of the others (no results.json) and exits 130.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from spnets_gym.config import ConfigError, to_dict
from spnets_gym.jobs import ray_engine
from spnets_gym.jobs.base import RunOptions
from spnets_gym.jobs.evaluate import POLICY_NAMES
from spnets_gym.jobs.results import headline_keys, results_record, write_results
from spnets_gym.jobs.rundir import RunDir
from spnets_gym.jobs.seeds import LOWER_IS_BETTER, check_seeds, describe_seeds, estimators, seed_command

if TYPE_CHECKING:
    from spnets_gym.jobs.evaluate import EvaluateConfig

__all__ = ["merge_seeds", "run_evaluate_seeds"]


def _evaluate_seed(config: EvaluateConfig, folder: Path, options: RunOptions) -> tuple[int | None, str | None]:
    """One seed's evaluate job: ``(exit code, error)``; a :class:`ConfigError` is raised (every seed would meet
    it)."""
    from spnets_gym.jobs import evaluate

    try:
        return evaluate.run(config, folder, options), None
    except ConfigError:
        raise
    except Exception as error:  # recorded; the other seeds still run
        logging.getLogger(__name__).exception("evaluation seed %d failed", config.evaluation.seed)
        return None, f"{type(error).__name__}: {error}"


def _figures(folder: Path) -> dict[str, dict[str, float]] | None:
    """Each set's scalar figures of a seed's ``summary.json`` (``None`` if it has none)."""
    try:
        summary = json.loads((folder / RunDir.SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    return {name: {k: float(v) for k, v in figures.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)}
            for name, figures in summary.get("sets", {}).items()}


def merge_seeds(per_seed: Mapping[int, Mapping[str, Mapping[str, float]]]) -> dict[str, dict[str, Any]]:
    """Per set and figure: ``{"seeds": {seed: value}, **estimators}`` over the seeds that have it, with a finite
    value (higher is better unless the figure is in :data:`~spnets_gym.jobs.seeds.LOWER_IS_BETTER`)."""
    merged: dict[str, dict[str, Any]] = {}
    for seed, sets in per_seed.items():
        for name, figures in sets.items():
            for key, value in figures.items():
                merged.setdefault(name, {}).setdefault(key, {})[seed] = value
    out: dict[str, dict[str, Any]] = {}
    for name, figures in merged.items():
        out[name] = {}
        for key, values in figures.items():
            higher = key not in LOWER_IS_BETTER
            finite = {s: v for s, v in values.items() if v == v and abs(v) != float("inf")}
            out[name][key] = {"seeds": values, **(estimators(finite, higher_is_better=higher) if finite else {})}
    return out


def _markdown(scene: str, policy: str, seeds: Sequence[int], merged: Mapping[str, Any], failed: Sequence[int]) -> str:
    lines = [f"# {policy} on {scene}, evaluation seeds {describe_seeds(seeds)}", ""]
    if failed:
        lines += [f"Failed seeds (not counted): {', '.join(map(str, failed))}.", ""]
    for name, figures in merged.items():
        lines += [f"## {scene}_{name}", "",
                  "| figure | " + " | ".join(f"seed {s}" for s in seeds) + " | median | mean | min | max |",
                  "|---|" + "---|" * (len(seeds) + 4)]
        for key, stats in figures.items():
            cells = [f"{stats['seeds'][s]:.4g}" if s in stats["seeds"] else "" for s in seeds]
            tail = [f"{stats[k]:.4g}" if k in stats else "" for k in ("median", "mean", "min", "max")]
            lines.append(f"| {key} | " + " | ".join(cells + tail) + " |")
        lines.append("")
    return "\n".join(lines)


def run_evaluate_seeds(config: EvaluateConfig, out: str | Path, options: RunOptions, seeds: Sequence[int], *,
                       engine: str = "local", address: str | None = None, cpus_per_seed: int = 1) -> int:
    """Evaluate ``config`` once per jitter seed into ``out/seed_<k>/`` and merge them into ``out`` (the module
    docstring); prints the merged headline. Returns 0; 1 if a seed failed; 130 after a Ctrl-C.

    Raises:
        ValueError: no seeds, a seed named twice or negative, or an unknown engine.
        ConfigError: ``--engine ray`` without Ray, or what the evaluate job raises before any work.
    """
    from spnets_gym.jobs import evaluate

    seeds = list(seeds)
    check_seeds(seeds)
    ray_engine.require_engine(engine, "evaluate --seeds --engine ray")
    evaluate.check_evaluation(config.evaluation, config.env)
    began = time.perf_counter()
    scene = config.env.scene
    with RunDir.create(out, force=options.force) as run_dir:
        run_dir.write_config({"seeds": seeds, **to_dict(config)})
        jobs = []
        for seed in seeds:
            folder = run_dir.path / f"seed_{seed}"
            seed_config = dataclasses.replace(config, evaluation=dataclasses.replace(config.evaluation, seed=seed))
            jobs.append((seed_config, folder, dataclasses.replace(
                options, force=False, progress=options.progress and engine == "local",
                command=seed_command(options.command, seed, folder, key="evaluation.seed"))))
        run_dir.logger.info("evaluating %s on %s over seeds %s (%s)", config.policy, scene, describe_seeds(seeds),
                            engine)
        outcomes = ray_engine.run_jobs(_evaluate_seed, jobs, engine=engine, address=address,
                                       cpus_per_task=cpus_per_seed)
        runs, per_seed, failed, interrupted = [], {}, [], []
        for seed, (_, folder, _), (code, error) in zip(seeds, jobs, outcomes):
            figures = _figures(folder) if code == 0 else None
            status = "ok" if figures is not None else "interrupted" if code == 130 else "failed"
            if figures is not None:
                per_seed[seed] = figures
            elif status == "interrupted":
                interrupted.append(seed)
            else:
                failed.append(seed)
                run_dir.logger.error("seed %d failed: exit %s %s", seed, code, error or "")
            runs.append({"seed": seed, "folder": folder.name, "status": status, "exit_code": code, "error": error})
        merged = merge_seeds(per_seed)
        wall = time.perf_counter() - began
        covers = f"evaluation seeds {describe_seeds(seeds)} (the liquid's start jitter)"
        record = {"command": options.command, "scene": scene, "policy": config.policy, "seeds": seeds,
                  "failed": failed, "interrupted": interrupted, "covers": covers, "sets": merged, "runs": runs,
                  "wall_seconds": round(wall, 1)}
        run_dir.write_json("seeds.json", record)
        run_dir.write_text("seeds.md", _markdown(scene, config.policy, seeds, merged, failed))
        complete = per_seed and not failed and not interrupted
        if complete:
            first = next(iter(merged))
            headline = {key: merged[first][key] for key in headline_keys(scene)
                        if "median" in merged[first].get(key, {})}
            episodes = merged[first].get("episodes", {}).get("median")
            write_results(run_dir, results_record(
                command=options.command, scene=scene, what=f"{POLICY_NAMES.get(config.policy, config.policy)}, "
                                                           f"{len(seeds)} evaluation seeds",
                sets={name: {key: stats.get("median") for key, stats in figures.items()}
                      | {"statistic": f"median over {len(per_seed)} evaluation seeds"}
                      for name, figures in merged.items()},
                covers=covers, wall_seconds=wall, device=options.device,
                over_seeds={"set": first, "episodes": None if episodes is None else int(episodes), "seeds": seeds,
                            "completed": sorted(per_seed), "failed": failed, "scores": headline}))
    print(json.dumps({"scene": scene, "policy": config.policy, "seeds": seeds, "failed": failed,
                      "median": {name: {k: s.get("median") for k, s in figures.items()}
                                 for name, figures in merged.items()}}, indent=2))
    print(f"wrote {out}/: seeds.json, seeds.md" + (", results.json" if complete else "")
          + ", " + ", ".join(f"seed_{s}/" for s in seeds))
    if interrupted:
        print(f"interrupted: seeds {interrupted} did not finish; the merged files cover the others", file=sys.stderr)
        return 130
    return 1 if failed else 0
