"""A scene of one's own: a block of liquid drops into an open box that slides along x.

    python examples/adding_a_scene.py [--out runs/examples/adding_a_scene] [--steps 40]

Defines a :class:`SceneConfig` subclass (the YAML schema, defaults in code) and a :class:`Scene` subclass
(objects, initial liquid, object poses from the controlled coordinates, task loss, metrics, a scripted
controller), registers it at run time under the name ``box_drop`` with
:func:`spnets_gym.registry.register_scene`, builds it with :func:`spnets_gym.scenes.make_scene` (with a config
override, as for any scene) and runs it twice: with the box standing still and with the scripted
controller sliding it under the falling liquid. Prints the metrics and writes them to ``metrics.json``, and a
picture of each run's last state (``still.png``, ``scripted.png``), into ``--out``. A scene needs no
Gymnasium env (README, "Adding a scene", for the optional one).

``SceneEntry.scene`` is a ``"module:Class"`` string imported with :mod:`importlib`, so the class must be
importable by its module's name. In a package of your own that is simply ``"mypackage.box_drop:BoxDropScene"``;
here the entry uses ``f"{__name__}:BoxDropScene"``, which names this file both when it is run as a script
(``__main__``, already imported) and when it is imported as ``examples.adding_a_scene``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import cv2
import torch
from torch import Tensor

from spnets_gym import geometry
from spnets_gym.camera import CameraConfig
from spnets_gym.config import require_numbers
from spnets_gym.physics.pbf import SPNetConfig
from spnets_gym.registry import SceneEntry, register_scene
from spnets_gym.scenes import make_scene
from spnets_gym.scenes.base import Scene, SceneConfig, SceneObject, SceneState
from spnets_gym.scenes.parts import GROUND_TRANSLATION, ground_object, liquid_lattice

SCENE_NAME = "box_drop"


def _physics() -> SPNetConfig:
    # Falling liquid reaches ~2 m/s: cap the speed and split the collisions into sub-steps so that no particle
    # moves more than a fraction of the 2 cm walls in one collision pass.
    return SPNetConfig(max_speed=1.5, collision_substeps=4)


def _camera() -> CameraConfig:
    # The observation camera (also the pose of Scene.render's pictures): in front of the box, looking down.
    return CameraConfig(eye=(0.0, 0.6, 0.6), target=(0.03, 0.05, 0.0), fov_deg=40.0)


@dataclass(frozen=True)
class BoxDropConfig(SceneConfig):
    """Settings of the box-drop scene (SI units). Every field can be overridden by YAML or a mapping.

    Attributes:
        box_inner_size: ``(sx, sy, sz)`` [m] cavity of the open box (its outer bottom sits on y = 0).
        box_wall: [m] wall and floor thickness of the box.
        block: liquid lattice ``(nx, ny, nz)`` at the rest spacing (times ``resolution`` per axis).
        drop_height: [m] height of the block's lowest layer above the box's rim.
        drop_offset_x: [m] horizontal offset of the block's centre from the box's starting position.
    """

    spacing: float = 0.02  # coarse on purpose: 64 particles, a few ms a step
    episode_steps: int = 60
    physics: SPNetConfig = field(default_factory=_physics)
    camera: CameraConfig = field(default_factory=_camera)
    box_inner_size: tuple[float, float, float] = (0.16, 0.12, 0.16)
    box_wall: float = 0.02
    block: tuple[int, int, int] = (4, 4, 4)
    drop_height: float = 0.03
    drop_offset_x: float = 0.07

    def __post_init__(self) -> None:
        super().__post_init__()  # the shared checks (spacing, resolution, particle limits, ...)
        require_numbers(self, ("box_wall", "drop_height"), minimum=0.0, strict=True)
        require_numbers(self, ("drop_offset_x",))
        if len(self.box_inner_size) != 3 or min(self.box_inner_size) <= 0:
            raise ValueError(f"BoxDropConfig.box_inner_size must be three sizes > 0, got {self.box_inner_size!r}")
        if len(self.block) != 3 or not all(isinstance(n, int) and n >= 1 for n in self.block):
            raise ValueError(f"BoxDropConfig.block must be three integers >= 1, got {self.block!r}")


class BoxDropScene(Scene):
    """An open box on the ground, moved along x by a velocity control; a block of liquid falls towards it.

    Objects: ``box`` (index 0, at ``(x, 0, 0)``), ``ground`` (index 1, fixed). Controls: ``box_velocity_x``
    [m/s], limited to ±0.5 m/s; the controlled coordinate is the box's x [m]. Loss: the mean squared
    horizontal distance [m²] of the liquid to the box's axis. Metrics: ``fraction_in_box``,
    ``fraction_on_ground``, ``mean_height`` [m], ``fraction_lost``.
    """

    name = SCENE_NAME
    config_class = BoxDropConfig
    control_names = ("box_velocity_x",)
    control_limits = (0.5,)
    config: BoxDropConfig

    def build_objects(self) -> list[SceneObject]:
        cfg = self.config
        # The SDF is the physics (exact, in the object's frame); the mesh is only for pictures.
        box = SceneObject("box", geometry.open_box_sdf(inner_size=cfg.box_inner_size, wall=cfg.box_wall),
                          geometry.open_box(inner_size=cfg.box_inner_size, wall=cfg.box_wall), (150, 150, 160))
        return [box, ground_object()]

    def liquid_points(self) -> Tensor:
        cfg = self.config
        s = cfg.particle_spacing
        nx, ny, nz = (max(1, round(n * cfg.resolution)) for n in cfg.block)
        bottom = cfg.box_wall + cfg.box_inner_size[1] + cfg.drop_height
        starts = (cfg.drop_offset_x - 0.5 * (nx - 1) * s, bottom, -0.5 * (nz - 1) * s)
        # liquid_lattice checks min_particles / max_particles before allocating (a ConfigError names the key).
        return liquid_lattice(starts, (nx, ny, nz), s, min_particles=cfg.min_particles,
                              max_particles=cfg.max_particles, what=f"{self.name}: the falling block")

    def object_poses(self, controlled: Tensor, time: float | Tensor,
                     variation: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        batch = controlled.shape[0]
        box = torch.zeros(batch, 3, dtype=self.dtype, device=self.device)
        box = torch.cat([controlled[:, :1], box[:, 1:]], dim=1)  # (B, 3): x from the control, differentiable
        ground = torch.tensor(GROUND_TRANSLATION, dtype=self.dtype, device=self.device).expand(batch, 3)
        translation = torch.stack([box, ground], dim=1)  # (B, M=2, 3) [m]
        rotation = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=self.dtype, device=self.device).expand(batch, 2, 4)
        return translation, rotation.contiguous()  # (B, 2, 4) identity quaternions (w, x, y, z)

    def loss(self, state: SceneState, control: Tensor) -> Tensor:
        box_x = state.translation[:, 0, 0]
        dx = state.positions[..., 0] - box_x[:, None]
        dz = state.positions[..., 2]
        return (dx * dx + dz * dz).mean(dim=1)  # (B,) [m²]

    def in_box(self, state: SceneState) -> Tensor:
        """``(B, N)`` bool: inside the box's cavity (walls included)."""
        cfg = self.config
        sx, sy, sz = cfg.box_inner_size
        local = state.positions - state.translation[:, :1]  # the box is not rotated
        return ((local[..., 0].abs() < sx / 2 + cfg.box_wall) & (local[..., 2].abs() < sz / 2 + cfg.box_wall)
                & (local[..., 1] > 0.0) & (local[..., 1] < cfg.box_wall + sy))

    def metrics(self, state: SceneState) -> dict[str, Tensor]:
        with torch.no_grad():
            inside = self.in_box(state)
            on_ground = ~inside & (state.positions[..., 1] < 2.0 * self.config.particle_spacing)
            return {"fraction_in_box": inside.to(self.dtype).mean(dim=1),
                    "fraction_on_ground": on_ground.to(self.dtype).mean(dim=1),
                    "mean_height": state.positions[..., 1].mean(dim=1),
                    "fraction_lost": self.fraction_lost(state)}

    def scripted_control(self, state: SceneState) -> Tensor:
        """Move the box under the liquid's mean x (proportional, clipped to the limit)."""
        error = state.positions[..., 0].mean(dim=1) - state.controlled[:, 0]
        return (10.0 * error).clamp(-self.control_limits[0], self.control_limits[0])[:, None]

    def terminated(self, state: SceneState) -> Tensor:
        return state.steps().to(self.device) >= self.config.episode_steps


