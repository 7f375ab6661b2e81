#!/usr/bin/env python
"""How gradients grow with the horizon, and whether the growth is the model's or autograd's.

For each case and start state, a rollout of ``T_max`` steps from ``(p₀, v₀)`` (the objects' controls fixed to what
the scene's scripted controller did on the unperturbed rollout), and three scalar outputs y (:data:`OUTPUTS`):
``random`` ``w·p_T`` (w a fixed random unit weight), ``centroid`` the liquid's mean position along a random axis,
and, in the scenes, ``task`` the scene's own loss at step T. Per horizon T:

* ``gradient_norm`` ``‖∂y/∂v₀‖`` [s for positions] (reverse mode, float64, and float32 from the same state);
* ``separation`` ``‖p_T(v₀ + εd) − p_T(v₀)‖ / ε`` (float64, ``d`` a random unit direction, ε tiny): the same
  sensitivity measured by the forward simulation alone, two twin rollouts. For random unit ``w`` and ``d``,
  ``‖∂(w·p_T)/∂v₀‖`` and the separation both estimate ``‖J_T‖_F / √n`` of the Jacobian ``J_T = ∂p_T/∂v₀``; if
  autograd grew faster than the twins diverge, the gradient would have a defect the forward has not;
* ``fd_rel_diff``: ``(∂y/∂v₀)·d`` against the central difference ``(y(v₀ + εd) − y(v₀ − εd)) / 2ε`` (float64);
* ``float32_rel_diff``: the float32 gradient against the float64 one (relative, whole vector).

The summary gives the per-step factor ``exp(slope)`` of ``log ‖∂y/∂v₀‖`` over T (least squares over the
horizons ≥ ``--fit-from``; the twins' only while the separation stays below 0.1 mm), and the horizons up to which
the main output's gradient (``task`` in a scene, else ``random``) agrees with the central difference
(``--fd-tolerance``) and the float32 gradient with the float64 one (``--float32-tolerance``).

Cases: ``block`` (the timing benchmarks' block, ``--particles`` at h = 0.1 m, collapsing in its box, 5 steps
in), ``box`` (the 512-particle settling block of ``cases.py``, jittered ±5 %, 10 steps into its fall), and the
scenes ``plate``, ``pouring``, ``catching`` at their mid-task state (``cases.MID_TASK_STEPS``); ``--offsets``
start later. ``--ablate`` reruns the given cases (not the block) with one physics setting changed at a time
(:data:`ABLATIONS`), float64 only.

    python benchmarks/gradient_horizon.py                                   # every case, 3 starts, ~2 min
    python benchmarks/gradient_horizon.py --cases box plate pouring catching --ablate --offsets 0   # ~2 min
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

import torch  # noqa: E402

from benchmarks.harness import RESULTS, add_threads_argument, markdown_table, set_threads, write_results  # noqa: E402

SCENES = ("plate", "pouring", "catching")
CASES = ("block", "box") + SCENES
#: One physics change per row of ``--ablate``: (label, SPNetConfig overrides, fluid overrides).
ABLATIONS: tuple[tuple[str, dict[str, Any], dict[str, float]], ...] = (
    ("defaults", {}, {}),
    ("1 solver pass", {"iterations": 1}, {}),
    ("6 solver passes", {"iterations": 6}, {}),
    ("pressure ×0.25", {}, {"pressure": 0.25}),
    ("no viscosity", {}, {"viscosity": 0.0}),
    ("no cohesion", {}, {"cohesion": 0.0}),
    ("no relaxation", {"relaxation": None}, {}),
    ("no walls' density", {"boundary_density": False}, {}),
    ("no correction limit", {"correction_limit": None}, {}),
    ("smooth switches", {"smooth": True}, {}),
)

#: ``rollout(v₀, T) -> ([p_1 … p_T], [ℓ_1 … ℓ_T] or None)``: positions and (scenes) the task loss of each step.
Rollout = Callable[[torch.Tensor, int], tuple[list[torch.Tensor], list[torch.Tensor] | None]]
#: The scalar outputs whose gradient is measured: ``random`` w·p_T (w a random unit weight), ``centroid`` the
#: liquid's mean position along a random axis, ``task`` the scene's own loss ℓ_T (scenes only).
OUTPUTS = ("random", "centroid", "task")


def _cast(value: Any, dtype: torch.dtype) -> Any:
    """Floating tensors (also inside a scene state) cast to ``dtype``; everything else as it is."""
    if isinstance(value, torch.Tensor):
        return value.to(dtype) if value.is_floating_point() else value
    if hasattr(value, "__dataclass_fields__"):
        return replace(value, **{k: _cast(getattr(value, k), dtype) for k in value.__dataclass_fields__
                                 if k != "variation"})
    return value


def _net_rollout(net: Any, positions: torch.Tensor, translation: torch.Tensor, rotation: torch.Tensor) -> Rollout:
    def rollout(v0: torch.Tensor, steps: int) -> tuple[list[torch.Tensor], None]:
        p, v, out = positions, v0, []
        for _ in range(steps):
            p, v = net(p, v, translation, rotation)
            out.append(p)
        return out, None

    return rollout


def _settled_case(net: Any, p: torch.Tensor, v: torch.Tensor, translation: torch.Tensor, rotation: torch.Tensor,
                  steps: int, start: Any, dtype: torch.dtype) -> tuple[Rollout, torch.Tensor, Any]:
    """A box case's ``(rollout, v₀, start)``: ``(p, v)`` advanced ``steps`` steps, or ``start`` when given."""
    if start is None:
        with torch.no_grad():
            for _ in range(steps):
                p, v = net(p, v, translation, rotation)
        start = (p, v)
    p, v = _cast(start[0], dtype), _cast(start[1], dtype)
    return _net_rollout(net, p, translation, rotation), v, start


