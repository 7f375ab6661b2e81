"""Report: the identification report (paper §5.1 / Fig. 2b–c, appendix D.1) and the studies beyond it.

    python benchmarks/reports/identify_report.py [--stages matched fidelity noise extra] [--resolution 0.5]
                                                 [--iterations 150] [--out results/identify]

Writes, under ``--out`` (default ``results/identify/``), one folder per stage (each the output of
:func:`spnets_gym.jobs.identify.run_identify`: ``errors.png``, ``final_errors.md``, ``history.csv``,
``summary.json``) and ``report.md`` / ``report.json`` collecting the final-error tables.

Stages:
    matched   the 9 sequences × 2 losses; truth at the model's solver settings in float64 (the model runs
              float32): reproduces the paper's setting, where the model family contains the truth.
    fidelity  the same with the truth at 6 solver iterations (higher fidelity than the model's 3).
    noise     robustness on one sequence: pixel noise, dropped particles, position noise.
    extra     identify λ_ω (pressure) and λ_s (surface tension).

Full paper-scale run (1,920 particles, 200 iterations; ~2.2 s per iteration here, ~2.5 h per stage)::

    python benchmarks/reports/identify_report.py --resolution 1 --iterations 200

What ``docs/identify.md`` reports was run with ``--resolution 0.5`` (240 particles) and fewer iterations.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

if not __package__:  # run as a file: run the harness by its path; it puts the repository root on sys.path
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

import torch  # noqa: E402

from benchmarks.harness import RESULTS, ROOT, set_threads, write_results  # noqa: E402
from spnets_gym.config import load_yaml  # noqa: E402
from spnets_gym.identify import IdentifyConfig, ObservationNoise  # noqa: E402
from spnets_gym.jobs.identify import run_identify  # noqa: E402


def _stage_configs(base: IdentifyConfig, args: argparse.Namespace) -> dict[str, list[tuple[str, IdentifyConfig]]]:
    scene = replace(base.scene, resolution=args.resolution)
    matched_truth = replace(base.truth, iterations=base.scene.physics.iterations, substeps=1, dtype="float64")
    common = replace(base, scene=scene, iterations=args.iterations, sequences=tuple(args.sequences))
    noise_seq = (args.noise_sequence,)
    noisy = replace(common, truth=matched_truth, sequences=noise_seq, iterations=args.noise_iterations)
    return {
        "matched": [("matched", replace(common, truth=matched_truth))],
        "fidelity": [("fidelity", replace(common, sequences=tuple(args.fidelity_sequences)))],
        "noise": [
            ("noise_pixel", replace(noisy, losses=("projection",), noise=ObservationNoise(pixel_noise=args.pixel_noise))),
            ("noise_drop", replace(noisy, noise=ObservationNoise(drop_fraction=args.drop_fraction))),
            ("noise_position", replace(noisy, losses=("l1",), noise=ObservationNoise(position_noise=args.position_noise,
                                                                                      velocity_noise=args.velocity_noise))),
        ],
        "extra": [
            ("extra_pressure", replace(noisy, parameters=("pressure",), truths=((4.0,),), sequences=(),
                                       initial_factor=(0.6,))),
            ("extra_surface_tension", replace(noisy, parameters=("surface_tension",), truths=((0.002,),),
                                              sequences=(), initial_factor=(1.5,))),
        ],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=ROOT / "configs/identify/ladle.yaml")
    parser.add_argument("--out", type=Path, default=RESULTS / "identify")
    parser.add_argument("--stages", nargs="+", default=["matched", "fidelity", "noise", "extra"])
    parser.add_argument("--resolution", type=float, default=0.5, help="ladle particle resolution (1 = 1,920 particles)")
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--sequences", type=int, nargs="*", default=[], help="matched/fidelity sequences (default all)")
    parser.add_argument("--fidelity-sequences", type=int, nargs="*", default=[0, 4, 8])
    parser.add_argument("--noise-sequence", type=int, default=4)
    parser.add_argument("--noise-iterations", type=int, default=100)
    parser.add_argument("--pixel-noise", type=float, default=0.1)
    parser.add_argument("--drop-fraction", type=float, default=0.3)
    parser.add_argument("--position-noise", type=float, default=0.001, help="[m]")
    parser.add_argument("--velocity-noise", type=float, default=0.06, help="[m/s]")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    set_threads(1)
    base = load_yaml(IdentifyConfig, args.config)
    stages = _stage_configs(base, args)
    args.out.mkdir(parents=True, exist_ok=True)
    report_path = args.out / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    for stage in args.stages:
        for name, config in stages[stage]:
            started = time.perf_counter()
            summary = run_identify(config, args.out / name, progress=not args.no_progress)
            report[name] = {"resolution": args.resolution,
                            "truth": {"iterations": config.truth.iterations, "substeps": config.truth.substeps,
                             "dtype": config.truth.dtype},
                            "noise": vars(config.noise), "wall_seconds": time.perf_counter() - started,
                            "runs": summary["runs"]}
            write_results(report_path, report)
            print(f"{name}: {summary['wall_seconds']:.0f} s, max rel. error {summary['max_rel_error']}", flush=True)
    lines = ["# Identification report (generated by benchmarks/reports/identify_report.py)\n"]
    for name, entry in report.items():
        lines.append(f"## {name}\n\nresolution {entry['resolution']}, truth {entry['truth']}, noise "
                     f"{ {k: v for k, v in entry['noise'].items() if v} or 'none'}, {entry['wall_seconds']:.0f} s\n")
        lines.append((args.out / name / "final_errors.md").read_text())
    (args.out / "report.md").write_text("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
