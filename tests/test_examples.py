"""The scripts in ``examples/`` run as a reader runs them (``python examples/<name>.py --out DIR``) and do what
they say: each exits 0 and writes its files, and the values it reports are finite (and, where the example makes a
claim, the claim holds). About 1.5 min in all on 2 cores with the kernels compiled."""

from __future__ import annotations

import importlib
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300  # generous: the first run on a fresh machine compiles the kernels


def run_example(name: str, out: Path, *args: str) -> str:
    """Run ``examples/<name>.py --out out`` from the repository root; its stdout (fails on a non-zero exit)."""
    result = subprocess.run([sys.executable, f"examples/{name}.py", "--out", str(out), *args], cwd=ROOT,
                            capture_output=True, text=True, timeout=TIMEOUT_S)
    assert result.returncode == 0, f"{name} exited {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result.stdout


def test_every_example_is_tested_and_documented():
    names = sorted(p.stem for p in (ROOT / "examples").glob("*.py") if p.stem != "__init__")
    tested = {"gym_make_and_render", "gradient_through_steps", "gradient_mpc", "sb3_ppo", "adding_a_scene"}
    assert set(names) == tested
    for name in names:
        text = (ROOT / "examples" / f"{name}.py").read_text()
        assert text.startswith('"""') and f"python examples/{name}.py" in text.split('"""')[1], name
        assert "--out" in text, name


def test_gym_make_and_render(tmp_path):
    stdout = run_example("gym_make_and_render", tmp_path)
    for file in ("first.png", "middle.png", "last.png", "pouring.mp4"):
        assert (tmp_path / file).stat().st_size > 0, file
    grams = float(re.search(r"grams_poured: ([-\d.]+)", stdout).group(1))
    assert math.isfinite(grams) and grams > 0.0  # the scripted tilt pours some liquid
    assert "sim_unstable: False" in stdout


def test_gradient_through_steps(tmp_path):
    run_example("gradient_through_steps", tmp_path)
    report = json.loads((tmp_path / "gradients.json").read_text())
    assert {row["input"] for row in report["rows"]} == {"viscosity", "cohesion", "velocity.u"}
    for row in report["rows"]:
        assert math.isfinite(row["autograd"]) and math.isfinite(row["finite_difference"])
        assert row["relative_error"] < 1e-4, row


def test_gradient_mpc(tmp_path):
    stdout = run_example("gradient_mpc", tmp_path)
    assert "gradient MPC" in stdout
    report = json.loads((tmp_path / "mpc.json").read_text())
    before, after = report["before"], report["after"]
    for b, a in zip(before["loss_m"], after["loss_m"]):
        assert math.isfinite(a) and a < b  # MPC brings the liquid closer to the target bowl than zero controls
    assert sum(after["fraction_in_target"]) > sum(before["fraction_in_target"])


def test_sb3_ppo(tmp_path):
    pytest.importorskip("stable_baselines3")
    stdout = run_example("sb3_ppo", tmp_path)
    for file in ("ppo_train_sb3.zip", "ppo_direct.zip"):
        assert (tmp_path / file).stat().st_size > 0, file
    value_losses = [float(v) for v in re.findall(r"value loss ([-\d.e+]+)", stdout)]
    assert value_losses and all(math.isfinite(v) for v in value_losses)
    assert "direct PPO: 64 steps" in stdout


def test_adding_a_scene_as_a_script(tmp_path):
    stdout = run_example("adding_a_scene", tmp_path)
    assert "__main__.BoxDropScene" in stdout  # registered as "__main__:BoxDropScene" and imported from there
    results = json.loads((tmp_path / "metrics.json").read_text())
    assert all(math.isfinite(v) for run in results.values() for v in run.values())
    assert results["scripted"]["fraction_in_box"] > results["still"]["fraction_in_box"]
    assert (tmp_path / "scripted.png").stat().st_size > 0


def test_adding_a_scene_when_imported(monkeypatch):
    """Imported as a module (``examples`` is a package), the entry names ``examples.adding_a_scene`` and
    ``make_scene`` builds the class from there."""
    import torch

    from spnets_gym.registry import SCENES
    from spnets_gym.scenes import make_scene

    monkeypatch.syspath_prepend(str(ROOT))
    module = importlib.import_module("examples.adding_a_scene")
    assert module.SCENE_NAME not in SCENES
    try:
        module.register()
        assert SCENES[module.SCENE_NAME].scene == "examples.adding_a_scene:BoxDropScene"
        scene = make_scene(module.SCENE_NAME, {"block": [2, 2, 2]})
        assert type(scene) is module.BoxDropScene and scene.particle_count == 8
        state = scene.initial_state(2)
        with torch.no_grad():
            state = scene.step(state, scene.scripted_control(state))
        assert all(bool(torch.isfinite(v).all()) for v in scene.metrics(state).values())
    finally:
        SCENES.pop(module.SCENE_NAME, None)
