"""benchmarks.harness: a benchmark run from another checkout imports that checkout's envs and policies."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from benchmarks.harness import ROOT, ThisTreeSubpackages


def test_the_finder_maps_envs_and_policies_to_its_tree(tmp_path: Path) -> None:
    """spnets_gym.envs and spnets_gym.policies come from the tree's envs/ and policies/ (submodules searched
    there); other names, and a tree without the folder, are left to the other finders."""
    (tmp_path / "policies").mkdir()
    (tmp_path / "policies" / "__init__.py").write_text("")
    finder = ThisTreeSubpackages(tmp_path)
    spec = finder.find_spec("spnets_gym.policies")
    assert spec is not None and Path(spec.origin) == tmp_path / "policies" / "__init__.py"
    assert spec.submodule_search_locations == [str(tmp_path / "policies")]
    assert finder.find_spec("spnets_gym.envs") is None  # no envs/ in this tree
    assert finder.find_spec("spnets_gym.physics") is None and finder.find_spec("policies") is None


def test_a_benchmark_process_imports_this_trees_policies() -> None:
    """In a fresh process that imports the harness, spnets_gym.policies and spnets_gym.envs are this tree's."""
    code = ("import benchmarks.harness, spnets_gym.policies.networks as n, spnets_gym.envs as e; "
            "print(n.__file__); print(e.__file__)")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    networks, envs = done.stdout.split()
    assert Path(networks) == ROOT / "policies" / "networks.py" and Path(envs) == ROOT / "envs" / "__init__.py"
