"""The evaluation report a person reads: columns that add up under a legend, smoke tests labelled, real-time video."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.base import ZeroPolicy
from spnets_gym.policies.evaluate import QUICK_NOTE, EpisodeResult, Evaluation, evaluate, write_report


def episode(variation: dict, metrics: dict, length: int = 30) -> EpisodeResult:
    return EpisodeResult(variation=variation, metrics=metrics, episode_return=-1.0, length=length, terminated=True,
                         unstable=False)


def table(markdown: str) -> tuple[list[str], list[list[str]]]:
    """The header cells and the body rows' cells of the markdown's one table."""
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in markdown.splitlines() if line.startswith("|")]
    return rows[0], rows[2:]


def catching_evaluation() -> Evaluation:
    # 60 % caught, 10 % in the source, 10 % on the ground, 15 % in the air of which 5 % lost, 10 % lost on
    # the ground: the scene's old "on ground" (20 %) and "lost" (15 %) columns overlap.
    metrics = {"fraction_caught": 0.55, "fraction_in_source": 0.1, "fraction_on_ground": 0.2, "fraction_in_air": 0.15,
               "fraction_on_ground_not_lost": 0.1, "fraction_in_air_not_lost": 0.1, "fraction_lost": 0.15,
               "caught_grams": 55.0, "on_ground_grams": 20.0}
    variation = {"initial_direction": 1.0, "switch_time": 3.3, "rotation_sense": 1.0}
    return Evaluation(scene="catching", policy="mpc", episodes=[episode(variation, metrics)], seconds=1.0,
                      label="catching_paper")


def test_catching_table_partitions_the_liquid_under_a_legend(tmp_path: Path) -> None:
    summary = write_report(catching_evaluation(), tmp_path)
    markdown = (tmp_path / "catching_paper.md").read_text()
    header, rows = table(markdown)
    assert header == ["sequence", "% caught", "% in source", "% on ground", "% in the air", "% lost", "steps"]
    assert sum(float(cell) for cell in rows[0][1:6]) == pytest.approx(100.0)
    for word in ("**caught**", "**in source**", "**on ground**", "**in the air**", "**lost**", "**steps**",
                 "adds up to 100 %"):
        assert word in markdown, word
    assert summary["mean_percent_caught"] == pytest.approx(55.0)


def test_plate_and_pouring_tables_partition_the_liquid_under_a_legend(tmp_path: Path) -> None:
    bowls = {f"fraction_in_bowl_{k}": 0.0 for k in range(8)}
    bowls.update(fraction_in_bowl_3=0.6, fraction_in_bowl_4=0.1)
    plate = {"fraction_in_target": 0.6, "grams_in_target": 60.0, "fraction_on_ground": 0.2, "fraction_on_plate": 0.05,
             **bowls, "fraction_lost": 0.15, "fraction_on_ground_not_lost": 0.1, "fraction_in_flight": 0.0}
    write_report(Evaluation(scene="plate", policy="scripted", episodes=[episode({"target_bowl": 3}, plate)],
                            seconds=1.0, label="plate_paper"), tmp_path)
    markdown = (tmp_path / "plate_paper.md").read_text()
    header, rows = table(markdown)
    assert header == ["target bowl", "% in target", "% other bowls", "% on plate", "% on ground", "% in flight",
                      "% lost", "steps"]
    assert sum(float(cell) for cell in rows[0][1:7]) == pytest.approx(100.0)
    for word in ("**in target**", "**other bowls**", "**on plate**", "**on ground**", "**in flight**", "**lost**",
                 "adds up to 100 %"):
        assert word in markdown, word

    pouring = {"grams_poured": 98.0, "grams_spilled": 3.0, "grams_in_flight": 12.0, "grams_in_cup": 230.0,
               "target_grams": 100.0, "pour_error_grams": 2.0, "fraction_lost": 0.0}
    evaluation = Evaluation(scene="pouring", policy="mpc", episodes=[episode({"target_grams": 100.0}, pouring)],
                            seconds=1.0, label="pouring_paper")
    summary = write_report(evaluation, tmp_path)
    markdown = (tmp_path / "pouring_paper.md").read_text()
    header, rows = table(markdown)
    assert header == ["target [g]", "poured [g]", "error [g]", "spilled [g]", "in flight [g]", "left in cup [g]",
                      "steps"]
    assert rows[0][3:6] == ["3", "12", "230"]
    for word in ("**poured**", "**spilled**", "**in flight**", "**left in cup**",
                 "poured + spilled + in flight + left in cup = the liquid's mass"):
        assert word in markdown, word
    assert summary["max_spilled_grams"] == 3.0 and summary["max_in_flight_grams"] == 12.0


def test_a_quick_evaluation_says_it_is_a_smoke_test(tmp_path: Path) -> None:
    quick = write_report(catching_evaluation(), tmp_path / "quick", quick=True)
    heading = (tmp_path / "quick" / "catching_paper.md").read_text().splitlines()[0]
    assert heading.startswith("## catching_paper: mpc") and "smoke test" in heading and "not a result" in heading
    saved = json.loads((tmp_path / "quick" / "catching_paper.json").read_text())["summary"]
    assert saved["quick"] is True and saved["note"] == QUICK_NOTE and quick["quick"] is True
    assert "smoke test" in QUICK_NOTE and "not a result" in QUICK_NOTE
    full = write_report(catching_evaluation(), tmp_path / "full")
    heading = (tmp_path / "full" / "catching_paper.md").read_text().splitlines()[0]
    assert heading == "## catching_paper: mpc" and full["quick"] is False and "note" not in full


def video_of(path: Path) -> tuple[float, int]:
    capture = cv2.VideoCapture(str(path))
    try:
        return capture.get(cv2.CAP_PROP_FPS), int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()


def test_the_video_plays_in_real_time(tmp_path: Path) -> None:
    """A 60 Hz episode's video: a frame every 2nd step, written at 30 fps, lasts as long as the episode."""
    task = EnvSpec(scene="pouring", overrides={"spacing": 0.02, "target_grams_max": 200.0}, obs_mode="state").task()
    timestep = task.scene.timestep
    assert timestep == pytest.approx(1 / 60)
    result = evaluate(ZeroPolicy(task.scene.control_dim), task, [{"target_grams": 100.0}], max_steps=10,
                      render_size=(64, 48), progress=False, label="pouring_quick")
    length = result.episodes[0].length
    assert length == 10 and len(result.frames) == 5 and result.frame_seconds == pytest.approx(2 * timestep)
    summary = write_report(result, tmp_path)
    fps, frames = video_of(tmp_path / "pouring_quick.mp4")
    assert frames == len(result.frames)
    assert fps == pytest.approx(30.0, rel=1e-3)
    assert frames / fps == pytest.approx(length * timestep, abs=1e-6)  # the video lasts the simulated episode
    assert summary["video"]["speed"] == pytest.approx(1.0) and summary["video"]["playback"] == "real time, 30 fps"
    assert "real time, 30 fps" in (tmp_path / "pouring_quick.md").read_text()
    # A rate asked for explicitly is used, and the report says how fast that plays.
    summary = write_report(result, tmp_path / "fast", fps=60)
    fps, _ = video_of(tmp_path / "fast" / "pouring_quick.mp4")
    assert fps == pytest.approx(60.0, rel=1e-3) and re.match(r"2× real time", summary["video"]["playback"])
    # Every frame at 60 fps is real time too.
    every = evaluate(ZeroPolicy(task.scene.control_dim), task, [{"target_grams": 100.0}], max_steps=4,
                     render_size=(64, 48), progress=False, video_fps=60.0)
    assert len(every.frames) == 4 and every.frame_seconds == pytest.approx(timestep)
    assert np.isfinite(every.episodes[0].episode_return)


