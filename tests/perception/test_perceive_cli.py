"""``train.py perceive``: config errors are usage errors before any work; a tiny run writes its run folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from spnets_gym import cli
from spnets_gym.config import ConfigError, from_dict
from spnets_gym.perception.train import PerceptionConfig

ROOT = Path(__file__).resolve().parents[2]

TINY = {
    "sequences": {"frames": 6, "sources": ["cup"], "fills": [0.9], "tilt_rates": [1.5], "training_fills": [0.75], "tracker_resolution": 0.7,
                  "camera": {"width": 48, "height": 36}},
    "training": {"pretrain_iterations": 2, "e2e_iterations": 1, "window": 2},
    "evaluation": {"video_sequences": 1, "untrained": False},
    "run": {"threads": 1},
}


def _write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "perception.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("data, overrides, message", [
    ({"training": {"pretrain_iters": 3}}, [], "unknown key"),
    ({}, ["constraint.stifness=0.3"], "unknown key"),
    ({}, ["constraint.stiffness=2"], "stiffness"),
    ({"sequences": {"sources": ["jug"]}}, [], "sources"),
    ({"sequences": {"fills": [1.5]}}, [], "fills"),
])
def test_config_errors_are_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], data: dict,
                                        overrides: list[str], message: str) -> None:
    """Unknown keys, unknown --set paths and out-of-range values exit 2 with the key named, and write nothing."""
    args = ["perceive", "--config", str(_write(tmp_path, data)), "--out", str(tmp_path / "run"), "--no-progress"]
    for pair in overrides:
        args += ["--set", pair]
    assert cli.main(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_code_defaults_are_the_papers_schedule() -> None:
    """The defaults are the paper's: 48,000 + 3,500 Adam iterations at lr 1e-4, batch 4, 30-frame windows, 12 sequences."""
    config = from_dict(PerceptionConfig, yaml.safe_load((ROOT / "configs/perception/paper.yaml").read_text()))
    training = config.training
    assert (training.pretrain_iterations, training.e2e_iterations, training.learning_rate, training.pretrain_batch,
            training.window) == (48_000, 3_500, 1e-4, 4, 30)
    sequences = config.sequences
    assert len(sequences.sources) * len(sequences.fills) * len(sequences.tilt_rates) == 12
    with pytest.raises(ConfigError, match="window"):
        from_dict(PerceptionConfig, {"training": {"window": 0}})


def test_perceive_subprocess_writes_the_run_folder(tmp_path: Path) -> None:
    """A tiny perceive run (subprocess) writes config, metrics, curve, IOU table, video, checkpoint and summary."""
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "perceive", "--config", str(_write(tmp_path, TINY)),
                             "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=300,
                            cwd=ROOT, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    for name in ("config.yaml", "metrics.csv", "metrics.jsonl", "learning_curve.png", "iou.md", "iou.json",
                 "overlay.mp4", "summary.json", "checkpoints/perception.pt"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["iou"]) == {"open_loop", "closed_loop"}
    assert all(0.0 <= value <= 1.0 for value in summary["iou"].values())
    assert "| cup_90 | cup | 90 % |" in (out / "iou.md").read_text()
    phases = {json.loads(line)["phase"] for line in (out / "metrics.jsonl").read_text().splitlines()}
    assert phases == {"pretrain", "e2e"}
