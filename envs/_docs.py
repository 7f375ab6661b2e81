"""Documentation shared by every environment page (appended to the class docstrings)."""

COMMON_SECTIONS = """
    ## Observation Space

    ``obs_mode="pixels"`` (default): the paper's projected camera, ``Box(0, 255, (120, 160, 1), uint8)``
    — binary liquid labels (255 where a particle projects within 1 px, else 0) through the scene's
    camera (``camera_size`` changes the size). Objects are not drawn, and the task variation (target
    bowl, target grams, ...) is not visible: use ``"state"`` or ``"dict"``, or fix it with ``options``.

    ``obs_mode="state"``: a ``float32`` vector; blocks in order (sizes for this scene in
    ``env.unwrapped.task.features``, each with its bounds and units):

    - ``time`` (1): elapsed time / episode length, ``[0, inf)``;
    - ``controlled`` (C): the controlled coordinates (integrated controls);
    - ``control`` (C): the last action after clipping, ``[-1, 1]``;
    - ``object_positions`` (3 per moving object) [m] and ``object_orientations`` (4 per moving
      object, unit quaternions w, x, y, z);
    - ``liquid_mean`` (3) [m], ``liquid_std`` (3) [m], ``liquid_velocity`` (3) [m/s]: statistics of
      the particles;
    - the task's blocks (see above).

    ``obs_mode="dict"``: ``Dict({"pixels": ..., "state": ...})`` (for ``MultiInputPolicy``).
    Observations always lie in ``observation_space``.

    ## Info

    Every ``reset`` and ``step`` info holds the scene's metrics (Python floats), the task variation
    (``target_bowl``, ``target_grams``, ...), ``time`` [s] and ``sim_unstable`` (bool).

    ## Bad input

    Out-of-range actions are **clipped** to ``[-1, 1]`` (so they act exactly like the clipped action);
    NaN, ±inf, non-numeric or wrongly shaped actions raise ``ValueError`` before anything changes.
    Unknown ``reset`` options raise ``ValueError``. If the simulation becomes non-finite, ``step``
    returns the last finite observation, reward ``-unstable_penalty``, ``terminated=True`` and
    ``info["sim_unstable"] = True``; further ``step`` calls raise ``RuntimeError`` until ``reset``.

    ## Differentiable access

    ``env.unwrapped.scene`` is the differentiable :class:`~spnets_gym.scenes.base.Scene`,
    ``env.unwrapped.state`` its current :class:`~spnets_gym.scenes.base.SceneState`, and
    ``env.unwrapped.differentiable_step(state, action)`` returns ``(next_state, reward)`` with autograd
    — the same physics and reward as ``step``. ``env.unwrapped.set_state(state)`` continues from a state.

    ## Arguments

    ``gym.make(id, obs_mode="pixels", render_mode=None, config=None, resolution=None, fluid=None,
    camera_size=None, render_size=(480, 360), unstable_penalty=10.0, device=None, dtype=torch.float32)``

    - ``config``: the scene config (``None`` = code defaults; a YAML path such as
      ``configs/scenes/<scene>.yaml``; a mapping; or a config object);
    - ``resolution``: particle resolution multiplier (2 = half the spacing, 8× the particles);
    - ``fluid``: fluid-parameter overrides, e.g. ``{"viscosity": 30.0, "cohesion": 0.05}``;
    - ``camera_size``: ``(width, height)`` of the observation [px]; ``render_size``: of ``render()``;
    - ``device``, ``dtype``: of the simulation.

    Unknown keys and out-of-range values raise ``ConfigError`` naming them. Episodes are truncated
    by the env after the config's ``episode_steps`` (``config={"episode_steps": 200}`` gives 200 steps; no
    ``TimeLimit`` is registered, and ``gym.make(id, max_episode_steps=n)`` adds one that can only end
    episodes earlier). Rendering:
    ``render_mode="rgb_array"`` gives ``(360, 480, 3)`` uint8 frames of the liquid (coloured by
    speed) and the objects, seen from the observation camera; it works with ``RecordVideo``.
    ``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")`` runs ``B`` copies in one
    batched simulation (:class:`~spnets_gym.envs.vector.SPNetsVectorEnv`).
"""
