"""Fluid-parameter identification (paper §5.1, appendix D.1) on a tiny ladle scene (64 particles, 40 frames)."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from spnets_gym.cache import CACHE_ENV_VAR
from spnets_gym.config import ConfigError, from_dict, load_yaml
from spnets_gym.datasets import (
    FluidSequence,
    TruthConfig,
    default_cache_dir,
    generate_sequence,
    load_or_generate,
)
from spnets_gym.identify import (
    IdentifyConfig,
    ObservationNoise,
    batch_loss,
    expected_loss,
    identify,
    identify_jointly,
    identify_sequence,
    image_l1,
    interpolate_poses,
    l1_state_loss,
    projection_loss,
    rollout_frames,
    soft_projection,
    steps_per_frame,
)
from spnets_gym.physics import set_threads
from spnets_gym.scenes.ladle import LadleScene

ROOT = Path(__file__).resolve().parents[1]
TRUE_VISCOSITY = 60.0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> IdentifyConfig:
    config = load_yaml(IdentifyConfig, ROOT / "configs/identify/tiny.yaml")
    return replace(config, cache_dir=str(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="module")
def scene(tiny) -> LadleScene:
    set_threads(1)
    fluid = replace(tiny.scene.fluid, viscosity=0.7 * TRUE_VISCOSITY)
    return LadleScene(replace(tiny.scene, fluid=fluid))


@pytest.fixture(scope="module")
def sequence(tiny, scene) -> FluidSequence:
    return load_or_generate(scene, replace(tiny.scene.fluid, viscosity=TRUE_VISCOSITY), tiny.truth,
                            cache_dir=tiny.cache_dir)


@pytest.fixture(scope="module")
def histories(tiny) -> dict:
    return {h.loss_name: h for h in identify(tiny)}


@pytest.mark.parametrize("loss", ["l1", "projection"])
def test_recovers_viscosity_within_5_percent(histories, loss) -> None:
    """From 30 % below the truth, 30 Adam iterations of either loss land within 5 % of the true λ_v."""
    history = histories[loss]
    assert history.values.shape == (31, 1)
    assert history.rel_error[0, 0] == pytest.approx(0.3)
    assert history.rel_error[-1, 0] < 0.05, history.values[:, 0]


@pytest.mark.parametrize("loss", ["l1", "projection"])
def test_sampled_loss_goes_down(histories, loss) -> None:
    """The sampled batch loss of the last iterations is well below that of the first ones."""
    losses = histories[loss].losses
    assert losses[-8:].mean() < 0.5 * losses[:8].mean()


@pytest.mark.parametrize("loss", ["l1", "projection"])
def test_expected_loss_decreases_monotonically_towards_truth(scene, sequence, loss) -> None:
    """Over all frames, the loss falls strictly as λ_v moves from the initial guess to the truth, and rises past it."""
    frames = np.arange(sequence.frame_count - 2)
    values = []
    with torch.no_grad():
        for viscosity in (0.7 * TRUE_VISCOSITY, 0.8 * TRUE_VISCOSITY, 0.9 * TRUE_VISCOSITY, TRUE_VISCOSITY,
                          1.2 * TRUE_VISCOSITY):
            scene.spnet.params.viscosity.fill_(viscosity)
            values.append(float(batch_loss(scene, sequence, frames, loss=loss)))
    assert all(a > b for a, b in itertools.pairwise(values[:4])), values
    assert values[4] > values[3], values


def test_gradient_matches_finite_difference(scene, sequence) -> None:
    """∂L/∂λ_v through a T = 2 rollout agrees with a central finite difference (float32, few frames)."""
    frames = np.array([15, 25])
    viscosity = 0.8 * TRUE_VISCOSITY
    params = scene.spnet.params
    with torch.no_grad():
        params.viscosity.fill_(viscosity)
    params.zero_grad(set_to_none=True)
    batch_loss(scene, sequence, frames, loss="l1").backward()
    grad = float(params.viscosity.grad)
    step = 2.0
    with torch.no_grad():
        params.viscosity.fill_(viscosity + step)
        up = float(batch_loss(scene, sequence, frames, loss="l1"))
        params.viscosity.fill_(viscosity - step)
        down = float(batch_loss(scene, sequence, frames, loss="l1"))
    params.zero_grad(set_to_none=True)
    assert grad < 0
    assert grad == pytest.approx((up - down) / (2 * step), rel=0.1)


def test_noisy_observations_still_run(scene, sequence) -> None:
    """Pixel noise and dropped particles give a finite loss; position noise raises the L1 loss at the truth."""
    frames = np.arange(0, 30, 3)
    rng = np.random.default_rng(0)
    with torch.no_grad():
        scene.spnet.params.viscosity.fill_(TRUE_VISCOSITY)
        clean = float(batch_loss(scene, sequence, frames, loss="l1"))
        noisy = float(batch_loss(scene, sequence, frames, loss="l1", generator=rng,
                                 noise=ObservationNoise(position_noise=1e-3, drop_fraction=0.3)))
        image = float(batch_loss(scene, sequence, frames, loss="projection", generator=rng,
                                 noise=ObservationNoise(pixel_noise=0.1, drop_fraction=0.3)))
    assert noisy > clean + 4e-4 and np.isfinite(image) and image > 0


def test_rollouts_can_return_every_frame(scene, sequence) -> None:
    """``every_frame`` stacks the state after each frame: its first is the one-frame rollout, its last the plain one."""
    frames = np.array([3, 11])
    with torch.no_grad():
        every_p, every_v = rollout_frames(scene, sequence, frames, 3, every_frame=True)
        last_p, last_v = rollout_frames(scene, sequence, frames, 3)
        first_p, _ = rollout_frames(scene, sequence, frames, 1)
    assert every_p.shape == (3, 2, sequence.positions.shape[1], 3) and every_v.shape == every_p.shape
    torch.testing.assert_close(every_p[-1], last_p, rtol=0, atol=0)
    torch.testing.assert_close(every_v[-1], last_v, rtol=0, atol=0)
    torch.testing.assert_close(every_p[0], first_p, rtol=0, atol=0)


def test_the_moments_loss_is_lowest_at_the_truth(scene, sequence) -> None:
    """Over every frame (``expected_loss``), the moments loss at the true λ_v is lower than at 0.5× and 2×, and
    ``expected_loss`` is the frame-weighted mean of its chunks' batch losses; it takes no observation noise."""
    frames = np.arange(0, sequence.frame_count - 5)
    values = {}
    for factor in (0.5, 1.0, 2.0):
        with torch.no_grad():
            scene.spnet.params.viscosity.fill_(factor * TRUE_VISCOSITY)
        values[factor] = expected_loss(scene, sequence, frames, loss="moments", horizon=5, chunk=8)
    assert values[1.0] < 0.5 * min(values[0.5], values[2.0]), values
    with torch.no_grad():
        parts = np.array_split(frames, len(frames) // 8)
        manual = sum(len(p) * float(batch_loss(scene, sequence, p, loss="moments", horizon=5)) for p in parts)
    assert values[2.0] == pytest.approx(manual / len(frames), rel=1e-12)
    with pytest.raises(ValueError, match="no observation noise"):
        batch_loss(scene, sequence, frames[:2], loss="moments", noise=ObservationNoise(position_noise=1e-3))
    with pytest.raises(ConfigError, match="moments loss takes no observation noise"):
        from_dict(IdentifyConfig, {"losses": ["moments"], "noise": {"position_noise": 1e-3}})


def test_viscosity_search_finds_the_truth(scene, sequence) -> None:
    """Brent's search in log λ_v on the moments loss over 5 frames finds the own solver's λ_v = 60 within 3 %
    from the interval [10, 400], and leaves the model there."""
    from spnets_gym.identify_external import ViscositySearch, search_viscosity

    search = ViscositySearch(loss="moments", horizon=5, bounds=(10.0, 400.0), tolerance=0.02)
    found = search_viscosity(scene, sequence, np.arange(0, sequence.frame_count - 5, 2), search)
    assert found.viscosity == pytest.approx(TRUE_VISCOSITY, rel=0.03), found.evaluations
    assert float(scene.spnet.params.viscosity.detach()) == pytest.approx(found.viscosity)
    assert all(10.0 <= v <= 400.0 for v, _ in found.evaluations) and len(found.evaluations) < 30
    assert found.loss == min(loss for _, loss in found.evaluations)
    # The L1 loss's velocity weight is the caller's (the study's), not batch_loss's default.
    frames = np.arange(0, sequence.frame_count - 2, 4)
    l1 = ViscositySearch(loss="l1", horizon=2, bounds=(30.0, 120.0), tolerance=0.5)
    positions_only = search_viscosity(scene, sequence, frames, l1, velocity_weight=0.0)
    viscosity, loss = positions_only.evaluations[-1]
    with torch.no_grad():
        scene.spnet.params.viscosity.fill_(viscosity)
    assert loss == expected_loss(scene, sequence, frames, loss="l1", horizon=2, velocity_weight=0.0)
    assert loss != expected_loss(scene, sequence, frames, loss="l1", horizon=2)


def test_l1_rejects_mismatched_particle_counts() -> None:
    """The L1 loss needs corresponding particles: different counts, shapes or an all-dropped mask are clear errors."""
    a, b = torch.zeros(2, 10, 3), torch.zeros(2, 9, 3)
    with pytest.raises(ValueError, match="10 particles and the truth 9"):
        l1_state_loss(a, a, b, b)
    with pytest.raises(ValueError, match="velocities must have the positions' shape"):
        l1_state_loss(a, a[:, :5], a, a)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        l1_state_loss(a[..., :2], a[..., :2], a[..., :2], a[..., :2])
    with pytest.raises(ValueError, match="no observed particle"):
        l1_state_loss(a, a, a, a, observed=torch.zeros(2, 10, dtype=torch.bool))


def test_projection_rejects_empty_images(scene) -> None:
    """Particles outside the camera's view (an empty true image), zero particles and zero-size images are errors."""
    inside = torch.tensor([[[0.0, 0.05, 0.0]]]).repeat(2, 5, 1)
    behind = torch.tensor([[[0.0, 0.05, 2.0]]]).repeat(2, 5, 1)  # behind the camera at z = 0.75
    assert float(projection_loss(scene, inside, inside)) == 0.0
    with pytest.raises(ValueError, match="empty"):
        projection_loss(scene, inside, behind)
    with pytest.raises(ValueError, match="no particles"):
        soft_projection(scene, torch.zeros(2, 0, 3))
    with pytest.raises(ValueError, match="empty images"):
        image_l1(torch.zeros(2, 0, 4), torch.zeros(2, 0, 4))
    with pytest.raises(ValueError, match="one shape"):
        image_l1(torch.zeros(2, 3, 4), torch.zeros(2, 4, 3))
    # No correspondence is needed: different particle counts are fine.
    assert float(projection_loss(scene, inside, inside[:, :3])) >= 0.0


def test_inactive_or_bad_parameters_are_errors(tiny, sequence) -> None:
    """Identifying a term that is off (λ_s = 0 when built), or a non-positive guess, fails with a clear message."""
    scene = LadleScene(tiny.scene)  # surface tension 0: not computed
    with pytest.raises(ValueError, match="not active"):
        identify_sequence(scene, sequence, ["surface_tension"], [0.001], iterations=1)
    with pytest.raises(ValueError, match="finite values > 0"):
        identify_sequence(scene, sequence, ["viscosity"], [-1.0], iterations=1)
    with pytest.raises(ValueError, match="unknown parameter"):
        identify_sequence(scene, sequence, ["stickiness"], [1.0], iterations=1)
    with pytest.raises(ValueError, match="start_frames"):
        identify_sequence(scene, sequence, ["viscosity"], [40.0], iterations=1, start_frames=[sequence.frame_count])


def test_start_frames_restrict_the_sampled_batches(tiny, sequence, monkeypatch) -> None:
    """With ``start_frames`` every batch starts at one of them."""
    import spnets_gym.identify as identify_module

    seen: list[int] = []
    original = identify_module.batch_loss

    def recording(scene, sequence, index, **kwargs):
        seen.extend(int(i) for i in index)
        return original(scene, sequence, index, **kwargs)

    monkeypatch.setattr(identify_module, "batch_loss", recording)
    identify_sequence(LadleScene(tiny.scene), sequence, ["viscosity"], [40.0], iterations=3, batch_size=4,
                      start_frames=[3, 7])
    assert len(seen) == 12 and set(seen) <= {3, 7}


def test_a_model_at_half_the_time_step_takes_two_steps_a_frame(tiny) -> None:
    """A model at Δt/2 takes two steps a recorded frame: from a truth made at Δt/2 (same passes, float64, the ladle
    parked in the liquid) its one-frame predictions from every frame match the truth to the storage's float32
    round-off, and the model at Δt's do not. A time step that does not divide the frame interval is an error."""
    scene_config = replace(tiny.scene, fluid=replace(tiny.scene.fluid, viscosity=TRUE_VISCOSITY),
                           script=((0.0, -0.03, 0.012, 0.0),))

    def model(divisor: float) -> LadleScene:
        physics = replace(scene_config.physics, timestep=scene_config.physics.timestep / divisor)
        return LadleScene(replace(scene_config, physics=physics), dtype=torch.float64)

    full, half = model(1.0), model(2.0)
    truth = TruthConfig(frames=12, iterations=full.spnet.config.iterations, substeps=2, dtype="float64")
    sequence = generate_sequence(full, scene_config.fluid, truth)
    assert steps_per_frame(full, sequence) == 1 and steps_per_frame(half, sequence) == 2
    frames = np.arange(sequence.frame_count - 1)
    recorded = sequence.frames(frames + 1, dtype=torch.float64)[0]
    with torch.no_grad():
        matched = (rollout_frames(half, sequence, frames, 1)[0] - recorded).abs().max()
        unmatched = (rollout_frames(full, sequence, frames, 1)[0] - recorded).abs().max()
    assert matched < 1e-6 and unmatched > 100 * matched, (matched, unmatched)
    with pytest.raises(ValueError, match="whole number"):
        rollout_frames(model(2.5), sequence, [0], 1)


def test_interpolated_poses_take_the_shorter_arc() -> None:
    """Halfway from the identity to 90° about z is 45° about z, whichever sign the second quaternion has;
    translations are interpolated linearly and the ends are returned as they are."""
    identity = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=torch.float64)
    quarter = torch.tensor([[[np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]]], dtype=torch.float64)
    eighth = torch.tensor([[[np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)]]], dtype=torch.float64)
    start, end = torch.zeros(1, 1, 3, dtype=torch.float64), torch.tensor([[[0.2, -0.4, 0.0]]], dtype=torch.float64)
    for target in (quarter, -quarter):
        translation, rotation = interpolate_poses(start, identity, end, target, 0.5)
        torch.testing.assert_close(rotation, eighth)
        torch.testing.assert_close(translation, 0.5 * end)
    torch.testing.assert_close(interpolate_poses(start, identity, end, -quarter, 1.0)[1], -quarter)


