"""spnets_gym.jobs.rundir.RunDir: the one helper that owns a run's output folder."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from spnets_gym.config import ConfigError
from spnets_gym.jobs.rundir import RunDir, as_run_dir, run_name


@dataclass(frozen=True)
class Inner:
    rate: float = 0.1


@dataclass(frozen=True)
class Trainer:
    iterations: int = 3
    sizes: tuple[int, ...] = (4, 8)
    inner: Inner = field(default_factory=Inner)


def test_config_round_trips_through_yaml(tmp_path: Path) -> None:
    """The resolved config is written as YAML and read back as the same dataclass, whole or by section."""
    config = Trainer(iterations=7, inner=Inner(rate=0.5))
    with RunDir.create(tmp_path / "a", config=config, console=False) as run:
        assert run.read_config(Trainer) == config
        assert run.read_config() == {"iterations": 7, "sizes": [4, 8], "inner": {"rate": 0.5}}
    with RunDir.create(tmp_path / "b", config={"env": {"name": "pouring"}, "trainer": config}, console=False) as run:
        assert run.read_config(Trainer, section="trainer") == config
        with pytest.raises(ConfigError, match="no section 'eval'"):
            run.read_config(Trainer, section="eval")
    (tmp_path / "b" / "config.yaml").write_text("trainer:\n  iteratons: 3\n")
    with RunDir.open(tmp_path / "b", console=False) as run, pytest.raises(ConfigError, match="iteratons"):
        run.read_config(Trainer, section="trainer")


def test_metrics_rows_go_to_jsonl_and_csv(tmp_path: Path) -> None:
    """Rows are appended to JSONL and CSV; a new key widens the CSV header, a missing one is an empty cell,
    NumPy and tensor scalars are converted and anything else is an error naming the key."""
    with RunDir.create(tmp_path, console=False) as run:
        run.log_metrics({"iteration": 0, "loss": np.float32(0.5)})
        run.log_metrics({"iteration": 1, "loss": torch.tensor(0.25)})
        run.log_metrics({"iteration": 2, "eval/return": 3.0})  # new key, no loss
        run.log_metrics({"iteration": 3, "loss": float("nan"), "eval/return": None})
        with pytest.raises(ValueError, match="'weights' must be a scalar"):
            run.log_metrics({"weights": np.zeros(3)})
        with pytest.raises(ValueError, match="'policy' must be a number"):
            run.log_metrics({"policy": object()})
        rows = run.read_metrics()
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3] and rows[1]["loss"] == 0.25 and np.isnan(rows[3]["loss"])
    assert (tmp_path / "metrics.csv").read_text().splitlines() == [
        "iteration,loss,eval/return", "0,0.5,", "1,0.25,", "2,,3.0", "3,nan,"]
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 4


def test_resume_appends_truncates_and_skips_a_torn_line(tmp_path: Path) -> None:
    """open() appends to the existing streams, truncate_metrics rewinds them to a checkpoint's row count,
    a torn last JSONL line is skipped, and create(force=True) on the same folder starts it afresh."""
    with RunDir.create(tmp_path, console=False) as run:
        for it in range(3):
            run.log_metrics({"it": it}, stream="history")
    with (tmp_path / "history.jsonl").open("a") as handle:
        handle.write('{"it": 3, "lo')  # a crash mid-write
    with RunDir.open(tmp_path, console=False) as run:
        assert run.row_count("history") == 3
        run.log_metrics({"it": 3, "extra": 1}, stream="history")
        assert [r["it"] for r in run.read_metrics("history")] == [0, 1, 2, 3]
        run.truncate_metrics(2, stream="history")
        run.log_metrics({"it": 2}, stream="history")
        with pytest.raises(ValueError, match=r"\[0, 3\]"):
            run.truncate_metrics(4, stream="history")
    assert (tmp_path / "history.csv").read_text().splitlines() == ["it", "0", "1", "2"]
    with RunDir.create(tmp_path, console=False, force=True) as run:
        assert not run.resumed
        run.log_metrics({"it": 0}, stream="history")
        assert run.read_metrics("history") == [{"it": 0}]
    with RunDir.open(tmp_path, console=False) as run:
        assert run.resumed
    with pytest.raises(FileNotFoundError, match="no run folder"):
        RunDir.open(tmp_path / "missing")


def test_summary_checkpoints_and_paths(tmp_path: Path) -> None:
    """Summary and checkpoints are written atomically and read back; plots and videos sit at the top level,
    checkpoints in checkpoints/; missing files are FileNotFoundErrors."""
    with RunDir.create(name=run_name("pouring", "apg", 0), root=tmp_path, console=False) as run:
        assert run.path.parent == tmp_path and run.name.startswith("pouring__apg__0__")
        with pytest.raises(FileNotFoundError, match="summary"):
            run.read_summary()
        run.write_summary({"loss": 0.5, "files": {"plot": "loss.png"}})
        assert run.read_summary()["loss"] == 0.5
        assert run.plot_path("loss.png") == run.path / "loss.png" and run.video_path("a.mp4") == run.path / "a.mp4"
        assert not run.has_checkpoint()
        path = run.save_checkpoint({"iteration": 4, "weights": torch.arange(3.0), "metrics_rows": 5})
        assert path == run.path / "checkpoints" / "latest.pt" and run.has_checkpoint()
        state = run.load_checkpoint()
        assert state["iteration"] == 4 and torch.equal(state["weights"], torch.arange(3.0))
        with pytest.raises(FileNotFoundError, match="best"):
            run.load_checkpoint("best")
        leftovers = [p.name for p in run.path.rglob("*") if ".tmp" in p.name]
    assert not leftovers
    with pytest.raises(ValueError, match="out= or a plain folder name="):
        RunDir.create(root=tmp_path)


def test_log_goes_to_log_txt_and_the_console(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The run's logger and every spnets_gym.* module logger write to log.txt and stderr (not stdout) while the
    run is open, and not after it is closed (nor after a create() that failed)."""
    with RunDir.create(tmp_path) as run:
        run.logger.info("hello from the run")
        logging.getLogger("spnets_gym.identify").info("hello from a module")
    logging.getLogger("spnets_gym.identify").warning("after close")
    log = (tmp_path / "log.txt").read_text()
    assert "hello from the run" in log and "hello from a module" in log and "after close" not in log
    captured = capsys.readouterr()
    assert "hello from the run" in captured.err and captured.out == ""
    with pytest.raises(yaml.YAMLError):  # a config YAML cannot hold: the half-made run lets go of its handlers
        RunDir.create(tmp_path / "bad", config={"policy": object()})
    assert not [h for h in logging.getLogger("spnets_gym").handlers if getattr(h, "_spnets_gym_console", False)]


