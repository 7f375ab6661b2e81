"""The command line, run as a subprocess with a tiny budget."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from spnets_gym import cli

ROOT = Path(__file__).resolve().parents[1]


def test_simulate_writes_picture_video_and_metrics(tmp_path) -> None:
    """`train.py simulate` with a small block writes a readable PNG, MP4, CSV and summary."""
    config = tmp_path / "tiny.yaml"
    config.write_text("block_particles: [4, 4, 4]\nblock_origin: [0.1, 0.3, 0.1]\nbox_size: [0.5, 0.6, 0.4]\n"
                      "steps: 6\nframe_every: 2\nimage_width: 160\nimage_height: 120\n")
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "simulate", "--config", str(config),
                             "--out", str(out), "--no-progress"], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["particles"] == 64 and summary["finite"] and summary["inside_box"]
    image = cv2.imread(str(out / "final.png"))
    assert image.shape == (120, 160, 3)
    video = cv2.VideoCapture(str(out / "falling_block.mp4"))
    frames = 0
    while video.read()[0]:
        frames += 1
    assert frames == 4  # the initial frame + steps 2, 4, 6
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,") and len(rows) == 4
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 3
    assert "block_particles:" in (out / "config.yaml").read_text() and "64 particles" in (out / "log.txt").read_text()


def test_bad_config_key_is_a_clear_error(tmp_path) -> None:
    """An unknown key exits with status 2 and names the key on stderr."""
    config = tmp_path / "bad.yaml"
    config.write_text("stepss: 3\n")
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "simulate", "--config", str(config),
                             "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2
    assert "stepss" in result.stderr


def test_scene_preview_writes_video_and_metrics(tmp_path) -> None:
    """`python -m spnets_gym preview pouring --out X.gif` writes that video with X.json beside it and prints the
    scene's metrics; a missing scene config is a usage error."""
    out = tmp_path / "pouring.gif"
    result = subprocess.run([sys.executable, "-m", "spnets_gym", "preview", "pouring", "--out", str(out), "--steps", "6",
                             "--every", "3", "--no-progress"], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["steps"] == 6 and summary["metrics"]["grams_in_cup"] > 0
    assert out.stat().st_size > 0 and out.with_suffix(".json").exists()
    bad = subprocess.run([sys.executable, "-m", "spnets_gym", "preview", "pouring", "--out", str(out),
                          "--config", str(tmp_path / "missing.yaml")], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "not found" in bad.stderr


def test_bad_arguments_exit_with_status_2(tmp_path) -> None:
    """--steps 0 and a video path with an unknown suffix are clear errors (status 2), not tracebacks."""
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "simulate", "--steps", "0",
                             "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and "steps" in result.stderr and "Traceback" not in result.stderr
    result = subprocess.run([sys.executable, "-m", "spnets_gym", "preview", "plate", "--out", str(tmp_path / "x.avi")],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and ".mp4 or .gif" in result.stderr


def test_identify_writes_plot_table_and_metrics(tmp_path) -> None:
    """`train.py identify` on the tiny config writes the error plot, the final-error table, history CSV and JSON."""
    import yaml

    config = yaml.safe_load((ROOT / "configs/identify/tiny.yaml").read_text())
    config["cache_dir"] = str(tmp_path / "cache")
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(config))
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "identify", "--config", str(path), "--out", str(out),
                             "--iterations", "3", "--no-progress"], check=False, capture_output=True, text=True,
                            cwd=ROOT)
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert [run["loss"] for run in summary["runs"]] == ["l1", "projection"]
    assert all(run["iterations"] == 3 and run["truth"] == {"viscosity": 60.0} for run in summary["runs"])
    assert cv2.imread(str(out / "errors.png")) is not None
    assert (out / "final_errors.md").read_text().startswith("| seq | loss |")
    rows = (out / "history.csv").read_text().strip().splitlines()
    assert rows[0].startswith("sequence,loss,iteration") and len(rows) == 1 + 2 * 4
    assert len((out / "history.jsonl").read_text().splitlines()) == 2 * 4
    assert "l1 seq 0: viscosity" in (out / "log.txt").read_text()
    assert list((tmp_path / "cache").glob("ladle-*.npz"))


