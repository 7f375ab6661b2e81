#!/usr/bin/env python
"""One kernel module of this tree against another version of it, on a workload's recorded kernel calls.

    python benchmarks/kernel_ab.py --module sdf --base HEAD~1                  # the main job's APG rollout
    python benchmarks/kernel_ab.py --module pass --base 8ab819a --env SPNets/Catching-v0 --batch 16
    python benchmarks/kernel_ab.py --module sdf --base-file /tmp/variant.py --no-grad

The A/B that the machine's drift allows (``docs/performance.md``, "Noise"): both versions in one process, on the
same inputs, alternated.

1. **Record** (``benchmarks/kernel_calls.py``): the workload's calls of this tree's kernels, their arguments
   copied (the APG rollout by default; ``--env`` steps or ``--block`` steps instead, as in ``kernel_profile.py``).
2. **The other version**: the module's file at a git revision (``--base REV``: ``git show REV:<path>``) or a file
   (``--base-file``: a copy you edited), imported as a module of its own. Only that file differs: its imports (the
   other kernel modules, ``_compiled``) are this tree's. Its kernels compile on first use, in a scratch folder.
3. **Check**: each recorded call of a kernel, run by both versions on copies of its arguments: "same outputs" if
   every array argument (what the call wrote, scratch included) and the return value are equal bit for bit.
4. **Time**: ``--rounds`` rounds a kernel, each calling all its recorded calls on fresh copies (made before the
   clock starts) with one version, then the other, the order alternating. Medians of the rounds' µs a call, their
   ratio, and the range of the rounds' own ratios.

A kernel the other version lacks, or whose arguments differ there (a changed signature), is listed and not
timed. Prints a table; writes ``results/kernel_ab.{json,md}``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import (RESULTS, ROOT, add_threads_argument, markdown_table, set_threads,  # noqa: E402
                                write_results)
from benchmarks.kernel_calls import Call, add_workload_arguments, dispatchers, fresh, record, workload  # noqa: E402


def resolve_module(text: str) -> str:
    """The kernel module whose name contains ``text`` (``"sdf"``, ``"pass"``, ``"cell"``, ``"pair"``, ``"camera"``
    or a full name). Raises ``ValueError`` naming the modules where none or several match."""
    from spnets_gym.physics.kernel_manifest import KERNEL_MODULES

    matches = [name for name in KERNEL_MODULES if text in name]
    if len(matches) != 1:
        raise ValueError(f"--module {text!r} matches {len(matches)} kernel modules; choose one of "
                         f"{', '.join(KERNEL_MODULES)}")
    return matches[0]


def module_source(module: str, revision: str) -> str:
    """The source of ``module`` (a dotted name under the repository root) at a git revision. Raises ``ValueError``
    with git's message where the revision or the file is not there."""
    path = module.replace(".", "/") + ".py"
    shown = subprocess.run(["git", "-C", str(ROOT), "show", f"{revision}:{path}"], capture_output=True, text=True)
    if shown.returncode != 0:
        raise ValueError(f"--base {revision!r}: git cannot show {path} there: {shown.stderr.strip()}")
    return shown.stdout


def load_version(source: str, folder: Path, label: str) -> ModuleType:
    """``source`` imported as a module of its own (file ``folder/<label>.py``; Numba caches its kernels beside it)."""
    path = folder / f"{label}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(label, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _equal(a: Any, b: Any) -> bool:
    import numpy as np

    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return bool(a == b) or (a != a and b != b)  # NaN == NaN here


def same_outputs(base: Callable[..., Any], tree: Callable[..., Any], arguments: Sequence[Any]) -> bool:
    """Whether both versions, each on its own copy of ``arguments``, leave every argument and return the same."""
    first, second = fresh(arguments), fresh(arguments)
    returned = base(*first), tree(*second)
    return _equal(returned[0], returned[1]) and all(_equal(a, b) for a, b in zip(first, second))


def compare(base: Callable[..., Any], tree: Callable[..., Any], calls: Sequence[Sequence[Any]],
            rounds: int) -> dict[str, Any]:
    """Check and time one kernel's recorded ``calls`` (argument lists) on both versions (see the module docs).

    Returns ``calls``, ``differing`` (calls whose outputs differ), ``base_us`` and ``tree_us`` (medians of the
    rounds' µs a call), ``ratio`` (tree / base), ``round_ratios`` (each round's)."""
    differing = sum(not same_outputs(base, tree, arguments) for arguments in calls)  # also compiles both
    seconds: dict[str, list[float]] = {"base": [], "tree": []}
    for round_ in range(rounds):
        order = [("base", base), ("tree", tree)]
        for side, kernel in order if round_ % 2 == 0 else reversed(order):
            prepared = [fresh(arguments) for arguments in calls]
            began = time.perf_counter()
            for arguments in prepared:
                kernel(*arguments)
            seconds[side].append((time.perf_counter() - began) / len(calls))
    base_us = 1e6 * statistics.median(seconds["base"])
    tree_us = 1e6 * statistics.median(seconds["tree"])
    return {"calls": len(calls), "differing": differing, "base_us": base_us, "tree_us": tree_us,
            "ratio": tree_us / base_us, "round_ratios": [t / b for t, b in zip(seconds["tree"], seconds["base"])]}


