"""Training over seeds: ``train.py train <algo> --config FILE --seeds 0-4 --out DIR`` (or ``--seeds 0,2,5``).

A learning result is a distribution over training seeds, not one run. :func:`run_seeds` runs the train job
(:func:`spnets_gym.jobs.train.run`) once per seed, one after another, each with ``algorithm.seed`` set to that seed
(the seed field of the apg, ppo and sac configs) into its own run folder, and then reports the distribution::

    DIR/
        config.yaml        the resolved config every seed ran with (``seeds:`` first; each run's algorithm.seed is
                           its seed)
        log.txt            the job's log (every seed's lines too)
        seed_<k>/          seed k's train run folder: everything ``train.py train`` writes
        seeds.json/.md     per seed its final evaluation score (:data:`SCORES`: the headline of the first evaluation
                           set, from the seed's summary.json), and over the seeds that completed: median,
                           interquartile mean (IQM), mean, min, max, the worst seed, and 95 % bootstrap intervals
                           of the IQM and the mean; the same for every further evaluation set (``other_sets``,
                           e.g. catching's ``clockwise`` beside ``paper``); the command and the seeds
        seeds.png          the evaluation score against env steps and seconds for every seed, with the seeds' median
                           and spread (:func:`seeds_figure`)
        results.json       the results record (:func:`spnets_gym.jobs.results.results_record` with ``over_seeds``),
                           for the README's results table

The estimators are plain functions (:func:`median`, :func:`interquartile_mean`, :func:`bootstrap_interval`,
:func:`estimators`). The IQM is rliable's: the mean of the scores left when ``⌊n/4⌋`` are dropped at each end
(:func:`iqm_weights`); the intervals are percentile bootstraps over seeds (with one task, rliable's
stratified bootstrap is this) with :data:`BOOTSTRAP_RESAMPLES` resamples from a fixed RNG seed, so the files are
reproducible.

A seed whose run fails (a non-zero exit, or an error, logged with its traceback) is recorded as failed and the
other seeds still run; the estimators cover the seeds that completed, and the job exits 1. Ctrl-C stops after
the current seed's checkpoint, as the train job does: the seeds not yet run are recorded as such, seeds.json,
seeds.md and seeds.png are written for the seeds that completed (no results.json), and the job exits 130. A seed
goes on with ``train.py train <algo> --resume --out DIR/seed_<k>``.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import shlex
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from spnets_gym.config import ConfigError, to_dict
from spnets_gym.jobs import ray_engine
from spnets_gym.jobs.base import RunOptions
from spnets_gym.jobs.results import figure_label, format_figure, results_record, write_results
from spnets_gym.jobs.rundir import RunDir, run_name

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from spnets_gym.jobs.train import TrainConfig

__all__ = ["SCORES", "LOWER_IS_BETTER", "BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "CONFIDENCE", "SeedRun",
           "parse_seeds", "check_seeds", "describe_seeds", "median", "iqm_weights", "interquartile_mean",
           "bootstrap_interval", "estimators", "over_seeds", "final_scores", "seed_command", "seeds_markdown",
           "seeds_figure", "default_out", "run_seeds"]

#: Per scene: the final evaluation's headline score(s), keys of its first set's summary (the first decides the
#: worst seed named in ``covers``). Their labels and formats are the results table's
#: (:func:`spnets_gym.jobs.results.figure_label`).
SCORES: dict[str, tuple[str, ...]] = {
    "catching": ("mean_percent_caught",),
    "plate": ("mean_percent_in_target",),
    "pouring": ("within_tolerance", "mean_abs_error_grams"),
}
#: Scores for which a lower value is better (their worst seed is the highest).
LOWER_IS_BETTER: frozenset[str] = frozenset({"mean_abs_error_grams", "max_abs_error_grams", "max_spilled_grams",
                                             "max_in_flight_grams"})

#: Bootstrap resamples of the seeds for each interval.
BOOTSTRAP_RESAMPLES = 2000
#: Seed of the bootstrap's RNG (fixed: the same scores give the same intervals).
BOOTSTRAP_SEED = 0
#: Coverage of the intervals.
CONFIDENCE = 0.95


# --------------------------------------------------------------------------------------------------- seed specs
def parse_seeds(spec: str) -> list[int]:
    """The seeds of a ``--seeds`` spec: ``"0-4"`` (a range, both ends included), ``"0,2,5"`` (a list) or both
    (``"0-2,7"``), in the order given.

    Raises:
        ValueError: an empty spec or item, a non-integer or negative seed, a range whose end is below its start, or
            a seed named twice (the message names the spec and what is wrong).
    """
    text = spec.strip()
    if not text:
        raise ValueError("--seeds: empty; give a range such as 0-4 or a list such as 0,2,5")
    seeds: list[int] = []
    for item in text.split(","):
        item = item.strip()
        start, dash, end = item.partition("-")
        parts = [start, end] if dash else [start]
        if not all(part.strip().isdigit() for part in parts):
            raise ValueError(f"--seeds {spec!r}: {item!r} is not a seed (a non-negative integer) or a range of seeds "
                             f"(such as 0-4); give e.g. 0-4 or 0,2,5")
        first, last = int(parts[0]), int(parts[-1])
        if last < first:
            raise ValueError(f"--seeds {spec!r}: the range {item!r} ends below its start")
        seeds.extend(range(first, last + 1))
    repeated = sorted({seed for seed in seeds if seeds.count(seed) > 1})
    if repeated:
        raise ValueError(f"--seeds {spec!r}: seed{'s' if len(repeated) > 1 else ''} "
                         f"{', '.join(map(str, repeated))} named twice")
    return seeds


def check_seeds(seeds: Sequence[int]) -> None:
    """Raise ``ValueError`` unless ``seeds`` is a non-empty list of distinct non-negative integers (what a
    multi-seed job is given from Python; the command line's :func:`parse_seeds` makes only such lists)."""
    if not seeds:
        raise ValueError("--seeds: no seeds")
    if len(set(seeds)) != len(seeds) or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"--seeds: seeds must be distinct non-negative integers, got {list(seeds)}")


