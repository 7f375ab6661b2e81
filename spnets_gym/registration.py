"""Registration of the Gymnasium environments (run on ``import spnets_gym``).

String entry points keep the import light: torch and the scenes load when an env is made. Gymnasium
1.x reads no plugin entry point, so ``gym.make("spnets_gym:SPNets/Catching-v0")`` (which imports
``spnets_gym`` first) or ``import spnets_gym`` before ``gym.make("SPNets/Catching-v0")`` is needed.
"""

from __future__ import annotations

from typing import Any

from spnets_gym.registry import SCENES, env_scenes

__all__ = ["ENV_SPECS", "register_env", "register_envs"]

#: id -> (module:Class, vector module:Class), from the scene table (:data:`spnets_gym.registry.SCENES`).
#:
#: No ``max_episode_steps`` is registered: the envs truncate episodes themselves after their config's
#: ``episode_steps`` (150, 360 and 480 by default), so ``config={"episode_steps": 200}`` gives 200-step
#: episodes. A registered ``TimeLimit`` would silently cut a longer config at the default's value.
#: ``gym.make(id, max_episode_steps=n)`` still adds a ``TimeLimit`` that can only end episodes earlier.
ENV_SPECS: dict[str, tuple[str, str]] = {SCENES[name].env_id: (SCENES[name].env, SCENES[name].vector_env)
                                         for name in env_scenes()}


def register_envs() -> None:
    """Register every id of :data:`ENV_SPECS` with Gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    for env_id, (entry_point, vector_entry_point) in ENV_SPECS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, vector_entry_point=vector_entry_point)


def register_env(entry: Any, *, replace: bool = False) -> None:
    """Register one scene entry's Gymnasium id (:func:`spnets_gym.registry.register_scene` calls it); nothing where
    Gymnasium is not installed."""
    from importlib.util import find_spec

    if find_spec("gymnasium") is None:
        return
    from gymnasium.envs.registration import register, registry

    if entry.env_id in registry and replace:
        del registry[entry.env_id]
    if entry.env_id not in registry:
        register(id=entry.env_id, entry_point=entry.env, vector_entry_point=entry.vector_env)
