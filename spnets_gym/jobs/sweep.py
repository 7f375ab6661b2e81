"""The sweep job (``train.py sweep``): a Ray Tune search over a training or evaluation config's settings.

``python train.py sweep --config configs/sweeps/<name>.yaml`` reads a :class:`SweepConfig` — ``base`` (a
``train`` or ``evaluate`` config file, e.g. ``configs/train/catching_apg_quick.yaml`` or
``configs/control/pouring.yaml``), ``parameters`` (dotted keys of that config, each with a search space) and
the ``metric`` — and runs every trial as a normal run folder of that command (``train.py train``/``evaluate``
with the trial's values as ``--set`` overrides)::

    config.yaml            the resolved sweep config
    trials/<trial>/        each trial's run folder (config.yaml, metrics, checkpoints, evaluation, results.json)
    tune/                  Ray Tune's own experiment folder
    sweep.json/.md         one row per trial: its values, its final metric, its status and its folder, best first
    sweep.png              the metric against each parameter, and each trial's reports against the iteration
    log.txt

A training trial reports the ``eval/*`` rows it logs every ``algorithm.eval_every`` iterations (keys without
``eval/``, e.g. ``mean_return``: the quick variation set) as it trains, so ASHA (``scheduler: asha``, training
sweeps only) stops the trials that lag at its rungs (counted in reports, up to the trial's last); every trial
reports the scalar numbers of its final evaluation's first set at its end (``final: true``), which is the metric
of the table for the trials that finished. A trial ASHA stopped has no final evaluation: its row shows its last
periodic evaluation, with the status ``stopped early (asha)``, and its run folder keeps its last checkpoint.

Ray is an optional extra (``pip install "spnets-gym[ray]"``): without it the command says how to install it and
exits with 2. It runs locally (``ray.init()`` on this machine, ``cpus_per_trial`` CPUs and threads a trial: with
2 cores and 1 CPU a trial, 2 trials at a time; with ``--device cuda`` also one GPU a trial) or on a running
cluster (``--address ray://host:10001``, ``address: auto``, or ``RAY_ADDRESS``); on a cluster the repository and
``--out`` must be on a filesystem every node sees at the same path (each trial runs in the driver's working
directory). The metric's name is checked when the first trial reports it (an unknown one fails the trials).
"""

from __future__ import annotations

import importlib
import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spnets_gym.config import ConfigError, read_yaml, require_integers, require_numbers
from spnets_gym.jobs import ray_engine
from spnets_gym.jobs.base import RunOptions, resolve_config, set_dotted
from spnets_gym.jobs.rundir import RunDir, run_name

__all__ = ["SPACES", "COMMANDS", "SweepConfig", "trial_overrides", "check", "default_out", "run"]

#: Search-space kinds: ``grid`` (every value, each ``samples`` times), ``choice`` (one value at random),
#: ``uniform`` / ``loguniform`` ([low, high]) and ``randint`` ([low, high), integers).
SPACES = ("grid", "choice", "uniform", "loguniform", "randint")
#: command -> (its job module, its config class).
COMMANDS = {"train": ("spnets_gym.jobs.train", "spnets_gym.jobs.train:TrainConfig"),
            "evaluate": ("spnets_gym.jobs.evaluate", "spnets_gym.jobs.evaluate:EvaluateConfig")}
