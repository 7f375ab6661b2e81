"""What the benchmark and report scripts share: the path set-up, threads, worker processes, results, tables.

Every script starts the same way, so that it runs both as a file and as a module from the repository root
(``python benchmarks/<name>.py`` or ``python -m benchmarks.<name>``)::

    if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
        import harness  # noqa: F401

    from benchmarks.harness import ROOT, write_results  # noqa: E402
    from benchmarks.cases import make_world  # noqa: E402  (shared scenes and cases)

A report (``benchmarks/reports/<name>.py``) runs the harness by its path instead of ``import harness``::

    if not __package__:
        import runpy

        runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

This is the only module that changes ``sys.path`` (and ``sys.meta_path``: :class:`ThisTreeSubpackages`, so that
a benchmark run from another checkout times that checkout's ``envs/`` and ``policies/`` too). It imports nothing
but the standard library (torch and the package are imported where they are used), so importing it costs
nothing.
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.machinery
import importlib.util
import json
import resource
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = [
    "RECORD_PREFIX",
    "RESULTS",
    "ROOT",
    "ThisTreeSubpackages",
    "add_threads_argument",
    "apply_overrides",
    "emit_record",
    "load_config",
    "markdown_table",
    "peak_rss_mb",
    "print_row",
    "rss_mb",
    "run_worker",
    "set_threads",
    "table_row",
    "write_results",
]

#: The repository root (``benchmarks/..``), put on ``sys.path`` so that ``benchmarks.*`` imports resolve.
ROOT = Path(__file__).resolve().parents[1]
#: Where the scripts write their results by default.
RESULTS = ROOT / "results"

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


class ThisTreeSubpackages(importlib.abc.MetaPathFinder):
    """Finds ``spnets_gym.envs`` and ``spnets_gym.policies`` in ``root``'s ``envs/`` and ``policies/``.

    The install maps those two names to the folders of the checkout it was made from (``package-dir`` in
    ``pyproject.toml``), and an editable install's finder keeps doing so when another tree (a ``git worktree`` of
    an older commit, run with ``PYTHONPATH``) comes first on ``sys.path``: that tree's ``spnets_gym`` would then
    run with the install's envs and policies, and an A/B of two trees would time one of them twice. Put first on
    ``sys.meta_path`` (by this module, for :data:`ROOT`), it makes a benchmark run the tree it is in.
    """

    NAMES = ("envs", "policies")

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def find_spec(self, name: str, path: Sequence[str] | None = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        parent, _, child = name.partition(".")
        folder = self.root / child
        if parent != "spnets_gym" or child not in self.NAMES or not (folder / "__init__.py").is_file():
            return None
        return importlib.util.spec_from_file_location(name, folder / "__init__.py",
                                                      submodule_search_locations=[str(folder)])


if not any(type(finder).__name__ == "ThisTreeSubpackages" for finder in sys.meta_path):  # run as a file too
    sys.meta_path.insert(0, ThisTreeSubpackages(ROOT))


# --- threads ------------------------------------------------------------------------------------------------------

def add_threads_argument(parser: argparse.ArgumentParser, default: int | None = 1, help: str | None = None) -> None:
    """``--threads N`` (torch's and Numba's threads; ``default`` ``None``: leave them as they are)."""
    parser.add_argument("--threads", type=int, default=default, help=help)


def set_threads(threads: int | None) -> None:
    """:func:`spnets_gym.physics.set_threads` (torch and Numba); ``None`` leaves the defaults."""
    if threads is None:
        return
    from spnets_gym.physics import set_threads as set_physics_threads

    set_physics_threads(threads)


# --- worker processes ---------------------------------------------------------------------------------------------

#: The prefix of the line a worker process prints its JSON record on.
RECORD_PREFIX = "RECORD "


def emit_record(record: dict) -> None:
    """Print a worker's result for :func:`run_worker` to read."""
    print(RECORD_PREFIX + json.dumps(record), flush=True)


def run_worker(command: list[str], label: str) -> dict | None:
    """Run ``command`` (a benchmark in its worker mode) in a fresh process and return the record it emitted;
    ``None`` (with its stderr tail printed under ``label``) when it failed."""
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    lines = [line for line in result.stdout.splitlines() if line.startswith(RECORD_PREFIX)]
    if result.returncode != 0 or not lines:
        print(f"{label} failed:\n{result.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(lines[-1][len(RECORD_PREFIX):])


def rss_mb() -> float:
    """This process's resident memory now [MB]."""
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")  # pragma: no cover


def peak_rss_mb() -> float:
    """This process's peak resident memory so far [MB] (``ru_maxrss``)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --- results ------------------------------------------------------------------------------------------------------

def write_results(path: Path, data: Any, *, markdown: str | None = None, indent: int = 2,
                  default: Any = None) -> Path:
    """Write ``data`` as JSON to ``path`` (its folder created) and, with ``markdown``, that text as it is to the
    same path with the suffix ``.md``; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=indent, default=default))
    if markdown is not None:
        path.with_suffix(".md").write_text(markdown)
    return path


# --- tables -------------------------------------------------------------------------------------------------------

def table_row(cells: Sequence[Any], widths: Sequence[int | str]) -> str:
    """One line of a console table: the cells one space apart, each right-aligned in its width (a ``str`` width
    is a format spec: ``"<18"`` left-aligns, ``""`` pads nothing). Format numbers before (``f"{x:.2f}"``)."""
    return " ".join(format(cell, f">{width}" if isinstance(width, int) else width)
                    for cell, width in zip(cells, widths, strict=True))


def print_row(cells: Sequence[Any], widths: Sequence[int | str]) -> None:
    """Print :func:`table_row` (flushed: rows come as they are measured)."""
    print(table_row(cells, widths), flush=True)


def markdown_table(header: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table (no trailing newline): ``| a | b |``, ``|---|---|``, one line a row."""
    lines = ["| " + " | ".join(str(cell) for cell in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


# --- config overrides ---------------------------------------------------------------------------------------------

def add_override_argument(parser: argparse.ArgumentParser, examples: str | None = None) -> None:
    """``--set KEY=VALUE`` (repeatable, into ``args.overrides``), read by :func:`apply_overrides`."""
    help_text = "a config override, as train.py's --set" + (f" ({examples})" if examples else "")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help_text)


def apply_overrides(raw: dict, assignments: Sequence[str]) -> dict:
    """Apply ``--set`` assignments ``key=value`` (dotted keys for nested sections, YAML values) to ``raw`` in place;
    returns ``raw``."""
    import yaml

    for assignment in assignments:
        key, _, value = assignment.partition("=")
        if not key or not _:
            raise SystemExit(f"--set needs key=value, got {assignment!r}")
        *parents, leaf = key.split(".")
        node = raw
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    return raw


def load_config(cls: type, path: Path, assignments: Sequence[str], *, base: dict | None = None) -> Any:
    """The config ``cls`` from the YAML file ``path`` (its values over ``base``, if given), with ``--set``
    ``assignments`` applied (:func:`apply_overrides`) and validated as the jobs do (``resolve_config``)."""
    from spnets_gym.config import read_yaml
    from spnets_gym.jobs.base import resolve_config

    raw = {**(base or {}), **(read_yaml(path) or {})}
    return resolve_config(cls, apply_overrides(raw, assignments), source=path)
