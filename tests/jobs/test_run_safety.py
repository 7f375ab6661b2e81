"""What a job does never hurts a run: run folders are never mixed, damaged or stale files are clear errors (exit 2),
a diverged or all-skipped training says so (exit 1), and a full disk is said in words."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest

from spnets_gym import cli

TINY_POURING = ["--set", "env.scene=pouring", "--set", "env.preset=null", "--set", "env.obs_mode=state",
                "--set", "env.overrides={spacing: 0.02, target_grams_max: 200.0, episode_steps: 8}",
                "--set", "evaluation.quick=true", "--set", "evaluation.quick_steps=2", "--set", "evaluation.video=false"]
TINY_APG = ["--set", "algorithm.iterations=2", "--set", "algorithm.batch_size=1", "--set", "algorithm.horizon=2",
            "--set", "algorithm.start.max_advance=1", "--no-progress"]
TINY_BLOCK = ["--steps", "2", "--set", "block_particles=[3, 3, 3]", "--set", "image_width=32", "--set", "image_height=24",
              "--no-progress"]


def _main(argv: list[str], capsys) -> tuple[int, str]:
    code = cli.main(argv)
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished tiny APG run (read only: tests copy it before they damage it)."""
    out = tmp_path_factory.mktemp("trained") / "apg"
    assert cli.main(["train", "apg", "--out", str(out), *TINY_POURING, *TINY_APG]) == 0
    return out


def _copy(run: Path, tmp_path: Path) -> Path:
    import shutil

    copy = tmp_path / run.name
    shutil.copytree(run, copy)
    return copy


def test_a_non_empty_out_is_refused_unless_force_clears_it(tmp_path: Path, capsys) -> None:
    """A rerun into an old folder exits 2 before any work; --force removes the old run's files first, so no stale
    summary or report is left beside the new run; --resume with --force is a contradiction."""
    out = tmp_path / "block"
    assert _main(["simulate", "--out", str(out), *TINY_BLOCK], capsys)[0] == 0
    (out / "old_report.md").write_text("an earlier run's report")
    before = (out / "summary.json").read_text()
    code, err = _main(["simulate", "--out", str(out), *TINY_BLOCK], capsys)
    assert code == 2 and "not empty" in err and "--force" in err and (out / "summary.json").read_text() == before
    assert _main(["simulate", "--out", str(out), "--force", *TINY_BLOCK], capsys)[0] == 0
    assert not (out / "old_report.md").exists() and (out / "summary.json").is_file()
    code, err = _main(["train", "apg", "--out", str(out), "--resume", "--force"], capsys)
    assert code == 2 and "--force would replace it" in err


def test_out_device_and_set_mistakes_exit_2(tmp_path: Path, capsys) -> None:
    """--out naming a file or a path under one, --device meta and a --set value that is not YAML exit 2 naming it."""
    file = tmp_path / "a_file"
    file.write_text("x")
    for out in (file, file / "below"):
        code, err = _main(["simulate", "--out", str(out), *TINY_BLOCK], capsys)
        assert code == 2 and "is a file" in err and "Traceback" not in err
    code, err = _main(["simulate", "--out", str(tmp_path / "x"), "--device", "meta", *TINY_BLOCK], capsys)
    assert code == 2 and "cpu, cuda or mps" in err
    code, err = _main(["simulate", "--out", str(tmp_path / "x"), "--set", "block_particles=[", *TINY_BLOCK], capsys)
    assert code == 2 and "not a YAML value" in err
    assert not (tmp_path / "x").exists()


def test_resume_without_a_checkpoint_never_duplicates_rows(trained: Path, tmp_path: Path, capsys) -> None:
    """Metric rows but no checkpoint: --resume starts over and keeps one row per iteration, not twice as many."""
    run = _copy(trained, tmp_path)
    (run / "checkpoints" / "latest.pt").unlink()
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2
    assert _main(["train", "apg", "--out", str(run), "--resume", "--no-progress"], capsys)[0] == 0
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, 1]