def describe_seeds(seeds: Sequence[int]) -> str:
    """``"0–4"`` for consecutive seeds in order, else ``"0, 2, 5"``."""
    seeds = list(seeds)
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(map(str, seeds))


# --------------------------------------------------------------------------------------------------- estimators
def _scores(values: Sequence[float] | np.ndarray) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"expected a non-empty 1-D sequence of scores, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"scores must be finite, got {array.tolist()}")
    return array


def median(values: Sequence[float] | np.ndarray) -> float:
    """The median of the scores (the mean of the middle two for an even count).

    Raises:
        ValueError: no scores, or a non-finite one.
    """
    return float(np.median(_scores(values)))


def iqm_weights(n: int) -> np.ndarray:
    """The interquartile mean's weights of ``n`` sorted scores (they sum to 1), as rliable computes it.

    rliable's ``aggregate_iqm`` is ``scipy.stats.trim_mean(scores, 0.25)``: it drops ``⌊n/4⌋`` whole scores at
    each end and averages the rest equally (``n = 4``: ``0, ½, ½, 0``; ``n = 5``: ``0, ⅓, ⅓, ⅓, 0``; ``n ≤ 3``:
    every score), so the figures here compare with the papers that report rliable's IQM.

    Raises:
        ValueError: ``n < 1``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    cut = int(n) // 4
    weights = np.zeros(int(n))
    weights[cut:int(n) - cut] = 1.0
    return weights / weights.sum()


def interquartile_mean(values: Sequence[float] | np.ndarray) -> float:
    """The interquartile mean (IQM) of the scores: the mean of the middle 50 %, rliable's way (:func:`iqm_weights`).
    ``[1, 2, 3, 4]`` → 2.5; ``[1, 2, 4, 8, 16]`` → (2 + 4 + 8)/3 = 4.67.

    Raises:
        ValueError: no scores, or a non-finite one.
    """
    array = np.sort(_scores(values))
    return float(array @ iqm_weights(array.size))


def bootstrap_interval(values: Sequence[float] | np.ndarray, statistic: Callable[[np.ndarray], float], *,
                       resamples: int = BOOTSTRAP_RESAMPLES, confidence: float = CONFIDENCE,
                       seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """The percentile bootstrap interval of ``statistic`` over the scores: ``resamples`` times, draw as many scores as
    there are, with replacement, and take the statistic; the interval is the ``(1 − confidence)/2`` and
    ``(1 + confidence)/2`` quantiles of those (rliable's stratified bootstrap, for one task). The RNG starts from
    ``seed`` every call: the same scores give the same interval.

    Args:
        values: the scores, one per seed.
        statistic: e.g. :func:`interquartile_mean` or :func:`numpy.mean` (of a 1-D array).
        resamples: how many bootstrap samples.
        confidence: the interval's coverage, in (0, 1).
        seed: the RNG's seed.

    Raises:
        ValueError: no scores or a non-finite one, fewer than 1 resample, a confidence outside (0, 1).
    """
    array = _scores(values)
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 1:
        raise ValueError(f"resamples must be a positive integer, got {resamples!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    rng = np.random.default_rng(seed)
    samples = array[rng.integers(0, array.size, size=(resamples, array.size))]
    statistics = np.array([statistic(sample) for sample in samples], dtype=float)
    low, high = np.quantile(statistics, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    return float(low), float(high)


def estimators(values: Mapping[int, float], *, higher_is_better: bool = True) -> dict[str, Any]:
    """Over seeds: ``n``, ``median``, ``iqm`` and ``iqm_ci95``, ``mean`` and ``mean_ci95`` (:func:`bootstrap_interval`),
    ``min``, ``max`` and ``worst`` (``{"seed", "value"}``: the lowest score, or the highest where a lower one is
    better; the first such seed on a tie), plus ``higher_is_better``.

    Args:
        values: seed -> its score.
        higher_is_better: whether a higher score is better.

    Raises:
        ValueError: no scores, or a non-finite one.
    """
    seeds = list(values)
    scores = _scores([values[seed] for seed in seeds])
    worst_index = int(np.argmin(scores) if higher_is_better else np.argmax(scores))
    return {"n": len(seeds), "higher_is_better": higher_is_better,
            "median": median(scores), "iqm": interquartile_mean(scores),
            "iqm_ci95": list(bootstrap_interval(scores, interquartile_mean)),
            "mean": float(np.mean(scores)), "mean_ci95": list(bootstrap_interval(scores, np.mean)),
            "min": float(scores.min()), "max": float(scores.max()),
            "worst": {"seed": seeds[worst_index], "value": float(scores[worst_index])}}


# ----------------------------------------------------------------------------------------------- the seeds' runs
@dataclass
class SeedRun:
    """One seed's run in a multi-seed job (a row of ``seeds.json``).

    Attributes:
        seed: the training seed (``algorithm.seed``).
        folder: its run folder, relative to the job's folder (``seed_<k>``).
        status: ``"ok"``, ``"failed"`` (a non-zero exit or an error), ``"interrupted"`` (Ctrl-C) or ``"not run"``.
        exit_code: the train job's exit status (``None``: not run, or it raised).
        wall_seconds: the run's wall time (its results.json's, else as measured here).
        scores: its final evaluation's :data:`SCORES` on the first evaluation set (where its summary.json has them;
            a failed run's are not counted in the estimators).
        other_sets: the same on each further evaluation set, by set name.
        error: the error a failed run raised.
    """

    seed: int
    folder: str
    status: str = "not run"
    exit_code: int | None = None
    wall_seconds: float | None = None
    scores: dict[str, float] = field(default_factory=dict)
    other_sets: dict[str, dict[str, float]] = field(default_factory=dict)
    error: str | None = None

    def scores_on(self, set_name: str) -> dict[str, float]:
        """The scores on ``set_name``: one of :attr:`other_sets`, else the first set's :attr:`scores`."""
        return self.other_sets.get(set_name, self.scores)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def final_scores(folder: str | Path, scene: str, set_name: str) -> dict[str, float]:
    """The :data:`SCORES` of a train run's final evaluation (its ``summary.json``'s ``sets[set_name]``); ``{}``
    where the run wrote none (it failed or was interrupted before its evaluation)."""
    summary = _read_json(Path(folder) / RunDir.SUMMARY)
    figures = summary.get("sets", {}).get(set_name, {}) if isinstance(summary, dict) else {}
    return {key: float(figures[key]) for key in SCORES.get(scene, ()) if _number(figures.get(key))}