@dataclass(frozen=True)
class SweepConfig:
    """``train.py sweep``: what is searched, how, and what is compared.

    Attributes:
        base: the ``train`` or ``evaluate`` config file every trial starts from.
        command: ``"train"`` or ``"evaluate"`` (the base config's command).
        parameters: dotted keys of the base config -> a one-key mapping ``{kind: values}`` with ``kind`` one of
            :data:`SPACES`, e.g. ``algorithm.learning_rate: {loguniform: [1.0e-4, 1.0e-2]}``.
        overrides: fixed dotted keys -> values for every trial (a smaller budget, ``evaluation.video: false``).
        metric: the reported number compared (a key of the final evaluation's first set, e.g. ``mean_return``,
            ``caught``, ``mean_abs_error_grams``).
            A config file's ``parameters`` and ``overrides`` replace these mappings as a whole would: they have no
            defaults to merge with (at least one parameter is required, checked by :func:`check`).
        mode: ``"max"`` or ``"min"`` of ``metric``.
        samples: Tune's ``num_samples`` (grids are repeated this many times; random spaces drawn this often).
        scheduler: ``"fifo"`` (every trial runs to its end) or ``"asha"`` (training trials that lag at a rung of
            reports are stopped).
        grace_period: ASHA: reports before a trial may be stopped.
        reduction_factor: ASHA: the fraction ``1 / reduction_factor`` of trials promoted at each rung.
        max_concurrent: trials at a time (``None``: as many as the CPUs allow).
        cpus_per_trial: CPUs (and torch/Numba threads) of a trial.
        seed: the random spaces' seed (Tune's search is then repeatable).
        address: a Ray cluster to run on (``None``: ``RAY_ADDRESS`` if set, else a local Ray on this machine).
    """

    base: str = "configs/train/catching_apg_quick.yaml"
    command: str = "train"
    parameters: Any = field(default_factory=dict)
    overrides: Any = field(default_factory=dict)
    metric: str = "mean_return"
    mode: str = "max"
    samples: int = 1
    scheduler: str = "fifo"
    grace_period: int = 1
    reduction_factor: float = 3.0
    max_concurrent: int | None = None
    cpus_per_trial: int = 1
    seed: int = 0
    address: str | None = None

    def __post_init__(self) -> None:
        if not self.base:
            raise ValueError("SweepConfig.base: name the train or evaluate config every trial starts from")
        if self.command not in COMMANDS:
            raise ValueError(f"SweepConfig.command must be one of {list(COMMANDS)}, got {self.command!r}")
        if not isinstance(self.parameters, dict):
            raise ValueError(f"SweepConfig.parameters must map dotted keys to search spaces, got {self.parameters!r}")
        for key, space in self.parameters.items():
            _check_space(key, space)
        if not isinstance(self.overrides, dict):
            raise ValueError(f"SweepConfig.overrides must map dotted keys to values, got {self.overrides!r}")
        if self.mode not in ("max", "min"):
            raise ValueError(f"SweepConfig.mode must be 'max' or 'min', got {self.mode!r}")
        if self.scheduler not in ("fifo", "asha"):
            raise ValueError(f"SweepConfig.scheduler must be 'fifo' or 'asha', got {self.scheduler!r}")
        if self.scheduler == "asha" and self.command != "train":
            raise ValueError("SweepConfig.scheduler: asha compares trials as they report while training; an "
                             "evaluate trial reports once, at its end: use fifo")
        require_integers(self, ("samples", "grace_period", "cpus_per_trial"), minimum=1)
        require_integers(self, ("max_concurrent",), minimum=1, allow_none=True)
        require_integers(self, ("seed",), minimum=0)
        require_numbers(self, ("reduction_factor",), minimum=1.0, strict=True)


def _check_space(key: str, space: Any) -> None:
    where = f"SweepConfig.parameters.{key}"
    if not isinstance(space, Mapping) or len(space) != 1 or next(iter(space)) not in SPACES:
        raise ValueError(f"{where}: a search space is one of {{{', '.join(f'{s}: ...' for s in SPACES)}}}, "
                         f"got {space!r}")
    kind, values = next(iter(space.items()))
    if not isinstance(values, list) or not values:
        raise ValueError(f"{where}.{kind}: give a non-empty list, got {values!r}")
    if kind in ("uniform", "loguniform", "randint"):
        if len(values) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values) \
                or not values[0] < values[1]:
            raise ValueError(f"{where}.{kind}: give [low, high] with low < high, got {values!r}")
        if kind == "loguniform" and values[0] <= 0:
            raise ValueError(f"{where}.loguniform: the bounds must be positive, got {values!r}")


