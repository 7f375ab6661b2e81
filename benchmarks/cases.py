"""Shared test worlds of the accuracy, stability and gradient benchmarks.

A :class:`World` wraps one SPNet (or one scene) with its initial state, one ``step`` and the
measurements every benchmark takes (density with the walls' share, containment, task metrics):

* ``settling_block`` — a 8·r × 8·r × 8·r block (spacing 5 cm / r, h = 2 × spacing) dropped 10 cm into a
  closed 0.4 × 0.8 × 0.4 m box.
* ``dam_break`` — a column of width a = 0.2 m and height 2a (spacing 2 cm / r) against the back wall of a
  5a × 3a box; a thin slab of 4 particle layers between two walls in z (Martin & Moyce's set-up).
* ``resting_liquid`` — a 8·r × 6·r × 8·r lattice at rest on the floor of a box that it fills in x and z.
* ``scene:<name>`` — a scene (``configs/scenes/<name>.yaml``) under its scripted controller.

:func:`mid_task_state` advances a scene to mid-task (:data:`MID_TASK_STEPS`); :func:`block_world` is the timing
benchmarks' block scene (``step_time.py``, ``rollout_memory.py``, ``step_breakdown.py``), shared with the peer.

Physics overrides (``iterations``, ``timestep``, any :class:`SPNetConfig` field) and fluid overrides
(``pressure``, ``viscosity`` …) are keyword arguments of :func:`make_world`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from spnets_gym.config import to_dict
from spnets_gym.physics.pbf import (
    FluidParams,
    PhysicsTerms,
    SPNet,
    SPNetConfig,
    water_particle_mass,
)
from spnets_gym.physics.sdf import BoxSDF

__all__ = [
    "BLOCK_RADIUS",
    "CASES",
    "IDENTITY",
    "PHYSICS",
    "RunRecord",
    "World",
    "block_lattice",
    "block_world",
    "box_world",
    "MID_TASK_STEPS",
    "make_world",
    "mid_task_state",
    "run_world",
    "scene_world",
]

ROOT = Path(__file__).resolve().parents[1]
CASES = ("settling_block", "dam_break", "resting_liquid")
IDENTITY = (1.0, 0.0, 0.0, 0.0)
BASE_TIMESTEP = 1.0 / 60.0
#: Scripted steps that bring each scene to mid-task, where the liquid touches the objects (catching: the
#: stream has left the source; before ~step 80 its loss is 0).
MID_TASK_STEPS = {"plate": 20, "pouring": 60, "catching": 110, "ladle": 40}


def block_lattice(counts: tuple[int, int, int], spacing: float, origin: tuple[float, float, float], *,
                  dtype: torch.dtype) -> Tensor:
    """Cell-centred lattice ``(1, prod(counts), 3)`` [m] filling cells of edge ``spacing`` from ``origin``."""
    axes = [torch.arange(n, dtype=dtype) * spacing + (o + spacing / 2) for n, o in zip(counts, origin)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(1, -1, 3)


@dataclass
class World:
    """One simulated set-up: an initial state, a step, and what the benchmarks measure.

    ``state`` is ``(positions, velocities)`` for box worlds and a ``SceneState`` for scenes.
    """

    name: str
    net: SPNet
    spacing: float
    state: Any
    step_fn: Callable[[Any], Any]
    positions_of: Callable[[Any], Tensor]
    velocities_of: Callable[[Any], Tensor]
    poses_of: Callable[[Any], tuple[Tensor | None, Tensor | None]]
    box: tuple[float, float, float] | None = None
    metrics_fn: Callable[[Any], dict[str, float]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def timestep(self) -> float:
        return self.net.config.timestep

    @property
    def particle_mass(self) -> float:
        return water_particle_mass(self.spacing)

    def step(self) -> None:
        self.state = self.step_fn(self.state)

    @property
    def positions(self) -> Tensor:
        return self.positions_of(self.state)

    @property
    def velocities(self) -> Tensor:
        return self.velocities_of(self.state)

    @torch.no_grad()
    def density_ratio(self) -> Tensor:
        """``ρ/ρ₀`` ``(B, N)`` as the solver sees it (walls' share included)."""
        translation, rotation = self.poses_of(self.state)
        if self.positions.shape[1] == 0:
            return self.positions.new_zeros(self.positions.shape[:2])
        return self.net.density(self.positions, translation, rotation) / self.net.rest_density

    @torch.no_grad()
    def inside(self, tolerance: float = 1e-5) -> bool:
        """Every particle inside the closed box (box worlds; scenes: True)."""
        if self.box is None:
            return True
        upper = torch.tensor(self.box, dtype=self.positions.dtype)
        p = self.positions
        return bool(((p >= -tolerance) & (p <= upper + tolerance)).all())

    def metrics(self) -> dict[str, float]:
        return self.metrics_fn(self.state) if self.metrics_fn is not None else {}


def _physics(base: SPNetConfig, overrides: dict[str, Any]) -> SPNetConfig:
    if "terms" in overrides and isinstance(overrides["terms"], dict):
        overrides = {**overrides, "terms": PhysicsTerms(**overrides["terms"])}
    return replace(base, **overrides)


def box_world(case: str, *, resolution: int = 1, dtype: torch.dtype = torch.float64,
              physics: dict[str, Any] | None = None, fluid: dict[str, float] | None = None) -> World:
    """One of :data:`CASES` at integer ``resolution`` r (spacing / r, r³ × the particles)."""
    if case == "settling_block":
        spacing, box = 0.05 / resolution, (0.4, 0.8, 0.4)
        counts, origin = (8 * resolution,) * 3, (0.0, 0.1, 0.0)
    elif case == "dam_break":
        a = 0.2
        spacing = 0.02 / resolution
        box = (5 * a, 3 * a, 4 * spacing)
        counts, origin = (10 * resolution, 20 * resolution, 4), (0.0, 0.0, 0.0)
    elif case == "resting_liquid":
        spacing, box = 0.05 / resolution, (0.4, 0.6, 0.4)
        counts, origin = (8 * resolution, 6 * resolution, 8 * resolution), (0.0, 0.0, 0.0)
    else:
        raise ValueError(f"unknown case {case!r}; expected one of {CASES}")
    config = _physics(SPNetConfig(smoothing_radius=2 * spacing, particle_spacing=spacing), physics or {})
    size = torch.tensor(box, dtype=dtype)
    net = SPNet(config, FluidParams(**(fluid or {}), dtype=dtype),
                sdfs=[BoxSDF((size / 2).tolist(), inside_out=True).to(dtype=dtype)])
    translation = (size / 2).reshape(1, 1, 3)
    rotation = torch.tensor(IDENTITY, dtype=dtype).reshape(1, 1, 4)
    positions = block_lattice(counts, spacing, origin, dtype=dtype)

    def step(state):
        return net(state[0], state[1], translation, rotation)

    world = World(case, net, spacing, (positions, torch.zeros_like(positions)), step, lambda s: s[0], lambda s: s[1],
                  lambda s: (translation, rotation), box=box)
    if case == "dam_break":
        world.extra["column_width"] = 0.2
    return world


def _scene_mapping(name: str, resolution: float, physics: dict[str, Any]) -> dict[str, Any]:
    from spnets_gym.scenes import load_scene_config  # here: the scenes import much that the box cases do not need

    # Every field of the resolved preset (the YAML files hold only what differs from the code's defaults).
    mapping = to_dict(load_scene_config(name))
    mapping["resolution"] = float(resolution)
    block = mapping.setdefault("physics", {})
    timestep = physics.get("timestep", block.get("timestep", BASE_TIMESTEP))
    # Keep the sweep's sub-step length (and so its protection against tunnelling) as configured at 1/60 s.
    substeps = int(block.get("collision_substeps", 1))
    block["collision_substeps"] = max(1, math.ceil(substeps * timestep / BASE_TIMESTEP - 1e-9))
    # The episode is counted in steps: keep its length in seconds (scripted switch times must fit).
    if "episode_steps" in mapping:
        mapping["episode_steps"] = math.ceil(mapping["episode_steps"] * BASE_TIMESTEP / timestep - 1e-9)
    # The ladle's keyframes are in steps too: rescale them so the ladle moves the same in seconds.
    if "script" in mapping:
        mapping["script"] = [[row[0] * BASE_TIMESTEP / timestep, *row[1:]] for row in mapping["script"]]
    for key, value in physics.items():
        if key == "terms":
            block.setdefault("terms", {}).update(value)
        else:
            block[key] = value
    return mapping


def scene_world(name: str, *, resolution: float = 1.0, dtype: torch.dtype = torch.float64,
                physics: dict[str, Any] | None = None, seed: int = 0) -> World:
    """Scene ``name`` under its scripted controller, with physics overrides (its YAML otherwise)."""
    from spnets_gym.scenes import make_scene

    scene = make_scene(name, _scene_mapping(name, resolution, dict(physics or {})), dtype=dtype)
    state = scene.initial_state(1, generator=torch.Generator().manual_seed(seed))

    def step(s):
        return scene.step(s, scene.scripted_control(s))

    def metrics(s) -> dict[str, float]:
        return {k: float(v[0]) for k, v in scene.metrics(s).items()}

    world = World(f"scene:{name}", scene.spnet, scene.config.particle_spacing, state, step,
                  lambda s: s.positions, lambda s: s.velocities, lambda s: (s.translation, s.rotation),
                  metrics_fn=metrics)
    world.extra["scene"] = scene
    return world


def mid_task_state(scene: Any, batch_size: int, variation: dict[str, Any] | None = None):
    """``batch_size`` copies of a scene (seed 0) advanced :data:`MID_TASK_STEPS` steps by its scripted controller."""
    state = scene.initial_state(batch_size, variation=variation, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for _ in range(MID_TASK_STEPS[scene.name]):
            state = scene.step(state, scene.scripted_control(state))
    return state


def make_world(case: str, *, resolution: float = 1, dtype: torch.dtype = torch.float64,
               fluid: dict[str, float] | None = None, **physics: Any) -> World:
    """A box case or ``"scene:<name>"``; ``physics`` keywords override :class:`SPNetConfig` fields."""
    if case.startswith("scene:"):
        if fluid:
            raise ValueError("scene worlds take their fluid from the scene config")
        return scene_world(case.split(":", 1)[1], resolution=resolution, dtype=dtype, physics=physics)
    return box_world(case, resolution=int(resolution), dtype=dtype, physics=physics, fluid=fluid)


@dataclass
class RunRecord:
    """What :func:`run_world` measured."""

    steps: int
    wall_s: float
    samples: list[dict[str, float]]

    @property
    def ms_per_step(self) -> float:
        return 1000.0 * self.wall_s / max(self.steps, 1)


@torch.no_grad()
def run_world(world: World, duration: float, *, sample_every: float | None = None,
              sample: Callable[[World], dict[str, float]] | None = None) -> RunRecord:
    """Step ``world`` for ``duration`` [s] (rounded to whole steps); time the steps only.

    With ``sample_every`` [s] (a multiple of the timestep) ``sample(world)`` is recorded at t = 0 and
    every ``sample_every`` seconds, untimed.
    """
    steps = round(duration / world.timestep)
    every = None if sample_every is None else max(1, round(sample_every / world.timestep))
    samples = []
    if every is not None and sample is not None:
        samples.append({"time_s": 0.0, **sample(world)})
    wall = 0.0
    for k in range(1, steps + 1):
        started = time.perf_counter()
        world.step()
        wall += time.perf_counter() - started
        if every is not None and sample is not None and k % every == 0:
            samples.append({"time_s": k * world.timestep, **sample(world)})
    return RunRecord(steps, wall, samples)


#: Smoothing radius [m] of the block scene (the lattice spacing is h/2).
BLOCK_RADIUS = 0.1


#: What our step computes for each ``--physics`` of the timing benchmarks (``step_time.py``'s docs): the fluid's
#: parameters and the walls' boundary density.
PHYSICS = {"full": ({"pressure": 4.0, "cohesion": 0.1, "surface_tension": 0.002, "viscosity": 60.0}, True),
           "peer": ({"pressure": 4.0, "cohesion": 0.0, "surface_tension": 0.0, "viscosity": 0.0}, False)}


def block_world(particles: int, *, iterations: int, device: str, dtype: str, physics: str = "full"):
    """The block scene's network (computing ``physics``: a key of :data:`PHYSICS`), its state ``(1, N, 3)`` at rest
    and the box's pose: ``(net, positions, velocities, translation, rotation)``.

    The scene is the peer's (``benchmarks/peers/taichi_pbf.make_block_scene``): a cube-ish block on a lattice of
    spacing h/2 (h = :data:`BLOCK_RADIUS`) resting on the floor of a box twice its size.
    """
    from benchmarks.peers.taichi_pbf import make_block_scene

    torch_dtype = getattr(torch, dtype)
    h = BLOCK_RADIUS
    x0, box = make_block_scene(particles, h)
    size = torch.tensor(box, dtype=torch_dtype, device=device)
    parameters, boundary_density = PHYSICS[physics]
    net = SPNet(SPNetConfig(smoothing_radius=h, particle_spacing=h / 2, iterations=iterations,
                            boundary_density=boundary_density),
                FluidParams(**parameters, dtype=torch_dtype, device=device),
                sdfs=[BoxSDF((size / 2).tolist(), inside_out=True).to(device=device, dtype=torch_dtype)])
    translation = (size / 2).reshape(1, 1, 3)
    rotation = torch.tensor([1.0, 0, 0, 0], dtype=torch_dtype, device=device).reshape(1, 1, 4)
    positions = torch.as_tensor(x0, dtype=torch_dtype, device=device).unsqueeze(0)
    return net, positions, torch.zeros_like(positions), translation, rotation
