"""The identify-external job (``train.py identify-external``): λ from SPlisHSPlasH's liquid, tested held out.

``python train.py identify-external --config configs/identify/splishsplash.yaml --out runs/identify_external``
runs :func:`spnets_gym.identify_external.identify_external` and writes the run folder: ``config.yaml``;
``history.csv`` / ``history.jsonl`` (the fits' rows, with ``nu``, the truth's viscosity); ``report.md`` (the
fitted λ per ν, and the held-out error of the default and the fitted λ at each pass count with its time per
step); ``fit.png`` (λ per iteration, one line per ν); ``held_out.png`` (held-out Chamfer distance against time
per step); ``summary.json``; ``log.txt``. Needs the ``identify`` extra (``pysplishsplash``).
"""

from __future__ import annotations

from pathlib import Path

from spnets_gym.identify_external import ExternalIdentifyConfig, ExternalResult, identify_external
from spnets_gym.jobs.base import RunOptions
from spnets_gym.jobs.rundir import RunDir
from spnets_gym.splishsplash import splishsplash_missing

__all__ = ["ExternalIdentifyConfig", "check", "default_out", "report_table", "run"]


def report_table(config: ExternalIdentifyConfig, results: list[ExternalResult]) -> str:
    """Markdown: the fitted λ per truth ν, then the held-out errors (default vs fitted) per pass count."""
    names = config.parameters
    defaults = ", ".join(f"{n} {v:.4g}" for n, v in zip(names, config.default_values))
    shared = f", {', '.join(config.shared)} shared by every truth" if config.shared else ""
    lines = [f"Fitted from the defaults ({defaults}), {config.iterations} iterations, {config.loss} loss, "
             f"{config.horizon} frames{shared}."]
    search = config.viscosity_search
    searched = search is not None and all(r.search is not None for r in results)
    if searched:
        lines[0] += (f" Then λ_v searched per truth on the {search.loss} loss over {search.horizon} frames, log λ_v "
                     f"in [{search.bounds[0]:g}, {search.bounds[1]:g}] (the other parameters held at the fit's).")
    extra = " | λ_v before the search | search evaluations | search [s]" if searched else ""
    shown = names + (("viscosity",) if searched and "viscosity" not in names else ())
    lines += ["", "| ν [m²/s] | " + " | ".join(f"fitted {n}" for n in shown) + " | fit [s]" + extra + " |",
              "|---|" + "---|" * (len(shown) + 1 + (3 if searched else 0))]
    for r in results:
        row = f"| {r.viscosity:g} | " + " | ".join(f"{r.final[n]:.4g}" for n in shown) + f" | {r.history.seconds:.0f}"
        if searched:
            before = r.history.final.get("viscosity", config.scene.fluid.viscosity)
            row += f" | {before:.4g} | {len(r.search.evaluations)} | {r.search.seconds:.0f}"
        lines.append(row + " |")
    h = config.held_out
    held = ", ".join(f"{k} {v}" for k, v in config.held_out_overrides.items() if k != "script")
    held += ", its own ladle script" if "script" in config.held_out_overrides else ""
    lines += ["", f"Held out (the scene with {held}): {h.horizon}-frame predictions from every {h.stride}th frame; "
              f"mean particle distance and Chamfer distance [mm] to SPlisHSPlasH's liquid, model time per frame [ms] "
              f"({config.model_substeps} model step(s) a frame).",
              "", "| ν [m²/s] | passes | default: distance | default: Chamfer | fitted: distance | fitted: Chamfer | "
              "Chamfer change | ms/frame |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for d, f in zip(r.default, r.fitted):
            change = 100.0 * (f.chamfer - d.chamfer) / d.chamfer
            lines.append(f"| {r.viscosity:g} | {d.iterations} | {1000 * d.mean_distance:.2f} | {1000 * d.chamfer:.2f} "
                         f"| {1000 * f.mean_distance:.2f} | {1000 * f.chamfer:.2f} | {change:+.1f} % "
                         f"| {f.ms_per_frame:.1f} |")
    return "\n".join(lines) + "\n"


def _plots(config: ExternalIdentifyConfig, results: list[ExternalResult], fit_path: Path, held_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = config.parameters
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.2), squeeze=False)
    for c, name in enumerate(names):
        for r in results:
            axes[0][c].plot(r.history.values[:, c], label=f"ν = {r.viscosity:g} m²/s")
        axes[0][c].set_title(f"fitted {name}", fontsize=10)
        axes[0][c].set_xlabel("iteration")
        axes[0][c].grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(fit_path, dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for i, r in enumerate(results):
        color = f"C{i}"
        for label, rows, style in (("default", r.default, "--"), ("fitted", r.fitted, "-")):
            ax.plot([x.ms_per_frame for x in rows], [1000 * x.chamfer for x in rows], style, marker="o", color=color,
                    label=f"ν = {r.viscosity:g}, {label}")
            for x in rows:
                ax.annotate(str(x.iterations), (x.ms_per_frame, 1000 * x.chamfer), fontsize=6)
    ax.set_xlabel(f"model time per frame [ms], {config.model_substeps} step(s) a frame (labels: solver passes)")
    ax.set_ylabel(f"held-out Chamfer after {config.held_out.horizon} frames [mm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(held_path, dpi=120)
    plt.close(fig)


def check(config: ExternalIdentifyConfig, out: str | Path) -> None:
    """Fail before any work when SPlisHSPlasH is not installed."""
    missing = splishsplash_missing()
    if missing:
        raise ValueError(missing)


def default_out(config: ExternalIdentifyConfig) -> Path:
    """``runs/identify_external``."""
    return Path("runs/identify_external")


def run(config: ExternalIdentifyConfig, out: str | Path, options: RunOptions) -> int:
    """Run the study into the run folder ``out`` and print the fitted λ and the held-out errors."""
    with RunDir.create(out, force=options.force, config=config) as run_dir:
        results = identify_external(config, device=options.device, progress=options.progress,
                                    progress_fn=lambda row: run_dir.log_metrics(row, stream="history"))
        table = report_table(config, results)
        run_dir.write_text("report.md", table)
        _plots(config, results, run_dir.plot_path("fit.png"), run_dir.plot_path("held_out.png"))
        summary = {"results": [r.summary(config.parameters) for r in results],
                   "files": {"report": "report.md", "fit": "fit.png", "held_out": "held_out.png",
                             "history": "history.csv"}}
        run_dir.write_summary(summary)
        run_dir.logger.info("\n%s", table)
    print(table)
    print(f"wrote {Path(out) / 'report.md'}, {Path(out) / 'fit.png'}, {Path(out) / 'held_out.png'}, "
          f"{Path(out) / 'summary.json'}")
    return 0
