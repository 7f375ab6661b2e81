"""Report: the external identification's objective against λ_v, at each SPlisHSPlasH truth viscosity ν.

For every truth of an ``identify-external`` config (the same sequences, from the same cache), the fit's own
objective — :func:`spnets_gym.identify.expected_loss` of the config's loss, horizon, ``sigma_px``,
``velocity_weight`` and ``model_substeps`` — averaged over *all* the frames a fit's batch may start from
(:func:`spnets_gym.identify_external.moving_frames`), at each λ_v of a grid, the other parameters fixed. Where
λ_v is identifiable the row has an interior minimum; where it is not, the objective falls to the viscosity cap
(``viscosity_limit``) and stays flat there, and a fit's λ_v only tells how far it climbed.

    python benchmarks/reports/viscosity_landscape.py                                  # L1, 5 steps, 1 model step a frame
    python benchmarks/reports/viscosity_landscape.py --set loss=projection --set sigma_px=3 --set horizon=10 \\
        --set model_substeps=2 --out results/viscosity_landscape_projection

Writes ``--out``.json and .md (default ``results/viscosity_landscape``). Needs the ``identify`` extra
(SPlisHSPlasH) unless every truth is cached. ``docs/identify.md`` reports it.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

if not __package__:  # run as a file: run the harness by its path; it puts the repository root on sys.path
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.harness import (RESULTS, ROOT, add_override_argument, add_threads_argument,  # noqa: E402
                                load_config, markdown_table, set_threads, write_results)
from spnets_gym.identify import expected_loss  # noqa: E402
from spnets_gym.identify_external import ExternalIdentifyConfig, moving_frames  # noqa: E402
from spnets_gym.scenes.ladle import LadleScene  # noqa: E402
from spnets_gym.splishsplash import load_or_simulate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=ROOT / "configs/identify/splishsplash.yaml")
    add_override_argument(parser, "loss, horizon, sigma_px, model_substeps, model_physics.<key>, ...")
    parser.add_argument("--grid", type=float, nargs="+", default=[15, 30, 60, 120, 240, 480, 960],
                        help="the λ_v values")
    parser.add_argument("--pressure", type=float, default=6.8, help="λ_ω held fixed (the joint fit's, rounded)")
    parser.add_argument("--cohesion", type=float, default=0.465, help="λ_c held fixed (the joint fit's, rounded)")
    parser.add_argument("--chunk", type=int, default=16, help="start frames rolled out together")
    add_threads_argument(parser, 1)
    parser.add_argument("--out", type=Path, default=RESULTS / "viscosity_landscape")
    args = parser.parse_args()
    set_threads(args.threads)
    config = load_config(ExternalIdentifyConfig, args.config, args.overrides)
    truth_scene = LadleScene(config.scene, dtype=torch.float64)
    fixed = {"pressure": args.pressure, "cohesion": args.cohesion}
    fluid = replace(config.scene.fluid, **fixed, viscosity=args.grid[0])  # λ_v is set per grid point
    model = LadleScene(config.model_scene(replace(config.scene, fluid=fluid)), dtype=getattr(torch, config.dtype))
    rows, records = [], []
    began = time.perf_counter()
    for viscosity in config.viscosities:
        sequence = load_or_simulate(truth_scene, replace(config.solver, viscosity=viscosity),
                                    cache_dir=config.cache_dir)
        frames = moving_frames(sequence, config)
        losses = []
        for viscosity_value in args.grid:
            with torch.no_grad():
                model.spnet.params.viscosity.fill_(viscosity_value)
            losses.append(expected_loss(model, sequence, frames, loss=config.loss, horizon=config.horizon,
                                        velocity_weight=config.velocity_weight, sigma_px=config.sigma_px,
                                        chunk=args.chunk))
        best = int(np.argmin(losses))
        records.append({"viscosity": viscosity, "start_frames": len(frames), "losses": losses,
                        "best_viscosity": args.grid[best]})
        rows.append([f"{viscosity:g}", len(frames), *(f"{x:.5g}" for x in losses), f"{args.grid[best]:g}"])
        print(" ".join(map(str, rows[-1])), flush=True)
    table = markdown_table(["ν [m²/s]", "start frames", *(f"λ_v {v:g}" for v in args.grid), "lowest at"], rows)
    heading = (f"{config.loss} loss, {config.horizon} frames ahead, {config.model_substeps} model step(s) a frame, "
               f"sigma_px {config.sigma_px:g}, velocity_weight {config.velocity_weight:g}; λ_ω {args.pressure:g}, "
               f"λ_c {args.cohesion:g}; {time.perf_counter() - began:.0f} s")
    print(heading)
    print(table)
    write_results(args.out.with_suffix(".json"),
                  {"args": {"config": str(args.config), "overrides": args.overrides, "grid": args.grid,
                            "fixed": fixed, "threads": args.threads},
                   "loss": config.loss, "horizon": config.horizon, "model_substeps": config.model_substeps,
                   "sigma_px": config.sigma_px, "rows": records}, markdown=heading + "\n\n" + table + "\n")
    print(f"wrote {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
