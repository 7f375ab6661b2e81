"""Training over seeds (``train.py train --seeds``, spnets_gym.jobs.seeds): the estimators against hand-computed
values, the seed specs, and the multi-seed job (its seed folders, seeds.json, seeds.png, results.json), with a
failing and an interrupted seed."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from spnets_gym import cli
from spnets_gym.jobs import seeds as seeds_job
from spnets_gym.jobs.results import render_table
from spnets_gym.jobs.seeds import (bootstrap_interval, estimators, interquartile_mean, iqm_weights, median,
                                   parse_seeds, seed_command)

# The tiny pouring scene and APG budget of test_run_safety.py (seconds per run).
TINY_POURING = ["--set", "env.scene=pouring", "--set", "env.preset=null", "--set", "env.obs_mode=state",
                "--set", "env.overrides={spacing: 0.02, target_grams_max: 200.0, episode_steps: 8}",
                "--set", "evaluation.quick=true", "--set", "evaluation.quick_steps=2",
                "--set", "evaluation.video=false"]
TINY_APG = ["--set", "algorithm.iterations=2", "--set", "algorithm.batch_size=1", "--set", "algorithm.horizon=2",
            "--set", "algorithm.start.max_advance=1", "--no-progress"]
PNG = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------------------- estimators
def test_the_iqm_of_four_scores_is_the_mean_of_the_middle_two() -> None:
    """Four scores: each stands for a quarter of the quantile range; [0.25, 0.75] is exactly the 2nd and 3rd, so
    IQM([1, 2, 3, 4]) = (2 + 3) / 2 = 2.5, in any order."""
    assert interquartile_mean([1, 2, 3, 4]) == pytest.approx(2.5)
    assert interquartile_mean([4, 1, 3, 2]) == pytest.approx(2.5)
    assert iqm_weights(4).tolist() == pytest.approx([0.0, 0.5, 0.5, 0.0])
    assert interquartile_mean([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx((3 + 4 + 5 + 6) / 4)


def test_the_iqm_of_five_scores_is_rliables_trimmed_mean() -> None:
    """Five scores sorted, [1, 2, 4, 8, 16]: rliable's IQM (scipy.stats.trim_mean(scores, 0.25)) drops
    floor(5/4) = 1 score at each end, 1 and 16, and averages the rest: (2 + 4 + 8) / 3 = 14/3 = 4.667, the weights
    0, 1/3, 1/3, 1/3, 0. Three scores: floor(3/4) = 0 dropped, weights 1/3 each; one: 1; two: 1/2 each."""
    assert iqm_weights(5).tolist() == pytest.approx([0.0, 1 / 3, 1 / 3, 1 / 3, 0.0])
    assert interquartile_mean([16, 1, 8, 2, 4]) == pytest.approx(14 / 3)
    assert iqm_weights(3).tolist() == pytest.approx([1 / 3, 1 / 3, 1 / 3])
    assert iqm_weights(1).tolist() == [1.0] and iqm_weights(2).tolist() == pytest.approx([0.5, 0.5])
    assert interquartile_mean([7.0]) == 7.0
    for n in range(1, 12):
        assert iqm_weights(n).sum() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        interquartile_mean([])
    with pytest.raises(ValueError):
        interquartile_mean([1.0, float("nan")])


def test_the_iqm_equals_scipys_trimmed_mean_as_rliable_computes_it() -> None:
    """For every seed count from 1 to 12, the IQM is scipy.stats.trim_mean(scores, 0.25) (rliable's aggregate_iqm)."""
    import numpy as np
    from scipy.stats import trim_mean

    rng = np.random.default_rng(0)
    for n in range(1, 13):
        scores = rng.normal(size=n) * 10
        assert interquartile_mean(scores) == pytest.approx(float(trim_mean(scores, 0.25)), rel=1e-12), n


def test_the_median() -> None:
    """The median of odd and even counts of scores."""
    assert median([3, 1, 2]) == 2.0
    assert median([4, 1, 3, 2]) == 2.5
    assert median([5]) == 5.0


def test_the_bootstrap_interval_contains_the_estimate_and_is_reproducible() -> None:
    """The percentile bootstrap over seeds (2,000 resamples, a fixed RNG seed) of the IQM and of the mean contains
    the estimate, lies within the scores' range, and is the same every time."""
    scores = [1.0, 2.0, 4.0, 8.0, 16.0]
    low, high = bootstrap_interval(scores, interquartile_mean)
    assert low <= interquartile_mean(scores) <= high and 1.0 <= low < high <= 16.0
    assert bootstrap_interval(scores, interquartile_mean) == (low, high)
    low_mean, high_mean = bootstrap_interval(scores, np.mean)
    assert low_mean <= 6.2 <= high_mean
    assert bootstrap_interval(scores, np.mean, seed=1) != (low_mean, high_mean)  # the seed is the only randomness
    assert bootstrap_interval([3.0, 3.0], np.mean) == (3.0, 3.0)
    # Two scores: the resamples' IQMs are a, (a + b) / 2 or b, so the interval is [a, b].
    assert bootstrap_interval([1.0, 3.0], interquartile_mean) == (1.0, 3.0)
    with pytest.raises(ValueError):
        bootstrap_interval(scores, np.mean, confidence=1.0)


def test_the_estimators_name_the_worst_seed_by_the_score_s_direction() -> None:
    values = {0: 40.0, 3: 10.0, 5: 70.0, 7: 10.0}
    higher = estimators(values)
    assert higher["worst"] == {"seed": 3, "value": 10.0}  # the first of the tied lowest
    assert higher["median"] == 25.0 and higher["iqm"] == pytest.approx(25.0) and higher["mean"] == 32.5
    assert higher["min"] == 10.0 and higher["max"] == 70.0 and higher["n"] == 4
    assert higher["iqm_ci95"][0] <= higher["iqm"] <= higher["iqm_ci95"][1]
    assert estimators(values, higher_is_better=False)["worst"] == {"seed": 5, "value": 70.0}


# ------------------------------------------------------------------------------------------------- seed specs
@pytest.mark.parametrize(("spec", "seeds"), [("0-4", [0, 1, 2, 3, 4]), ("0,2,5", [0, 2, 5]), ("3", [3]),
                                             (" 0-1, 7 ", [0, 1, 7]), ("2-2", [2]), ("5,1", [5, 1])])
def test_good_seed_specs(spec: str, seeds: list[int]) -> None:
    assert parse_seeds(spec) == seeds


@pytest.mark.parametrize(("spec", "message"), [("", "empty"), ("a", "'a' is not a seed"), ("4-0", "ends below"),
                                               ("0,,1", "'' is not a seed"), ("-1", "is not a seed"),
                                               ("0-", "is not a seed"), ("1.5", "is not a seed"),
                                               ("0,0", "seed 0 named twice"), ("0-2,1", "named twice")])
def test_bad_seed_specs_are_named(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match="--seeds") as error:
        parse_seeds(spec)
    assert message in str(error.value)


def test_a_seed_s_command_reruns_that_seed_alone() -> None:
    command = "python train.py train apg --seeds 0-4 --out runs/x --force --set 'a.b=c d'"
    assert seed_command(command, 3, Path("runs/x/seed_3")) == (
        "python train.py train apg --force --set 'a.b=c d' --out runs/x/seed_3 --set algorithm.seed=3")
    assert seed_command("python train.py train apg --seeds=0,1 --out=y", 1, "y/seed_1") == (
        "python train.py train apg --out y/seed_1 --set algorithm.seed=1")
    assert seed_command(None, 0, "y") is None


def test_seed_usage_errors_exit_2_before_any_work(tmp_path: Path, capsys) -> None:
    """A bad spec, --seeds with --resume or with --set algorithm.seed exit 2 with a one-line message."""
    out = tmp_path / "seeds"
    for extra, message in ((["--seeds", "4-0"], "ends below its start"), (["--seeds", "x"], "'x' is not a seed"),
                           (["--seeds", "0-1", "--resume"], "--resume goes on with one run"),
                           (["--seeds", "0-1", "--set", "algorithm.seed=3"], "drop --set algorithm.seed")):
        assert cli.main(["train", "apg", "--out", str(out), *extra, *TINY_POURING, *TINY_APG]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    assert not out.exists()


# ---------------------------------------------------------------------------------------------------- the job
@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory) -> Path:
    """``train apg --seeds 0-1`` on the tiny pouring scene, with a periodic evaluation every iteration."""
    out = tmp_path_factory.mktemp("seeds") / "pouring_apg"
    assert cli.main(["train", "apg", "--seeds", "0-1", "--out", str(out), *TINY_POURING, *TINY_APG,
                     "--set", "algorithm.eval_every=1", "--set", "algorithm.eval_steps=2"]) == 0
    return out


def test_every_seed_trains_into_its_own_run_folder(two_seeds: Path) -> None:
    import yaml

    for seed in (0, 1):
        folder = two_seeds / f"seed_{seed}"
        config = yaml.safe_load((folder / "config.yaml").read_text())
        assert config["trainer"] == "apg" and config["algorithm"]["seed"] == seed
        for name in ("summary.json", "results.json", "metrics.jsonl", "learning_curve.png", "checkpoints/latest.pt",
                     "pouring_paper.md"):
            assert (folder / name).is_file(), name
        record = json.loads((folder / "results.json").read_text())
        assert f"--out {folder}" in record["command"] and record["command"].endswith(f"algorithm.seed={seed}")
        assert "--seeds" not in record["command"]
    assert yaml.safe_load((two_seeds / "config.yaml").read_text())["seeds"] == [0, 1]


def test_seeds_json_holds_each_seed_s_score_and_the_estimators(two_seeds: Path) -> None:
    record = json.loads((two_seeds / "seeds.json").read_text())
    assert record["seeds"] == [0, 1] and record["completed"] == [0, 1] and record["failed"] == []
    assert record["set"] == "paper" and record["episodes"] == 2 and "--seeds 0-1" in record["command"]
    values: dict[str, dict[int, float]] = {"within_tolerance": {}, "mean_abs_error_grams": {}}
    for row, seed in zip(record["runs"], (0, 1)):
        assert row["seed"] == seed and row["status"] == "ok" and row["exit_code"] == 0
        assert row["folder"] == f"seed_{seed}" and row["wall_seconds"] > 0
        summary = json.loads((two_seeds / row["folder"] / "summary.json").read_text())["sets"]["paper"]
        for key in values:
            assert row["scores"][key] == summary[key]
            values[key][seed] = summary[key]
    for key, higher in (("within_tolerance", True), ("mean_abs_error_grams", False)):
        stats = record["scores"][key]
        assert stats == estimators(values[key], higher_is_better=higher)
        assert stats["median"] == pytest.approx(np.median(list(values[key].values())))
        assert stats["iqm_ci95"][0] <= stats["iqm"] <= stats["iqm_ci95"][1]
        assert stats["worst"]["seed"] in (0, 1)
    markdown = (two_seeds / "seeds.md").read_text()
    assert "| 0 | ok |" in markdown and "| 1 | ok |" in markdown and "IQM [95 % CI]" in markdown


def test_seeds_png_and_the_results_record(two_seeds: Path) -> None:
    assert (two_seeds / "seeds.png").read_bytes()[:8] == PNG
    record = json.loads((two_seeds / "results.json").read_text())
    seeds = json.loads((two_seeds / "seeds.json").read_text())
    worst = seeds["scores"]["within_tolerance"]["worst"]["seed"]
    assert record["covers"].startswith(f"seeds 0–1: median, IQM [95 % CI], worst seed {worst}")
    assert "quick: a smoke test" in record["covers"] and record["what"] == "apg, 2 iterations, 2 seeds"
    assert record["over_seeds"]["scores"] == seeds["scores"] and "--seeds 0-1" in record["command"]
    assert record["sets"]["paper"]["mean_abs_error_grams"] == seeds["scores"]["mean_abs_error_grams"]["median"]
    row = render_table([("pouring_apg_seeds.json", record)]).splitlines()[2]
    assert "targets within 11 g (of 2): median" in row and "IQM" in row and f"(seed {worst})" in row
    assert "mean \\|error\\|: median" in row and "seeds 0–1" in row


def test_the_seeds_figure_plots_every_seed_and_the_median(two_seeds: Path) -> None:
    """Periodic eval rows: a line per seed at (iteration + 1) × batch × horizon env steps, the median over seeds,
    and each seed's final score at its run's end."""
    from spnets_gym.jobs.train import read_train_config

    config = read_train_config(two_seeds / "seed_0")
    record = json.loads((two_seeds / "seeds.json").read_text())
    runs = [seeds_job.SeedRun(**row) for row in record["runs"]]
    curves = {run.seed: seeds_job._seed_curve(two_seeds / run.folder, config, run, "pouring") for run in runs}
    assert curves[0].steps == [2.0, 4.0] and curves[0].final_steps == 4.0  # batch 1 × horizon 2 per iteration
    assert curves[0].final_seconds == json.loads((two_seeds / "seed_0/results.json").read_text())["wall_seconds"]
    fig = seeds_job.seeds_figure(curves, "pouring", set_name="paper")
    assert len(fig.axes) == 4
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert "seed 0" in labels and "seed 1" in labels and "median over seeds" in labels
    assert any("env steps" in ax.get_xlabel() for ax in fig.axes) and any("seconds" in ax.get_xlabel()
                                                                          for ax in fig.axes)


def test_a_multi_seed_folder_is_refused_where_one_run_is_meant(two_seeds: Path, capsys) -> None:
    """--resume and evaluate --run on the multi-seed folder name a seed's folder instead; a rerun without --force
    is refused before any work."""
    code = cli.main(["train", "apg", "--out", str(two_seeds), "--resume", "--no-progress"])
    assert code == 2 and "multi-seed run" in capsys.readouterr().err
    code = cli.main(["evaluate", "--run", str(two_seeds), "--out", str(two_seeds.parent / "eval"), "--no-progress"])
    assert code == 2 and "multi-seed run" in capsys.readouterr().err
    code = cli.main(["train", "apg", "--seeds", "0-1", "--out", str(two_seeds), *TINY_POURING, *TINY_APG])
    assert code == 2 and "not empty" in capsys.readouterr().err


def _fake_train(outcomes: dict[int, object], commands: list[str | None]):
    """A stand-in for the train job: seed k returns ``outcomes[k]`` (an exit status, or raises it), and a seed that
    exits 0 writes a summary with a score of 10 × k."""
    def run(config, out, options) -> int:
        seed = config.algorithm.seed
        commands.append(options.command)
        Path(out).mkdir(parents=True)
        outcome = outcomes.get(seed, 0)
        if isinstance(outcome, BaseException):
            raise outcome
        if outcome == 0:
            figures = {"episodes": 2, "within_tolerance": seed % 3, "mean_abs_error_grams": 10.0 * seed}
            (Path(out) / "summary.json").write_text(json.dumps({"sets": {"paper": figures}}))
            (Path(out) / "results.json").write_text(json.dumps({"wall_seconds": 1.5}))
        return outcome

    return run


def test_a_failed_seed_is_recorded_and_the_others_still_run(tmp_path: Path, monkeypatch, capsys) -> None:
    """Seed 1 exits 1 and seed 2 raises: both are failed in seeds.json, seeds 0 and 3 ran, the estimators cover 0
    and 3, and the job exits 1 naming them."""
    from spnets_gym.jobs import train

    commands: list[str | None] = []
    monkeypatch.setattr(train, "run", _fake_train({1: 1, 2: RuntimeError("boom")}, commands))
    out = tmp_path / "seeds"
    assert cli.main(["train", "apg", "--seeds", "0-3", "--out", str(out), *TINY_POURING, *TINY_APG]) == 1
    err = capsys.readouterr().err
    assert "seeds 1, 2 failed" in err and "RuntimeError: boom" in err
    record = json.loads((out / "seeds.json").read_text())
    assert [row["status"] for row in record["runs"]] == ["ok", "failed", "failed", "ok"]
    assert record["runs"][1]["exit_code"] == 1 and record["runs"][2]["error"] == "RuntimeError: boom"
    assert record["completed"] == [0, 3] and record["failed"] == [1, 2]
    assert record["scores"]["mean_abs_error_grams"]["median"] == 15.0
    assert record["scores"]["mean_abs_error_grams"]["worst"] == {"seed": 3, "value": 30.0}
    assert record["scores"]["within_tolerance"]["worst"] == {"seed": 0, "value": 0.0}
    assert "(1, 2 failed)" in json.loads((out / "results.json").read_text())["covers"]
    assert [c.rsplit("=", 1)[-1] for c in commands] == ["0", "1", "2", "3"]  # --set algorithm.seed=k, last


def test_ctrl_c_stops_after_the_current_seed(tmp_path: Path, monkeypatch, capsys) -> None:
    """Seed 1 is interrupted (the train job's 130): seed 2 is not run, seeds.json says so, no results.json, exit 130;
    --force then replaces the folder."""
    from spnets_gym.jobs import train

    commands: list[str | None] = []
    monkeypatch.setattr(train, "run", _fake_train({1: 130}, commands))
    out = tmp_path / "seeds"
    argv = ["train", "apg", "--seeds", "0,1,2", "--out", str(out), *TINY_POURING, *TINY_APG]
    assert cli.main(argv) == 130
    record = json.loads((out / "seeds.json").read_text())
    assert [row["status"] for row in record["runs"]] == ["ok", "interrupted", "not run"]
    assert record["not_run"] == [2] and len(commands) == 2 and not (out / "results.json").exists()
    assert (out / "seeds.png").is_file() and not (out / "seed_2").exists()
    monkeypatch.setattr(train, "run", _fake_train({1: KeyboardInterrupt()}, commands))
    assert cli.main([*argv, "--force"]) == 130  # a Ctrl-C outside training (e.g. in the evaluation) too
    record = json.loads((out / "seeds.json").read_text())
    assert [row["status"] for row in record["runs"]] == ["ok", "interrupted", "not run"]


def test_every_evaluation_set_gets_its_own_estimators_and_table_row() -> None:
    """Catching evaluated on ``paper`` and ``clockwise``: each set's estimators come from its own scores, seeds.md
    has a table per set, and the results table a row per set with that set's median and worst seed."""
    from spnets_gym.jobs.results import results_record

    ccw, cw = {0: 90.0, 1: 80.0, 2: 70.0}, {0: 10.0, 1: 60.0, 2: 50.0}
    runs = [seeds_job.SeedRun(seed=k, folder=f"seed_{k}", status="ok", exit_code=0, wall_seconds=1.0,
                              scores={"mean_percent_caught": ccw[k]},
                              other_sets={"clockwise": {"mean_percent_caught": cw[k]}}) for k in (0, 1, 2)]
    first = seeds_job.over_seeds(runs, "catching", "paper", 8)
    other = seeds_job.over_seeds(runs, "catching", "clockwise", 8)
    assert first["scores"]["mean_percent_caught"] == estimators(ccw)
    assert other["scores"]["mean_percent_caught"] == estimators(cw)
    assert other["set"] == "clockwise" and other["scores"]["mean_percent_caught"]["worst"]["seed"] == 0
    record = {"command": "train.py train apg --seeds 0-2", "trainer": "apg", "scene": "catching", "covers": "seeds 0–2",
              **first, "runs": [dataclasses.asdict(run) for run in runs], "other_sets": {"clockwise": other}}
    markdown = seeds_job.seeds_markdown(record)
    assert "On the set `clockwise` (8 episodes)" in markdown
    assert "| 0 | 10.0 % |" in markdown and "| median | 50.0 % |" in markdown and "| median | 80.0 % |" in markdown
    sets = {"paper": {"episodes": 8, "mean_percent_caught": 80.0}, "clockwise": {"episodes": 8, "mean_percent_caught": 50.0}}
    results = results_record(command=record["command"], scene="catching", what="apg, 3 seeds", sets=sets,
                             covers="seeds 0–2", wall_seconds=3.0, over_seeds=first,
                             over_seeds_other_sets={"clockwise": other})
    rows = render_table([("catching_seeds.json", results)]).splitlines()[2:4]
    assert "`paper`" in rows[0] and "median 80.0 %" in rows[0] and "worst 70.0 % (seed 2)" in rows[0]
    assert "`clockwise`" in rows[1] and "median 50.0 %" in rows[1] and "worst 10.0 % (seed 0)" in rows[1]