def over_seeds(runs: Sequence[SeedRun], scene: str, set_name: str, episodes: int | None) -> dict[str, Any]:
    """What ``seeds.json`` and ``results.json`` (``over_seeds``) say over the seeds on the evaluation set ``set_name``
    (:meth:`SeedRun.scores_on`): the set, its episode count, the seeds (all, completed, failed, not run), each
    score's :func:`estimators` over the completed seeds (``None`` if none completed) and how the intervals were
    made."""
    completed = [run for run in runs if run.status == "ok"]
    scores: dict[str, Any] = {}
    for key in SCORES.get(scene, ()):
        values = {run.seed: run.scores_on(set_name)[key] for run in completed if key in run.scores_on(set_name)}
        scores[key] = (estimators(values, higher_is_better=key not in LOWER_IS_BETTER) if values
                       else {"n": 0, "higher_is_better": key not in LOWER_IS_BETTER, "median": None})
    return {"set": set_name, "episodes": episodes, "seeds": [run.seed for run in runs],
            "completed": [run.seed for run in completed],
            "failed": [run.seed for run in runs if run.status == "failed"],
            "interrupted": [run.seed for run in runs if run.status == "interrupted"],
            "not_run": [run.seed for run in runs if run.status == "not run"],
            "scores": scores,
            "estimators": {"iqm": "mean of the seeds' scores without the lowest and highest floor(n/4) "
                                  "(rliable's trim_mean(0.25))",
                           "ci95": f"percentile bootstrap over seeds, {BOOTSTRAP_RESAMPLES} resamples, "
                                   f"RNG seed {BOOTSTRAP_SEED}",
                           "worst": "the lowest score (the highest where lower is better)"}}