def register() -> None:
    """Add ``box_drop`` to the scene table (scene only: no ``task``/``env_id``, so no Gymnasium env)."""
    register_scene(SceneEntry(name=SCENE_NAME, scene=f"{__name__}:BoxDropScene"), replace=True)


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/examples/adding_a_scene"))
    parser.add_argument("--steps", type=int, default=40)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    register()
    # From here on the scene is one of the package's: make_scene, config overrides (the one merge rule),
    # train.py preview's scene names (in this process), ...
    scene = make_scene(SCENE_NAME, {"physics": {"iterations": 3}})
    print(f"{SCENE_NAME}: {type(scene).__module__}.{type(scene).__name__}, {scene.particle_count} particles, "
          f"objects {[obj.name for obj in scene.objects]}, controls {scene.control_names}")

    results = {}
    for controller in ("still", "scripted"):
        state = scene.initial_state(1)
        with torch.no_grad():
            for step in range(args.steps):
                control = scene.scripted_control(state) if controller == "scripted" else torch.zeros(1, 1)
                state = scene.step(state, control)  # controls in m/s (clamped to ±0.5 m/s)
        metrics = {name: float(value[0]) for name, value in scene.metrics(state).items()}
        metrics["box_x"] = float(state.controlled[0, 0])
        results[controller] = metrics
        print(f"{controller:>9} box after {args.steps} steps: "
              + ", ".join(f"{name} {value:.3f}" for name, value in metrics.items()))
        # Scene.render draws the liquid and the objects' meshes from the camera's pose (config.camera).
        cv2.imwrite(str(args.out / f"{controller}.png"), cv2.cvtColor(scene.render(state, width=320, height=240),
                                                                      cv2.COLOR_RGB2BGR))
    (args.out / "metrics.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out / 'metrics.json'}, still.png and scripted.png")
    return results


if __name__ == "__main__":
    main()