def _block_case(particles: int, dtype: torch.dtype, physics: dict, fluid: dict, start: Any, offset: int):
    from benchmarks.cases import block_world

    if physics or fluid:
        raise ValueError("the block case runs the timing benchmarks' physics only: ablate the box or a scene")
    net, p, v, translation, rotation = block_world(particles, iterations=3, device="cpu",
                                                   dtype=str(dtype).removeprefix("torch."))
    return _settled_case(net, p, v, translation, rotation, 5 + offset, start, dtype)


def _box_case(dtype: torch.dtype, physics: dict, fluid: dict, start: Any, offset: int):
    from benchmarks.cases import make_world

    base_fluid = {"pressure": 4.0, "cohesion": 0.1, "viscosity": 60.0}
    world = make_world("settling_block", dtype=dtype, fluid=base_fluid | _scaled(base_fluid, fluid), **physics)
    translation, rotation = world.poses_of(world.state)
    generator = torch.Generator().manual_seed(0)
    p, v = world.state
    p = p + 0.05 * world.spacing * (2.0 * torch.rand(p.shape, generator=generator, dtype=dtype) - 1.0)
    return _settled_case(world.net, p, v, translation, rotation, 10 + offset, start, dtype)


def _scaled(base: dict[str, float], fluid: dict[str, float]) -> dict[str, float]:
    """Ablation fluid values: ``pressure: 0.25`` scales the base value; other keys are set as given."""
    return {k: (base[k] * val if k == "pressure" else val) for k, val in fluid.items()}


