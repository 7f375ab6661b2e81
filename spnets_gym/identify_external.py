"""Identify SPNets' fluid parameters from liquid simulated by another solver (SPlisHSPlasH), and test them held out.

The paper (§5.1) identified λ from FleX's liquid. Here the truth is SPlisHSPlasH's (:mod:`spnets_gym.splishsplash`:
DFSPH pressure, Weiler 2018 viscosity of kinematic viscosity ν, Akinci 2013 surface tension) in the ladle scene's
tank — by default a dam break, the ladle parked — at several viscosities ν. Its parameters are not SPNets' (ν in
m²/s is not λ_v), so there is no "true λ" to converge to; what can be asked is

* whether the λ fitted to each truth **order like the truth's ν** (a more viscous truth, a larger λ_v), and
* whether the fitted model **predicts held-out liquid better** than the default parameters: sequences of a
  *different scene* (``held_out_overrides``: by default a column of another shape), never fitted, rolled out
  ``horizon`` frames from many recorded frames and compared with what SPlisHSPlasH did (mean particle distance
  and Chamfer distance), at several solver pass counts with their time per frame (the fidelity report's
  error-against-run-time form). ``model_substeps`` lets the model take several steps a recorded frame.

The fit itself is :func:`spnets_gym.identify.identify_jointly` (Adam on ``log λ``, B frames, T steps, L1,
projection or moments loss) from the model's default parameters: one fit per truth, or one joint fit of all the
truths with the ``shared`` parameters one value for all; optionally followed by a search for each truth's λ_v
without gradients on a longer horizon (:class:`ViscositySearch`, :func:`search_viscosity`), which is what orders
λ_v like ν (``configs/identify/splishsplash_search.yaml``).
``python train.py identify-external --config configs/identify/splishsplash.yaml`` runs the study
(:mod:`spnets_gym.jobs.identify_external`); ``docs/identify.md`` reports it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from spnets_gym.config import merge, require_integers
from spnets_gym.datasets import FluidSequence
from spnets_gym.identify import (LOSS_NAMES, IdentifyHistory, LossName, check_parameter_names, expected_loss,
                                 identify_jointly, rollout_frames)
from spnets_gym.scenes.ladle import LadleConfig, LadleScene
from spnets_gym.splishsplash import SplishConfig, load_or_simulate

__all__ = ["HELD_OUT_SCRIPT", "PARKED_LADLE", "ExternalIdentifyConfig", "ExternalResult", "HeldOutConfig",
           "HeldOutResult", "SearchResult", "ViscositySearch", "chamfer_distance", "held_out_error",
           "identify_external", "moving_frames", "search_viscosity"]

#: The ladle parked above the liquid at +x, out of the way of a dam break (keyframes as
#: :data:`spnets_gym.scenes.ladle.DEFAULT_SCRIPT`).
PARKED_LADLE: tuple[tuple[float, float, float, float], ...] = ((0.0, 0.05, 0.14, 0.0),)

#: The held-out ladle motion for a study on the ladle's scoop (``configs/identify/splishsplash_ladle.yaml``):
#: the scoop enters further right, sweeps the other way (−x), lifts less high and pours nearer the middle at a
#: steeper tilt, sooner.
HELD_OUT_SCRIPT: tuple[tuple[float, float, float, float], ...] = (
    (0.0, 0.02, 0.14, 0.0),
    (40.0, 0.02, 0.14, 0.0),
    (130.0, 0.02, 0.013, 0.0),
    (220.0, -0.03, 0.013, 0.0),
    (310.0, -0.03, 0.13, 0.0),
    (350.0, -0.03, 0.13, 0.0),
    (410.0, 0.0, 0.13, 125.0),
    (500.0, 0.0, 0.13, 125.0),
    (580.0, 0.02, 0.14, 0.0),
)


def _dam_break() -> LadleConfig:
    """The fitted scene: a column 8 cm wide and 9 cm tall against the tank's −x wall, the ladle parked (864
    particles in the SPNet's lattice, 616 in SPlisHSPlasH's)."""
    return LadleConfig(fill_length=0.08, fill_depth=0.09, script=PARKED_LADLE)


def _dam_break_solver() -> SplishConfig:
    return SplishConfig(frames=240)


def _wider_lower_column() -> dict[str, Any]:
    return {"fill_length": 0.12, "fill_depth": 0.06}


@dataclass(frozen=True)
class ViscositySearch:
    """A derivative-free search for each truth's λ_v on a long-horizon loss, after the gradient fit.

    The liquid is chaotic: a rollout's gradient grows by a factor of 1.5-4 a frame (``docs/stability.md``), so
    beyond about five frames autograd's ∂L/∂λ is no longer the slope of the loss a fit averages (on the dam break,
    float64, ``benchmarks/reports/identify_gradient_horizon.py``: within 40 % of a central difference at 5 frames,
    4-17× it and of the wrong sign at 10, 60-200× at 20), while the viscosity's effect on the bulk motion takes
    longer than that to show. Holding the gradient fit's other parameters, the search minimises
    :func:`~spnets_gym.identify.expected_loss` (every frame that can start, no sampling) over ``log λ_v`` in
    ``bounds`` with Brent's bounded method (``scipy.optimize.minimize_scalar``).

    Attributes:
        loss: the searched loss (default ``"moments"``, the bulk motion, :func:`~spnets_gym.losses.moment_loss`).
        horizon: [frames] its rollout length.
        bounds: [λ_v] the search interval (> 0).
        tolerance: the search stops when ``log λ_v`` is known to within this.
        chunk: start frames rolled out together.
    """

    loss: LossName = "moments"
    horizon: int = 10
    bounds: tuple[float, float] = (1.0, 1.0e6)
    tolerance: float = 0.02
    chunk: int = 16

    def __post_init__(self) -> None:
        if self.loss not in LOSS_NAMES:
            raise ValueError(f"viscosity_search.loss must be one of {list(LOSS_NAMES)}, got {self.loss!r}")
        require_integers(self, ("horizon", "chunk"), minimum=1)
        object.__setattr__(self, "bounds", tuple(float(b) for b in self.bounds))
        if len(self.bounds) != 2 or not all(math.isfinite(b) and b > 0 for b in self.bounds) \
                or self.bounds[0] >= self.bounds[1]:
            raise ValueError(f"viscosity_search.bounds must be two finite numbers 0 < low < high, got "
                             f"{list(self.bounds)}")
        if not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"viscosity_search.tolerance must be a finite number > 0, got {self.tolerance}")


@dataclass(frozen=True)
class HeldOutConfig:
    """How the held-out error is measured.

    Attributes:
        horizon: [frames] each prediction rolls the model this many frames from a recorded frame.
        stride: [frames] a prediction starts every ``stride`` frames (from frame 0 to the last that fits).
        iterations: the model's solver pass counts at which the error and the time per frame are measured.
        batch_size: predictions rolled out together.
    """

    horizon: int = 10
    stride: int = 10
    iterations: tuple[int, ...] = (1, 3, 6)
    batch_size: int = 16

    def __post_init__(self) -> None:
        require_integers(self, ("horizon", "stride", "batch_size"), minimum=1)
        object.__setattr__(self, "iterations", tuple(self.iterations))
        if not self.iterations or any(isinstance(i, bool) or not isinstance(i, int) or i < 1
                                      for i in self.iterations):
            raise ValueError(f"HeldOutConfig.iterations must be a non-empty list of integers >= 1, "
                             f"got {list(self.iterations)}")


@dataclass(frozen=True)
class ExternalIdentifyConfig:
    """One study: fit λ to SPlisHSPlasH's liquid in the ladle scene at each viscosity ν, then predict held-out liquid.

    Attributes:
        scene: the model's ladle scene of the fitted sequences (default: a dam break in the tank, the ladle
            parked; its ``fluid`` holds the default parameters, the fit's start and the held-out baseline).
        solver: SPlisHSPlasH's settings (its ``viscosity`` is replaced by each of ``viscosities``).
        viscosities: [m²/s] the truths' kinematic viscosities ν, one fitted sequence and one held-out
            sequence each.
        held_out_overrides: scene values merged over ``scene`` for the held-out sequences (default: a wider,
            lower column, 12 × 6 cm; ``{"script": ...}`` for another ladle motion).
        parameters: the identified :class:`~spnets_gym.physics.pbf.FluidParams`.
        shared: the names of ``parameters`` fitted as one value for every truth, in one joint fit of all the
            sequences (:func:`~spnets_gym.identify.identify_jointly`); the others get one value per truth. The
            truths differ only in ν, so their pressure and surface tension are the same liquid's: sharing λ_ω
            and λ_c leaves λ_v alone to tell the truths apart (fitted on its own per truth, λ_c takes up part of
            the damping, ``docs/identify.md``). Empty: one independent fit per truth.
        loss: ``"l1"``, ``"projection"`` or ``"moments"`` (see :mod:`spnets_gym.identify`).
        iterations, batch_size, horizon, learning_rate, velocity_weight, sigma_px, seed: the fit's settings
            (as :class:`~spnets_gym.identify.IdentifyConfig`). The defaults fit positions only (``velocity_weight``
            0) five steps ahead: SPlisHSPlasH's velocities are its solver's, not a position difference over
            Δt, and with them in the loss (T = 2, the paper's) the fitted λ_v came out in the reverse order of ν.
        fit_min_speed: [m/s] batches start only from frames whose mean particle speed is at least this (0:
            every frame): where the liquid rests, only its compressibility is seen, not its viscosity (the dam
            break moves faster than 2 cm/s for about its first 1.5 s).
        model_substeps: the model takes this many steps of ``Δt / model_substeps`` per recorded frame (the truth's
            frames stay ``Δt`` apart), in the fit and in the held-out predictions. The viscosity's blend factor
            ``α = Δt λ_v Σ W / ρ₀`` is capped at ``viscosity_limit``: at one step a frame the cap binds in the
            bulk above ν ≈ 0.01 m²/s (``docs/identify.md``), and ``K`` steps can express up to ``K`` full
            averagings a frame.
        model_physics: :class:`~spnets_gym.physics.pbf.SPNetConfig` values merged over the scene's physics for
            the model only (the fit and the held-out predictions; the truths and their cache keys keep the
            scene's), e.g. ``{viscosity_iterations: 10}`` for the implicit viscosity.
        viscosity_search: after the gradient fit, each truth's λ_v searched without gradients on a long-horizon
            loss, the other parameters held at the fit's values (:class:`ViscositySearch`); ``None``: none.
            ``viscosity`` must not be ``shared``; it need not be in ``parameters`` (then the gradient fit holds
            it at ``scene.fluid``'s and only the search sets it).
        held_out: how the held-out error is measured.
        dtype: the model's floating dtype.
        cache_dir: folder of the cached SPlisHSPlasH sequences (default: the cache root's ``sequences/``).
    """

    scene: LadleConfig = field(default_factory=_dam_break)
    solver: SplishConfig = field(default_factory=_dam_break_solver)
    viscosities: tuple[float, ...] = (0.001, 0.003, 0.01, 0.03, 0.1)
    held_out_overrides: Any = field(default_factory=_wider_lower_column)
    parameters: tuple[str, ...] = ("pressure", "cohesion", "viscosity")
    shared: tuple[str, ...] = ()
    loss: LossName = "l1"
    iterations: int = 300
    batch_size: int = 8
    horizon: int = 5
    learning_rate: float = 1e-2
    velocity_weight: float = 0.0
    sigma_px: float = 1.0
    seed: int = 0
    fit_min_speed: float = 0.02
    model_substeps: int = 1
    model_physics: Any = field(default_factory=dict)
    viscosity_search: ViscositySearch | None = None
    held_out: HeldOutConfig = field(default_factory=HeldOutConfig)
    dtype: Literal["float32", "float64"] = "float32"
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "viscosities", tuple(float(v) for v in self.viscosities))
        if not self.viscosities or any(not (math.isfinite(v) and v > 0) for v in self.viscosities):
            raise ValueError(f"viscosities must be a non-empty list of finite numbers > 0 [m²/s], "
                             f"got {list(self.viscosities)}")
        if self.solver.viscosity_method == "none":
            raise ValueError("solver.viscosity_method is 'none': the truths' viscosities would have no effect")
        check_parameter_names(self.parameters)
        object.__setattr__(self, "shared", tuple(self.shared))
        if any(p not in self.parameters for p in self.shared) or len(set(self.shared)) != len(self.shared):
            raise ValueError(f"shared must be distinct names of parameters {list(self.parameters)}, "
                             f"got {list(self.shared)}")
        if self.shared and len(self.viscosities) < 2:
            raise ValueError("shared parameters need at least two viscosities (one joint fit of their sequences)")
        if any(getattr(self.scene.fluid, p) <= 0 for p in self.parameters):
            raise ValueError("every identified parameter must be > 0 in scene.fluid (the fit starts there, on log λ)")
        if self.loss not in LOSS_NAMES:
            raise ValueError(f"loss must be one of {list(LOSS_NAMES)}, got {self.loss!r}")
        require_integers(self, ("iterations",))
        require_integers(self, ("batch_size", "horizon", "model_substeps"), minimum=1)
        if self.viscosity_search is not None:
            if "viscosity" in self.shared:
                raise ValueError("viscosity_search needs 'viscosity' not in shared (it searches each truth's own λ_v)")
            if self.scene.fluid.viscosity <= 0:
                raise ValueError("viscosity_search needs scene.fluid.viscosity > 0 (a zero λ_v switches the term off)")
            if self.viscosity_search.horizon >= self.solver.frames:
                raise ValueError(f"viscosity_search.horizon ({self.viscosity_search.horizon}) must be smaller than "
                                 f"solver.frames ({self.solver.frames})")
        if self.horizon >= self.solver.frames or self.held_out.horizon >= self.solver.frames:
            raise ValueError(f"horizon ({self.horizon}) and held_out.horizon ({self.held_out.horizon}) must be "
                             f"smaller than solver.frames ({self.solver.frames})")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if not (math.isfinite(self.fit_min_speed) and self.fit_min_speed >= 0):
            raise ValueError(f"fit_min_speed must be a finite number >= 0 [m/s], got {self.fit_min_speed}")
        if not isinstance(self.held_out_overrides, dict) or not self.held_out_overrides:
            raise ValueError("held_out_overrides must be a non-empty mapping of scene values: held-out sequences "
                             "must differ from the fitted ones")
        self.held_out_scene  # merged and checked now (an unknown key or a bad value fails here)
        if not isinstance(self.model_physics, dict):
            raise ValueError(f"model_physics must be a mapping of SPNetConfig values, got {self.model_physics!r}")
        self.model_scene(self.scene)  # likewise

    @property
    def held_out_scene(self) -> LadleConfig:
        """The held-out sequences' scene: ``scene`` with ``held_out_overrides`` merged over it."""
        return merge(self.scene, self.held_out_overrides, path="held_out_overrides")

    def model_scene(self, scene: LadleConfig) -> LadleConfig:
        """The model's scene for the truth scene ``scene``: ``model_physics`` merged over its physics, and its time
        step divided by ``model_substeps``."""
        physics = merge(scene.physics, self.model_physics, path="model_physics")
        return replace(scene, physics=replace(physics, timestep=physics.timestep / self.model_substeps))

    @property
    def default_values(self) -> tuple[float, ...]:
        """The model's default parameter values (the fit's start and the held-out baseline)."""
        return tuple(float(getattr(self.scene.fluid, p)) for p in self.parameters)


# ------------------------------------------------------------------------------------------------ metrics
def chamfer_distance(a: Tensor, b: Tensor) -> Tensor:
    """Symmetric Chamfer distance [m] of point sets ``a`` ``(B, N, 3)`` and ``b`` ``(B, M, 3)``: the mean over both
    sets of each point's distance to the nearest point of the other, halved. Returns ``(B,)``."""
    out = []
    for x, y in zip(a, b):  # one (N, M) distance matrix at a time
        d = torch.cdist(x[None], y[None])[0]
        out.append(0.5 * (d.min(dim=1).values.mean() + d.min(dim=0).values.mean()))
    return torch.stack(out)


@dataclass(frozen=True)
class HeldOutResult:
    """The model's prediction error on one held-out sequence at one pass count (means over the predictions).

    Attributes:
        iterations: the model's solver passes.
        mean_distance: [m] mean distance of each particle from its recorded position ``horizon`` frames on.
        chamfer: [m] :func:`chamfer_distance` of predicted and recorded liquid ``horizon`` frames on.
            Both leave out particles that the record has outside the scene's world bounds then.
        ms_per_frame: [ms] wall time of one recorded frame of one sequence: the model's ``model_substeps`` steps
            (batched rollouts, divided out).
        predictions: how many predictions were averaged.
    """

    iterations: int
    mean_distance: float
    chamfer: float
    ms_per_frame: float
    predictions: int


def held_out_error(scene_config: LadleConfig, sequence: FluidSequence, config: HeldOutConfig,
                   values: dict[str, float], *, dtype: torch.dtype = torch.float32,
                   device: str = "cpu") -> list[HeldOutResult]:
    """Roll the model (the scene ``scene_config`` with ``values`` for its parameters) ``config.horizon`` frames from
    every ``stride``-th recorded frame of ``sequence``, at each pass count of ``config.iterations`` (a scene
    built for each: cohesion's scaling depends on it), and compare with the record."""
    starts = np.arange(0, sequence.frame_count - config.horizon, config.stride)
    chunks = np.array_split(starts, max(1, math.ceil(len(starts) / config.batch_size)))
    fluid = replace(scene_config.fluid, **values)
    results = []
    with torch.no_grad():
        for iterations in config.iterations:
            physics = replace(scene_config.physics, iterations=iterations)
            scene = LadleScene(replace(scene_config, fluid=fluid, physics=physics), dtype=dtype, device=device)
            distances, chamfers, seconds = [], [], 0.0
            for chunk in chunks:
                started = time.perf_counter()
                predicted, _ = rollout_frames(scene, sequence, chunk, config.horizon)
                seconds += time.perf_counter() - started
                recorded, _, _, _ = sequence.frames(chunk + config.horizon, dtype=scene.dtype, device=scene.device)
                # Liquid the truth has let out of the world bounds (spilled over a rim) is left out of both sets:
                # the SPNet stops simulating it there, the other solver lets it fall on.
                for p, r, k in zip(predicted, recorded, scene.inside_bounds(recorded)):
                    distances.append((p[k] - r[k]).norm(dim=-1).mean())
                    chamfers.append(chamfer_distance(p[k][None], r[k][None])[0])
            results.append(HeldOutResult(
                iterations, float(torch.stack(distances).mean()), float(torch.stack(chamfers).mean()),
                1000.0 * seconds / (len(starts) * config.horizon), len(starts)))
    return results


# ---------------------------------------------------------------------------------------------- the study
#: ``progress_fn(row)``: called with every fit's rows (see :func:`spnets_gym.identify.identify_sequence`).
ProgressFn = Callable[[dict], None]


@dataclass(frozen=True)
class SearchResult:
    """One truth's :class:`ViscositySearch`: the λ_v found, every evaluation ``(λ_v, loss)`` in order, the wall time."""

    viscosity: float
    evaluations: tuple[tuple[float, float], ...]
    seconds: float

    @property
    def loss(self) -> float:
        """The searched loss at :attr:`viscosity`."""
        return min(loss for _, loss in self.evaluations)


def search_viscosity(model: LadleScene, sequence: FluidSequence, frames: np.ndarray, search: ViscositySearch, *,
                     velocity_weight: float = 1.0, sigma_px: float = 1.0) -> SearchResult:
    """Minimise :func:`~spnets_gym.identify.expected_loss` of ``search.loss`` over ``frames`` in ``log λ_v``
    (Brent's bounded method) with the model's other parameters as they are; leaves λ_v at the best value found.
    ``velocity_weight`` [s] and ``sigma_px`` [px] are the L1 and projection losses' settings (as in
    :func:`~spnets_gym.identify.batch_loss`).
    """
    from scipy.optimize import minimize_scalar

    evaluations: list[tuple[float, float]] = []
    viscosity = model.spnet.params.viscosity

    def objective(log_viscosity: float) -> float:
        with torch.no_grad():
            viscosity.fill_(math.exp(log_viscosity))
        value = expected_loss(model, sequence, frames, loss=search.loss, horizon=search.horizon,
                              velocity_weight=velocity_weight, sigma_px=sigma_px, chunk=search.chunk)
        evaluations.append((math.exp(log_viscosity), value))
        return value

    started = time.perf_counter()
    minimize_scalar(objective, bounds=tuple(math.log(b) for b in search.bounds), method="bounded",
                    options={"xatol": search.tolerance})
    best = min(evaluations, key=lambda e: e[1])[0]
    with torch.no_grad():
        viscosity.fill_(best)
    return SearchResult(best, tuple(evaluations), time.perf_counter() - started)


def _identified(history: IdentifyHistory, search: SearchResult | None) -> dict[str, float]:
    """The fit's final values, with λ_v the search's where one ran (then ``viscosity`` is a key even when the
    gradient fit did not fit it)."""
    return history.final | ({} if search is None else {"viscosity": search.viscosity})


@dataclass
class ExternalResult:
    """One truth viscosity: the fit's history, the viscosity search (if any), and the held-out errors before and
    after them."""

    viscosity: float
    history: IdentifyHistory
    default: list[HeldOutResult]
    fitted: list[HeldOutResult]
    truth_seconds: float
    search: SearchResult | None = None

    @property
    def final(self) -> dict[str, float]:
        """The identified values (:func:`_identified`)."""
        return _identified(self.history, self.search)

    def summary(self, names: Sequence[str]) -> dict:
        def rows(results: list[HeldOutResult]) -> list[dict]:
            return [vars(r).copy() for r in results]

        search = None if self.search is None else {
            "viscosity": self.search.viscosity, "loss": self.search.loss, "seconds": self.search.seconds,
            "evaluations": [list(e) for e in self.search.evaluations]}
        return {"viscosity": self.viscosity, "initial": dict(zip(names, map(float, self.history.values[0]))),
                "fitted": self.final, "gradient_fit": self.history.final, "fit_seconds": self.history.seconds,
                "final_batch_loss": float(self.history.losses[-5:].mean()) if len(self.history.losses) else None,
                "viscosity_search": search, "held_out_default": rows(self.default),
                "held_out_fitted": rows(self.fitted), "truth_seconds": self.truth_seconds}


def moving_frames(sequence: FluidSequence, config: ExternalIdentifyConfig, horizon: int | None = None) -> np.ndarray:
    """The frames a fit's batch may start from: mean particle speed >= ``config.fit_min_speed``, ``horizon``
    (default ``config.horizon``) frames left.

    Raises:
        ValueError: no frame is fast enough.
    """
    horizon = config.horizon if horizon is None else horizon
    speed = np.linalg.norm(sequence.velocities.astype(np.float64), axis=-1).mean(axis=-1)
    frames = np.flatnonzero(speed[: sequence.frame_count - horizon] >= config.fit_min_speed)
    if frames.size == 0:
        raise ValueError(f"no frame's mean particle speed reaches fit_min_speed = {config.fit_min_speed} m/s "
                         f"(the fastest: {speed.max():.3g} m/s)")
    return frames


def identify_external(config: ExternalIdentifyConfig, *, device: str = "cpu", progress: bool = False,
                      progress_fn: ProgressFn | None = None) -> list[ExternalResult]:
    """Run the study: per truth viscosity, simulate (or load) the fitted and the held-out SPlisHSPlasH sequences,
    fit ``config.parameters`` from the defaults (one fit per truth, or one joint fit of all the truths where
    ``config.shared`` names parameters they share), and measure both parameter sets on each held-out sequence.

    Raises:
        spnets_gym.splishsplash.SplishUnavailable: SPlisHSPlasH is missing or its process failed.
    """
    dtype = getattr(torch, config.dtype)
    held_scene_config = config.held_out_scene
    fit_truth_scene = LadleScene(config.scene, dtype=torch.float64, device="cpu")
    held_truth_scene = LadleScene(held_scene_config, dtype=torch.float64, device="cpu")
    defaults = dict(zip(config.parameters, config.default_values))
    truths = []
    for viscosity in config.viscosities:
        solver = replace(config.solver, viscosity=viscosity)
        started = time.perf_counter()
        fitted_sequence = load_or_simulate(fit_truth_scene, solver, cache_dir=config.cache_dir, progress=progress)
        held_sequence = load_or_simulate(held_truth_scene, solver, cache_dir=config.cache_dir, progress=progress)
        truths.append((fitted_sequence, held_sequence, time.perf_counter() - started))

    def fit(indices: Sequence[int]) -> list[IdentifyHistory]:
        nus = {i: config.viscosities[i] for i in indices}
        return identify_jointly(
            LadleScene(config.model_scene(config.scene), dtype=dtype, device=device),
            [truths[i][0] for i in indices], config.parameters, config.default_values, shared=config.shared,
            truths=[tuple(math.nan for _ in config.parameters)] * len(indices), loss=config.loss,
            iterations=config.iterations, batch_size=config.batch_size, horizon=config.horizon,
            learning_rate=config.learning_rate, velocity_weight=config.velocity_weight, sigma_px=config.sigma_px,
            seed=config.seed + 1000 * indices[0], progress=progress, sequence_indices=list(indices),
            start_frames=[moving_frames(truths[i][0], config) for i in indices],
            progress_fn=None if progress_fn is None else (
                lambda row: progress_fn({**row, "nu": nus[row["sequence"]]})))

    indices = list(range(len(config.viscosities)))
    histories = fit(indices) if config.shared else [fit([i])[0] for i in indices]
    results = []
    model_held_scene = config.model_scene(held_scene_config)
    rows = tqdm(list(zip(config.viscosities, histories, truths)), desc="λ_v search and held-out errors",
                disable=not progress, leave=False)
    for viscosity, history, (fitted_sequence, held_sequence, truth_seconds) in rows:
        search = None
        if config.viscosity_search is not None:
            fluid = replace(config.scene.fluid, **history.final)
            model = LadleScene(config.model_scene(replace(config.scene, fluid=fluid)), dtype=dtype, device=device)
            search = search_viscosity(model, fitted_sequence,
                                      moving_frames(fitted_sequence, config, config.viscosity_search.horizon),
                                      config.viscosity_search, velocity_weight=config.velocity_weight,
                                      sigma_px=config.sigma_px)
        default = held_out_error(model_held_scene, held_sequence, config.held_out, defaults, dtype=dtype,
                                 device=device)
        fitted = held_out_error(model_held_scene, held_sequence, config.held_out, _identified(history, search),
                                dtype=dtype, device=device)
        results.append(ExternalResult(viscosity, history, default, fitted, truth_seconds, search))
    return results


