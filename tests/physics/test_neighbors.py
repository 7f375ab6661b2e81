"""Neighbour search: compiled and PyTorch paths against an O(N²) brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spnets_gym.physics.neighbors import NeighborList, brute_force_pairs, find_neighbors

H = 0.1
BACKENDS = ["torch", "numba"]


def as_pairs(neighbors) -> list[tuple[int, int]]:
    return [(min(a, b), max(a, b)) for a, b in zip(neighbors.first.tolist(), neighbors.second.tolist())]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dim", [2, 3])
def test_matches_brute_force_random(backend: str, dim: int) -> None:
    """Random batched particles: exactly the brute-force pair set, each pair once."""
    gen = torch.Generator().manual_seed(dim)
    positions = torch.rand(3, 250, dim, generator=gen, dtype=torch.float64) * 0.6 - 0.2
    pairs = as_pairs(find_neighbors(positions, H, backend=backend))
    assert len(pairs) == len(set(pairs))
    assert set(pairs) == brute_force_pairs(positions, H)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dim", [2, 3])
def test_particles_exactly_on_cell_boundaries(backend: str, dim: int) -> None:
    """A lattice with spacing h/2 puts particles on cell faces; pairs at exactly d = h are excluded."""
    axis = torch.arange(6, dtype=torch.float64) * (H / 2) - H
    grid = torch.stack(torch.meshgrid(*([axis] * dim), indexing="ij"), -1).reshape(1, -1, dim)
    pairs = set(as_pairs(find_neighbors(grid, H, backend=backend)))
    assert pairs == brute_force_pairs(grid, H)
    assert len(pairs) > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_batches_do_not_interact(backend: str) -> None:
    """Identical particles in two batch elements never pair across the batch."""
    positions = torch.zeros(2, 3, 3, dtype=torch.float64)
    positions[:, 1, 0] = 0.05
    positions[:, 2, 0] = 0.5
    pairs = as_pairs(find_neighbors(positions, H, backend=backend))
    assert sorted(pairs) == [(0, 1), (3, 4)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_coincident_and_far_apart(backend: str) -> None:
    """Coincident particles are neighbours; a runaway particle 1 km away neither breaks nor joins the search."""
    positions = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [1000.0, -5e3, 2.0]]])
    pairs = set(as_pairs(find_neighbors(positions, H, backend=backend)))
    assert pairs == {(0, 1), (0, 2), (1, 2)}


def test_empty_and_single_particle() -> None:
    """0 and 1 particles give an empty pair list."""
    for count in (0, 1):
        neighbors = find_neighbors(torch.zeros(1, count, 3), H)
        assert neighbors.pair_count == 0


def test_rejects_bad_input() -> None:
    """NaN positions, wrong shapes and bad radii raise ValueError naming the problem."""
    for bad in ([float("nan")], [float("inf")], [float("inf"), -float("inf")]):  # the last two sum to NaN
        positions = torch.zeros(1, 4, 3)
        positions[0, :len(bad), 1] = torch.tensor(bad)
        with pytest.raises(ValueError, match="NaN or inf"):
            find_neighbors(positions, H)
    huge = torch.zeros(1, 4, 3)
    huge[0, :2, 0] = 3e38  # finite, though their sum overflows float32: accepted
    assert find_neighbors(huge, H).pair_count == 2
    with pytest.raises(ValueError, match="shape"):
        find_neighbors(torch.zeros(4, 3), H)
    with pytest.raises(ValueError, match="radius"):
        find_neighbors(torch.zeros(1, 4, 3), 0.0)


def test_batch_offsets_find_each_elements_pairs() -> None:
    """The pairs come grouped by batch element; batch_offsets delimits them, survives among(), and is None for a
    list that is not grouped."""
    gen = torch.Generator().manual_seed(5)
    positions = torch.rand(3, 60, 3, generator=gen, dtype=torch.float64) * 0.4
    neighbors = find_neighbors(positions, 0.1)
    offsets = neighbors.batch_offsets
    assert offsets is not None and offsets.shape == (4,) and int(offsets[-1]) == neighbors.pair_count
    for b in range(3):
        rows = slice(int(offsets[b]), int(offsets[b + 1]))
        assert bool((neighbors.first[rows] // 60 == b).all()) and bool((neighbors.second[rows] // 60 == b).all())
        assert int(offsets[b + 1] - offsets[b]) == int((neighbors.first // 60 == b).sum())
    members = torch.rand(180, generator=gen) < 0.7
    assert neighbors.among(members).batch_offsets is not None
    order = torch.randperm(neighbors.pair_count, generator=gen)
    shuffled = NeighborList(neighbors.first[order], neighbors.second[order], 3, 60, 0.1)
    assert shuffled.batch_offsets is None


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_search_offsets_equal_those_computed_from_the_pairs(backend: str) -> None:
    """The compiled search hands over the offsets it knows; they equal the ones computed from the pairs, also with
    empty elements and elements without pairs. among() with every particle a member is the list itself."""
    gen = torch.Generator().manual_seed(6)
    positions = torch.rand(5, 40, 3, generator=gen, dtype=torch.float64) * 0.4
    lattice = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 3, indexing="ij"), dim=-1).reshape(-1, 3)[:40]
    positions[1] = 0.15 * lattice  # farther apart than the radius: no pairs in element 1
    positions[3] = positions[3, :1]  # all coincident
    neighbors = find_neighbors(positions, 0.1, backend=backend)
    assert (neighbors.known_batch_offsets is not None) == (backend == "numba")
    recomputed = NeighborList(neighbors.first, neighbors.second, 5, 40, 0.1).batch_offsets
    assert torch.equal(neighbors.batch_offsets, recomputed)
    assert int(recomputed[2] - recomputed[1]) == 0 and int(recomputed[4] - recomputed[3]) == 40 * 39 // 2
    assert neighbors.among(torch.ones(200, dtype=torch.bool)) is neighbors


@pytest.mark.parametrize(("crowd", "beyond_the_limit"), [(48, "compiled"), (49, "torch"), (200, "compiled")])
def test_a_full_table_row_and_an_overflowing_one(crowd: int, beyond_the_limit: str, monkeypatch) -> None:
    """``crowd + 1`` coincident particles: the first has ``crowd`` half-shell neighbours. A row of exactly the
    table's width (48) fits; a wider one gets the table searched again as wide as it (no hand-over to PyTorch).
    With the wider table's entry limit at 1, PyTorch lists the pairs, unless the pairs alone are a quarter of that
    table's entries (the crowd of 200: 20k pairs). All list every pair. Candidates tested after a full row (written
    to the scratch column, then dropped) corrupt nothing."""
    from spnets_gym.physics import _cell_list_numba

    gen = torch.Generator().manual_seed(7)
    spread = torch.rand(1, 200, 3, generator=gen, dtype=torch.float64) * 0.6
    # The crowd at one corner of a cell, and three particles at its far corner: in the same cell, listed after the
    # crowd, but farther than H from it.
    crowd_at = torch.full((1, crowd + 1, 3), 0.801, dtype=torch.float64)
    far_corner = torch.full((1, 3, 3), 0.899, dtype=torch.float64) + 1e-4 * torch.arange(3.0)[None, :, None]
    positions = torch.cat([crowd_at, far_corner, spread], dim=1)
    for limit, compiled in ((_cell_list_numba._RETRY_ENTRIES, True), (1, beyond_the_limit == "compiled")):
        monkeypatch.setattr(_cell_list_numba, "_RETRY_ENTRIES", limit)
        neighbors = find_neighbors(positions, H, backend="numba")
        assert (neighbors.known_batch_offsets is not None) == compiled
        found = {(min(a, b), max(a, b)) for a, b in zip(neighbors.first.tolist(), neighbors.second.tolist())}
        assert len(found) == neighbors.pair_count and found == brute_force_pairs(positions, H)


@pytest.mark.parametrize("dim", [2, 3])
def test_far_apart_elements_keep_the_compiled_search(dim: int) -> None:
    """Each batch element gets a grid over its own particles: elements 500 m apart (one grid around all of them
    would hold ~10¹¹ cells) stay on the compiled search, with every element's pairs in the dense path's order;
    one element spread that far (a grid too large even alone) gets a virtual grid, still compiled. Both list every
    pair; a coordinate beyond the cell arithmetic (10⁸ m) hands over to PyTorch."""
    gen = torch.Generator().manual_seed(9)
    positions = torch.rand(3, 120, dim, generator=gen, dtype=torch.float64) * 0.5
    positions[1] += 500.0
    positions[2] -= 500.0
    neighbors = find_neighbors(positions, H, backend="numba")
    assert neighbors.known_batch_offsets is not None  # the compiled search
    assert set(as_pairs(neighbors)) == brute_force_pairs(positions, H) and neighbors.pair_count > 0
    for element in range(3):  # each element's list is the one it gets searched alone, in the same order
        alone = find_neighbors(positions[element:element + 1], H, backend="numba")
        lo, hi = neighbors.batch_offsets[element:element + 2].tolist()
        assert torch.equal(neighbors.first[lo:hi] - 120 * element, alone.first)
        assert torch.equal(neighbors.second[lo:hi] - 120 * element, alone.second)
    spread = positions.clone()
    spread[0, 0] += 1000.0  # element 0 alone now spans 1 km: a virtual grid
    virtual = find_neighbors(spread, H, backend="numba")
    assert virtual.known_batch_offsets is not None  # still the compiled search
    assert set(as_pairs(virtual)) == brute_force_pairs(spread, H)
    spread[0, 0] += 1e8  # beyond 2^24 cells
    fallback = find_neighbors(spread, H, backend="numba")
    assert fallback.known_batch_offsets is None  # the PyTorch path
    assert set(as_pairs(fallback)) == brute_force_pairs(spread, H)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_virtual_grid_lists_the_dense_grids_pairs(dim: int, monkeypatch) -> None:
    """With no dense grid allowed, the compiled search sorts the keys and finds each row by bisection: exactly the
    dense grid's pairs, in the same order, and the same element offsets and layout (batches with an empty element,
    coincident particles, particles on cell faces)."""
    from spnets_gym.physics import neighbors as module

    gen = torch.Generator().manual_seed(12)
    positions = torch.rand(4, 150, dim, generator=gen, dtype=torch.float64) * 0.5
    positions[1] = torch.round(positions[1] / (H / 2)) * (H / 2)  # on cell faces
    positions[2, :20] = positions[2, :1]  # coincident
    positions[3] = 10.0 * torch.arange(150.0, dtype=torch.float64)[:, None]  # no pairs
    dense = find_neighbors(positions, H, backend="numba")
    monkeypatch.setattr(module, "_DENSE_CELLS_MIN", 0)
    monkeypatch.setattr(module, "_DENSE_CELLS_PER_PARTICLE", 0)
    virtual = find_neighbors(positions, H, backend="numba")
    assert virtual.known_batch_offsets is not None and virtual.pair_count > 0
    for name in ("first", "second", "known_batch_offsets"):
        assert torch.equal(getattr(virtual, name), getattr(dense, name)), name
    assert torch.equal(virtual.known_layout[0], dense.known_layout[0])
    assert virtual.known_layout[1] == dense.known_layout[1]


def test_among_keeps_the_element_offsets() -> None:
    """among() hands the kept pairs' element offsets on (no search over the pairs later); they equal the ones
    computed from the kept pairs, with elements that lose every pair and an element with none to begin with."""
    gen = torch.Generator().manual_seed(10)
    positions = torch.rand(4, 60, 3, generator=gen, dtype=torch.float64) * 0.3
    positions[2] = 0.0
    positions[2, :, 0] = 0.2 * torch.arange(60.0, dtype=torch.float64)  # no pairs in element 2
    neighbors = find_neighbors(positions, H, backend="numba")
    members = torch.rand(240, generator=gen) > 0.3
    members[:60] = False  # element 0 loses every pair
    kept = neighbors.among(members)
    assert kept.known_batch_offsets is not None and kept.pair_count < neighbors.pair_count
    recomputed = NeighborList(kept.first, kept.second, 4, 60, H).batch_offsets
    assert torch.equal(kept.batch_offsets, recomputed)
    assert int(recomputed[1]) == 0 and int(recomputed[3] - recomputed[2]) == 0 and int(recomputed[4]) > 0


def _chunk_spans(neighbors: NeighborList, bounds) -> torch.Tensor:
    """How many chunks past its first each particle's pairs reach (0 or 1 for valid scatter chunks; −1: no pairs)."""
    chunk_of = torch.bucketize(torch.arange(neighbors.pair_count), torch.from_numpy(bounds[1:]), right=True)
    particles = torch.cat([neighbors.first, neighbors.second])
    chunks = torch.cat([chunk_of, chunk_of])
    size = neighbors.batch_size * neighbors.particle_count
    low = torch.full((size,), 10**9, dtype=torch.long).scatter_reduce(0, particles, chunks, "amin")
    high = torch.full((size,), -1, dtype=torch.long).scatter_reduce(0, particles, chunks, "amax")
    return torch.where(high >= 0, high - low, -1)


