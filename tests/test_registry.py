"""The one scene table: every scene-naming place derives from it, and its evaluation sets are the paper's."""

from __future__ import annotations

import pytest

from spnets_gym.registry import SCENES, env_scenes, import_object, scene_entry, variation_set, variation_set_names

ENV_SCENES = env_scenes()


def test_every_place_that_names_scenes_derives_from_the_table() -> None:
    """Gymnasium ids, env specs, the scene factory and the CLI's scene names all come from SCENES."""
    from spnets_gym.envs.spec import EnvSpec
    from spnets_gym.registration import ENV_SPECS
    from spnets_gym.scenes import SCENES as scene_table, scene_class

    assert ENV_SCENES == ("plate", "pouring", "catching") and scene_table is SCENES
    assert sorted(ENV_SPECS) == sorted(SCENES[name].env_id for name in ENV_SCENES)
    for name, entry in SCENES.items():
        assert scene_class(name).__name__ == entry.scene.split(":")[1]
        if entry.has_env:
            assert EnvSpec(scene=name).env_id == entry.env_id
            assert import_object(entry.task).scene_name == name
            assert import_object(entry.env).task_class is import_object(entry.task)
    with pytest.raises(ValueError, match="has no environment; scenes with one"):
        EnvSpec(scene="ladle")


def test_variation_sets_are_the_papers() -> None:
    """plate: 8 bowls; pouring: 11 targets 75..275 g; catching: 8 CCW and 8 CW sequences; a few quick ones each."""
    assert [v["target_bowl"] for v in variation_set("plate")] == list(range(8))
    assert [v["target_grams"] for v in variation_set("pouring")] == [75.0 + 20.0 * k for k in range(11)]
    ccw, cw = variation_set("catching"), variation_set("catching", "clockwise")
    assert len(ccw) == len(cw) == 8 and {v["rotation_sense"] for v in ccw} == {1} and {v["rotation_sense"] for v in cw} == {-1}
    assert {v["switch_time"] for v in ccw} == {3.3, 4.4, 5.6, 6.7}
    # The generalisation config trains on both senses without ever seeing an evaluation sequence.
    training = variation_set("catching", "both_senses")
    assert len(training) == 16 and {v["rotation_sense"] for v in training} == {1, -1}
    assert not {tuple(sorted(v.items())) for v in training} & {tuple(sorted(v.items())) for v in ccw + cw}
    for name in ENV_SCENES:
        for set_name in variation_set_names(name):
            quick = variation_set(name, set_name, quick=True)
            assert 0 < len(quick) < len(variation_set(name, set_name))
            assert all(sorted(v) == sorted(variation_set(name, set_name)[0]) for v in quick)  # the same keys


def test_unknown_names_are_clear_errors() -> None:
    """An unknown scene or a set the scene lacks names what is known."""
    with pytest.raises(ValueError, match="unknown scene 'bath'.*catching"):
        scene_entry("bath")
    with pytest.raises(ValueError, match=r"no evaluation set 'clockwise'; its sets: \['paper'\]"):
        variation_set("plate", "clockwise")
    with pytest.raises(ValueError, match="has no environment"):
        scene_entry("ladle", env=True)
    variation_set("plate")[0]["target_bowl"] = 99  # a copy: the table is not changed through it
    assert variation_set("plate")[0]["target_bowl"] == 0
