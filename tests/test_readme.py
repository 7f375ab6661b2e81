"""The README's Python example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs_and_backpropagates() -> None:
    """Execute the first ```python block of README.md; it must produce finite gradients."""
    block = re.search(r"```python\n(.*?)```", README.read_text(), re.S)
    assert block is not None
    namespace: dict = {}
    exec(compile(block.group(1), str(README), "exec"), namespace)
    assert torch.isfinite(namespace["start"].grad).all()
    assert namespace["net"].params.viscosity.grad is not None


def test_readme_scene_example_runs() -> None:
    """The README's scene example (second ```python block) runs and backpropagates to the controls."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 2
    namespace: dict = {}
    exec(compile(blocks[1], str(README), "exec"), namespace)
    assert torch.isfinite(namespace["controls"].grad).all()


def test_readme_env_example_runs() -> None:
    """The README's environment example (third ```python block) runs and backpropagates to the action."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 3
    namespace: dict = {}
    exec(compile(blocks[2], str(README), "exec"), namespace)
    assert torch.isfinite(namespace["action"].grad).all()
    assert namespace["frames"].shape == (8, 120, 160, 1)


def test_readme_trainer_example_runs() -> None:
    """The README's trainer example (fourth ```python block) trains, goes on from the returned state, evaluates."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 4
    namespace: dict = {}
    exec(compile(blocks[3], str(README), "exec"), namespace)
    assert len(namespace["rows"]) == 2 and len(namespace["more"]) == 2 and namespace["state"]["iteration"] == 3


def test_readme_results_table_is_made_from_the_results_files() -> None:
    """The README's results table is exactly what docs/results/*.json give (python -m spnets_gym.jobs.results)."""
    from spnets_gym.jobs.results import update_readme

    assert update_readme(check=True), "README.md's results table is stale: run python -m spnets_gym.jobs.results"


def test_results_table_rows_name_their_command_and_what_they_cover(tmp_path) -> None:
    """A results record renders as a row with its figures, what it covers, its machine and its command."""
    from spnets_gym.jobs.results import render_table, results_record

    record = results_record(command="python train.py evaluate --policy mpc --config configs/control/pouring.yaml",
                            scene="pouring", what="gradient MPC", covers="one run, evaluation seed 0",
                            wall_seconds=84.7, sets={"paper": {"episodes": 11, "mean_abs_error_grams": 3.3,
                                                               "within_tolerance": 11, "max_spilled_grams": 0.0}})
    table = render_table([("pouring_mpc.json", record)])
    row = table.splitlines()[2]
    assert "mean \\|error\\| 3.3 g" in row and "11 of 11" in row and "one run, evaluation seed 0" in row
    assert "`python train.py evaluate --policy mpc" in row and "85 s" in row and "CPU cores" in row


def test_a_results_file_names_a_dirty_tree_as_such(tmp_path, monkeypatch) -> None:
    """The commit of a results file says ``-dirty`` when tracked files differ from it (the figures are then not
    that commit's)."""
    import subprocess

    from spnets_gym.jobs import results

    git = ["git", "-c", "user.name=t", "-c", "user.email=t@example.com"]
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    (tmp_path / "a.txt").write_text("one")
    subprocess.run(git + ["-C", str(tmp_path), "add", "a.txt"], check=True)
    subprocess.run(git + ["-C", str(tmp_path), "commit", "-qm", "one"], check=True)
    monkeypatch.setattr(results, "ROOT", tmp_path)
    clean = results._commit()
    assert clean and not clean.endswith("-dirty")
    (tmp_path / "a.txt").write_text("two")
    assert results._commit() == f"{clean}-dirty"