def seed_command(command: str | None, seed: int, folder: str | Path, *, key: str = "algorithm.seed") -> str | None:
    """The command line that reruns one seed of a multi-seed command alone: without ``--seeds`` (and its
    ``--engine``, ``--ray-address``, ``--cpus-per-seed``), with ``--out`` the seed's folder and ``--set
    <key>=<seed>`` (``None`` for ``None``: run from Python)."""
    if command is None:
        return None
    dropped = ("--seeds", "--out", "--engine", "--ray-address", "--cpus-per-seed")
    words = shlex.split(command)
    kept: list[str] = []
    index = 0
    while index < len(words):
        word = words[index]
        if word in dropped:
            index += 2
            continue
        if not word.startswith(tuple(f"{flag}=" for flag in dropped)):
            kept.append(word)
        index += 1
    return shlex.join([*kept, "--out", str(folder), "--set", f"{key}={seed}"])


# --------------------------------------------------------------------------------------------------- reports
def _plain_label(scene: str, key: str) -> str:
    return figure_label(scene, key).replace("\\|", "|")


def _show(scene: str, key: str, value: float | None, episodes: int | None, *, fractional: bool = True) -> str:
    if value is None:
        return "–"
    return format_figure(scene, key, value, episodes=episodes if episodes is not None else "?", fractional=fractional)


def _estimator_table(scene: str, keys: Sequence[str], labels: Sequence[str], stats: Mapping[str, Any],
                     episodes: int | None, completed: int) -> list[str]:
    """The lines of a set's table of estimators over the ``completed`` seeds (``stats``: key -> estimators)."""
    plural = "s" if completed != 1 else ""
    lines = [f"| over the {completed} completed seed{plural} | " + " | ".join(labels) + " |",
             "|---|" + "---|" * len(keys)]
    columns = [stats[key] for key in keys]

    def row(name: str, cell: Callable[[str, Mapping[str, Any]], str]) -> str:
        return f"| {name} | " + " | ".join(cell(key, s) if s.get("median") is not None else "–"
                                           for key, s in zip(keys, columns)) + " |"

    def interval(which: str) -> Callable[[str, Mapping[str, Any]], str]:
        def cell(key: str, s: Mapping[str, Any]) -> str:
            low, high = (format_figure(scene, key, v, unit=False, fractional=True) for v in s[f"{which}_ci95"])
            return f"{_show(scene, key, s[which], episodes)} [{low}, {high}]"

        return cell

    def worst(key: str, s: Mapping[str, Any]) -> str:  # one seed's score: a count stays a whole number
        return f"{s['worst']['seed']}: {_show(scene, key, s['worst']['value'], episodes, fractional=False)}"

    lines.append(row("median", lambda key, s: _show(scene, key, s["median"], episodes)))
    lines.append(row("IQM [95 % CI]", interval("iqm")))
    lines.append(row("mean [95 % CI]", interval("mean")))
    lines.append(row("min", lambda key, s: _show(scene, key, s["min"], episodes)))
    lines.append(row("max", lambda key, s: _show(scene, key, s["max"], episodes)))
    lines.append(row("worst seed", worst))
    return lines


