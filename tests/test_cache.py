"""spnets_gym.cache: one cache root (with its environment override) and atomic file writes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from spnets_gym.cache import CACHE_ENV_VAR, atomic_path, cache_dir, cache_root, save_npz_atomic


def test_cache_root_follows_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """$SPNETS_GYM_CACHE wins, then $XDG_CACHE_HOME/spnets_gym, then ~/.cache/spnets_gym; kinds are sub-folders."""
    monkeypatch.delenv(CACHE_ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "spnets_gym"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "spnets_gym"
    monkeypatch.setenv(CACHE_ENV_VAR, str(tmp_path / "mine"))
    assert cache_root() == tmp_path / "mine" and cache_dir("sdf") == tmp_path / "mine" / "sdf"
    assert not (tmp_path / "mine").exists()  # asking does not create it
    for bad in ("", "..", "a/b"):
        with pytest.raises(ValueError, match="plain folder name"):
            cache_dir(bad)


def test_save_npz_atomic_round_trips_and_replaces(tmp_path: Path) -> None:
    """save_npz_atomic creates the folder, writes exactly the file asked for, and replaces an older one whole."""
    path = tmp_path / "deep" / "grid.npz"
    save_npz_atomic(path, values=np.arange(6.0).reshape(2, 3), key="a")
    save_npz_atomic(path, values=np.ones(4), key="b")
    with np.load(path) as data:
        assert data["values"].tolist() == [1.0, 1.0, 1.0, 1.0] and str(data["key"]) == "b"
    assert sorted(p.name for p in path.parent.iterdir()) == ["grid.npz"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600: others can read the cache


def test_atomic_path_keeps_the_old_file_when_the_writer_fails(tmp_path: Path) -> None:
    """A writer that raises leaves the target as it was and no temporary file behind."""
    target = tmp_path / "summary.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["summary.json"]