def test_identify_bad_arguments_exit_with_status_2(tmp_path) -> None:
    """A negative --iterations or an unknown config key is a clear error (status 2), not a traceback."""
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "identify", "--config",
                             str(ROOT / "configs/identify/tiny.yaml"), "--iterations", "-1",
                             "--out", str(tmp_path / "run")], check=False, capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and "iterations" in result.stderr and "Traceback" not in result.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("learning_rat: 0.1\n")
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "identify", "--config", str(bad),
                             "--out", str(tmp_path / "run")], check=False, capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and "learning_rat" in result.stderr


def test_preview_is_a_train_py_sub_command(tmp_path, capsys) -> None:
    """`train.py preview pouring --out FOLDER` writes a run folder: the video, per-frame metrics, config, summary
    and log, and prints the summary as JSON on stdout."""
    out = tmp_path / "preview"
    code = cli.main(["preview", "pouring", "--out", str(out), "--steps", "4", "--every", "2", "--format", "gif",
                     "--no-progress"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 4 and summary["video"] == str(out / "pouring.gif")
    assert {p.name for p in out.iterdir()} >= {"pouring.gif", "metrics.csv", "metrics.jsonl", "config.yaml",
                                               "summary.json", "log.txt"}
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,time_s,") and "grams_in_cup" in rows[0] and len(rows) == 1 + 3  # steps 0, 2, 4
    assert "scene: pouring" in (out / "config.yaml").read_text()


def test_usage_errors_exit_2_naming_the_problem(tmp_path, capsys) -> None:
    """A bad config key, a missing config file, an unknown device or scene, and a late ConfigError exit with 2
    and a one-line message naming the culprit."""
    bad = tmp_path / "bad.yaml"
    bad.write_text("block_particles: [2, 2, 2]\nframe_evry: 3\n")
    cases = [(["simulate", "--config", str(bad)], "frame_evry"),
             (["identify", "--config", str(tmp_path / "missing.yaml")], "not found"),
             (["simulate", "--device", "gpu0"], "'gpu0'"),
             (["preview", "nosuch"], "unknown scene 'nosuch'")]
    for argv, expected in cases:
        assert cli.main([*argv, "--out", str(tmp_path / "run")]) == 2, argv
        err = capsys.readouterr().err
        assert expected in err and "Traceback" not in err, (argv, err)


def test_unexpected_errors_are_not_usage_errors(tmp_path, monkeypatch, capsys) -> None:
    """A RuntimeError (or a ValueError) raised by the job itself propagates instead of becoming exit 2, while a
    ConfigError raised by the job is still a usage error."""
    import spnets_gym.jobs.simulate

    argv = ["simulate", "--steps", "2", "--out", str(tmp_path / "run"), "--force", "--no-progress"]
    for error in (RuntimeError("boom: a real bug"), ValueError("a bug deep inside")):
        def broken(*args, error=error, **kwargs):
            raise error

        monkeypatch.setattr(spnets_gym.jobs.simulate, "run_falling_block", broken)
        with pytest.raises(type(error), match=str(error)):
            cli.main(argv)

    def late(*args, **kwargs):
        raise cli.ConfigError("physics.gravity: expected a list")

    monkeypatch.setattr(spnets_gym.jobs.simulate, "run_falling_block", late)
    assert cli.main(argv) == 2 and "physics.gravity" in capsys.readouterr().err


def test_a_crash_exits_1_with_its_traceback(tmp_path) -> None:
    """Run as a program, a RuntimeError inside a command exits with status 1 and prints its traceback."""
    script = ("import sys, spnets_gym.jobs.simulate as s\n"
              "def boom(*a, **k):\n    raise RuntimeError('boom: a real bug')\n"
              "s.run_falling_block = boom\n"
              "from spnets_gym.cli import main\n"
              f"sys.exit(main(['simulate', '--steps', '2', '--out', {str(tmp_path / 'run')!r}]))\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 1
    assert "Traceback" in result.stderr and "RuntimeError: boom: a real bug" in result.stderr


def test_evaluate_quick_mpc_writes_its_run_folder(tmp_path: Path) -> None:
    """``train.py evaluate --policy mpc --quick`` runs as a subprocess and writes tables, plot, video, metrics."""
    out = tmp_path / "plate_mpc"
    result = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "evaluate", "--policy", "mpc", "--config",
         str(ROOT / "configs/control/plate.yaml"), "--quick", "--out", str(out), "--no-progress",
         "--set", "evaluation.quick_steps=3", "--set", "mpc.horizon=2", "--set", "env.preset=null",
         "--set", "env.overrides={resolution: 0.5}"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    for name in ("plate_paper.md", "plate_paper.json", "plate_paper.png", "plate_paper.mp4", "metrics.csv",
                 "summary.json", "config.yaml"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sets"]["paper"]["episodes"] == 2 and summary["policy"] == "mpc"
    assert "target bowl" in (out / "plate_paper.md").read_text()


def test_evaluate_usage_errors_exit_2(tmp_path: Path) -> None:
    """An unknown policy, a bad --set path or a clockwise set on plate exit 2 naming the problem, before any work."""
    cases = [(["--policy", "dqn"], "dqn"), (["--set", "mpc.horizn=3"], "horizn"), (["--set", "mpc"], "KEY=VALUE"),
             (["--scene", "plate", "--set", "evaluation.sets=[clockwise]"], "clockwise")]
    for extra, needle in cases:
        result = subprocess.run([sys.executable, str(ROOT / "train.py"), "evaluate", "--out", str(tmp_path / "x"),
                                 *extra], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert result.returncode == 2 and needle in result.stderr, (extra, result.stderr)
    assert not (tmp_path / "x").exists()


TINY_POURING = ["--set", "env.scene=pouring", "--set", "env.preset=null", "--set", "env.obs_mode=state",
                "--set", "env.overrides={spacing: 0.02, target_grams_max: 200.0, episode_steps: 8}",
                "--set", "evaluation.quick=true", "--set", "evaluation.quick_steps=3"]


def _train(algorithm: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "train.py"), "train", algorithm, "--out", str(out), "--no-progress",
                           *TINY_POURING, *extra], capture_output=True, text=True, timeout=600, cwd=ROOT)


def test_train_apg_writes_its_run_and_evaluate_run_reads_it(tmp_path: Path) -> None:
    """``train.py train apg`` writes config, metrics, checkpoint, learning curve, evaluation table and video;
    ``train.py evaluate --run`` rebuilds the trained network from the run and evaluates it on the run's scene."""
    out = tmp_path / "apg"
    result = _train("apg", out, "--set", "algorithm.iterations=2", "--set", "algorithm.batch_size=1",
                    "--set", "algorithm.horizon=2", "--set", "algorithm.start.max_advance=2")
    assert result.returncode == 0, result.stderr
    for name in ("config.yaml", "metrics.csv", "metrics.jsonl", "checkpoints/latest.pt", "learning_curve.png",
                 "pouring_paper.md", "pouring_paper.mp4", "eval.csv", "summary.json", "log.txt"):
        assert (out / name).is_file(), name
    assert (out / "config.yaml").read_text().startswith("trainer: apg")
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 2
    evaluated = subprocess.run([sys.executable, str(ROOT / "train.py"), "evaluate", "--run", str(out), "--quick",
                                "--no-progress", "--set", "evaluation.quick_steps=2", "--set", "evaluation.video=false"],
                               capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert evaluated.returncode == 0, evaluated.stderr
    summary = json.loads((out / "evaluate" / "summary.json").read_text())
    assert summary["policy"] == "apg" and summary["scene"] == "pouring" and summary["sets"]["paper"]["episodes"] == 2


@pytest.mark.parametrize("algorithm, extra", [
    ("ppo", ["--set", "algorithm.n_steps=4", "--set", "algorithm.batch_size=8", "--set", "algorithm.n_epochs=1"]),
    ("sac", ["--set", "algorithm.learning_starts=4", "--set", "algorithm.batch_size=8", "--set", "algorithm.log_every=8",
             "--set", "algorithm.buffer_size=64"]),
])
def test_train_sb3_writes_its_run(tmp_path: Path, algorithm: str, extra: list[str]) -> None:
    """``train.py train ppo|sac`` (MlpPolicy on the state vector, 2 batched copies) writes metrics, model, curve,
    report; ``--resume`` with a changed ``num_envs`` exits 2 naming it and leaves ``config.yaml`` alone."""
    out = tmp_path / algorithm
    result = _train(algorithm, out, "--set", "algorithm.total_timesteps=16", "--set", "algorithm.num_envs=2",
                    "--set", "evaluation.video=false", *extra)
    assert result.returncode == 0, result.stderr
    for name in ("config.yaml", "metrics.csv", "checkpoints/model.zip", "learning_curve.png", "pouring_paper.md",
                 "summary.json"):
        assert (out / name).is_file(), name
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows and rows[-1]["timesteps"] == 16 and json.loads(result.stdout.split("\nwrote")[0])["trainer"] == algorithm
    config = (out / "config.yaml").read_text()
    resumed = _train(algorithm, out, "--resume", "--set", "algorithm.num_envs=3")
    assert resumed.returncode == 2 and "algorithm.num_envs is 3" in resumed.stderr, resumed.stderr
    assert (out / "config.yaml").read_text() == config  # the refused setting was not written


def test_train_usage_errors_exit_2(tmp_path: Path, capsys) -> None:
    """An unknown algorithm, config key, scene override or malformed --set, and --resume without a run, exit 2 before any work."""
    out = ["--out", str(tmp_path / "x")]
    cases = [(["dqn", *out], "dqn"), (["apg", *out, "--set", "algorithm.iteratons=3"], "iteratons"),
             (["ppo", *out, "--set", "env.overrides={resolutoin: 2}"], "resolutoin"),
             (["sac", *out, "--set", "algorithm"], "KEY=VALUE"), (["apg", "--resume"], "--out"),
             (["apg", "--resume", *out], "no run at"), (["apg", *out, "--config", str(tmp_path / "no.yaml")], "not found")]
    for extra, needle in cases:
        assert cli.main(["train", *extra]) == 2, extra
        assert needle in capsys.readouterr().err, extra
    untrained = tmp_path / "untrained"  # a run folder whose trainer has not checkpointed yet
    untrained.mkdir()
    (untrained / "config.yaml").write_text("trainer: apg\n")
    assert cli.main(["evaluate", "--run", str(untrained), "--out", str(tmp_path / "x")]) == 2
    assert "no trained policy" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_train_presets_resolve_and_ctrl_c_exits_130(tmp_path: Path, monkeypatch, capsys) -> None:
    """Every configs/train preset resolves (env preset found, keys known); Ctrl-C during training exits with 130."""
    from spnets_gym.config import read_yaml
    from spnets_gym.jobs import train
    from spnets_gym.jobs.base import resolve_config

    monkeypatch.chdir(ROOT)
    presets = sorted((ROOT / "configs/train").glob("*.yaml"))
    assert {p.stem for p in presets} >= {"catching_apg", "catching_apg_quick", "catching_ppo", "catching_sac"}
    for path in presets:  # <scene>_<algorithm>[_variant].yaml
        scene, algorithm = path.stem.split("_")[:2]
        config = resolve_config(train.TrainConfig, read_yaml(path))
        assert config.env.scene == scene and config.trainer == algorithm
        assert config.env.obs_mode == ("pixels" if scene == "catching" else "state")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "train_in_run", interrupted)
    assert cli.main(["train", "apg", "--out", str(tmp_path / "run"), "--no-progress"]) == 130
    assert "checkpoint" in capsys.readouterr().err
