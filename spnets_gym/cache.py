"""Where spnets-gym caches computed data on disk, and how files are written so that readers never see half one.

One cache root holds every cache, one sub-folder per kind:

* ``sdf/``        sampled mesh SDF grids (:meth:`spnets_gym.physics.GridSDF.from_mesh`);
* ``sequences/``  ground-truth fluid sequences (:func:`spnets_gym.datasets.load_or_generate`).

The root is ``$SPNETS_GYM_CACHE`` if that variable is set, else ``$XDG_CACHE_HOME/spnets_gym``, else
``~/.cache/spnets_gym``. Every cache file can be deleted at any time: it is regenerated on demand, and a
file that cannot be read (truncated, foreign, an older layout) is treated as missing.

Writes are atomic: the data goes to a temporary file in the target's folder, which then replaces the
target with :func:`os.replace`. A crash leaves either the old file or the new one, never a torn one.

This module imports only the standard library and NumPy, so the physics core can use it.
"""

from __future__ import annotations

import contextlib
import os
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "CACHE_ENV_VAR",
    "UNREADABLE_CACHE_ERRORS",
    "atomic_path",
    "cache_dir",
    "cache_root",
    "save_npz_atomic",
]

#: Environment variable that overrides the cache root.
CACHE_ENV_VAR = "SPNETS_GYM_CACHE"

#: What reading a truncated or foreign ``.npz`` can raise; callers catch these and regenerate the file.
UNREADABLE_CACHE_ERRORS: tuple[type[BaseException], ...] = (
    OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile,
)


def cache_root() -> Path:
    """The cache root: ``$SPNETS_GYM_CACHE``, else ``$XDG_CACHE_HOME/spnets_gym``, else ``~/.cache/spnets_gym``.

    Read at every call, so setting the variable later takes effect. The folder is not created here.
    """
    override = os.environ.get(CACHE_ENV_VAR)
    if override:
        return Path(override).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "spnets_gym"


def cache_dir(kind: str) -> Path:
    """The sub-folder of :func:`cache_root` for one kind of cached data (``"sdf"``, ``"sequences"``, ...).

    Raises:
        ValueError: ``kind`` is empty or not a single plain folder name.
    """
    if not kind or kind in (".", "..") or "/" in kind or "\\" in kind:
        raise ValueError(f"cache kind must be a plain folder name such as 'sdf', got {kind!r}")
    return cache_root() / kind


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on normal exit it replaces ``path`` atomically.

    The parent folder is created. If the body raises, the temporary file is removed and ``path`` is
    left as it was. ``suffix`` is the temporary file's ending (``np.savez`` appends ``.npz`` to names
    without it, so pass ``".npz"`` when writing through a file name rather than a handle).

    Example:
        >>> with atomic_path(run / "summary.json") as tmp:  # doctest: +SKIP
        ...     tmp.write_text(json.dumps(summary))
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    # A unique name created with open(..., "x") rather than tempfile.mkstemp, whose 0600 mode would
    # make cache files and run folders unreadable to anyone else; this way the umask decides as usual.
    tmp = target.with_name(f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}{suffix}")
    tmp.open("xb").close()
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_npz_atomic(path: str | Path, **arrays: object) -> Path:
    """Write ``arrays`` as an uncompressed ``.npz`` at ``path`` atomically (temporary file + :func:`os.replace`).

    Args:
        path: the target file (its folder is created).
        **arrays: name → array-like (anything :func:`numpy.savez` accepts: arrays, scalars, strings).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    target = Path(path)
    with atomic_path(target, suffix=".npz") as tmp:
        with tmp.open("wb") as handle:
            np.savez(handle, **arrays)
    return target