def _corners(config: SweepConfig) -> list[dict[str, Any]]:
    """Values of every parameter to check the base config against before any trial (each list entry, each bound)."""
    corners = []
    for key, space in config.parameters.items():
        kind, values = next(iter(space.items()))
        if kind == "randint":
            values = [int(values[0]), int(values[1]) - 1]
        corners += [{key: value} for value in values]
    return corners


def trial_overrides(config: SweepConfig, values: Mapping[str, Any]) -> dict[str, Any]:
    """The nested ``--set`` overrides of a trial: ``config.overrides`` and the trial's parameter values."""
    overrides: dict[str, Any] = {}
    for key, value in {**config.overrides, **values}.items():
        set_dotted(overrides, key, value, what=f"sweep key {key}")
    return overrides


def _resolve_trial(config: SweepConfig, values: Mapping[str, Any]) -> Any:
    """The trial's config object (the base config with its overrides), checked as the command checks it."""
    from spnets_gym.registry import import_object

    module_name, config_class = COMMANDS[config.command]
    data = read_yaml(config.base)
    resolved = resolve_config(import_object(config_class), data, trial_overrides(config, values), source=config.base)
    check = getattr(importlib.import_module(module_name), "check", None)
    if check is not None:
        check(resolved, None)
    return resolved


def check(config: SweepConfig, out: str | Path | None = None) -> None:
    """Raise, before Ray starts, what every trial would raise: a missing base config, a key the base config does
    not have or a value out of its range (at each list value and bound of every parameter), or no Ray."""
    if not config.parameters:
        raise ConfigError("sweep: parameters: give at least one dotted key with a search space, e.g. "
                          "algorithm.learning_rate: {loguniform: [1.0e-4, 1.0e-2]}")
    if not Path(config.base).is_file():
        raise FileNotFoundError(f"SweepConfig.base: no config file {config.base}")
    for values in _corners(config) or [{}]:
        try:
            _resolve_trial(config, values)
        except (ConfigError, ValueError) as error:
            raise ConfigError(f"sweep: the trial with {values} does not resolve: {error}") from None
    if config.scheduler == "asha":
        algorithm = _resolve_trial(config, {}).algorithm
        if getattr(algorithm, "eval_every", None) is None:
            raise ConfigError("sweep: scheduler asha needs the training trials to report as they train: set "
                              "algorithm.eval_every (in the base config or the sweep's overrides)")
    if not ray_engine.ray_available():
        raise ConfigError(ray_engine.ray_missing("train.py sweep"))


def default_out(config: SweepConfig) -> Path:
    """``runs/sweeps/<base config's name>__<time>``."""
    return Path("runs/sweeps") / run_name(Path(config.base).stem, "sweep", config.seed)


def _reports(algorithm: Any) -> int:
    """The reports a training trial makes: one every ``eval_every`` of its iterations (or timesteps), and the final."""
    budget = getattr(algorithm, "iterations", None) or getattr(algorithm, "total_timesteps", None) \
        or getattr(algorithm, "rounds", 1)
    return max(1, int(budget) // int(algorithm.eval_every)) + 1


def _search_space(config: SweepConfig) -> dict[str, Any]:
    from ray import tune

    makers = {"grid": tune.grid_search, "choice": tune.choice, "uniform": lambda v: tune.uniform(*v),
              "loguniform": lambda v: tune.loguniform(*v), "randint": lambda v: tune.randint(*v)}
    return {key: makers[kind](values) for key, space in config.parameters.items() for kind, values in space.items()}


def _numbers(values: Mapping[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in values.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))}