@pytest.mark.parametrize("case", ["lattice", "random batch", "plane", "kept"])
def test_the_search_layout_cuts_scatter_chunks(case: str) -> None:
    """The compiled search's pair layout (grouped by a sorted slot, the other particle at most ``reach`` slots
    ahead) holds, and the chunks cut from it without a pass over the pairs put every particle's pairs in two
    consecutive chunks at most (also after among()), as many chunks as allowed where the list is long enough."""
    from spnets_gym.physics import _pass_kernels_numba as kernels

    gen = torch.Generator().manual_seed(11)
    axis = torch.arange(12, dtype=torch.float64) * (H / 2)
    lattice = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(1, -1, 3)
    positions = {"lattice": lattice + 0.004 * torch.randn(lattice.shape, generator=gen, dtype=torch.float64),
                 "random batch": torch.rand(3, 600, 3, generator=gen, dtype=torch.float64) * 0.45,
                 "plane": torch.rand(1, 700, 2, generator=gen, dtype=torch.float64) * 0.9,
                 "kept": lattice}[case]
    neighbors = find_neighbors(positions, H, backend="numba")
    if case == "kept":
        neighbors = neighbors.among(torch.rand(lattice.shape[1], generator=gen) > 0.2)
    slot_offsets, reach = neighbors.known_layout
    assert int(slot_offsets[-1]) == neighbors.pair_count and reach > 0
    group = torch.repeat_interleave(torch.arange(slot_offsets.numel() - 1), slot_offsets.diff())
    slot_of = torch.full((positions.shape[0] * positions.shape[1],), -1, dtype=torch.long)
    slot_of[neighbors.first] = group  # every pair of a group has the group's particle first
    assert torch.equal(slot_of[neighbors.first], group)
    ahead = slot_of[neighbors.second] - group
    known = slot_of[neighbors.second] >= 0
    assert bool((ahead[known] > 0).all()) and int(ahead[known].max()) <= reach
    for target in (16, 8, 4):
        bounds = kernels.slot_chunks(slot_offsets.numpy(), reach, target, 2)
        spans = _chunk_spans(neighbors, bounds)
        assert int(spans.max()) <= 1 and bounds[0] == 0 and bounds[-1] == neighbors.pair_count
        assert bool((np.diff(bounds) > 0).all())
        if case == "lattice":
            assert bounds.shape[0] - 1 >= min(target, 4)
    scan = kernels.scatter_chunks(neighbors.first.numpy(), neighbors.second.numpy(), slot_of.numel(), 8, 2)
    assert int(_chunk_spans(neighbors, scan).max()) <= 1  # the pass over the pairs, for lists without a layout


@pytest.mark.parametrize("count", [0, 1, 2, 5, 64, 1001])
def test_the_compiled_sort_and_bisection_equal_numpys(count: int) -> None:
    """The virtual grid's own stable argsort and bisection (compiled in place of NumPy's, which compile slowly):
    NumPy's stable order, ties included, and both sides of ``searchsorted``, keys present and absent."""
    from spnets_gym.physics._cell_list_numba import _bisect, _stable_argsort

    keys = np.random.default_rng(count).integers(0, 12, count).astype(np.int64)
    np.testing.assert_array_equal(_stable_argsort(keys), np.argsort(keys, kind="stable"))
    ordered = np.sort(keys)
    for key in range(-1, 14):
        assert _bisect(ordered, key, False) == np.searchsorted(ordered, key, side="left")
        assert _bisect(ordered, key, True) == np.searchsorted(ordered, key, side="right")