def seeds_markdown(record: Mapping[str, Any]) -> str:
    """``seeds.md``: the per-seed scores and the estimators over seeds of a ``seeds.json`` record, on its first
    evaluation set and then on each of its ``other_sets``."""
    scene, episodes = record["scene"], record["episodes"]
    keys = list(SCORES.get(scene, ()))
    labels = [figure_label(scene, key) + (" (lower is better)" if key in LOWER_IS_BETTER else "") for key in keys]
    lines = [f"# {record['trainer']} on {scene} over seeds {describe_seeds(record['seeds'])}", ""]
    lines.append(f"Command: `{record['command']}`" if record.get("command") else "Run from Python.")
    lines += ["", f"Each seed's final evaluation on the set `{record['set']}` ({episodes} episodes), "
              f"{record['covers']}. "
              f"Seed k's run folder is `seed_<k>/` (`algorithm.seed` = k).", ""]
    lines.append("| seed | status | " + " | ".join(labels) + " | wall time |")
    lines.append("|---|---|" + "---|" * len(keys) + "---|")
    for run in record["runs"]:
        status = run["status"] + (f" (exit {run['exit_code']})" if run["status"] == "failed"
                                  and run["exit_code"] is not None else "")
        cells = [_show(scene, key, run["scores"].get(key), episodes, fractional=False) for key in keys]
        wall = "–" if run["wall_seconds"] is None else f"{run['wall_seconds']:.0f} s"
        lines.append(f"| {run['seed']} | {status} | " + " | ".join(cells) + f" | {wall} |")
    completed = len(record["completed"])
    lines += [""] + _estimator_table(scene, keys, labels, record["scores"], episodes, completed)
    for set_name, other in record.get("other_sets", {}).items():
        count = other["episodes"]
        episodes_text = f" ({count} episodes)" if count is not None else ""
        lines += ["", f"On the set `{set_name}`{episodes_text}, the same seeds:", "",
                  "| seed | " + " | ".join(labels) + " |", "|---|" + "---|" * len(keys)]
        for run in record["runs"]:
            scores = run.get("other_sets", {}).get(set_name, {})
            lines.append(f"| {run['seed']} | " + " | ".join(_show(scene, key, scores.get(key), count, fractional=False)
                                                          for key in keys) + " |")
        lines += [""] + _estimator_table(scene, keys, labels, other["scores"], count, completed)
    lines += ["", f"IQM: {record['estimators']['iqm']}. 95 % CI: {record['estimators']['ci95']}. "
              f"Worst seed: {record['estimators']['worst']}."]
    for name in ("failed", "interrupted", "not_run"):
        if record.get(name):
            which = ", ".join(map(str, record[name]))
            lines.append(f"Seeds {name.replace('_', ' ')}: {which} (not in the estimators).")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class _Curve:
    """One seed's evaluation score over training: the periodic ``eval/*`` points and the final evaluation."""

    steps: list[float]
    seconds: list[float | None]
    values: dict[str, list[float]]
    final_steps: float | None
    final_seconds: float | None
    final: dict[str, float]


def _read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue  # a torn line: the plot shows the rest
    return rows


def _seed_curve(folder: Path, config: TrainConfig, run: SeedRun, scene: str) -> _Curve:
    """A seed's :class:`_Curve` from its ``metrics.jsonl`` and ``results.json`` (steps and seconds as in
    ``learning_curve.png``: :func:`spnets_gym.jobs.plots.row_axes`)."""
    from spnets_gym.jobs.plots import row_axes
    from spnets_gym.jobs.train import TRAINERS

    rows = _read_rows(folder / f"{RunDir.METRICS}.jsonl")
    per_iteration = TRAINERS[config.trainer].env_steps_per_iteration(config.algorithm)
    steps, seconds = row_axes(rows, config.trainer, per_iteration)
    keys = SCORES.get(scene, ())
    points = [(s, t, row) for s, t, row in zip(steps, seconds, rows)
              if s is not None and any(_number(row.get(f"eval/{key}")) for key in keys)]
    trained = [s for s, row in zip(steps, rows) if s is not None and not any(k.startswith("eval/") for k in row)]
    results = _read_json(folder / "results.json")
    wall = results.get("wall_seconds") if isinstance(results, dict) else None
    return _Curve(steps=[p[0] for p in points], seconds=[p[1] for p in points],
                  values={key: [float(p[2][f"eval/{key}"]) if _number(p[2].get(f"eval/{key}")) else math.nan
                                for p in points] for key in keys},
                  final_steps=max(trained) if trained else None,
                  final_seconds=float(wall) if _number(wall) else run.wall_seconds, final=dict(run.scores))


