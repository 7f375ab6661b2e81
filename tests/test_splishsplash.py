"""SPlisHSPlasH as an independent truth (spnets_gym.splishsplash) and the identify-external study.

The tests that run the solver are marked ``splishsplash`` and skip, with the reason, where ``pysplishsplash``
(the ``identify`` extra) is not installed or cannot be imported.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from spnets_gym import splishsplash as splish
from spnets_gym.config import load_yaml
from spnets_gym.identify_external import ExternalIdentifyConfig, ViscositySearch, chamfer_distance, held_out_error
from spnets_gym.scenes.ladle import LadleConfig, LadleScene

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs/identify/splishsplash_tiny.yaml"

_REASON = splish.splishsplash_import_error()
needs_solver = [pytest.mark.splishsplash,
                pytest.mark.skipif(_REASON is not None, reason=f"SPlisHSPlasH unavailable: {_REASON}")]


def tiny_config() -> ExternalIdentifyConfig:
    return load_yaml(ExternalIdentifyConfig, TINY)


# ------------------------------------------------------------------------------------------- no solver needed
def test_starting_block_is_the_liquid_box_with_one_particle_fewer_a_side() -> None:
    scene = LadleScene(tiny_config().scene)
    block, count = splish._starting_block(scene)
    points = scene.rest_liquid.numpy()
    spacing = scene.config.particle_spacing
    np.testing.assert_allclose(block["start"], points.min(0) - spacing / 2, atol=1e-9)
    np.testing.assert_allclose(block["end"], points.max(0) + spacing / 2, atol=1e-9)
    sides = np.rint((points.max(0) - points.min(0)) / spacing).astype(int) + 1
    assert count == int(np.prod(sides - 1)) < points.shape[0]


def test_a_liquid_that_is_not_a_box_is_refused(monkeypatch) -> None:
    scene = LadleScene(tiny_config().scene)
    monkeypatch.setattr(scene, "rest_liquid", scene.rest_liquid[1:])
    with pytest.raises(ValueError, match="does not fill its bounding box"):
        splish._starting_block(scene)


def test_angular_velocity_from_quaternions() -> None:
    """A turn of 0.1 rad about z in 0.01 s is 10 rad/s about z, either way round."""
    angle, dt = 0.1, 0.01
    q0 = np.array([[1.0, 0.0, 0.0, 0.0]])
    q1 = np.array([[math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]])
    np.testing.assert_allclose(splish._quaternion_log_rate(q0, q1, dt), [[0.0, 0.0, 10.0]], atol=1e-9)
    np.testing.assert_allclose(splish._quaternion_log_rate(q1, q0, dt), [[0.0, 0.0, -10.0]], atol=1e-9)
    np.testing.assert_allclose(splish._quaternion_log_rate(q1, -q1, dt), [[0.0, 0.0, 0.0]], atol=1e-9)


def test_pose_schedule_follows_the_scene_and_its_velocities_integrate() -> None:
    config = tiny_config()
    scene = LadleScene(config.scene)
    solver = replace(config.solver, frames=12)
    state = scene.initial_state(1)
    schedule = splish.pose_schedule(scene, solver, state.controlled, state.variation)
    steps = (solver.frames - 1) * solver.substeps
    assert schedule["translation"].shape == (steps + 1, 2, 3)
    dt = scene.timestep / solver.substeps
    t, q = scene.object_poses(state.controlled, 7 * dt, {})
    np.testing.assert_allclose(schedule["translation"][7], t[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(schedule["rotation"][7], q[0].numpy(), atol=1e-6)
    integrated = schedule["translation"][0] + np.cumsum(schedule["velocity"][1:] * dt, axis=0)
    np.testing.assert_allclose(integrated, schedule["translation"][1:], atol=1e-9)
    assert np.abs(schedule["translation"][-1, 1] - schedule["translation"][0, 1]).max() > 0.01  # the ladle moved


@pytest.mark.parametrize("change, message", [
    ({"substeps": 0}, "substeps"), ({"viscosity": -1.0}, "viscosity"), ({"pressure_solver": "sph"}, "pressure_solver"),
    ({"viscosity_method": "xsph"}, "viscosity_method"), ({"frames": 1}, "frames"),
])
def test_solver_config_rejects_bad_values(change: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        splish.SplishConfig(**change)


def test_study_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="viscosities"):
        ExternalIdentifyConfig(viscosities=(0.01, -1.0))
    with pytest.raises(ValueError, match="parameters"):
        ExternalIdentifyConfig(parameters=("stickiness",))
    with pytest.raises(ValueError, match="viscosity_method is 'none'"):
        ExternalIdentifyConfig(solver=splish.SplishConfig(viscosity_method="none"))
    with pytest.raises(ValueError, match="script"):
        ExternalIdentifyConfig(held_out_overrides={"script": [[5.0, 0.0, 0.1, 0.0]]})
    with pytest.raises(Exception, match="fill_lenght"):
        ExternalIdentifyConfig(held_out_overrides={"fill_lenght": 0.1})
    with pytest.raises(ValueError, match="non-empty mapping"):
        ExternalIdentifyConfig(held_out_overrides={})
    with pytest.raises(ValueError, match="fit_min_speed"):
        ExternalIdentifyConfig(fit_min_speed=-1.0)
    with pytest.raises(ValueError, match="shared must be distinct names of parameters"):
        ExternalIdentifyConfig(shared=("surface_tension",))
    with pytest.raises(ValueError, match="at least two viscosities"):
        ExternalIdentifyConfig(shared=("cohesion",), viscosities=(0.01,))
    with pytest.raises(ValueError, match="model_substeps"):
        ExternalIdentifyConfig(model_substeps=0)
    with pytest.raises(ValueError, match="loss must be one of"):
        ExternalIdentifyConfig(loss="chamfer")
    search = ViscositySearch()
    assert ExternalIdentifyConfig(parameters=("pressure",), viscosity_search=search).viscosity_search == search
    with pytest.raises(ValueError, match="needs 'viscosity' not in shared"):
        ExternalIdentifyConfig(shared=("viscosity",), viscosity_search=search)
    with pytest.raises(ValueError, match="viscosity_search.horizon"):
        ExternalIdentifyConfig(viscosity_search=ViscositySearch(horizon=500))
    for bad, message in (({"bounds": (10.0, 1.0)}, "0 < low < high"), ({"bounds": (0.0, 1.0)}, "0 < low < high"),
                         ({"tolerance": 0.0}, "tolerance"), ({"horizon": 0}, "horizon"),
                         ({"loss": "l2"}, "viscosity_search.loss")):
        with pytest.raises(ValueError, match=message):
            ViscositySearch(**bad)


def test_the_model_scene_divides_the_time_step_and_takes_the_model_physics() -> None:
    config = ExternalIdentifyConfig(model_substeps=3, model_physics={"viscosity_iterations": 10})
    model = config.model_scene(config.scene)
    assert model.physics.timestep == pytest.approx(config.scene.physics.timestep / 3)
    assert model.physics.viscosity_iterations == 10 and config.scene.physics.viscosity_iterations is None
    assert replace(model, physics=config.scene.physics) == config.scene
    with pytest.raises(Exception, match="viscosity_iteratons"):
        ExternalIdentifyConfig(model_physics={"viscosity_iteratons": 10})


def test_held_out_scene_is_the_scene_with_the_overrides() -> None:
    config = ExternalIdentifyConfig()
    held = config.held_out_scene
    assert (held.fill_length, held.fill_depth) == (0.12, 0.06) and held.script == config.scene.script
    assert held.tank_inner_size == config.scene.tank_inner_size


def test_moving_frames_picks_the_fast_frames_and_refuses_none() -> None:
    from spnets_gym.datasets import FluidSequence
    from spnets_gym.identify_external import moving_frames

    velocities = np.zeros((10, 4, 3), dtype=np.float32)
    velocities[2:5, :, 0] = 0.5
    sequence = FluidSequence(np.zeros((10, 4, 3), np.float32), velocities, np.zeros((10, 2, 3)), np.zeros((10, 2, 4)),
                             LadleConfig().fluid, 1 / 60)
    config = replace(ExternalIdentifyConfig(), fit_min_speed=0.1, horizon=2)
    np.testing.assert_array_equal(moving_frames(sequence, config), [2, 3, 4])
    with pytest.raises(ValueError, match="fit_min_speed = 1.0 m/s"):
        moving_frames(sequence, replace(config, fit_min_speed=1.0))


def test_shipped_configs_load() -> None:
    full = load_yaml(ExternalIdentifyConfig, ROOT / "configs/identify/splishsplash.yaml")
    assert full == ExternalIdentifyConfig()  # the preset is the code defaults
    assert full.parameters == ("pressure", "cohesion", "viscosity") and len(full.viscosities) >= 3
    assert tiny_config().solver.frames == 40
    from spnets_gym.identify_external import HELD_OUT_SCRIPT
    from spnets_gym.scenes.ladle import DEFAULT_SCRIPT

    ladle = load_yaml(ExternalIdentifyConfig, ROOT / "configs/identify/splishsplash_ladle.yaml")
    assert ladle.scene.script == DEFAULT_SCRIPT and ladle.held_out_scene.script == HELD_OUT_SCRIPT
    assert ladle.scene.fill_length is None and ladle.held_out_scene.fill_length is None
    joint = load_yaml(ExternalIdentifyConfig, ROOT / "configs/identify/splishsplash_joint.yaml")
    assert joint == replace(full, shared=("pressure", "cohesion"), model_substeps=2)
    implicit = load_yaml(ExternalIdentifyConfig, ROOT / "configs/identify/splishsplash_implicit.yaml")
    assert implicit.parameters == ("viscosity",) and implicit.loss == "projection"
    assert implicit.model_scene(implicit.scene).physics.viscosity_iterations == 10
    searched = load_yaml(ExternalIdentifyConfig, ROOT / "configs/identify/splishsplash_search.yaml")
    assert searched.parameters == searched.shared == ("pressure", "cohesion")
    assert searched.viscosity_search == ViscositySearch(loss="moments", horizon=10)
    assert searched.model_scene(searched.scene).physics.viscosity_solver == "cg"


def test_the_cache_key_ignores_the_spnet_models_own_settings() -> None:
    """The SPNet's fluid parameters and solver settings do not change what SPlisHSPlasH simulates, so they keep
    the key; the frame interval, the liquid's shape and the solver's settings change it."""
    config = ExternalIdentifyConfig()
    base = LadleScene(config.scene, dtype=torch.float64)
    key = splish.splishsplash_sequence_key(base, config.solver)
    model_only = replace(config.scene, fluid=replace(config.scene.fluid, cohesion=0.4),
                         physics=replace(config.scene.physics, iterations=6, viscosity_iterations=10))
    assert splish.splishsplash_sequence_key(LadleScene(model_only, dtype=torch.float64), config.solver) == key
    for changed in (replace(config.scene, physics=replace(config.scene.physics, timestep=1 / 120)),
                    replace(config.scene, fill_depth=0.05)):
        assert splish.splishsplash_sequence_key(LadleScene(changed, dtype=torch.float64), config.solver) != key
    assert splish.splishsplash_sequence_key(base, replace(config.solver, viscosity=0.5)) != key


def test_missing_package_is_a_clear_error(monkeypatch) -> None:
    monkeypatch.setattr(splish.importlib.util, "find_spec", lambda name: None)
    scene = LadleScene(tiny_config().scene)
    with pytest.raises(splish.SplishUnavailable, match=r"spnets-gym\[identify\]"):
        splish.simulate_scene(scene, tiny_config().solver)
    from spnets_gym.jobs import identify_external as job

    with pytest.raises(ValueError, match="pysplishsplash"):
        job.check(tiny_config(), "runs/x")


def test_a_crashing_solver_process_is_reported(monkeypatch) -> None:
    """A segfault in the solver's process is an error that says so, with the process's last output."""
    monkeypatch.setattr(splish, "splishsplash_missing", lambda: None)
    crash = "import os, signal; print('about to crash', flush=True); os.kill(os.getpid(), signal.SIGSEGV)"
    monkeypatch.setattr(splish, "_worker_command", lambda spec: [sys.executable, "-c", crash])
    scene = LadleScene(tiny_config().scene)
    with pytest.raises(splish.SplishUnavailable, match=r"(?s)signal 11.*OpenGL.*about to crash"):
        splish.simulate_scene(scene, replace(tiny_config().solver, frames=3))


def test_a_hanging_solver_process_is_stopped_at_its_timeout(monkeypatch) -> None:
    monkeypatch.setattr(splish, "splishsplash_missing", lambda: None)
    monkeypatch.setattr(splish, "_worker_command", lambda spec: [sys.executable, "-c", "import time; time.sleep(60)"])
    scene = LadleScene(tiny_config().scene)
    with pytest.raises(splish.SplishUnavailable, match="timeout_s = 1.0 s"):
        splish.simulate_scene(scene, replace(tiny_config().solver, frames=3, timeout_s=1.0))


def test_chamfer_distance_against_brute_force() -> None:
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(2, 7, 3, generator=g), torch.rand(2, 5, 3, generator=g)
    expected = []
    for x, y in zip(a, b):
        d = ((x[:, None] - y[None]) ** 2).sum(-1).sqrt()
        expected.append(0.5 * (d.min(1).values.mean() + d.min(0).values.mean()))
    torch.testing.assert_close(chamfer_distance(a, b), torch.stack(expected))
    assert float(chamfer_distance(a, a).abs().max()) == 0.0


# ------------------------------------------------------------------------------------------ the solver runs
@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory):
    if _REASON is not None:
        pytest.skip(f"SPlisHSPlasH unavailable: {_REASON}")
    config = tiny_config()
    scene = LadleScene(config.scene, dtype=torch.float64)
    folder = tmp_path_factory.mktemp("splish_cache")
    solver = replace(config.solver, viscosity=config.viscosities[0])  # the job test below finds it in the cache
    return scene, replace(config, solver=solver), folder, splish.load_or_simulate(scene, solver, cache_dir=folder)


@pytest.mark.splishsplash
def test_tiny_ladle_is_simulated_in_the_tank(tiny_sequence) -> None:
    scene, config, _, sequence = tiny_sequence
    frames, count = config.solver.frames, splish._starting_block(scene)[1]
    assert sequence.positions.shape == (frames, count, 3) and sequence.velocities.shape == (frames, count, 3)
    assert np.isfinite(sequence.positions).all() and np.isfinite(sequence.velocities).all()
    solver = json.loads(sequence.solver)
    assert solver["name"] == "SPlisHSPlasH" and solver["config"]["viscosity"] == config.viscosities[0]
    assert solver["frames_reported"] == frames and solver["particles_left_bounds"] == 0
    # The recorded poses are the scene's at the frame times.
    t, q = scene.object_poses(torch.zeros(1, 0, dtype=torch.float64), 17 * scene.timestep, {})
    np.testing.assert_allclose(sequence.translation[17], t[0].numpy(), atol=1e-9)
    np.testing.assert_allclose(sequence.rotation[17], q[0].numpy(), atol=1e-9)
    # No liquid gets through the tank's floor or into its walls, most stays in the tank (the sweep splashes some
    # over the low rim or lifts it in the bowl), and the ladle moves it.
    positions = torch.as_tensor(sequence.positions, dtype=torch.float64)
    tank = scene.objects[0].sdf(positions.reshape(-1, 3)).reshape(frames, count)
    assert float(tank.min()) > -0.25 * scene.config.particle_spacing
    assert float(positions[..., 1].min()) > scene.floor_y
    state = scene.initial_state(1)
    inside = scene.in_tank(replace(state, positions=positions[-1:].to(state.positions.dtype)))
    assert float(inside.double().mean()) > 0.8
    assert float(positions[..., 0::2].abs().max()) < 0.2
    assert float((positions[-1] - positions[0]).norm(dim=-1).max()) > scene.config.particle_spacing


@pytest.mark.splishsplash
def test_the_cache_returns_the_same_sequence_without_the_solver(tiny_sequence, monkeypatch) -> None:
    scene, config, folder, sequence = tiny_sequence
    monkeypatch.setattr(splish, "simulate_scene", lambda *a, **k: pytest.fail("simulated again"))
    again = splish.load_or_simulate(scene, config.solver, cache_dir=folder)
    np.testing.assert_array_equal(again.positions, sequence.positions)
    assert again.solver == sequence.solver and again.key == sequence.key
    other = replace(config.solver, viscosity=2 * config.solver.viscosity)
    assert splish.splishsplash_sequence_key(scene, other) != sequence.key


@pytest.mark.splishsplash
def test_held_out_error_of_the_record_itself_is_small_and_grows_with_horizon(tiny_sequence) -> None:
    scene, config, _, sequence = tiny_sequence
    values = dict(zip(config.parameters, config.default_values))
    short = held_out_error(config.scene, sequence, replace(config.held_out, horizon=1), values)[0]
    long = held_out_error(config.scene, sequence, replace(config.held_out, horizon=8), values)[0]
    assert 0 < short.chamfer < long.chamfer < scene.config.particle_spacing * 5
    assert short.predictions == len(range(0, config.solver.frames - 1, config.held_out.stride))


@pytest.mark.splishsplash
def test_identify_external_job_writes_its_report(tiny_sequence, tmp_path) -> None:
    """The command end to end, on the first truth viscosity (its fitted sequence is the fixture's, cached)."""
    out = tmp_path / "run"
    config = yaml.safe_load(TINY.read_text())
    config["cache_dir"] = str(tiny_sequence[2])
    config["viscosities"] = config["viscosities"][:1]
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(config))
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "identify-external", "--config", str(path),
                             "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert [r["viscosity"] for r in summary["results"]] == config["viscosities"]
    for r in summary["results"]:
        assert r["fitted"]["viscosity"] > 0 and math.isfinite(r["fitted"]["viscosity"])
        for row in r["held_out_default"] + r["held_out_fitted"]:
            assert math.isfinite(row["chamfer"]) and row["chamfer"] > 0
    assert "Chamfer change" in (out / "report.md").read_text()
    assert (out / "fit.png").stat().st_size > 0 and (out / "held_out.png").stat().st_size > 0
    rows = (out / "history.csv").read_text().splitlines()
    assert len(rows) == 1 + len(config["viscosities"]) * (config["iterations"] + 1)


@pytest.mark.splishsplash
def test_identify_external_searches_the_viscosity_after_the_fit(tiny_sequence) -> None:
    """With a viscosity search the held-out 'fitted' values take the search's λ_v and the fit's other values; the
    report and the summary say so."""
    from spnets_gym.identify_external import identify_external
    from spnets_gym.jobs.identify_external import report_table

    config = load_yaml(ExternalIdentifyConfig, TINY)
    search = ViscositySearch(loss="moments", horizon=3, bounds=(10.0, 1000.0), tolerance=0.5)
    config = replace(config, viscosities=config.viscosities[:1], cache_dir=str(tiny_sequence[2]), iterations=2,
                     viscosity_search=search, held_out=replace(config.held_out, iterations=(1,)))
    (result,) = identify_external(config)
    assert result.search is not None and 10.0 <= result.search.viscosity <= 1000.0
    assert result.final == result.history.final | {"viscosity": result.search.viscosity}
    summary = result.summary(config.parameters)
    assert summary["fitted"]["viscosity"] == result.search.viscosity
    assert summary["gradient_fit"] == result.history.final and summary["viscosity_search"]["evaluations"]
    assert "λ_v searched per truth on the moments loss over 3 frames" in report_table(config, [result])
