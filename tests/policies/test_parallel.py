"""Data-parallel APG over 2 gloo ranks on this machine: the same parameters as one process with the union batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from spnets_gym.envs.pouring import PouringTask
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.apg import APGConfig, CriticConfig, StartConfig, train_apg
from spnets_gym.policies.networks import NetworkConfig
from spnets_gym.policies.parallel import DataParallel, shard_range

TINY = {"spacing": 0.02, "target_grams_max": 200.0, "episode_steps": 5}
SPEC = EnvSpec(scene="pouring", overrides=TINY, obs_mode="state")
# Everything that must agree across ranks at once: fresh starts replacing the ended episodes (source: continue),
# action noise, the observation standardisation and a critic.
CONFIG = APGConfig(iterations=3, batch_size=4, horizon=3, discount=0.9, learning_rate=1e-2, action_noise=0.2,
                   batch_shards=2, checkpoint_every=2,
                   start=StartConfig(source="continue", max_advance=2, variation={"target_grams": 150.0}),
                   critic=CriticConfig(hidden=(8,), updates=2, minibatches=1),
                   network=NetworkConfig(normalize_observations=True))
ROOT = Path(__file__).resolve().parents[2]


def _nan_on_rank_one_at_iteration_one(rank: int) -> None:
    """Rank 1's rewards are NaN in its second rollout (iteration 1): every rank must skip that update."""
    original, calls = PouringTask.rewards, {"n": 0}

    def rewards(self, state, control):
        calls["n"] += 1
        value = original(self, state, control)
        return value * float("nan") if rank == 1 and CONFIG.horizon < calls["n"] <= 2 * CONFIG.horizon else value

    PouringTask.rewards = rewards


def _worker(rank: int, world_size: int, init_file: str, out: str) -> None:
    from spnets_gym.physics import set_threads

    set_threads(1)
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size)
    try:
        parallel = DataParallel(rank=rank, world_size=world_size)
        checkpoints: list[dict] = []
        policy, state, rows = train_apg(SPEC, CONFIG, parallel=parallel, on_checkpoint=checkpoints.append)
        _nan_on_rank_one_at_iteration_one(rank)
        skipped, _, skipped_rows = train_apg(SPEC, replace(CONFIG, critic=None), parallel=parallel)
        # A gradient on one rank only is averaged with zeros; a parameter without one anywhere keeps none.
        used, unused = torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(2))
        used.grad = torch.full((2,), 4.0) if rank == 0 else None
        values = parallel.all_reduce_gradients([used, unused], [float(rank)])
        reduced = {"used": used.grad.tolist(), "unused": unused.grad, "values": values}
        torch.save({"policy": policy.network.state_dict(), "state": state, "rows": rows, "checkpoints": checkpoints,
                    "skipped": skipped.network.state_dict(), "skipped_rows": skipped_rows, "reduced": reduced},
                   Path(out) / f"rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory) -> list[dict]:
    folder = tmp_path_factory.mktemp("ranks")
    mp.spawn(_worker, args=(2, str(folder / "init"), str(folder)), nprocs=2, join=True)
    return [torch.load(folder / f"rank{r}.pt", weights_only=False) for r in range(2)]


def _assert_close(a: dict, b: dict, **tolerance) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], **tolerance, msg=lambda m: f"{key}: {m}")


def test_two_ranks_equal_one_process_with_the_union_batch(two_ranks) -> None:
    """After 3 iterations the ranks hold identical parameters, equal to one process that simulates both shards
    (float32 round-off); the rows, the critic and the carried episodes agree too."""
    ranks = two_ranks
    _assert_close(ranks[0]["policy"], ranks[1]["policy"], rtol=0, atol=0)  # one all-reduce: bit-equal ranks
    policy, state, rows = train_apg(SPEC, CONFIG)  # one process, both shards
    _assert_close(ranks[0]["policy"], policy.network.state_dict(), rtol=1e-4, atol=1e-6)
    _assert_close(ranks[0]["state"]["critic"]["net"], state["critic"]["net"], rtol=1e-4, atol=1e-6)
    _assert_close(ranks[0]["state"]["critic"]["target"], ranks[1]["state"]["critic"]["target"], rtol=0, atol=0)
    _assert_close(ranks[0]["state"]["policy"], ranks[1]["state"]["policy"], rtol=0, atol=0)  # normaliser too
    carried, union = ranks[0]["state"]["carried"], state["carried"]
    assert carried["ended"].tolist() == union["ended"].tolist()
    torch.testing.assert_close(carried["state"]["positions"], union["state"]["positions"], rtol=1e-4, atol=1e-6)
    assert [r["iteration"] for r in ranks[0]["rows"]] == [0, 1, 2] and ranks[1]["rows"] == []
    assert [r["train/loss"] for r in ranks[0]["rows"]] == pytest.approx([r["train/loss"] for r in rows], rel=1e-4)
    assert [r["train/critic_loss"] for r in ranks[0]["rows"]] == pytest.approx(
        [r["train/critic_loss"] for r in rows], rel=1e-4)
    assert len(ranks[0]["checkpoints"]) == 1 and ranks[1]["checkpoints"] == []  # only rank 0 hands them over
    # The shards are the random streams: the same B in one shard starts elsewhere and trains another policy.
    one, two = (train_apg(SPEC, replace(CONFIG, batch_shards=k, iterations=1))[0].network.state_dict() for k in (1, 2))
    assert any(bool(one[key].ne(two[key]).any()) for key in one)


