"""``spnets_gym.physics`` imports its public names on first use (PEP 562), so that its kernel modules load without
torch (a compile worker's start)."""

from __future__ import annotations

import subprocess
import sys

import pytest

import spnets_gym.physics as physics


def test_every_public_name_resolves_to_its_submodules_object() -> None:
    import spnets_gym.physics.pbf as pbf

    for name in physics.__all__:
        assert getattr(physics, name) is not None, name
    assert physics.SPNet is pbf.SPNet and set(physics.__all__) <= set(dir(physics))
    assert physics.fused_pass.__name__ == "spnets_gym.physics.fused_pass"  # a submodule, as the eager imports gave


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'SPNett'"):
        physics.SPNett  # noqa: B018 - the lookup is the point


def test_the_package_alone_imports_no_torch() -> None:
    probe = "import sys, spnets_gym.physics, spnets_gym.physics.kernel_manifest; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          check=True).stdout.strip() == "False"