def _comparable(base: Callable[..., Any], calls: Sequence[Sequence[Any]]) -> str | None:
    """``None`` if the other version's kernel takes these arguments, else why not (its error's first line)."""
    try:
        base(*fresh(calls[0]))
    except Exception as error:  # noqa: BLE001 - Numba raises TypeError or TypingError for other arguments
        return f"{type(error).__name__}: {str(error).strip().splitlines()[0] if str(error).strip() else ''}"[:200]
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--module", required=True, help="the kernel module (sdf, pass, cell, pair, camera)")
    other = parser.add_mutually_exclusive_group(required=True)
    other.add_argument("--base", metavar="REV", help="the module as it is at this git revision")
    other.add_argument("--base-file", type=Path, help="the module's other version, a file")
    add_workload_arguments(parser)
    parser.add_argument("--rounds", type=int, default=12, help="alternated rounds a kernel")
    parser.add_argument("--kernels", nargs="+", help="only these kernels (names in the module)")
    add_threads_argument(parser, 2)
    parser.add_argument("--json", type=Path, default=RESULTS / "kernel_ab.json")
    args = parser.parse_args()
    if args.rounds < 2:
        parser.error(f"--rounds must be at least 2, got {args.rounds}")
    try:
        module_name = resolve_module(args.module)
        if args.base is not None:
            source, against = module_source(module_name, args.base), args.base
        elif not args.base_file.is_file():
            raise ValueError(f"--base-file {args.base_file}: no such file")
        else:
            source, against = args.base_file.read_text(), str(args.base_file)
    except ValueError as error:
        parser.error(str(error))
    set_threads(args.threads)
    tree_module = importlib.import_module(module_name)
    try:
        run_workload, what = workload(args)
    except ValueError as error:
        parser.error(str(error))
    calls: list[Call] = record(run_workload)
    by_kernel: dict[str, list[list[Any]]] = {}
    for module, name, arguments in calls:
        if module == module_name and (args.kernels is None or name in args.kernels):
            by_kernel.setdefault(name, []).append(arguments)
    print(f"{what}: {len(calls)} kernel calls recorded, {sum(map(len, by_kernel.values()))} of {module_name}",
          flush=True)
    missing = sorted(set(args.kernels or ()) - set(by_kernel))
    if missing or not by_kernel:
        called = sorted({name for module, name, _ in calls if module == module_name})
        raise SystemExit(f"kernel_ab: the workload did not call {', '.join(missing) if missing else 'any of them'}; "
                         f"of {module_name} it called {', '.join(called) if called else 'nothing'}")
    rows, skipped = [], {}
    with tempfile.TemporaryDirectory(prefix="kernel_ab_") as scratch:
        base_module = load_version(source, Path(scratch), "kernel_ab_base")
        base_kernels = dispatchers(base_module)
        tree_kernels = dispatchers(tree_module)
        for name, kernel_calls in sorted(by_kernel.items()):
            if name not in base_kernels:
                skipped[name] = "not in the other version"
                continue
            why = _comparable(base_kernels[name], kernel_calls)
            if why is not None:
                skipped[name] = f"its arguments differ there ({why})"
                continue
            row = {"kernel": name, **compare(base_kernels[name], tree_kernels[name], kernel_calls, args.rounds)}
            rows.append(row)
            print(f"  {name}: {row['ratio']:.3f}", flush=True)
    table = markdown_table(
        ["kernel", "calls", f"µs a call, {against}", "µs a call, this tree", "this tree / other", "rounds' ratios",
         "same outputs"],
        [[r["kernel"], r["calls"], f"{r['base_us']:.1f}", f"{r['tree_us']:.1f}", f"{r['ratio']:.3f}",
          f"{min(r['round_ratios']):.2f}–{max(r['round_ratios']):.2f}",
          "yes" if r["differing"] == 0 else f"no ({r['differing']} of {r['calls']} calls)"] for r in rows])
    notes = "".join(f"\n- {name}: {why}, not timed" for name, why in skipped.items())
    header = (f"{module_name}: this tree against {against}; {what}; {args.rounds} alternated rounds a kernel, "
              f"{args.threads} threads")
    print(f"{header}\n{table}{notes}")
    write_results(args.json, {"module": module_name, "against": against, "workload": what, "rounds": args.rounds,
                              "threads": args.threads, "kernels": rows, "skipped": skipped},
                  markdown=f"{header}\n\n{table}\n{notes}\n")


if __name__ == "__main__":
    sys.exit(main())
