"""The identify job (``train.py identify``): fluid parameters from ground-truth sequences, with its reports.

``python train.py identify --config configs/identify/ladle.yaml --out runs/identify`` runs
:func:`spnets_gym.identify.identify` (paper §5.1, appendix D.1) as an :class:`~spnets_gym.identify.IdentifyConfig`
says, and writes the run folder: ``config.yaml``; ``history.csv`` / ``history.jsonl`` (one row per run and
iteration: estimates, ``abs_error_<parameter>`` and the batch loss); ``final_errors.md`` (a table);
``errors.png`` (|estimate − truth| per iteration, the paper's Figure 2b/c); ``summary.json``; ``log.txt``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

from spnets_gym.identify import LOSS_NAMES, IdentifyConfig, IdentifyHistory, identify
from spnets_gym.jobs.base import RunOptions
from spnets_gym.jobs.rundir import RunDir, as_run_dir

__all__ = ["IdentifyConfig", "final_error_table", "plot_errors", "run_identify", "default_out", "run"]


def final_error_table(histories: Sequence[IdentifyHistory]) -> str:
    """A markdown table of the final estimates and errors, one row per run."""
    names = histories[0].parameters
    head = ["seq", "loss", *[f"true {n}" for n in names], *[f"est. {n}" for n in names],
            *[f"rel. err {n}" for n in names], "iters", "s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for h in histories:
        cells = [str(h.sequence), h.loss_name, *[f"{v:.4g}" for v in h.truth], *[f"{v:.4g}" for v in h.values[-1]],
                 *[f"{100 * e:.1f} %" for e in h.rel_error[-1]], str(len(h.losses)), f"{h.seconds:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_errors(histories: Sequence[IdentifyHistory], path: str | Path, *, title: str = "") -> None:
    """|estimate − truth| per iteration: one panel per (loss, parameter), one line per sequence (paper Fig. 2b/c)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = histories[0].parameters
    losses = sorted({h.loss_name for h in histories}, key=LOSS_NAMES.index)
    fig, axes = plt.subplots(len(losses), len(names), figsize=(4.5 * len(names), 3.2 * len(losses)), squeeze=False)
    for r, loss in enumerate(losses):
        for c, name in enumerate(names):
            ax = axes[r][c]
            for h in (h for h in histories if h.loss_name == loss):
                label = ", ".join(f"{n}={v:g}" for n, v in zip(names, h.truth))
                ax.plot(h.abs_error[:, c], lw=1.2, label=label)
            ax.set_title(f"{loss} loss: |{name} − truth|", fontsize=10)
            ax.set_xlabel("iteration")
            ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=6, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_identify(config: IdentifyConfig, out: str | Path | RunDir, *, device: str = "cpu",
                 progress: bool = True) -> dict:
    """Run ``config``, writing the run folder ``out`` (a path, or an open :class:`RunDir`).

    Files: ``config.yaml``; ``history.csv`` / ``history.jsonl`` (one row per run and iteration, written as
    the runs go: estimates, ``abs_error_<parameter>`` and the batch loss); ``final_errors.md`` (a table);
    ``errors.png`` (|estimate − truth| per iteration); ``summary.json``; ``log.txt``.

    Returns:
        The summary (also in ``summary.json``): one entry per run, plus totals.
    """
    with as_run_dir(out, config=config) as run:
        started = time.perf_counter()
        histories = identify(config, device=device, progress=progress,
                             progress_fn=lambda row: run.log_metrics(row, stream="history"))
        wall = time.perf_counter() - started
        names = config.parameters
        run.write_text("final_errors.md", final_error_table(histories))
        plot_errors(histories, run.plot_path("errors.png"), title=f"{config.iterations} iterations, "
                    f"B={config.batch_size}, T={config.horizon}, lr={config.learning_rate}")
        summary = {"runs": [h.summary() for h in histories], "wall_seconds": wall,
                   "max_rel_error": {loss: {n: max(h.summary()["rel_error"][n] for h in histories
                                                   if h.loss_name == loss)
                                            for n in names} for loss in config.losses},
                   "files": {"history": "history.csv", "table": "final_errors.md", "plot": "errors.png"}}
        run.write_summary(summary)
        for h in histories:
            run.logger.info("%s seq %d: %s [%.1f s]", h.loss_name, h.sequence, ", ".join(
                f"{n} {v0:.4g} -> {v1:.4g} (truth {t:.4g})"
                for n, v0, v1, t in zip(names, h.values[0], h.values[-1], h.truth)), h.seconds)
        run.logger.info("total %.1f s", wall)
        return summary


def default_out(config: IdentifyConfig) -> Path:
    """``runs/identify``."""
    return Path("runs/identify")


def run(config: IdentifyConfig, out: str | Path, options: RunOptions) -> int:
    """Identify into the run folder ``out`` and print each run's final estimates."""
    with RunDir.create(out, force=options.force) as run_dir:
        summary = run_identify(config, run_dir, device=options.device, progress=options.progress)
    print(json.dumps({"runs": [{k: run[k] for k in ("sequence", "loss", "truth", "final", "rel_error")}
                               for run in summary["runs"]], "wall_seconds": summary["wall_seconds"]}, indent=2))
    out = Path(out)
    print(f"wrote {out / 'errors.png'}, {out / 'final_errors.md'}, {out / 'summary.json'}, {out / 'history.csv'}")
    return 0