def test_a_joint_fit_shares_one_value_and_fits_the_others_per_sequence(tiny) -> None:
    """Two sequences of one liquid (λ_c = 0.1) at λ_v = 40 and 80, fitted jointly from λ_c = 0.13, λ_v = 60 with
    λ_c shared: the two histories hold the same λ_c at every iteration, and each λ_v heads to its own truth."""
    truths = ((0.1, 40.0), (0.1, 80.0))
    scene = LadleScene(replace(tiny.scene, fluid=replace(tiny.scene.fluid, cohesion=0.13, viscosity=60.0)))
    sequences = [generate_sequence(scene, replace(tiny.scene.fluid, cohesion=c, viscosity=v), tiny.truth)
                 for c, v in truths]  # not cached: the module's cache holds one sequence (a test counts them)
    low, high = identify_jointly(scene, sequences, ["cohesion", "viscosity"], [0.13, 60.0], shared=["cohesion"],
                                 iterations=30, batch_size=4, learning_rate=0.03, sequence_indices=[3, 5])
    np.testing.assert_array_equal(low.values[:, 0], high.values[:, 0])
    assert (low.sequence, high.sequence) == (3, 5) and low.truth == truths[0] and high.truth == truths[1]
    assert low.values[-1, 1] < 50.0 < 70.0 < high.values[-1, 1]
    assert np.all(low.rel_error[-1] < low.rel_error[0]) and np.all(high.rel_error[-1] < high.rel_error[0])
    with pytest.raises(ValueError, match="shared must be distinct names"):
        identify_jointly(scene, sequences, ["viscosity"], [60.0], shared=["cohesion"], iterations=1)
    with pytest.raises(ValueError, match="one entry per sequence"):
        identify_jointly(scene, sequences, ["viscosity"], [60.0], sequence_indices=[0], iterations=1)


