"""Shared fixtures of the test suite."""

from __future__ import annotations

import numba
import pytest
import torch

from spnets_gym.physics import set_threads


@pytest.fixture(autouse=True)
def one_thread():
    """Tests use tiny systems: one thread (torch's and the compiled kernels') avoids thread start-up costs
    (restored afterwards)."""
    threads = torch.get_num_threads(), numba.get_num_threads()
    set_threads(1)
    yield
    torch.set_num_threads(threads[0])
    numba.set_num_threads(threads[1])


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler (KeyboardInterrupt) for a test that sends real SIGINTs, restored afterwards: a
    suite started in the background by a non-interactive shell inherits SIGINT ignored, and Python then installs
    no handler."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)