def seeds_figure(curves: Mapping[int, _Curve], scene: str, *, set_name: str, title: str = "") -> Figure:
    """The ``seeds.png`` figure (not saved): per score of :data:`SCORES` a row of two panels, the score against env
    steps (left) and seconds (right). Every seed: its periodic evaluations (``eval/*`` rows of ``eval_every``, on
    the quick variation set) as a thin line, its final evaluation (on ``set_name``) as a star at the run's end
    (its last training step; its wall time); over the seeds: the median (black) with the 25–75 % band at each
    evaluation step, and the final evaluations' median with its 25–75 % bar (a diamond).

    Args:
        curves: seed -> its curve (completed seeds).
        scene: the scene (its :data:`SCORES`).
        set_name: the final evaluation's set.
        title: the figure's title.
    """
    from matplotlib.figure import Figure

    keys = SCORES.get(scene, ())
    fig = Figure(figsize=(11.0, 3.0 * max(1, len(keys)) + 0.5), dpi=110)
    axes = fig.subplots(max(1, len(keys)), 2, squeeze=False)
    x_labels = ("env steps (as in learning_curve.png)",
                "seconds (lines: training time, as in learning_curve.png;\n★: the run's wall time)")
    colours = [f"C{i % 10}" for i in range(len(curves))]
    for row_axes_, key in zip(axes, keys):
        for column, ax in enumerate(row_axes_):
            for colour, (seed, curve) in zip(colours, curves.items()):
                xs = curve.steps if column == 0 else curve.seconds
                pairs = [(x, y) for x, y in zip(xs, curve.values[key]) if x is not None and math.isfinite(y)]
                if pairs:
                    ax.plot(*zip(*pairs), color=colour, lw=1.0, alpha=0.7, marker=".", label=f"seed {seed}")
                end = curve.final_steps if column == 0 else curve.final_seconds
                if end is not None and key in curve.final:
                    ax.plot([end], [curve.final[key]], color=colour, marker="*", ms=11, ls="none",
                            label=None if pairs else f"seed {seed}")
            _median_curve(ax, curves, key, column)
            _median_final(ax, curves, key, column)
            lower = " (lower is better)" if key in LOWER_IS_BETTER else ""
            ax.set(xlabel=x_labels[column], ylabel=f"{_plain_label(scene, key)}{lower}\n"
                                                   f"(lines: quick set; ★: {set_name})")
            ax.grid(alpha=0.3)
    if not curves or not keys:
        axes[0, 0].text(0.5, 0.5, "no completed seed" if keys else f"no score for scene {scene!r}",
                        ha="center", va="center", transform=axes[0, 0].transAxes)
    elif axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _median_curve(ax: Any, curves: Mapping[int, _Curve], key: str, column: int) -> None:
    """The seeds' median and 25–75 % band of the periodic evaluations, at each env step they share."""
    at: dict[float, list[tuple[float | None, float]]] = {}
    for curve in curves.values():
        for step, second, value in zip(curve.steps, curve.seconds, curve.values[key]):
            if math.isfinite(value):
                at.setdefault(step, []).append((second, value))
    if len(curves) < 2 or not at:
        return
    xs, mids, lows, highs = [], [], [], []
    for step in sorted(at):
        values = np.array([value for _, value in at[step]])
        if column == 0:
            x = step
        else:
            known = [second for second, _ in at[step] if second is not None]
            if not known:
                continue
            x = float(np.median(known))
        xs.append(x)
        mids.append(float(np.median(values)))
        lows.append(float(np.quantile(values, 0.25)))
        highs.append(float(np.quantile(values, 0.75)))
    if xs:
        ax.plot(xs, mids, color="black", lw=2.0, label="median over seeds")
        ax.fill_between(xs, lows, highs, color="black", alpha=0.15, label="25–75 % over seeds")


def _median_final(ax: Any, curves: Mapping[int, _Curve], key: str, column: int) -> None:
    """The final evaluations' median (at the runs' median end) with their 25–75 % bar."""
    ends = [(curve.final_steps if column == 0 else curve.final_seconds, curve.final[key])
            for curve in curves.values() if key in curve.final]
    ends = [(x, y) for x, y in ends if x is not None]
    if len(ends) < 2:
        return
    xs, ys = np.array([x for x, _ in ends]), np.array([y for _, y in ends])
    mid = float(np.median(ys))
    bar = [[mid - float(np.quantile(ys, 0.25))], [float(np.quantile(ys, 0.75)) - mid]]
    ax.errorbar([float(np.median(xs))], [mid], yerr=bar, fmt="D", color="black", ms=6, capsize=4,
                label="final: median, 25–75 %")


# ------------------------------------------------------------------------------------------------------ the job
def default_out(config: TrainConfig, seeds: Sequence[int]) -> Path:
    """``runs/<run.name>``, or ``runs/<scene>__<trainer>__<n>seeds__<time>``."""
    return Path("runs") / (config.run.name or run_name(config.env.scene, config.trainer, f"{len(seeds)}seeds"))


def _covers(config: TrainConfig, summary: Mapping[str, Any]) -> str:
    from spnets_gym.jobs.evaluate import covers

    seeds = summary["seeds"]
    text = f"seeds {describe_seeds(seeds)}"
    missing = [(name.replace("_", " "), summary[name]) for name in ("failed", "interrupted", "not_run")
               if summary[name]]
    if missing:
        text += " (" + "; ".join(f"{', '.join(map(str, s))} {name}" for name, s in missing) + ")"
    first = next(iter(summary["scores"].values()), {"median": None})
    if first.get("median") is None:
        text += ": no seed completed"
    else:
        text += f": median, IQM [95 % CI], worst seed {first['worst']['seed']}"
    return text + covers(config.evaluation).removeprefix("one run")