def test_as_run_dir_accepts_a_path_or_an_open_run(tmp_path: Path) -> None:
    """Jobs take a folder (a run is created and closed) or an open RunDir (left open for the caller)."""
    with as_run_dir(tmp_path / "x", config=Inner(), console=False) as run:
        run.write_json("extra.json", {"a": 1})
    assert json.loads((tmp_path / "x" / "extra.json").read_text()) == {"a": 1}
    with RunDir.create(tmp_path / "y", console=False) as outer:
        with as_run_dir(outer, config=Inner(rate=2.0)) as inner:
            assert inner is outer
        outer.logger.info("still open")
        assert outer.read_config(Inner) == Inner(rate=2.0)
    assert "still open" in (tmp_path / "y" / "log.txt").read_text()


def test_a_new_run_never_mixes_with_an_earlier_one(tmp_path: Path) -> None:
    """A folder holding files is refused without force; force clears every earlier file first; a folder of
    someone else's files is never cleared; a file (or a path under one) as the folder is refused."""
    from spnets_gym.jobs.rundir import RunFolderError

    with RunDir.create(tmp_path / "run", config={"a": 1}, console=False) as run:
        run.write_summary({"old": True})
        run.write_text("old_report.md", "old")
    with pytest.raises(RunFolderError, match="not empty.*--resume.*--force"):
        RunDir.create(tmp_path / "run", console=False)
    with RunDir.create(tmp_path / "run", config={"a": 2}, console=False, force=True):
        pass
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["config.yaml", "log.txt"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    with pytest.raises(RunFolderError, match="holds no run"):
        RunDir.create(tmp_path / "mine", console=False, force=True)
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "file", tmp_path / "file" / "below"):
        with pytest.raises(RunFolderError, match="is a file"):
            RunDir.create(out, console=False)