def test_config_validation() -> None:
    """Unknown keys, NaN and inconsistent rows are rejected when the config is loaded."""
    with pytest.raises(ConfigError, match="iteratons"):
        from_dict(IdentifyConfig, {"iteratons": 3})
    with pytest.raises(ConfigError, match="learning_rate"):
        from_dict(IdentifyConfig, {"learning_rate": float("nan")})
    with pytest.raises(ConfigError, match="rows of 2 values"):
        from_dict(IdentifyConfig, {"truths": [[0.1]]})
    with pytest.raises(ConfigError, match="> 0"):
        from_dict(IdentifyConfig, {"truths": [[0.0, 60.0]]})
    default = load_yaml(IdentifyConfig, ROOT / "configs/identify/ladle.yaml")
    # The YAML is the code defaults (it may pin the cache folder; the code default is the shared cache root).
    assert len(default.run_sequences) == 9 and replace(default, cache_dir=None) == IdentifyConfig()
    finer = default.truth.iterations > default.scene.physics.iterations or default.truth.substeps > 1
    assert finer  # a higher-fidelity truth than the model: not an inverse crime


def test_sequences_are_cached_by_config(tiny, scene, sequence, tmp_path) -> None:
    """The cache returns the stored frames for the same config and a new key for another fidelity; float16 storage
    round-trips within its precision."""
    fluid = replace(tiny.scene.fluid, viscosity=TRUE_VISCOSITY)
    again = load_or_generate(scene, fluid, tiny.truth, cache_dir=tiny.cache_dir)
    assert again.key == sequence.key and np.array_equal(again.positions, sequence.positions)
    assert len(list(Path(tiny.cache_dir).glob("ladle-*.npz"))) == 1
    short = TruthConfig(frames=4, iterations=4, storage_dtype="float16")
    half = load_or_generate(scene, fluid, short, cache_dir=tmp_path)
    assert half.key != sequence.key and half.positions.dtype == np.float16 and half.frame_count == 4
    full = generate_sequence(scene, fluid, replace(short, storage_dtype="float32"))
    assert np.abs(half.positions.astype(np.float64) - full.positions).max() < 2e-4
    assert sequence.frames([0, 1])[0].shape == (2, sequence.particle_count, 3)