@pytest.mark.parametrize("damage, needle", [
    ("truncate_checkpoint", "not a readable checkpoint"),
    ("empty_checkpoint", "not a readable checkpoint"),
    ("bad_config_yaml", "not valid YAML"),
    ("corrupt_metrics", "metrics.jsonl:1: not a JSON row"),
])
def test_damaged_run_files_are_usage_errors(trained: Path, tmp_path: Path, capsys, damage: str, needle: str) -> None:
    """A truncated or empty latest.pt, a malformed config.yaml, a corrupt metrics line: --resume (and evaluate
    --run where it reads the file) exit 2 naming the file, never a traceback."""
    run = _copy(trained, tmp_path)
    if damage == "truncate_checkpoint":
        data = (run / "checkpoints" / "latest.pt").read_bytes()
        (run / "checkpoints" / "latest.pt").write_bytes(data[: len(data) // 2])
    elif damage == "empty_checkpoint":
        (run / "checkpoints" / "latest.pt").write_bytes(b"")
    elif damage == "bad_config_yaml":
        (run / "config.yaml").write_text("trainer: apg\nenv: [unclosed\n")
    else:
        lines = (run / "metrics.jsonl").read_text().splitlines()
        (run / "metrics.jsonl").write_text("\n".join(["{oops", *lines[1:]]) + "\n")
    commands = [["train", "apg", "--out", str(run), "--resume", "--no-progress"]]
    if damage != "corrupt_metrics":
        commands.append(["evaluate", "--run", str(run), "--out", str(tmp_path / "eval"), "--no-progress"])
    for argv in commands:
        code, err = _main(argv, capsys)
        assert code == 2 and needle in err and "Traceback" not in err, (argv, err)


def test_evaluate_run_refuses_a_stale_checkpoint_and_another_env(trained: Path, tmp_path: Path, capsys) -> None:
    """evaluate --run checks that the checkpoint is the run's own (its settings equal config.yaml's) and refuses an
    env the network cannot take (another observation mode), naming the setting."""
    run = _copy(trained, tmp_path)
    code, err = _main(["evaluate", "--run", str(run), "--set", "env.obs_mode=pixels",
                       "--out", str(tmp_path / "e1")], capsys)
    assert code == 2 and "env.obs_mode" in err
    config = (run / "config.yaml").read_text()
    (run / "config.yaml").write_text(config.replace("learning_rate: 0.001", "learning_rate: 0.5"))
    code, err = _main(["evaluate", "--run", str(run), "--out", str(tmp_path / "e2")], capsys)
    assert code == 2 and "algorithm.learning_rate" in err and "earlier run" in err


def test_ppo_divergence_stops_with_a_clear_message_and_keeps_finite_files(tmp_path: Path, capsys) -> None:
    """learning_rate 1e9 makes PPO's weights NaN: the run stops with exit 1 and a message naming the divergence; no
    NaN model is written; the summary says where it diverged."""
    out = tmp_path / "ppo"
    code, err = _main(["train", "ppo", "--out", str(out), *TINY_POURING, "--no-progress",
                       "--set", "algorithm.total_timesteps=32", "--set", "algorithm.num_envs=2",
                       "--set", "algorithm.n_steps=4", "--set", "algorithm.batch_size=8", "--set", "algorithm.n_epochs=4",
                       "--set", "algorithm.learning_rate=1e9"], capsys)
    assert code == 1 and "diverged at" in err and "learning_rate" in err and "Traceback" not in err
    assert not (out / "checkpoints" / "model.zip").exists()
    assert json.loads((out / "summary.json").read_text())["diverged_at"] >= 8


def test_all_updates_skipped_is_said_and_fails(tmp_path: Path, monkeypatch, capsys) -> None:
    """An APG run whose every update was skipped (non-finite rewards) says so in its summary and exits 1."""
    from spnets_gym.envs.pouring import PouringTask

    original = PouringTask.rewards
    monkeypatch.setattr(PouringTask, "rewards", lambda self, state, control: original(self, state, control) * float("nan"))
    out = tmp_path / "apg"
    code, err = _main(["train", "apg", "--out", str(out), *TINY_POURING, *TINY_APG], capsys)
    summary = json.loads((out / "summary.json").read_text())
    assert code == 1 and "every update was skipped" in err
    assert summary["updates_skipped"] == summary["updates"] == 2 and "untrained" in summary["warning"]


def test_a_full_disk_is_said_in_words(tmp_path: Path, monkeypatch, capsys) -> None:
    """ENOSPC while a job writes exits 1 with a sentence about the disk, not a traceback."""
    from spnets_gym.jobs.rundir import RunDir

    def full(self, name, text):
        raise OSError(errno.ENOSPC, "No space left on device", str(self.path / name))

    monkeypatch.setattr(RunDir, "write_text", full)
    code, err = _main(["simulate", "--out", str(tmp_path / "x"), *TINY_BLOCK], capsys)
    assert code == 1 and "disk is full" in err and "Traceback" not in err


def test_a_truncated_sb3_model_is_a_usage_error(tmp_path: Path, capsys) -> None:
    """evaluate --run on a PPO run whose model.zip was cut short exits 2 naming the file."""
    out = tmp_path / "ppo"
    assert cli.main(["train", "ppo", "--out", str(out), *TINY_POURING, "--no-progress",
                     "--set", "algorithm.total_timesteps=8", "--set", "algorithm.num_envs=2",
                     "--set", "algorithm.n_steps=4", "--set", "algorithm.batch_size=8",
                     "--set", "algorithm.n_epochs=1"]) == 0
    model = out / "checkpoints" / "model.zip"
    model.write_bytes(model.read_bytes()[:100])
    code, err = _main(["evaluate", "--run", str(out), "--out", str(tmp_path / "eval"), "--no-progress"], capsys)
    assert code == 2 and "model.zip is not a readable SB3 model" in err and "Traceback" not in err
