"""``train.py sweep`` (Ray Tune) and ``train --seeds --engine ray`` on a local Ray, with tiny budgets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from spnets_gym.cli import main

BASE = {"trainer": "apg",
        "env": {"scene": "pouring", "obs_mode": "state", "overrides": {"spacing": 0.02, "target_grams_max": 200.0}},
        "algorithm": {"iterations": 3, "batch_size": 1, "horizon": 2, "eval_every": 1, "eval_steps": 3,
                      "start": {"max_advance": 2}},
        "evaluation": {"quick": True, "quick_steps": 3, "video": False},
        "run": {"threads": 1}}


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def _sweep(tmp_path: Path, **changes) -> Path:
    base = _write(tmp_path / "base.yaml", BASE)
    return _write(tmp_path / "sweep.yaml", {
        "base": str(base), "parameters": {"algorithm.learning_rate": {"grid": [1.0e-3, 1.0e-2]}},
        "metric": "mean_return", "scheduler": "asha", "grace_period": 1, **changes})


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module's tests (the commands use a running Ray as it is and leave it running)."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.ray
def test_a_two_trial_sweep_writes_its_table_and_a_run_folder_per_trial(tmp_path, local_ray) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "--config", str(_sweep(tmp_path)), "--out", str(out), "--no-progress"]) == 0
    record = json.loads((out / "sweep.json").read_text())
    trials = record["trials"]
    assert len(trials) == 2 and {t["values"]["algorithm.learning_rate"] for t in trials} == {1.0e-3, 1.0e-2}
    assert trials[0]["status"] == "ok" and all(t["status"] in ("ok", "stopped early (asha)") for t in trials)
    for trial in trials:  # each trial is a normal train run folder with its own values
        config = yaml.safe_load((out / trial["folder"] / "config.yaml").read_text())
        assert config["algorithm"]["learning_rate"] == trial["values"]["algorithm.learning_rate"]
        assert trial["history"], "the eval rows were reported to Tune as the trial trained"
    best = trials[0]
    summary = json.loads((out / best["folder"] / "summary.json").read_text())
    assert best["metric"] == pytest.approx(summary["sets"]["paper"]["mean_return"])
    assert "| rank | trial | algorithm.learning_rate | mean_return |" in (out / "sweep.md").read_text()
    assert (out / "sweep.png").stat().st_size > 0


@pytest.mark.ray
def test_seeds_on_ray_equal_seeds_one_after_another(tmp_path, local_ray) -> None:
    base = _write(tmp_path / "base.yaml", {**BASE, "algorithm": {**BASE["algorithm"], "eval_every": None}})
    scores = {}
    for engine in ("local", "ray"):
        out = tmp_path / engine
        assert main(["train", "apg", "--config", str(base), "--seeds", "0-1", "--engine", engine, "--out", str(out),
                     "--no-progress"]) == 0
        record = json.loads((out / "seeds.json").read_text())
        assert [run["status"] for run in record["runs"]] == ["ok", "ok"]
        scores[engine] = [run["scores"] for run in record["runs"]]
    assert scores["ray"] == scores["local"]


def test_without_ray_sweep_says_how_to_install_it(tmp_path, monkeypatch, capsys) -> None:
    from spnets_gym.jobs import ray_engine

    monkeypatch.setattr(ray_engine, "ray_available", lambda: False)
    assert main(["sweep", "--config", str(_sweep(tmp_path)), "--out", str(tmp_path / "s")]) == 2
    assert 'pip install "spnets-gym[ray]"' in capsys.readouterr().err
    base = _write(tmp_path / "base.yaml", BASE)
    assert main(["train", "apg", "--config", str(base), "--seeds", "0-1", "--engine", "ray",
                 "--out", str(tmp_path / "r")]) == 2
    assert "--engine ray runs on Ray, which is not installed" in capsys.readouterr().err
    assert not (tmp_path / "s").exists() and not (tmp_path / "r").exists()


def test_a_sweep_key_the_base_config_lacks_is_refused_before_ray(tmp_path, capsys) -> None:
    config = _sweep(tmp_path, parameters={"algorithm.learnin_rate": {"grid": [1.0e-3]}})
    assert main(["sweep", "--config", str(config), "--out", str(tmp_path / "s")]) == 2
    assert "learnin_rate" in capsys.readouterr().err
    bad_space = _sweep(tmp_path, parameters={"algorithm.learning_rate": {"loguniform": [0.0, 1.0]}})
    assert main(["sweep", "--config", str(bad_space), "--out", str(tmp_path / "s")]) == 2
    assert "bounds must be positive" in capsys.readouterr().err
    assert main(["train", "apg", "--engine", "ray"]) == 2
    assert "give --seeds" in capsys.readouterr().err


@pytest.mark.ray
def test_an_evaluation_over_jitter_seeds_merges_the_same_on_ray_as_one_after_another(tmp_path, local_ray) -> None:
    """``evaluate --seeds 0-1``: a run folder per seed, merged per figure; Ray gives the same files' numbers."""
    config = _write(tmp_path / "eval.yaml", {"env": BASE["env"], "policy": "scripted",
                                             "evaluation": {"quick": True, "quick_steps": 4, "video": False}})
    merged = {}
    for engine in ("local", "ray"):
        out = tmp_path / engine
        assert main(["evaluate", "--config", str(config), "--seeds", "0,1", "--engine", engine, "--out", str(out),
                     "--no-progress"]) == 0
        record = json.loads((out / "seeds.json").read_text())
        assert [run["status"] for run in record["runs"]] == ["ok", "ok"] and record["failed"] == []
        for seed in (0, 1):
            assert yaml.safe_load((out / f"seed_{seed}" / "config.yaml").read_text())["evaluation"]["seed"] == seed
            single = json.loads((out / f"seed_{seed}" / "summary.json").read_text())["sets"]["paper"]
            assert record["sets"]["paper"]["mean_return"]["seeds"][str(seed)] == single["mean_return"]
        stats = record["sets"]["paper"]["mean_return"]
        assert stats["median"] == pytest.approx(sum(stats["seeds"].values()) / 2)
        assert "| mean_return |" in (out / "seeds.md").read_text() and (out / "results.json").is_file()
        merged[engine] = {key: stats for key, stats in record["sets"]["paper"].items() if key != "seconds"}
    assert merged["ray"] == merged["local"]  # every figure but the wall-clock seconds