def test_a_non_finite_loss_on_one_rank_skips_the_update_on_every_rank(two_ranks) -> None:
    """Rank 1's NaN in iteration 1 makes both ranks skip it (no hang), and they stay equal afterwards."""
    for rank in two_ranks:
        assert [r["train/skipped"] for r in rank["skipped_rows"]] == ([False, True, False] if rank is two_ranks[0]
                                                                       else [])
    _assert_close(two_ranks[0]["skipped"], two_ranks[1]["skipped"], rtol=0, atol=0)


def test_missing_gradients_average_as_zero_and_stay_missing_where_no_rank_has_one(two_ranks) -> None:
    for rank in two_ranks:
        assert rank["reduced"] == {"used": [2.0, 2.0], "unused": None, "values": [0.5]}


def test_a_batch_that_does_not_split_is_refused_before_any_work() -> None:
    with pytest.raises(ValueError, match="multiple of the world size"):
        shard_range(3, 0, 2)
    with pytest.raises(ValueError, match="batch_size .4. must be a multiple of the 3 ranks"):
        train_apg(SPEC, replace(CONFIG, batch_shards=None), parallel=DataParallel(rank=0, world_size=3))
    with pytest.raises(ValueError, match="batch_size .4. must be a multiple of batch_shards .3."):
        replace(CONFIG, batch_shards=3)


def test_torchrun_trains_into_one_run_folder_and_resumes_in_one_process(tmp_path) -> None:
    """``torchrun --nproc-per-node 2 train.py train apg``: rank 0 writes the run (batch_shards fixed to 2 in its
    config.yaml); resumed by one process it reaches the same policy as one process with the union batch."""
    from spnets_gym.jobs.rundir import RunDir
    from spnets_gym.jobs.train import read_train_config, train_in_run

    out = tmp_path / "run"
    config = ("trainer: apg\nenv: {scene: pouring, obs_mode: state, overrides: {spacing: 0.02, target_grams_max: "
              "200.0}}\nalgorithm: {iterations: 2, batch_size: 2, horizon: 2, checkpoint_every: 1, start: "
              "{max_advance: 2}}\nevaluation: {quick: true, video: false, quick_steps: 3}\nrun: {threads: 1}\n")
    (tmp_path / "config.yaml").write_text(config)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               str(ROOT / "train.py"), "train", "apg", "--config", str(tmp_path / "config.yaml"), "--out", str(out),
               "--no-progress"]
    done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert read_train_config(out).algorithm.batch_shards == 2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["data_parallel"] == {"world_size": 2, "batch_shards": 2}
    assert len((out / "metrics.csv").read_text().splitlines()) >= 3
    assert not list(tmp_path.glob("seed_*")) and sorted(p.name for p in tmp_path.iterdir()) == ["config.yaml", "run"]

    resumed = read_train_config(out)
    resumed = replace(resumed, algorithm=replace(resumed.algorithm, iterations=3))
    with RunDir.open(out, console=False) as run:
        policy, _ = train_in_run(resumed, run, progress=False)
    reference, _, _ = train_apg(resumed.env, resumed.algorithm)
    _assert_close(policy.network.state_dict(), reference.network.state_dict(), rtol=1e-4, atol=1e-6)


def test_only_apg_trains_data_parallel_and_seeds_are_refused_under_torchrun(monkeypatch, capsys) -> None:
    from spnets_gym.cli import main
    from spnets_gym.config import ConfigError
    from spnets_gym.jobs.train import TrainConfig, data_parallel_config

    two = DataParallel(rank=0, world_size=2)
    assert data_parallel_config(TrainConfig(trainer="apg", env=SPEC), two).algorithm.batch_shards == 2
    with pytest.raises(ConfigError, match="trainer 'ppo' trains in one process.*for apg"):
        data_parallel_config(TrainConfig(trainer="ppo", env=SPEC), two)
    odd = TrainConfig(trainer="apg", env=SPEC, algorithm=APGConfig(batch_size=3))
    with pytest.raises(ConfigError, match="batch_size 3 in 2 shards .* cannot be split evenly over 2 ranks"):
        data_parallel_config(odd, two)
    with pytest.raises(ConfigError, match="runs on cpu .gloo. or cuda .NCCL., not --device mps"):
        data_parallel_config(TrainConfig(trainer="apg", env=SPEC), two, "mps")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["train", "apg", "--seeds", "0-1"]) == 2
    assert "under torchrun, train one seed" in capsys.readouterr().err
    assert main(["evaluate", "--policy", "zero"]) == 2
    assert "torchrun runs `train` data-parallel" in capsys.readouterr().err