def test_truth_does_not_depend_on_the_model_dtype(tiny) -> None:
    """Scenes in float32 and float64 share a cache key, so they must generate the same ground truth."""
    fluid = replace(tiny.scene.fluid, viscosity=TRUE_VISCOSITY)
    truth = replace(tiny.truth, frames=12)
    single, double = (LadleScene(tiny.scene, dtype=d) for d in (torch.float32, torch.float64))
    a, b = generate_sequence(single, fluid, truth), generate_sequence(double, fluid, truth)
    assert a.key == b.key
    np.testing.assert_array_equal(a.positions, b.positions)


def test_truncated_cache_file_is_regenerated(tiny, scene, tmp_path) -> None:
    """A truncated cache file is replaced by a fresh generation instead of raising."""
    fluid = replace(tiny.scene.fluid, viscosity=TRUE_VISCOSITY)
    truth = replace(tiny.truth, frames=6)
    first = load_or_generate(scene, fluid, truth, cache_dir=tmp_path)
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(path.read_bytes()[:200])
    again = load_or_generate(scene, fluid, truth, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.positions, first.positions)



def test_sequences_are_cached_under_the_cache_root(tiny, scene, tmp_path, monkeypatch) -> None:
    """Without a cache_dir, sequences go to sequences/ under $SPNETS_GYM_CACHE; use_cache=False writes nothing."""
    monkeypatch.setenv(CACHE_ENV_VAR, str(tmp_path / "root"))
    fluid = replace(tiny.scene.fluid, viscosity=TRUE_VISCOSITY)
    truth = replace(tiny.truth, frames=3)
    load_or_generate(scene, fluid, truth)
    assert default_cache_dir() == tmp_path / "root" / "sequences"
    assert len(list(default_cache_dir().glob("ladle-*.npz"))) == 1
    load_or_generate(scene, fluid, replace(truth, frames=4), use_cache=False)
    assert len(list((tmp_path / "root").rglob("*.npz"))) == 1 and not list(tmp_path.rglob("*.tmp*"))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_identify_runs_on_cuda(tiny) -> None:
    """identify takes Adam steps with the scene on cuda."""
    histories = identify(replace(tiny, iterations=2, losses=("l1",)), device="cuda")
    assert np.isfinite(histories[0].values).all()
