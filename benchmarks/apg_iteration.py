#!/usr/bin/env python
"""Where an APG iteration's time goes: the main job's configuration by default.

Times, in one process and in turn (``--rounds`` rounds, medians):

* ``iteration``: whole iterations of :func:`policies.apg.train_apg` (its ``time/iteration_s``;
  ``--iterations`` of them, evaluation and checkpoints off, the start-state pool recorded before);
* ``starts``: drawing the batch's start states from the pool;
* ``rollout forward``: the rollout with the policy, without autograd (simulation, camera, network);
* ``rollout forward + backward``: the same rollout with its graph, and the backward through it;
* ``physics forward`` and ``physics forward + backward``: the same number of scene steps under the actions the
  policy took, without the policy and the camera (the backward to the actions);
* ``camera``: the observations of the rollout's states;
* ``network forward + backward``: the policy on those observations, and its backward;
* ``update``: the gradient clipping and the optimizer's step;
* ``... (dense front)``: the rollout's and the network's forward + backward again, in the same rounds, with the
  CNN's convolution and hidden layer computed densely (``policies.networks.SPARSE_MAX_ACTIVE`` below zero) instead
  of at the active positions of the labels only: the A/B of the sparse front;
* ``... (plain hidden layer)``: the same, dense, with the CNN's hidden layer a plain ``torch.nn.Linear`` (its
  weight gradient written at every step) instead of :class:`policies.deferred_linear.DeferredWeightLinear`
  (summed once per backward): the A/B of that layer.

Each part calls the trainer's own steps (``policies.apg``'s private ``_shard_starts``, ``_rollout_loss`` and
``_observation``), so that it times the code a training run runs. The last column is each part's share of the
median iteration. The parts overlap (the rollout holds the physics,
the camera and the network), so they do not add up; ``rest`` is the iteration minus the starts, the rollout
and the update.

    python benchmarks/apg_iteration.py                                   # the main job (catching, B = 8, T = 10)
    python benchmarks/apg_iteration.py --config configs/train/catching_apg.yaml --set algorithm.batch_size=4
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

import torch  # noqa: E402

from benchmarks.harness import (RESULTS, add_override_argument, add_threads_argument, markdown_table,  # noqa: E402
                                set_threads, write_results)

ROOT = Path(__file__).resolve().parents[1]


def _timed(function: Callable[[], object]) -> float:
    started = time.perf_counter()
    function()
    return time.perf_counter() - started


@contextmanager
def _dense_front() -> Iterator[None]:
    """The CNN's convolution and hidden layer computed densely on every batch, while in the block."""
    from spnets_gym.policies import networks

    saved = networks.SPARSE_MAX_ACTIVE
    networks.SPARSE_MAX_ACTIVE = -1.0
    try:
        yield
    finally:
        networks.SPARSE_MAX_ACTIVE = saved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=ROOT / "configs/train/catching_apg_demo.yaml")
    add_override_argument(parser)
    parser.add_argument("--iterations", type=int, default=10, help="whole training iterations timed")
    parser.add_argument("--rounds", type=int, default=10, help="rounds of the parts")
    add_threads_argument(parser, 2)
    parser.add_argument("--out", type=Path, default=RESULTS / "apg_iteration.json")
    args = parser.parse_args()
    if args.iterations < 2:
        parser.error(f"--iterations must be at least 2 (the first warms up and is not timed), got {args.iterations}")
    set_threads(args.threads)

    from benchmarks.harness import load_config
    from policies import apg
    from spnets_gym.jobs.train import TrainConfig

    config = load_config(TrainConfig, args.config, args.overrides)
    algorithm = replace(config.algorithm, iterations=args.iterations, eval_every=None,
                        checkpoint_every=args.iterations + 1)
    task = config.env.task()
    scene = task.scene

    began = time.perf_counter()
    _, _, rows = apg.train_apg(config.env, algorithm, task=task)
    whole_s = time.perf_counter() - began
    iteration = [row["time/iteration_s"] for row in rows if "time/iteration_s" in row][1:]  # the first warms up

    network = apg.make_network(task, algorithm)
    plain = None  # the same network with a plain hidden layer, for the A/B
    if isinstance(getattr(network, "hidden", None), torch.nn.Linear):
        plain = copy.deepcopy(network)
        hidden = network.hidden
        plain.hidden = torch.nn.Linear(hidden.in_features, hidden.out_features, dtype=hidden.weight.dtype)
        plain.hidden.load_state_dict(hidden.state_dict())
    parameters = [p for p in network.parameters() if p.requires_grad]
    optimizer = apg.fused_adam(parameters, algorithm.learning_rate)
    pool = None
    if algorithm.start.source == "pool":
        pool = apg.record_pool(task, algorithm.start, torch.Generator().manual_seed(0))
    times: dict[str, list[float]] = {}

    def record(name: str, seconds: float) -> None:
        times.setdefault(name, []).append(seconds)

    for round_ in range(args.rounds + 1):  # round 0 warms up
        generator = torch.Generator().manual_seed(round_)
        starts = apg._shard_starts(task, algorithm, [generator], algorithm.batch_size, pool)
        parts: dict[str, float] = {}
        parts["starts"] = _timed(lambda: apg._shard_starts(task, algorithm, [torch.Generator().manual_seed(round_)],
                                                           algorithm.batch_size, pool))
        with torch.no_grad():
            parts["rollout forward"] = _timed(lambda: apg._rollout_loss(task, network, algorithm, starts))
        optimizer.zero_grad(set_to_none=True)
        parts["rollout forward + backward"] = _timed(lambda: apg._rollout_loss(task, network, algorithm, starts))
        if plain is not None:
            optimizer.zero_grad(set_to_none=True)
            with _dense_front():
                parts["rollout forward + backward (dense front)"] = _timed(
                    lambda: apg._rollout_loss(task, network, algorithm, starts))
            plain.zero_grad(set_to_none=True)
            parts["rollout forward + backward (plain hidden layer)"] = _timed(
                lambda: apg._rollout_loss(task, plain, algorithm, starts))
        parts["update"] = _timed(lambda: (apg.clip_gradients(parameters, algorithm.max_grad_norm), optimizer.step()))
        # The same steps under the policy's actions, without the policy: physics, then camera, then network.
        with torch.no_grad():
            states, actions, state = [], [], starts
            for _ in range(algorithm.horizon):
                observation = apg._observation(task, algorithm, state, None)
                action = network(observation)
                states.append(state)
                actions.append(action)
                state, _ = task.differentiable_step(state, action)

        def physics(grad: bool) -> None:
            state, total = starts, 0.0
            for action in actions:
                action = action.clone().requires_grad_(grad)
                state, rewards = task.differentiable_step(state, action)
                total = total + rewards.sum()
            if grad:
                total.backward()

        with torch.no_grad():
            parts["physics forward"] = _timed(lambda: physics(False))
        parts["physics forward + backward"] = _timed(lambda: physics(True))
        observations: list[torch.Tensor] = []
        with torch.no_grad():  # timed once, and kept for the network's pass
            parts["camera"] = _timed(lambda: observations.extend(apg._observation(task, algorithm, s, None)
                                                                 for s in states))

        def network_pass(net: torch.nn.Module) -> None:
            total = sum(net(o).sum() for o in observations)
            total.backward()

        optimizer.zero_grad(set_to_none=True)
        parts["network forward + backward"] = _timed(lambda: network_pass(network))
        if plain is not None:
            optimizer.zero_grad(set_to_none=True)
            with _dense_front():
                parts["network forward + backward (dense front)"] = _timed(lambda: network_pass(network))
            plain.zero_grad(set_to_none=True)
            parts["network forward + backward (plain hidden layer)"] = _timed(lambda: network_pass(plain))
        if round_:
            for name, seconds in parts.items():
                record(name, seconds)

    medians = {name: statistics.median(values) for name, values in times.items()}
    medians["iteration"] = statistics.median(iteration)
    medians["rest"] = medians["iteration"] - medians["starts"] - medians["rollout forward + backward"] - medians["update"]
    order = ["iteration", "starts", "rollout forward", "rollout forward + backward", "physics forward",
             "physics forward + backward", "camera", "network forward + backward", "update", "rest"]
    order += [name for name in medians if name.endswith(("(dense front)", "(plain hidden layer)"))]
    table = markdown_table(["part", "ms (median)", "share of the iteration"],
                           [[name, f"{1000 * medians[name]:.1f}", f"{medians[name] / medians['iteration']:.0%}"]
                            for name in order])
    print(f"{scene.name}: {scene.particle_count} particles, {task.obs_mode} observations, B = {algorithm.batch_size}, "
          f"T = {algorithm.horizon}; {len(iteration)} iterations timed, {args.rounds} rounds of the parts")
    print(table)
    ratios = {f"{name}: this network / {over}": medians[name] / medians[f"{name} ({over})"]
              for name in ("rollout forward + backward", "network forward + backward")
              for over in ("dense front", "plain hidden layer") if f"{name} ({over})" in medians}
    for name, ratio in ratios.items():
        print(f"{name} = {ratio:.2f}")
    write_results(args.out, {"args": {"config": str(args.config), "overrides": args.overrides,
                                      "iterations": args.iterations, "rounds": args.rounds, "threads": args.threads},
                             "scene": scene.name, "particles": scene.particle_count, "batch_size": algorithm.batch_size,
                             "horizon": algorithm.horizon, "medians_s": medians, "over_variants": ratios,
                             "samples_s": times | {"iteration": iteration}, "train_apg_s": whole_s},
                  markdown=table + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
