"""Package layout: the core imports no RL libraries, and envs/policies live inside spnets_gym."""

from __future__ import annotations

import subprocess
import sys


def test_physics_imports_neither_gymnasium_nor_sb3() -> None:
    """The physics core and the scenes (imported and used) load neither gymnasium nor stable_baselines3."""
    code = (
        "import sys, torch, spnets_gym.physics as p\n"
        "import spnets_gym.scene, spnets_gym.camera, spnets_gym.geometry\n"
        "from spnets_gym.scenes import make_scene\n"
        "net = p.SPNet()\n"
        "net(torch.zeros(1, 8, 3), torch.zeros(1, 8, 3))\n"
        "make_scene('pouring')\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('gymnasium', 'gym', 'stable_baselines3')]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_envs_and_policies_are_subpackages() -> None:
    """envs/ and policies/ install as spnets_gym.envs / spnets_gym.policies, with no top-level twins."""
    import importlib.util

    import spnets_gym.envs
    import spnets_gym.policies

    assert spnets_gym.envs.__name__ == "spnets_gym.envs"
    assert spnets_gym.policies.__name__ == "spnets_gym.policies"
    for name in ("envs", "policies"):
        spec = importlib.util.find_spec(name)
        assert spec is None or "site-packages" not in str(spec.origin), spec


def test_every_subpackage_is_packaged() -> None:
    """pyproject.toml lists every package under spnets_gym/ (a missing one breaks non-editable installs)."""
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(init.parent.relative_to(root).parts) for init in (root / "spnets_gym").rglob("__init__.py")}
    assert found <= listed, f"not in pyproject.toml packages: {sorted(found - listed)}"