def _train_seed(config: TrainConfig, folder: Path, options: RunOptions, logger: Any = None
                ) -> tuple[int | None, str | None]:
    """One seed's train job: ``(exit code, error)`` (``(None, "Type: message")`` after an unexpected error, logged
    with its traceback). A :class:`ConfigError` and a full disk are raised (every seed would meet them)."""
    import logging

    from spnets_gym.jobs import train as train_job

    try:
        return train_job.run(config, folder, options), None
    except KeyboardInterrupt:
        return 130, None
    except ConfigError:
        raise
    except Exception as error:
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
            raise
        (logger or logging.getLogger(__name__)).exception("seed %d failed: %s: %s", config.algorithm.seed,
                                                          type(error).__name__, error)
        return None, f"{type(error).__name__}: {error}"


def _seed_config(config: TrainConfig, seed: int) -> TrainConfig:
    """``config`` with ``algorithm.seed = seed``."""
    return dataclasses.replace(config, algorithm=dataclasses.replace(config.algorithm, seed=seed))


def _headline(stats: Mapping[str, Any]) -> dict[str, Any]:
    """A set's estimators as the job prints them: per score its median, IQM, interval and worst seed."""
    return {key: {k: v.get(k) for k in ("median", "iqm", "iqm_ci95", "worst")} for key, v in stats["scores"].items()}