def test_the_shipped_sweep_configs_resolve_against_their_base_configs(monkeypatch) -> None:
    """Every configs/sweeps/*.yaml: each parameter's values and bounds resolve in its base config (no Ray run)."""
    from spnets_gym.jobs import ray_engine, sweep
    from spnets_gym.jobs.base import resolve_config
    from spnets_gym.config import read_yaml

    monkeypatch.setattr(ray_engine, "ray_available", lambda: True)
    monkeypatch.chdir(Path(__file__).resolve().parents[2])
    paths = sorted(Path("configs/sweeps").glob("*.yaml"))
    assert paths
    for path in paths:
        sweep.check(resolve_config(sweep.SweepConfig, read_yaml(path), source=path))


def _task(value: int) -> tuple[int, None]:
    if value == 1:
        raise RuntimeError("task one broke")
    if value == 2:
        raise KeyboardInterrupt
    return value * 10, None


def test_tasks_keep_the_others_results_when_one_fails_or_is_interrupted() -> None:
    """One engine contract: a task's error is its entry (the others still run), a Ctrl-C stops the rest; the job
    outcome of each entry; a usage error is raised."""
    from spnets_gym.config import ConfigError
    from spnets_gym.jobs.ray_engine import job_outcome, run_tasks

    entries = run_tasks(_task, [(0,), (1,), (3,), (2,), (4,)])
    assert entries[0] == (0, None) and entries[2] == (30, None)
    assert isinstance(entries[1], RuntimeError) and all(isinstance(e, KeyboardInterrupt) for e in entries[3:])
    assert [job_outcome(e) for e in entries] == [(0, None), (None, "RuntimeError: task one broke"), (30, None),
                                                 (130, None), (130, None)]
    with pytest.raises(ConfigError, match="bad key"):
        job_outcome(ConfigError("bad key"))


def test_sweep_and_engine_settings_that_cannot_work_are_refused(tmp_path, capsys) -> None:
    from spnets_gym.jobs.sweep import SweepConfig

    with pytest.raises(ValueError, match="asha compares trials as they report while training"):
        SweepConfig(base="x.yaml", command="evaluate", scheduler="asha")
    no_eval = _write(tmp_path / "quiet.yaml", {**BASE, "algorithm": {**BASE["algorithm"], "eval_every": None}})
    config = _write(tmp_path / "sweep.yaml", {"base": str(no_eval), "scheduler": "asha",
                                              "parameters": {"algorithm.learning_rate": {"grid": [1.0e-3]}}})
    assert main(["sweep", "--config", str(config), "--out", str(tmp_path / "s")]) == 2
    assert "asha needs the training trials to report as they train" in capsys.readouterr().err
    assert main(["train", "apg", "--seeds", "0-1", "--cpus-per-seed", "2", "--out", str(tmp_path / "t")]) == 2
    assert "--cpus-per-seed set how Ray runs the seeds: add --engine ray" in capsys.readouterr().err