def test_the_scenes_own_metrics_fill_columns_that_add_up_with_lost_liquid(tmp_path: Path) -> None:
    """Hand-placed particles, some lost on the ground and some lost in the air: each is in one column only."""
    import torch

    from spnets_gym.scenes.catching import CatchingConfig, CatchingScene
    from spnets_gym.scenes.plate import PlateConfig, PlateScene

    scene = CatchingScene(CatchingConfig(), dtype=torch.float64)
    variation = {"initial_direction": 1, "switch_time": 3.3, "rotation_sense": 1}
    base = scene.initial_state(1, variation=variation)
    points = [(0.0, 0.03, 0.0),                       # caught (the target cup starts at x = 0)
              (0.4, 0.005, 0.0), (-1.5, 0.005, 0.0),  # on the ground; lost beyond x = -1.2 m, on the ground
              (0.2, 0.15, 0.0), (0.0, 0.5, 0.7)]      # in the air; lost beyond z = 0.5 m, in the air
    state = scene.make_state(torch.tensor([points], dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64),
                             variation=base.variation)
    metrics = {k: float(v[0]) for k, v in scene.metrics(state).items()}
    assert metrics["fraction_on_ground"] + metrics["fraction_lost"] == pytest.approx(0.8)  # 2 + 2 of 5: overlap
    write_report(Evaluation(scene="catching", policy="zero", episodes=[episode(variation, metrics)], seconds=0.0,
                            label="catching_paper"), tmp_path)
    header, rows = table((tmp_path / "catching_paper.md").read_text())
    cells = dict(zip(header, rows[0]))
    assert [cells[k] for k in ("% caught", "% in source", "% on ground", "% in the air", "% lost")] == \
        ["20.0", "0.0", "20.0", "20.0", "40.0"]

    plate = PlateScene(PlateConfig(block=(1, 1, 1), min_particles=1), dtype=torch.float64)
    cfg = plate.config
    centre = plate.bowl_centres[3] + torch.tensor([0.0, cfg.bowl_wall + 0.5 * cfg.bowl_depth, 0.0], dtype=torch.float64)
    positions = torch.stack([
        centre,                                                                       # in bowl 3 (the target)
        plate.bowl_centres[0] + (centre - plate.bowl_centres[3]),                     # in bowl 0
        torch.tensor([0.4, 0.006, 0.1], dtype=torch.float64),                         # on the ground
        torch.tensor([0.6, 0.006, 0.1], dtype=torch.float64),                         # lost (x > 0.5 m), on the ground
        torch.tensor([0.02, cfg.plate_height + 0.005, -0.01], dtype=torch.float64),   # on the plate
        torch.tensor([0.15, 0.15, 0.0], dtype=torch.float64),                         # in flight
        torch.tensor([0.0, 0.3, 0.6], dtype=torch.float64),                           # lost (z > 0.5 m), in the air
        torch.tensor([0.0, 0.3, -0.6], dtype=torch.float64),                          # lost, in the air
    ])[None]
    state = plate.make_state(positions, torch.zeros(1, 2, dtype=torch.float64),
                             variation={"target_bowl": torch.tensor([3])})
    metrics = {k: float(v[0]) for k, v in plate.metrics(state).items()}
    write_report(Evaluation(scene="plate", policy="zero", episodes=[episode({"target_bowl": 3}, metrics)],
                            seconds=0.0, label="plate_paper"), tmp_path)
    header, rows = table((tmp_path / "plate_paper.md").read_text())
    cells = dict(zip(header, rows[0]))
    assert [cells[k] for k in ("% in target", "% other bowls", "% on plate", "% on ground", "% in flight", "% lost")] \
        == ["12.5", "12.5", "12.5", "12.5", "12.5", "37.5"]