def run_seeds(config: TrainConfig, out: str | Path, options: RunOptions, seeds: Sequence[int], *,
              engine: str = "local", address: str | None = None, cpus_per_seed: int = 1) -> int:
    """Train ``config`` once per seed into ``out/seed_<k>/`` (:func:`spnets_gym.jobs.train.run`, with
    ``algorithm.seed = k``), then write the distribution into ``out`` (the module docstring); prints its headline.

    ``out`` is a new run folder (empty, or cleared with ``options.force``); each seed's folder is created fresh
    inside it. ``engine="ray"`` runs the seeds as Ray tasks (``cpus_per_seed`` CPUs each; on the cluster at
    ``address`` or ``RAY_ADDRESS``, else a local Ray): the same per-seed runs as one after another (each seed's run
    is deterministic), at the same time; with ``run.threads`` unset each task uses ``cpus_per_seed`` threads.

    Returns:
        0; 1 if a seed's run failed (the others still ran); 130 after a Ctrl-C (it stops after the current seed's
        checkpoint; the seeds not run are recorded as such).

    Raises:
        ValueError: no seeds, a seed named twice or negative, or ``options.resume`` (a seed's run goes on by itself:
            ``--resume --out <out>/seed_<k>``).
        ConfigError: what the train job raises before any work (a bad preset, an unknown evaluation set).
    """
    from spnets_gym.jobs import train as train_job

    seeds = list(seeds)
    check_seeds(seeds)
    if options.resume:
        raise ValueError("--seeds starts a new multi-seed run; go on with one seed's run with --resume --out "
                         f"{Path(out) / 'seed_<k>'}")
    ray_engine.require_engine(engine, "train --seeds --engine ray")
    for seed in seeds:  # each seed's config (an init_from with {seed} names each seed's own run), before any work
        train_job.check(_seed_config(config, seed))
    scene, set_name, other_names = config.env.scene, config.evaluation.sets[0], config.evaluation.sets[1:]
    began = time.perf_counter()
    runs = [SeedRun(seed=seed, folder=f"seed_{seed}") for seed in seeds]
    with RunDir.create(out, force=options.force) as run_dir:
        run_dir.write_config({"seeds": seeds, **to_dict(config)})
        jobs = []
        for entry in runs:
            folder = run_dir.path / entry.folder
            seed_config = _seed_config(config, entry.seed)
            jobs.append((seed_config, folder, dataclasses.replace(
                options, resume=False, force=False, progress=options.progress and engine == "local",
                command=seed_command(options.command, entry.seed, folder))))
        ray_outcomes = None
        if engine == "ray":
            run_dir.logger.info("seeds %s: training as Ray tasks, %d CPU each", describe_seeds(seeds), cpus_per_seed)
            ray_outcomes = ray_engine.run_jobs(_train_seed, jobs, engine="ray", address=address,
                                               cpus_per_task=cpus_per_seed)
        for number, (entry, (seed_config, folder, seed_options)) in enumerate(zip(runs, jobs), start=1):
            started = time.perf_counter()
            if ray_outcomes is None:
                run_dir.logger.info("seed %d (%d of %d): training into %s", entry.seed, number, len(runs), folder)
                entry.exit_code, entry.error = _train_seed(seed_config, folder, seed_options, logger=run_dir.logger)
            else:
                entry.exit_code, entry.error = ray_outcomes[number - 1]
            entry.status = ("ok" if entry.exit_code == 0 else "interrupted" if entry.exit_code == 130
                            else "failed")
            entry.scores = final_scores(folder, scene, set_name)
            entry.other_sets = {name: final_scores(folder, scene, name) for name in other_names}
            if entry.status == "ok" and set(entry.scores) != set(SCORES.get(scene, ())):
                entry.status, entry.error = "failed", f"its summary.json has no final scores of set {set_name!r}"
            recorded = _read_json(folder / "results.json")
            wall = recorded.get("wall_seconds") if isinstance(recorded, dict) else None
            entry.wall_seconds = float(wall) if _number(wall) else round(time.perf_counter() - started, 1)
            run_dir.logger.info("seed %d: %s %s", entry.seed, entry.status, entry.scores)
            if entry.status == "interrupted" and ray_outcomes is None:
                run_dir.logger.warning("interrupted: seed %d keeps its last checkpoint; seeds %s are not run",
                                       entry.seed, [r.seed for r in runs[number:]] or "none")
                break
            if entry.status == "interrupted":  # a Ray task cancelled by Ctrl-C (the others' results are kept)
                run_dir.logger.warning("interrupted: seed %d's task was cancelled; its run folder keeps what it "
                                       "wrote", entry.seed)
        completed = [run for run in runs if run.status == "ok"]
        counts: dict[str, int | None] = dict.fromkeys(config.evaluation.sets)
        if completed:
            summary = _read_json(run_dir.path / completed[0].folder / RunDir.SUMMARY)
            counts = {name: summary["sets"].get(name, {}).get("episodes") for name in counts}
        episodes = counts[set_name]
        stats = over_seeds(runs, scene, set_name, episodes)
        other_stats = {name: over_seeds(runs, scene, name, counts[name]) for name in other_names}
        wall_seconds = time.perf_counter() - began
        what = f"{config.trainer}, {train_job.training_budget(config)}, {len(seeds)} seeds"
        record = {"command": options.command, "trainer": config.trainer, "scene": scene, "what": what,
                  "covers": _covers(config, stats), **stats, "runs": [dataclasses.asdict(run) for run in runs],
                  **({"other_sets": other_stats} if other_stats else {}), "wall_seconds": round(wall_seconds, 1)}
        run_dir.write_json("seeds.json", record)
        run_dir.write_text("seeds.md", seeds_markdown(record))
        curves = {run.seed: _seed_curve(run_dir.path / run.folder, config, run, scene) for run in completed}
        fig = seeds_figure(curves, scene, set_name=set_name,
                           title=f"{config.trainer} on {scene}, seeds {describe_seeds(seeds)}")
        fig.savefig(run_dir.plot_path("seeds.png"))
        interrupted = any(run.status == "interrupted" for run in runs)
        written = "seeds.json, seeds.md, seeds.png"
        if completed and not interrupted:
            every_set = {set_name: stats, **other_stats}
            sets = {name: {"episodes": s["episodes"], **{key: v["median"] for key, v in s["scores"].items()
                                                         if v["median"] is not None},
                           "statistic": f"median over {len(completed)} seeds"} for name, s in every_set.items()}
            write_results(run_dir, results_record(
                command=options.command, scene=scene, what=what, sets=sets, covers=record["covers"],
                wall_seconds=wall_seconds, device=options.device, over_seeds=stats,
                over_seeds_other_sets=other_stats or None))
            written += ", results.json"
    print(json.dumps({"trainer": config.trainer, "scene": scene, "set": set_name,
                      "seeds": {run.seed: {"status": run.status, **run.scores} for run in runs},
                      "over_seeds": _headline(stats),
                      **({"other_sets": {name: _headline(s) for name, s in other_stats.items()}} if other_stats
                         else {})}, indent=2))
    print(f"wrote {out}/: {written}, " + ", ".join(f"{run.folder}/" for run in runs if run.status != "not run"))
    if interrupted:
        print(f"interrupted: the last checkpoint of the current seed is kept; seeds not run: {stats['not_run']}",
              file=sys.stderr)
        return 130
    failed = stats["failed"]
    if failed:
        print(f"train.py train: error: seed{'s' if len(failed) > 1 else ''} {', '.join(map(str, failed))} failed "
              f"(see {' and '.join(str(Path(out) / f'seed_{s}' / 'log.txt') for s in failed)}); the estimators cover "
              f"seeds {stats['completed']}", file=sys.stderr)
        return 1
    return 0
