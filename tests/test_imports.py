"""Package layout: the core imports no RL libraries, and envs/policies live inside spnets_gym."""

from __future__ import annotations

import subprocess
import sys


CORE_MODULES = ("physics", "scenes", "camera.py", "geometry.py", "config.py", "render.py", "registry.py",
                "jobs/base.py", "jobs/rundir.py", "jobs/simulate.py")
RL_LIBRARIES = ("gymnasium", "gym", "stable_baselines3")


def _imported_roots(path) -> set[str]:
    import ast

    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def test_core_modules_import_no_rl_library() -> None:
    """The physics core, the scenes and their helpers never import gymnasium or stable_baselines3."""
    from pathlib import Path

    package = Path(__file__).resolve().parents[1] / "spnets_gym"
    files = [f for name in CORE_MODULES for f in ((package / name).rglob("*.py") if (package / name).is_dir()
                                                   else [package / name])]
    assert len(files) > 10
    offenders = {str(f.relative_to(package)): sorted(_imported_roots(f) & set(RL_LIBRARIES)) for f in files}
    assert not {k: v for k, v in offenders.items() if v}


def test_core_runs_without_rl_libraries() -> None:
    """With gymnasium and SB3 unimportable, the core and the scenes still import and run (registration is skipped)."""
    code = (
        "import sys\n"
        "for name in ('gymnasium', 'stable_baselines3'): sys.modules[name] = None\n"
        "import torch, spnets_gym.physics as p\n"
        "from spnets_gym.scenes import make_scene\n"
        "net = p.SPNet()\n"
        "net(torch.zeros(1, 8, 3), torch.zeros(1, 8, 3))\n"
        "make_scene('pouring')\n"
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
