"""Report: how far the identification's gradient can be trusted, by horizon, on a SPlisHSPlasH truth.

For one truth of an ``identify-external`` config, at the config's default parameters (``scene.fluid``), the fit's
loss over a fixed batch of moving start frames is differentiated twice for every identified parameter and λ_v:
by autograd through the ``horizon``-frame rollouts, and by a central difference of the same batch's loss (a
relative step of ``--step``). Where the two agree, a gradient fit follows the loss's slope; where autograd is far
larger, the rollout's sensitivity to every detail of the liquid's chaotic motion dominates it (``docs/stability.md``),
and a fit on that horizon is a random walk. This is why the viscosity search (``viscosity_search``) uses no gradient.

    python benchmarks/reports/identify_gradient_horizon.py --config configs/identify/splishsplash_search.yaml \\
        --set loss=moments --horizons 5 10 20 --out results/identify_gradient_horizon

Writes ``--out``.json and .md (default ``results/identify_gradient_horizon``). Float64 unless ``--set
dtype=float32``. Needs the ``identify`` extra (SPlisHSPlasH) unless the truth is cached. ``docs/identify.md``
reports it.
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
from spnets_gym.identify import batch_loss  # noqa: E402
from spnets_gym.identify_external import ExternalIdentifyConfig, moving_frames  # noqa: E402
from spnets_gym.scenes.ladle import LadleScene  # noqa: E402
from spnets_gym.splishsplash import load_or_simulate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=ROOT / "configs/identify/splishsplash_search.yaml")
    add_override_argument(parser, "loss, model_physics.<key>, dtype, ...")
    parser.add_argument("--horizons", type=int, nargs="+", default=[5, 10, 20], help="rollout lengths [frames]")
    parser.add_argument("--viscosity", type=float, default=0.003, help="the truth's ν [m²/s]")
    parser.add_argument("--frames", type=int, default=4, help="start frames in the batch (evenly among the moving)")
    parser.add_argument("--step", type=float, default=1e-3, help="the central difference's relative step")
    add_threads_argument(parser, 1)
    parser.add_argument("--out", type=Path, default=RESULTS / "identify_gradient_horizon")
    args = parser.parse_args()
    set_threads(args.threads)
    config = load_config(ExternalIdentifyConfig, args.config, args.overrides, base={"dtype": "float64"})
    names = tuple(dict.fromkeys((*config.parameters, "viscosity")))
    truth = load_or_simulate(LadleScene(config.scene, dtype=torch.float64),
                             replace(config.solver, viscosity=args.viscosity), cache_dir=config.cache_dir)
    model = LadleScene(config.model_scene(config.scene), dtype=getattr(torch, config.dtype))
    params = model.spnet.params
    rows, records = [], []
    began = time.perf_counter()
    for horizon in args.horizons:
        moving = moving_frames(truth, config, horizon)
        frames = moving[np.linspace(0, len(moving) - 1, args.frames).round().astype(int)]

        def loss() -> torch.Tensor:
            return batch_loss(model, truth, frames, loss=config.loss, horizon=horizon,
                              velocity_weight=config.velocity_weight, sigma_px=config.sigma_px)

        grads = torch.autograd.grad(loss(), [getattr(params, n) for n in names])
        for name, grad in zip(names, grads):
            parameter = getattr(params, name)
            value = float(parameter.detach())
            step = args.step * value
            with torch.no_grad():
                parameter.fill_(value + step)
                up = float(loss())
                parameter.fill_(value - step)
                down = float(loss())
                parameter.fill_(value)
            central = (up - down) / (2 * step)
            ratio = float(grad) / central if central else float("nan")
            records.append({"horizon": horizon, "parameter": name, "value": value, "autograd": float(grad),
                            "central_difference": central, "ratio": ratio, "frames": frames.tolist()})
            rows.append([horizon, name, f"{value:g}", f"{float(grad):.3e}", f"{central:.3e}", f"{ratio:.3g}"])
            print(" ".join(map(str, rows[-1])), flush=True)
    table = markdown_table(["horizon [frames]", "parameter", "value", "autograd ∂L/∂λ", "central difference",
                            "autograd / difference"], rows)
    heading = (f"{config.loss} loss, ν = {args.viscosity:g} m²/s, {args.frames} start frames, {config.dtype}, "
               f"relative step {args.step:g}; {time.perf_counter() - began:.0f} s")
    print(heading)
    print(table)
    write_results(args.out.with_suffix(".json"),
                  {"args": {"config": str(args.config), "overrides": args.overrides, "horizons": args.horizons,
                            "viscosity": args.viscosity, "step": args.step, "threads": args.threads},
                   "loss": config.loss, "dtype": config.dtype, "rows": records},
                  markdown=heading + "\n\n" + table + "\n")
    print(f"wrote {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