def _trial(values: dict[str, Any], *, sweep: SweepConfig, out: str, cwd: str, device: str) -> None:
    """One trial, inside a Ray worker: the command's job in the run folder ``out/trials/<trial id>``, reporting
    the ``eval/*`` rows as they come and the final evaluation's numbers at the end."""
    from ray import tune

    ray_engine.enter_task(cwd, sweep.cpus_per_trial)
    folder = Path(out) / "trials" / tune.get_context().get_trial_id()
    config = _resolve_trial(sweep, values)
    module = importlib.import_module(COMMANDS[sweep.command][0])

    def report_row(row: Mapping[str, Any]) -> None:
        evaluation = {k[len("eval/"):]: v for k, v in row.items() if k.startswith("eval/")}
        if evaluation:
            tune.report({**_numbers(evaluation), "iteration": row.get("iteration", 0), "final": False})

    options = RunOptions(device=device, progress=False, command=_trial_command(sweep, values, folder))
    arguments = {"on_metrics": report_row} if sweep.command == "train" else {}
    code = module.run(config, folder, options, **arguments)
    if code != 0:
        raise RuntimeError(f"the trial's {sweep.command} job exited with {code} (see {folder / 'log.txt'})")
    summary = json.loads((folder / RunDir.SUMMARY).read_text())
    first = next(iter(summary["sets"].values()))
    final = _numbers({k: v for k, v in first.items() if not isinstance(v, dict)})
    if sweep.metric not in final:
        raise RuntimeError(f"sweep.metric {sweep.metric!r} is not among the final evaluation's numbers: "
                           f"{sorted(final)}")
    last = summary.get("last", {}).get("iteration")  # a training trial's last iteration (evaluations have none)
    tune.report({**final, **({"iteration": last} if isinstance(last, int) else {}), "final": True})


def _trial_command(sweep: SweepConfig, values: Mapping[str, Any], folder: Path) -> str:
    import shlex

    sets = [f"{key}={json.dumps(value)}" for key, value in {**sweep.overrides, **values}.items()]
    words = ["python", "train.py", sweep.command, "--config", sweep.base]
    for assignment in sets:
        words += ["--set", assignment]
    return shlex.join(words + ["--out", str(folder)])


def _rows(sweep: SweepConfig, results: Any, out: Path) -> list[dict[str, Any]]:
    rows = []
    for result in results:
        metrics, values = result.metrics or {}, {k: result.config[k] for k in sweep.parameters}
        trial = metrics.get("trial_id") or _trial_id_of(result.path, out / "trials")
        folder = f"trials/{trial}" if trial and (out / "trials" / str(trial)).is_dir() else None
        status = ("error: " + str(result.error).splitlines()[0] if result.error is not None
                  else "ok" if metrics.get("final") else "stopped early (asha)")
        rows.append({"trial": trial, "values": values, "metric": metrics.get(sweep.metric), "status": status,
                     "reports": metrics.get("training_iteration"), "folder": folder,
                     "history": _history(result.metrics_dataframe, sweep.metric)})
    sign = -1.0 if sweep.mode == "max" else 1.0
    rows.sort(key=lambda r: (r["status"] != "ok", sign * r["metric"] if r["metric"] is not None else math.inf))
    return rows


def _trial_id_of(path: str | None, trials: Path) -> str | None:
    """The id of a trial that reported nothing, from Tune's folder name (it contains the id)."""
    if not path or not trials.is_dir():
        return None
    return next((folder.name for folder in trials.iterdir() if folder.name in Path(path).name), None)


def _history(frame: Any, metric: str) -> list[tuple[float, float]]:
    """``(iteration, metric)`` of a trial's reports that have both (a training trial's; an evaluation has none)."""
    if frame is None or "iteration" not in frame or metric not in frame:
        return []
    return [(float(i), float(m)) for i, m in zip(frame["iteration"], frame[metric]) if i == i and m == m]


def _markdown(sweep: SweepConfig, rows: list[dict[str, Any]]) -> str:
    keys = list(sweep.parameters)
    lines = [f"# Sweep of {sweep.base} ({sweep.command}): {sweep.metric}, {sweep.mode} is best", "",
             "| rank | trial | " + " | ".join(keys) + f" | {sweep.metric} | status | run folder |",
             "|---|---|" + "---|" * len(keys) + "---|---|---|"]
    for k, row in enumerate(rows, start=1):
        cells = [f"{row['values'][key]:.4g}" if isinstance(row["values"][key], float) else str(row["values"][key])
                 for key in keys]
        metric = "" if row["metric"] is None else f"{row['metric']:.4g}"
        lines.append(f"| {k} | {row['trial']} | " + " | ".join(cells) + f" | {metric} | {row['status']} | "
                     f"{row['folder'] or ''} |")
    return "\n".join(lines) + "\n"