def test_two_processes_never_share_a_run_folder(tmp_path: Path) -> None:
    """A live process's run.lock refuses another process (naming its pid); a lock whose process is gone is taken
    over; the lock goes when the run closes; one process may open its own run twice."""
    import json
    import os
    import subprocess
    import sys

    from spnets_gym.jobs.rundir import LOCK, RunFolderError

    folder = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\n"
        "from spnets_gym.jobs.rundir import RunDir\n"
        f"run = RunDir.create({str(folder)!r}, console=False)\n"
        "print('ready', flush=True)\n"
        "time.sleep(60)\n")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(RunFolderError, match=f"in use by process {holder.pid}"):
            RunDir.open(folder, console=False)
    finally:
        holder.kill()
        holder.wait()
    assert json.loads((folder / LOCK).read_text())["pid"] == holder.pid  # killed: its lock stayed behind, stale
    with RunDir.open(folder, console=False) as run:
        assert json.loads((folder / LOCK).read_text())["pid"] == os.getpid()
        with RunDir.open(folder, console=False):  # the same process: allowed
            pass
        assert (folder / LOCK).exists()  # still held by the outer run
        run.log_metrics({"x": 1})
    assert not (folder / LOCK).exists()


def test_damaged_files_are_clear_errors_and_stale_temporaries_go(tmp_path: Path) -> None:
    """A truncated checkpoint and a corrupt metrics line are RunFolderErrors naming the file; the temporary
    file of a killed write (its pid gone) is removed when the folder is opened, one of a live process is not."""
    import os

    from spnets_gym.jobs.rundir import RunFolderError

    with RunDir.create(tmp_path, console=False) as run:
        run.save_checkpoint({"iteration": 3})
        for it in range(3):
            run.log_metrics({"it": it})
    (tmp_path / "checkpoints" / "latest.pt").write_bytes(b"PK\x03\x04 truncated")
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    (tmp_path / "metrics.jsonl").write_text("\n".join([lines[0], "{not json", lines[2]]) + "\n")
    dead = tmp_path / "checkpoints" / ".latest.pt.999999.0123456789ab.tmp"
    alive = tmp_path / f".summary.json.{os.getpid()}.0123456789ab.tmp"
    dead.write_text("torn")
    alive.write_text("being written")
    with RunDir.open(tmp_path, console=False) as run:
        assert not dead.exists() and alive.exists()
        with pytest.raises(RunFolderError, match="latest.pt is not a readable checkpoint"):
            run.load_checkpoint()
        with pytest.raises(RunFolderError, match="metrics.jsonl:2: not a JSON row"):
            run.read_metrics()


def test_metric_rows_are_tensorboard_events(tmp_path: Path) -> None:
    """Every numeric metric becomes a TensorBoard scalar at the row's iteration (other streams prefixed by name)."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    with RunDir.create(tmp_path, console=False) as run:
        for it in range(3):
            run.log_metrics({"iteration": it, "train/loss": 1.0 / (it + 1), "note": "text", "ok": True})
        run.log_metrics({"eval/return": -2.0}, stream="eval")
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert sorted(events.Tags()["scalars"]) == ["eval/eval/return", "train/loss"]
    assert [(e.step, round(e.value, 4)) for e in events.Scalars("train/loss")] == [(0, 1.0), (1, 0.5), (2, 0.3333)]
    assert [e.step for e in events.Scalars("eval/eval/return")] == [0]
