"""The one table of scenes: each scene's classes, its Gymnasium ids and its evaluation sets.

Every place that names scenes derives from :data:`SCENES` — the scene factory
(:func:`spnets_gym.scenes.make_scene`), the Gymnasium registration (:mod:`spnets_gym.registration`), the
env specs of trainers and evaluations (:class:`spnets_gym.envs.spec.EnvSpec`), the command line's scene
choices and the evaluation's variation sets (:func:`variation_set`). Classes are named by ``"module:Class"``
strings and imported on first use, so this module imports nothing heavy (no torch, no Gymnasium) and the
physics core stays free of Gymnasium.

Adding a scene is one scene module (``spnets_gym/scenes/<name>.py``: a :class:`~spnets_gym.scenes.base.Scene`
subclass with its config class), one env module if it gets an env (``envs/<name>.py``: its
:class:`~spnets_gym.envs.task.SceneTask`, env and vector env), and one :class:`SceneEntry` below (README,
"Adding a scene").
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["SceneEntry", "VariationSet", "SCENES", "env_scenes", "register_scene", "scene_entry", "import_object",
           "variation_set", "variation_set_names"]


@dataclass(frozen=True)
class VariationSet:
    """A named set of task variations an evaluation runs, all in one batch.

    Attributes:
        variations: one mapping of the scene's variation keys per episode (the full set).
        quick: the few of them a ``quick`` evaluation runs (tests, trying it out).
        description: what the set is, for reports and ``--help``.
    """

    variations: tuple[Mapping[str, float], ...]
    quick: tuple[Mapping[str, float], ...]
    description: str = ""


@dataclass(frozen=True)
class SceneEntry:
    """Everything the package knows about one scene, by name.

    Attributes:
        name: the scene's name (``make_scene(name)``, ``EnvSpec(scene=name)``, ``train.py preview name``).
        scene: ``"module:Class"`` of its :class:`~spnets_gym.scenes.base.Scene` subclass (whose
            ``config_class`` is its config).
        task: ``"module:Class"`` of its :class:`~spnets_gym.envs.task.SceneTask` (``None``: no env).
        env_id: the registered Gymnasium id (``None``: no env).
        env: ``"module:Class"`` of the single Gymnasium env.
        vector_env: ``"module:Class"`` of the batched vector env.
        variation_sets: evaluation sets by name (the first is the default one, ``"paper"``).
    """

    name: str
    scene: str
    task: str | None = None
    env_id: str | None = None
    env: str | None = None
    vector_env: str | None = None
    variation_sets: Mapping[str, VariationSet] = field(default_factory=dict)

    @property
    def has_env(self) -> bool:
        """Whether the scene has a Gymnasium env (and so trainers and evaluations)."""
        return self.env_id is not None


def _catching(sense: int, times: Sequence[float]) -> tuple[dict[str, float], ...]:
    return tuple({"initial_direction": d, "switch_time": t, "rotation_sense": sense} for d in (-1, 1) for t in times)


_POUR_TARGETS = tuple(75.0 + 20.0 * k for k in range(11))  # 75, 95, ..., 275 g (the paper's 11 targets)
_SWITCH_TIMES = (3.3, 4.4, 5.6, 6.7)
_OTHER_SWITCH_TIMES = (2.8, 3.9, 5.0, 6.1)  # none of the paper's: training sequences that leave the CW set unseen

#: Scene name -> its entry. The paper's scenes (appendix D); the ladle has no env (identification only).
SCENES: dict[str, SceneEntry] = {entry.name: entry for entry in (
    SceneEntry(
        name="plate", scene="spnets_gym.scenes.plate:PlateScene", task="spnets_gym.envs.plate:PlateTask",
        env_id="SPNets/Plate-v0", env="spnets_gym.envs.plate:PlateEnv", vector_env="spnets_gym.envs.plate:PlateVectorEnv",
        variation_sets={"paper": VariationSet(tuple({"target_bowl": k} for k in range(8)),
                                              ({"target_bowl": 0}, {"target_bowl": 3}), "the 8 target bowls")}),
    SceneEntry(
        name="pouring", scene="spnets_gym.scenes.pouring:PouringScene", task="spnets_gym.envs.pouring:PouringTask",
        env_id="SPNets/Pouring-v0", env="spnets_gym.envs.pouring:PouringEnv",
        vector_env="spnets_gym.envs.pouring:PouringVectorEnv",
        variation_sets={"paper": VariationSet(tuple({"target_grams": g} for g in _POUR_TARGETS),
                                              ({"target_grams": 100.0}, {"target_grams": 200.0}),
                                              "11 targets from 75 to 275 g")}),
    SceneEntry(
        name="catching", scene="spnets_gym.scenes.catching:CatchingScene",
        task="spnets_gym.envs.catching:CatchingTask", env_id="SPNets/Catching-v0",
        env="spnets_gym.envs.catching:CatchingEnv", vector_env="spnets_gym.envs.catching:CatchingVectorEnv",
        variation_sets={
            "paper": VariationSet(_catching(1, _SWITCH_TIMES), _catching(1, (3.3,)),
                                  "the 8 counter-clockwise sequences (direction ±1 × switch at 3.3/4.4/5.6/6.7 s)"),
            "clockwise": VariationSet(_catching(-1, _SWITCH_TIMES), _catching(-1, (3.3,)),
                                      "the 8 clockwise sequences (generalisation: never trained on)"),
            "both_senses": VariationSet(_catching(1, _OTHER_SWITCH_TIMES) + _catching(-1, _OTHER_SWITCH_TIMES),
                                        _catching(1, (3.9,)) + _catching(-1, (3.9,)),
                                        "16 training sequences: CCW and CW × direction ±1 × switch at 2.8/3.9/5.0/"
                                        "6.1 s (none of the paper's)")}),
    SceneEntry(name="ladle", scene="spnets_gym.scenes.ladle:LadleScene"),
)}


def env_scenes() -> tuple[str, ...]:
    """The scenes with a Gymnasium env, in registration order (those of :func:`register_scene` too)."""
    return tuple(name for name, entry in SCENES.items() if entry.has_env)


def register_scene(entry: SceneEntry, *, replace: bool = False) -> None:
    """Add a scene of your own package to the table (and its Gymnasium id, if it has one and Gymnasium is there).

    After this, ``make_scene(entry.name)``, ``train.py preview``'s scene names, ``EnvSpec(scene=entry.name)``,
    ``gym.make(entry.env_id)`` and the evaluation's sets know it, as they know the built-in scenes.

    Raises:
        ValueError: the name is taken (unless ``replace``), or an env entry lacks its task, env or vector env.
    """
    if not isinstance(entry, SceneEntry):
        raise ValueError(f"register_scene takes a SceneEntry, got {type(entry).__name__}")
    if entry.name in SCENES and not replace:
        raise ValueError(f"scene {entry.name!r} is registered already (replace=True to replace it)")
    if entry.has_env and not (entry.task and entry.env and entry.vector_env):
        raise ValueError(f"scene {entry.name!r}: an entry with an env_id needs task, env and vector_env")
    SCENES[entry.name] = entry
    if entry.has_env:
        from spnets_gym.registration import register_env

        register_env(entry, replace=replace)


def scene_entry(name: str, *, env: bool = False) -> SceneEntry:
    """The entry of scene ``name`` (``env``: it must have a Gymnasium env).

    Raises:
        ValueError: an unknown scene, or one without an env when ``env`` is asked for, naming the known ones.
    """
    entry = SCENES.get(name) if isinstance(name, str) else None
    if entry is None:
        raise ValueError(f"unknown scene {name!r}; expected one of {sorted(SCENES)}")
    if env and not entry.has_env:
        raise ValueError(f"scene {name!r} has no environment; scenes with one: {list(env_scenes())}")
    return entry


def import_object(reference: str) -> Any:
    """The object a ``"module:Name"`` reference names (imported now)."""
    module, _, name = reference.partition(":")
    return getattr(importlib.import_module(module), name)


def variation_set_names(scene: str) -> tuple[str, ...]:
    """The names of scene ``scene``'s evaluation sets (the default one first)."""
    return tuple(scene_entry(scene).variation_sets)


def variation_set(scene: str, name: str = "paper", *, quick: bool = False) -> list[dict[str, float]]:
    """The variations of scene ``scene``'s evaluation set ``name`` (``quick``: its few quick ones).

    Raises:
        ValueError: an unknown scene, or a set the scene does not have (the known sets named).
    """
    sets = scene_entry(scene).variation_sets
    if name not in sets:
        known = list(sets) or "none"
        raise ValueError(f"scene {scene!r} has no evaluation set {name!r}; its sets: {known}")
    chosen = sets[name]
    return [dict(v) for v in (chosen.quick if quick else chosen.variations)]