def _scene_case(name: str, dtype: torch.dtype, physics: dict, fluid: dict, steps: int, start: Any, offset: int):
    from benchmarks.cases import mid_task_state
    from spnets_gym.scenes import load_scene_config, make_scene

    overrides: dict[str, Any] = {}
    if physics:
        overrides["physics"] = dict(physics)
    if fluid:
        overrides["fluid"] = _scaled(vars(load_scene_config(name).fluid), fluid)
    scene = make_scene(name, overrides, dtype=dtype)
    if start is None:
        state = mid_task_state(scene, 1)
        controls = []
        with torch.no_grad():  # the scripted controller's controls along the unperturbed rollout, then held fixed
            for _ in range(offset):
                state = scene.step(state, scene.scripted_control(state))
            first = state
            for _ in range(steps):
                controls.append(scene.scripted_control(state))
                state = scene.step(state, controls[-1])
        start = (first, controls)
    first, controls = _cast(start[0], dtype), [_cast(c, dtype) for c in start[1]]

    def rollout(v0: torch.Tensor, count: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        state, out, task = replace(first, velocities=v0), [], []
        for control in controls[:count]:
            state = scene.step(state, control)
            out.append(state.positions)
            task.append(scene.loss(state, control).sum())
        return out, task

    return rollout, first.velocities, start


def make_case(name: str, dtype: torch.dtype, steps: int, *, particles: int, physics: dict | None = None,
              fluid: dict | None = None, start: Any = None, offset: int = 0) -> tuple[Rollout, torch.Tensor, Any]:
    """``(rollout, v₀, start)`` of a case in ``dtype`` (see :data:`Rollout`).

    ``offset`` more steps (scripted controls, or settling for the box cases) before the probed state. ``start``
    (what an earlier call returned) makes the case start from that call's state and controls, cast to ``dtype``:
    the float32 run starts where the float64 one did.
    """
    physics, fluid = physics or {}, fluid or {}
    if name == "block":
        return _block_case(particles, dtype, physics, fluid, start, offset)
    if name == "box":
        return _box_case(dtype, physics, fluid, start, offset)
    if name in SCENES:
        return _scene_case(name, dtype, physics, fluid, steps, start, offset)
    raise ValueError(f"unknown case {name!r}; expected one of {CASES}")


def _outputs(trajectory: tuple[list[torch.Tensor], list[torch.Tensor] | None], t: int,
             weights: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The scalar outputs (:data:`OUTPUTS`) at horizon ``t``."""
    positions, task = trajectory
    out = {name: (w.to(positions[t - 1].dtype) * positions[t - 1]).sum() for name, w in weights.items()}
    if task is not None:
        out["task"] = task[t - 1]
    return out


def gradients(rollout: Rollout, v0: torch.Tensor, weights: dict[str, torch.Tensor],
              horizons: list[int]) -> dict[tuple[str, int], torch.Tensor]:
    """``∂y/∂v₀`` of every output y at every T in ``horizons``, from one recorded rollout."""
    velocities = v0.detach().clone().requires_grad_(True)
    trajectory = rollout(velocities, max(horizons))
    grads = {}
    for t in horizons:
        for name, value in _outputs(trajectory, t, weights).items():
            (grads[name, t],) = torch.autograd.grad(value, velocities, retain_graph=True)
    return grads


def measure(name: str, *, horizons: list[int], eps: float, particles: int, physics: dict | None = None,
            fluid: dict | None = None, float32: bool = True, offset: int = 0) -> list[dict]:
    """The rows of one case and start state (one per output and horizon); see the module docs."""
    steps = max(horizons)
    started = time.perf_counter()
    rollout64, v64, start = make_case(name, torch.float64, steps, particles=particles, physics=physics, fluid=fluid,
                                      offset=offset)
    generator = torch.Generator().manual_seed(1)
    weight = torch.randn(v64.shape, generator=generator, dtype=torch.float64)
    axis = torch.randn(3, generator=generator, dtype=torch.float64)
    weights = {"random": weight / weight.norm(),
               "centroid": (axis / axis.norm()).expand_as(v64) / v64.shape[1]}
    direction = torch.randn(v64.shape, generator=generator, dtype=torch.float64)
    direction = direction / direction.norm()
    grad64 = gradients(rollout64, v64, weights, horizons)
    with torch.no_grad():  # the twin rollouts
        base, plus, minus = (rollout64(v64 + sign * eps * direction, steps) for sign in (0.0, 1.0, -1.0))
    grad32 = {}
    if float32:
        rollout32, v32, _ = make_case(name, torch.float32, steps, particles=particles, physics=physics, fluid=fluid,
                                      start=start)
        grad32 = gradients(rollout32, v32, weights, horizons)
    rows = []
    for t in horizons:
        separation = float((plus[0][t - 1] - base[0][t - 1]).norm()) / eps
        up, down = _outputs(plus, t, weights), _outputs(minus, t, weights)
        for output in [o for o in OUTPUTS if (o, t) in grad64]:
            g = grad64[output, t]
            directional = float((g * direction).sum())
            central = float(up[output] - down[output]) / (2 * eps)
            row = {"case": name, "offset": offset, "output": output, "T": t, "particles": int(v64.shape[1]),
                   "gradient_norm": float(g.norm()), "separation": separation,
                   "directional": directional, "central_difference": central,
                   "fd_rel_diff": abs(directional - central) / max(abs(directional), abs(central), 1e-300),
                   "finite64": bool(torch.isfinite(g).all())}
            if float32:
                g32 = grad32[output, t].double()
                row["gradient_norm32"] = float(g32.norm())
                row["finite32"] = bool(torch.isfinite(g32).all())
                row["float32_rel_diff"] = float((g32 - g).norm() / g.norm().clamp_min(1e-300))
            rows.append(row)
    seconds = time.perf_counter() - started
    for row in rows:
        row["seconds"] = seconds
    return rows


def growth(rows: list[dict], key: str, fit_from: int) -> float:
    """Per-step factor ``exp(slope)`` of ``log rows[key]`` against T over T ≥ ``fit_from`` (finite values)."""
    points = [(r["T"], math.log(r[key])) for r in rows if r["T"] >= fit_from and 0 < r.get(key, 0) < math.inf]
    if len(points) < 2:
        return math.nan
    mean_t = sum(t for t, _ in points) / len(points)
    mean_y = sum(y for _, y in points) / len(points)
    slope = sum((t - mean_t) * (y - mean_y) for t, y in points) / sum((t - mean_t) ** 2 for t, _ in points)
    return math.exp(slope)


def main_output(case: str) -> str:
    """The output whose horizons are summarised: the scene's task loss, else the random weight."""
    return "task" if case in SCENES else "random"


def agreeing_horizon(rows: list[dict], key: str, tolerance: float) -> int:
    """The largest T such that ``rows[key] ≤ tolerance`` at every horizon up to T (0 if not even the first)."""
    last = 0
    for row in sorted(rows, key=lambda r: r["T"]):
        if not row.get(key, math.inf) <= tolerance:
            break
        last = row["T"]
    return last


def summarise(case_rows: list[dict], *, fit_from: int, eps: float, float32_tolerance: float,
              fd_tolerance: float) -> dict:
    """Growth a step of each output and of the twins, and the horizons up to which the gradient is trustworthy."""
    first = case_rows[0]
    by_output = {o: [r for r in case_rows if r["output"] == o] for o in OUTPUTS}
    main = by_output[main_output(first["case"])]
    return {"case": first["case"], "variant": first["variant"], "offset": first["offset"],
            "particles": first["particles"],
            **{f"growth_{o}": growth(rs, "gradient_norm", fit_from) for o, rs in by_output.items()},
            "growth_twins": growth([r for r in by_output["random"] if r["separation"] * eps < 1e-4], "separation",
                                   fit_from),
            "fd_horizon": agreeing_horizon(main, "fd_rel_diff", fd_tolerance),
            "float32_horizon": agreeing_horizon(main, "float32_rel_diff", float32_tolerance) if "float32_rel_diff"
            in main[0] else None,
            "seconds": first["seconds"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    parser.add_argument("--horizons", nargs="+", type=int, default=[1, 2, 5, 10, 15, 20, 30, 50])
    parser.add_argument("--offsets", nargs="+", type=int, default=[0, 10, 20],
                        help="start states: this many steps after the case's first probed state")
    parser.add_argument("--eps", type=float, default=1e-10, help="twin-rollout perturbation of v₀ [m/s] (float64)")
    parser.add_argument("--particles", type=int, default=9000, help="particles of the block case")
    parser.add_argument("--fit-from", type=int, default=5, help="first horizon of the growth fit")
    parser.add_argument("--float32-tolerance", type=float, default=0.2,
                        help="relative difference of the float32 gradient from the float64 one still counted as equal")
    parser.add_argument("--fd-tolerance", type=float, default=0.05,
                        help="relative difference from the central difference still counted as agreeing")
    parser.add_argument("--ablate", action="store_true", help="one physics change at a time (float64 only)")
    add_threads_argument(parser, 2)
    parser.add_argument("--out", type=Path, default=None, help="JSON path (default results/gradient_horizon[_ablate].json)")
    args = parser.parse_args()
    set_threads(args.threads)
    from tqdm.auto import tqdm

    out = args.out or RESULTS / ("gradient_horizon_ablate.json" if args.ablate else "gradient_horizon.json")
    variants = ABLATIONS if args.ablate else ABLATIONS[:1]
    grid = [(case, variant, offset) for case in args.cases for variant in variants for offset in args.offsets]
    rows, summary = [], []
    for case, (label, physics, fluid), offset in tqdm(grid, desc="cases", unit="case"):
        case_rows = measure(case, horizons=args.horizons, eps=args.eps, particles=args.particles, physics=physics,
                            fluid=fluid, float32=not args.ablate, offset=offset)
        for row in case_rows:
            row["variant"] = label
        rows += case_rows
        summary.append(summarise(case_rows, fit_from=args.fit_from, eps=args.eps,
                                 float32_tolerance=args.float32_tolerance, fd_tolerance=args.fd_tolerance))
    header = ["case", "variant", "start", "output", "T", "‖∂y/∂v₀‖ f64", "twin separation/ε", "FD rel. diff",
              "‖∂y/∂v₀‖ f32", "f32 vs f64"]
    table = markdown_table(header, [
        [r["case"], r["variant"], r["offset"], r["output"], r["T"], f"{r['gradient_norm']:.3g}",
         f"{r['separation']:.3g}", f"{r['fd_rel_diff']:.1e}",
         f"{r['gradient_norm32']:.3g}" if "gradient_norm32" in r else "",
         f"{r['float32_rel_diff']:.1e}" if "float32_rel_diff" in r else ""] for r in rows])
    growth_table = markdown_table(
        ["case", "variant", "start", "N", "growth a step: random", "centroid", "task", "twins",
         "e-folding steps (random)", "FD agrees to T", "f32 = f64 to T", "s"],
        [[s["case"], s["variant"], s["offset"], s["particles"], *(f"{s[f'growth_{o}']:.3f}" for o in OUTPUTS),
          f"{s['growth_twins']:.3f}",
          f"{1 / math.log(s['growth_random']):.1f}" if s["growth_random"] > 1 else "∞", s["fd_horizon"],
          "" if s["float32_horizon"] is None else s["float32_horizon"], f"{s['seconds']:.0f}"] for s in summary])
    write_results(out, {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                        "rows": rows, "summary": summary}, markdown=growth_table + "\n\n" + table + "\n", indent=1)
    print(growth_table)
    print(f"wrote {out} and its .md (every row)")


if __name__ == "__main__":
    main()
