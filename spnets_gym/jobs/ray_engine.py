"""Ray, the optional engine of ``train.py sweep`` and ``train --seeds --engine ray``: whether it is installed and
one way to connect to it.

Ray is never a dependency of the core: ``pip install "spnets-gym[ray]"`` (or ``scripts/setup.sh ray``) installs
it. :func:`ray_session` joins the cluster at ``address`` (or ``RAY_ADDRESS``), else starts a local Ray on this
machine; a Ray the caller already started (``ray.init()`` in a script) is used as it is and left running.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["RAY_MISSING", "ray_available", "ray_missing", "ray_session"]

#: What a command that needs Ray says without it (``{what}``: the command).
RAY_MISSING = '{what} runs on Ray, which is not installed: pip install "spnets-gym[ray]" (or scripts/setup.sh ray)'


def ray_available() -> bool:
    """Whether Ray Tune can be imported."""
    try:
        import ray.tune  # noqa: F401
    except ImportError:
        return False
    return True


def ray_missing(what: str) -> str:
    """:data:`RAY_MISSING` for the command ``what``."""
    return RAY_MISSING.format(what=what)


@contextmanager
def ray_session(address: str | None = None) -> Iterator[None]:
    """Ray connected for the block: the cluster at ``address`` or ``RAY_ADDRESS``, else a local Ray (no dashboard;
    the workers' output is not echoed). Shut down at the end only if this call started it."""
    import ray

    started = not ray.is_initialized()
    if started:
        address = address or os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        if started:
            ray.shutdown()
