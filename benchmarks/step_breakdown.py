#!/usr/bin/env python
"""Where a compiled step's time goes: the milliseconds of each kernel call site and of everything else.

    python benchmarks/step_breakdown.py [--block 9000] [--physics full] [--steps 200]
    python benchmarks/step_breakdown.py --env SPNets/Catching-v0 [--batch 16] [--steps 200]
    python benchmarks/step_breakdown.py --block 9000 --grad          # or --env ID --grad

``--block N``: forward steps (no grad) of ``benchmarks/step_time.py``'s block of ~N particles (``--physics`` as
there). ``--env ID``: steps of the vector env with ``--batch`` copies, pixel observations, random actions.
After ``--warmup`` steps, each call site below is timed (``time.perf_counter`` around the call, the Python
between it and the kernel included; a call site inside another counts in the outer one) and summed over
``--steps`` steps:

* ``solver pass``: :meth:`spnets_gym.physics.fused_pass._Plan.correction` (one a solver iteration);
* ``viscosity``: ``_Plan.viscosity``;
* ``scene SDF``: :func:`spnets_gym.physics.fused_sdf._evaluate` and ``_surface_forward`` (walls' queries,
  collisions, ``may_touch``; forward-only walls' queries and collisions take the second);
* ``collision sweep``: ``FusedSceneSDF.sweep`` (the moving objects' sub-steps; its kernel call is not in
  ``scene SDF``);
* ``neighbour search``: ``find_neighbors`` as the step calls it;
* ``the rest``: the step less those: PyTorch operations, the scene's and env's Python, the camera, and the pair
  list's scatter chunks (cut once a list, before the first pass).

With ``--env`` it also prints the call sites' sum (the compiled kernels with the Python that calls them) and the
env steps a second the vector env would reach if everything else cost nothing: a bound on its throughput.

``--grad``: every step is timed twice from the same state, one after the other: without a graph and with one (the
graph-recorded forward, then one backward); each call site gets three columns, forward-only, graph forward and
backward ms a step. The block's step is ``SPNet.forward``, from positions and velocities that require a gradient
in the graph, its loss a fixed random weighting of the new positions and velocities. An env's step is its task's
physics, not the vector env's step: ``SceneTask.differentiable_step`` under random actions (that require a
gradient in the graph; the loss the rewards' sum; no camera, no env bookkeeping). The backward's call sites are the
adjoints: ``_Plan.correction_adjoint``, ``_Plan.viscosity_adjoint``, ``fused_sdf._adjoint`` and
``_surface_adjoint`` (``scene SDF``), ``_Sweep.backward``. It prints ``(graph forward + backward) / forward-only``
for the step and each call site, and what a ratio of ``--target`` (issue 30's 2.0 by default) leaves every part but
the solver passes and the viscosity: the ms of graph + backward it allows them beside their forward-only ms, and
the step's ratio were their graph free and their backward free or as long as their forward.

Prints a table (ms a step, share, calls a step) and writes JSON. Medians are not meaningful here (the parts are
summed), so run it twice on a noisy machine.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.cases import PHYSICS, block_world  # noqa: E402
from benchmarks.harness import RESULTS, add_threads_argument, print_row, set_threads, write_results  # noqa: E402

WIDTHS = ("<18", 8, 6, 10)
GRAD_WIDTHS = ("<18", 9, 9, 8, 9)
#: The parts whose graph and backward the bound of ``--grad`` keeps (every other part's is taken as free).
SOLVER_PARTS = ("solver pass", "viscosity")
REST = "the rest"

PHASES = ("forward", "graph", "backward")


class Totals:
    """Seconds and calls of each call site, and seconds of the steps, by phase: ``forward`` (no graph), ``graph``
    (the graph-recorded forward) or ``backward``."""

    def __init__(self) -> None:
        self.seconds: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.calls: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.steps: collections.Counter = collections.Counter()  # the whole steps' seconds
        self.phase = "forward"  # what the call sites' times are added to
        self.depth = 0  # a call site inside another counts in the outer one only

    def clear(self) -> None:
        """Forget what was timed (the warm-up's steps)."""
        self.seconds.clear()
        self.calls.clear()
        self.steps.clear()

    def timed(self, phase: str, function: Callable[[], object]) -> object:
        """``function()``, its time added to the steps' ``phase`` and its call sites' to theirs."""
        self.phase = phase
        started = time.perf_counter()
        try:
            return function()
        finally:
            self.steps[phase] += time.perf_counter() - started
            self.phase = "forward"


@contextlib.contextmanager
def instrumented(totals: Totals) -> Iterator[Totals]:
    """While in the block, the call sites named in the module docs add their wall time to ``totals`` (the
    originals are put back on leaving)."""
    import spnets_gym.physics.fused_pass as fused_pass
    import spnets_gym.physics.fused_sdf as fused_sdf
    import spnets_gym.physics.pbf as pbf

    originals: list[tuple[object, str, object]] = []

    def timed(owner, name: str, label: str) -> None:
        original = owner.__dict__[name]  # as stored: a staticmethod stays one
        static = isinstance(original, staticmethod)
        function = original.__func__ if static else original

        def wrapper(*args, **kwargs):
            if totals.depth:
                return function(*args, **kwargs)
            totals.depth += 1
            started = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                totals.depth -= 1
                totals.seconds[totals.phase][label] += time.perf_counter() - started
                totals.calls[totals.phase][label] += 1

        originals.append((owner, name, original))
        setattr(owner, name, staticmethod(wrapper) if static else wrapper)

    try:
        timed(fused_pass._Plan, "correction", "solver pass")
        timed(fused_pass._Plan, "viscosity", "viscosity")
        timed(fused_sdf, "_evaluate", "scene SDF")
        timed(fused_sdf, "_surface_forward", "scene SDF")
        timed(fused_sdf.FusedSceneSDF, "sweep", "collision sweep")
        timed(pbf, "find_neighbors", "neighbour search")
        # the adjoints (--grad's backward)
        timed(fused_pass._Plan, "correction_adjoint", "solver pass")
        timed(fused_pass._Plan, "viscosity_adjoint", "viscosity")
        timed(fused_sdf, "_adjoint", "scene SDF")
        timed(fused_sdf, "_surface_adjoint", "scene SDF")
        timed(fused_sdf._Sweep, "backward", "collision sweep")  # autograd looks it up on the class
        yield totals
    finally:
        for owner, name, original in reversed(originals):
            setattr(owner, name, original)


def _block_stepper(particles: int, physics: str, grad: bool, totals: Totals) -> Callable[[], None]:
    import torch

    net, positions, velocities, translation, rotation = block_world(particles, iterations=3, device="cpu",
                                                                    dtype="float32", physics=physics)
    state = [positions, velocities]
    generator = torch.Generator().manual_seed(0)
    weights = [torch.randn(positions.shape, generator=generator, dtype=positions.dtype) for _ in range(2)]

    def forward(p: torch.Tensor, v: torch.Tensor) -> tuple:
        with torch.no_grad():
            return net(p, v, translation, rotation)

    def graph(p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        p, v = p.detach().requires_grad_(True), v.detach().requires_grad_(True)
        new_p, new_v = net(p, v, translation, rotation)
        return (new_p * weights[0]).sum() + (new_v * weights[1]).sum()

    def step() -> None:
        start = tuple(state)
        after = totals.timed("forward", lambda: forward(*start))
        if grad:  # the same step from the same state, with its graph
            loss = totals.timed("graph", lambda: graph(*start))
            totals.timed("backward", loss.backward)
        state[:] = after

    return step


def _env_stepper(env_id: str, batch: int, grad: bool, totals: Totals) -> Callable[[], None]:
    import gymnasium as gym
    import torch

    import spnets_gym  # noqa: F401  (registers the ids)

    env = gym.make_vec(env_id, num_envs=batch, vectorization_mode="vector_entry_point", obs_mode="pixels")
    env.reset(seed=0)
    env.action_space.seed(0)
    if not grad:
        return lambda: totals.timed("forward", lambda: env.step(env.action_space.sample()))
    vector = env.unwrapped
    task = vector.task
    held = [vector.state.detach()]
    dtype = task.scene.dtype

    def step() -> None:
        actions = torch.as_tensor(env.action_space.sample(), dtype=dtype)
        state = held[0]
        with torch.no_grad():
            after, _ = totals.timed("forward", lambda: task.differentiable_step(state, actions))
        differentiable = actions.clone().requires_grad_(True)
        _, rewards = totals.timed("graph", lambda: task.differentiable_step(state, differentiable))
        totals.timed("backward", lambda: rewards.sum().backward())
        held[0] = after.detach()

    return step


def _forward_rows(totals: Totals, elapsed: float) -> list[tuple[str, float, float]]:
    seconds, calls = totals.seconds["forward"], totals.calls["forward"]
    rest = elapsed - sum(seconds.values())
    return [(label, value, calls[label]) for label, value in seconds.most_common()] + [(REST, rest, 0)]


def grad_headroom(parts: dict[str, dict[str, float]], step: dict[str, float], target: float) -> dict[str, float]:
    """What a ``(graph forward + backward) / forward-only`` of ``target`` leaves the step's other parts.

    ``parts[label]`` and ``step`` map ``forward``, ``graph`` and ``backward`` to ms a step. Returns the ms of
    graph forward + backward of :data:`SOLVER_PARTS` (``solver_ms``), the ms the target leaves every other part
    for its graph forward and backward (``left_ms``), those parts' forward-only ms (``others_forward_ms``), and
    the step's ratio with the solver parts as measured and the others at their forward-only cost in the graph
    and either without a backward (``bound``) or with a backward as long as their forward wherever they have one
    (a measured backward above zero; ``bound_backward_as_forward``)."""
    solver = sum(parts[label]["graph"] + parts[label]["backward"] for label in SOLVER_PARTS if label in parts)
    others = step["forward"] - sum(parts[label]["forward"] for label in SOLVER_PARTS if label in parts)
    with_backward = sum(ms["forward"] for label, ms in parts.items()
                        if label not in SOLVER_PARTS and ms["backward"] > 0.0)
    return {"solver_ms": solver, "left_ms": target * step["forward"] - solver, "others_forward_ms": others,
            "bound": (solver + others) / step["forward"],
            "bound_backward_as_forward": (solver + others + with_backward) / step["forward"]}


def _grad_ratio(ms: dict[str, float]) -> float:
    """``(graph forward + backward) / forward-only`` of a part or the step (``ms`` by phase; NaN without a
    forward)."""
    return (ms["graph"] + ms["backward"]) / ms["forward"] if ms["forward"] > 0 else float("nan")


def _grad_table(totals: Totals, count: int, target: float) -> dict:
    labels = sorted(set().union(*(totals.seconds[p] for p in PHASES)),
                    key=lambda label: -totals.seconds["forward"][label])
    per_step = {phase: 1000 * totals.steps[phase] / count for phase in PHASES}
    parts = {label: {phase: 1000 * totals.seconds[phase][label] / count for phase in PHASES} for label in labels}
    parts[REST] = {phase: per_step[phase] - sum(parts[label][phase] for label in labels) for phase in PHASES}
    ratio = _grad_ratio(per_step)
    print_row(("part", "fwd ms", "graph ms", "bwd ms", "(g+b)/f"), GRAD_WIDTHS)
    for label, ms in [("the step", per_step), *parts.items()]:
        print_row((label, f"{ms['forward']:.3f}", f"{ms['graph']:.3f}", f"{ms['backward']:.3f}",
                   f"{_grad_ratio(ms):.2f}"), GRAD_WIDTHS)
    headroom = grad_headroom(parts, per_step, target)
    print(f"(graph forward + backward) / forward-only of the step: {ratio:.2f}. The {' and '.join(SOLVER_PARTS)} "
          f"alone: {headroom['solver_ms']:.2f} ms of graph + backward; {target:g}x the forward leaves "
          f"{headroom['left_ms']:.2f} ms for every other part's graph + backward, whose forward-only takes "
          f"{headroom['others_forward_ms']:.2f} ms. The step's ratio with those free in the graph: "
          f"{headroom['bound']:.2f} without their backward, {headroom['bound_backward_as_forward']:.2f} with a "
          f"backward as long as their forward")
    return {"ms_per_step": per_step, "parts": parts, "ratio": ratio, "target": target, **headroom}


def main() -> None:
    from spnets_gym.physics._compiled import retain_freed_memory

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--block", type=int, default=None, metavar="N", help="the step_time block of ~N particles")
    what.add_argument("--env", default=None, metavar="ID", help="a registered env id (vector env)")
    parser.add_argument("--physics", default="full", choices=sorted(PHYSICS),
                        help="with --block: what the step computes, as step_time.py's --physics")
    parser.add_argument("--batch", type=int, default=16, help="with --env: copies")
    parser.add_argument("--grad", action="store_true",
                        help="time each step without and with its graph and backward, alternately")
    parser.add_argument("--target", type=float, default=2.0,
                        help="with --grad: the (graph forward + backward) / forward-only ratio whose headroom "
                             "is printed")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    add_threads_argument(parser, 2)
    parser.add_argument("--json", type=Path, default=RESULTS / "step_breakdown.json")
    args = parser.parse_args()
    if args.env is None and args.block is None:
        args.block = 9000
    for name in ("batch", "steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.warmup < 0:
        parser.error(f"--warmup must be at least 0, got {args.warmup}")
    set_threads(args.threads)
    retain_freed_memory()
    totals = Totals()
    if args.env:
        step = _env_stepper(args.env, args.batch, args.grad, totals)
    else:
        step = _block_stepper(args.block, args.physics, args.grad, totals)
    for _ in range(args.warmup):
        step()
    totals.clear()
    with instrumented(totals):
        for _ in range(args.steps):
            step()
    title = f"{args.env} B = {args.batch}" if args.env else f"block of ~{args.block} ({args.physics} physics)"
    record = {"what": title, "steps": args.steps, "threads": args.threads, "grad": args.grad}
    if args.grad:
        print(f"{title}: {args.steps} steps, each without and with its graph, {args.threads} threads")
        record.update(_grad_table(totals, args.steps, args.target))
    else:
        elapsed = totals.steps["forward"]
        rows = _forward_rows(totals, elapsed)
        print(f"{title}: {1000 * elapsed / args.steps:.2f} ms a step over {args.steps} steps, {args.threads} threads")
        print_row(("part", "ms/step", "share", "calls/step"), WIDTHS)
        for label, seconds, count in rows:
            print_row((label, f"{1000 * seconds / args.steps:.3f}", f"{100 * seconds / elapsed:.1f}%",
                       f"{count / args.steps:.1f}"), WIDTHS)
        record.update(ms_per_step=1000 * elapsed / args.steps,
                      parts={label: {"ms_per_step": 1000 * seconds / args.steps, "calls_per_step": count / args.steps}
                             for label, seconds, count in rows})
        if args.env:
            sites = 1000 * (elapsed - rows[-1][1]) / args.steps
            bound = 1000 * args.batch / sites
            print(f"the call sites alone: {sites:.2f} ms a step; with everything else free: at most {bound:,.0f} "
                  f"env steps/s at B = {args.batch}")
            record.update(call_sites_ms_per_step=sites, env_steps_per_s_bound=bound)
    write_results(args.json, record)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