def _figure(sweep: SweepConfig, rows: list[dict[str, Any]]) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(sweep.parameters)
    curves = any(row["history"] for row in rows)
    panels = len(keys) + (1 if curves else 0)
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys):
        points = [(row["values"][key], row["metric"]) for row in rows if row["metric"] is not None]
        numeric = all(isinstance(x, (int, float)) for x, _ in points)
        xs = [x if numeric else str(x) for x, _ in points]
        ax.scatter(xs, [y for _, y in points], c=["C0" if r["status"] == "ok" else "C3" for r in rows
                                                  if r["metric"] is not None])
        if numeric and "loguniform" in sweep.parameters[key]:
            ax.set_xscale("log")
        ax.set_xlabel(key)
        ax.set_ylabel(sweep.metric)
        ax.set_title("red: stopped early or failed", fontsize=9)
        ax.grid(alpha=0.3)
    if not curves:
        fig.tight_layout()
        return fig
    ax = axes[0][-1]
    for row in rows:
        if row["history"]:
            ax.plot(*zip(*row["history"]), marker="o", ms=3, label=str(row["trial"]))
    ax.set_xlabel("training iteration")
    ax.set_ylabel(sweep.metric)
    ax.set_title("each trial's reports (periodic evaluations, then the final one)", fontsize=9)
    ax.grid(alpha=0.3)
    if len(rows) <= 8:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def run(config: SweepConfig, out: str | Path, options: RunOptions) -> int:
    """Run the search into the run folder ``out``; prints the best trial. Returns 0; 1 if every trial failed."""
    check(config)
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler

    out = Path(out).resolve()
    began = time.perf_counter()
    with RunDir.create(out, force=options.force) as run_dir:
        run_dir.write_config(config)
        with ray_engine.ray_session(config.address):
            scheduler = FIFOScheduler()
            if config.scheduler == "asha":  # rungs in reports; a trial's last is its final evaluation
                scheduler = ASHAScheduler(time_attr="training_iteration", grace_period=config.grace_period,
                                          reduction_factor=config.reduction_factor,
                                          max_t=_reports(_resolve_trial(config, {}).algorithm))
            trainable = tune.with_parameters(_trial, sweep=config, out=str(out), cwd=os.getcwd(),
                                             device=ray_engine.task_device(options.device))
            trainable = tune.with_resources(trainable, {"cpu": config.cpus_per_trial,
                                                        "gpu": ray_engine.task_gpus(options.device)})
            search = None
            if any(next(iter(s)) != "grid" for s in config.parameters.values()):
                from ray.tune.search.basic_variant import BasicVariantGenerator

                search = BasicVariantGenerator(random_state=config.seed)
            tuner = tune.Tuner(
                trainable, param_space=_search_space(config),
                tune_config=tune.TuneConfig(metric=config.metric, mode=config.mode, num_samples=config.samples,
                                            scheduler=scheduler, search_alg=search,
                                            max_concurrent_trials=config.max_concurrent),
                run_config=tune.RunConfig(name="tune", storage_path=str(out), verbose=1 if options.progress else 0))
            results = tuner.fit()
            rows = _rows(config, results, out)
        record = {"command": options.command, "base": config.base, "metric": config.metric, "mode": config.mode,
                  "scheduler": config.scheduler, "trials": rows, "wall_seconds": round(time.perf_counter() - began, 1)}
        run_dir.write_json("sweep.json", record)
        run_dir.write_text("sweep.md", _markdown(config, rows))
        _figure(config, rows).savefig(run_dir.plot_path("sweep.png"))
        ok = [row for row in rows if row["status"] == "ok"]
        run_dir.logger.info("%d trials: %d ok; best %s", len(rows), len(ok), ok[0] if ok else None)
    print(json.dumps({"best": ok[0] if ok else None, "trials": len(rows), "ok": len(ok)}, indent=2, default=str))
    print(f"wrote {out}/: sweep.json, sweep.md, sweep.png, trials/, tune/")
    return 0 if ok else 1
