#!/usr/bin/env python
"""Where the compiled kernels' time goes, function by function: Linux ``perf`` on their machine code.

    python benchmarks/kernel_profile.py                               # the main job's APG rollout, with its backward
    python benchmarks/kernel_profile.py --no-grad                     # the same rollout without autograd
    python benchmarks/kernel_profile.py --env SPNets/Pouring-v0 --batch 16   # 10 vector env steps with pixels
    python benchmarks/kernel_profile.py --block 9000                  # 10 block steps, then one with its backward

1. **Record** (``benchmarks/kernel_calls.py``). The workload runs once to load (or compile) its kernels, then once
   more with every compiled kernel of the five kernel modules wrapped: each call's arguments are copied into a
   recording (the APG workload: one rollout of ``policies.apg._rollout_loss`` on the main job's configuration,
   ``--config`` and ``--set``; the env workload: ``--steps`` steps of ``gym.make_vec`` with ``--batch`` copies,
   random actions; the block workload: ``--steps`` forward steps of ``step_time.py``'s block, then one with its
   backward).
2. **Replay under perf.** A fresh process compiles those kernels afresh, in an empty ``NUMBA_CACHE_DIR`` (machine
   code loaded from the cache keeps no symbols), writes the symbol map that ``perf`` reads
   (``/tmp/perf-<pid>.map``, removed after the report), then repeats the recorded calls, each on fresh copies of its arguments, for
   ``--seconds`` under ``perf record`` (``--threads`` threads).
3. **Report.** Each compiled function's share of the samples in compiled code. LLVM inlines small callees into
   their callers, whose rows then hold them; a ``prange`` loop's body is ``<kernel> [loop body]``; the same
   function linked into several kernels is one row. Also the process's samples split into compiled code, the
   OpenMP runtime (a loop's threads waiting at its end, and idle workers spinning while the replay copies the
   next call's arguments) and the rest (the copies, Python), so the shares of the first are the kernels' own.

The recording is the calls of one rollout or ``--steps`` steps: the replay's per-kernel mix is the workload's.
Needs Linux ``perf`` that may profile this user's processes (``kernel.perf_event_paranoid`` ≤ 2); without it the
script says why and exits with status 2. Writes ``results/kernel_profile.json``.
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, add_threads_argument, markdown_table, set_threads, write_results  # noqa: E402
from benchmarks.kernel_calls import (add_workload_arguments, dispatchers, fresh, kernel_modules, record,  # noqa: E402
                                     workload)

#: Rows of the function table printed (the JSON keeps every row).
SHOWN = 25


# --- the replay process ---------------------------------------------------------------------------------------

#: Numba's escapes of the characters of ``<dynamic>`` and ``<locals>`` in mangled names (it keeps ``_`` as it is,
#: so only these are undone: ``_ce`` in ``_cell_list`` is no escape).
_ESCAPES = {"_3c": "<", "_3e": ">"}


def _demangle(symbol: str) -> str:
    """The dotted Python name of a Numba-mangled symbol (``_ZN10spnets_gym7physics…9_revolvedB3v…`` →
    ``spnets_gym.physics._sdf_kernels_numba._revolved``), or the symbol itself."""
    if not symbol.startswith("_ZN"):
        return symbol
    parts, i = [], 3
    while i < len(symbol) and symbol[i].isdigit():
        j = i
        while symbol[j].isdigit():
            j += 1
        length = int(symbol[i:j])
        part = symbol[j:j + length]
        for escape, character in _ESCAPES.items():
            part = part.replace(escape, character)
        parts.append(part)
        i = j + length
    return ".".join(parts) or symbol


def _label(symbol: str, kernel: str) -> str:
    """The table row of a function of ``kernel``'s machine code: ``<kernel module>.<function>``, a ``prange`` loop's
    body ``<kernel> [loop body]``."""
    name = _demangle(symbol)
    if "__numba_parfor_gufunc" in name:
        return f"{kernel} [loop body]"
    if name.startswith(("cpython.", "cfunc.")):
        return "(call wrappers)"
    if name.startswith("spnets_gym."):
        return ".".join(name.split(".")[-2:])
    return name


def _write_symbol_map() -> int:
    """Write ``/tmp/perf-<pid>.map`` for the machine code of every compiled kernel of this process; returns the
    number of functions mapped."""
    entries: dict[int, str] = {}
    for module in kernel_modules():
        for name, kernel in dispatchers(module).items():
            for result in kernel.overloads.values():
                library = result.library
                final = getattr(library, "_final_module", None)
                if final is None:  # loaded from a cache: no symbols
                    continue
                for function in final.functions:
                    if function.is_declaration:
                        continue
                    address = library.get_pointer_to_function(function.name)
                    if address:
                        entries[address] = _label(function.name, f"{module.__name__.rsplit('.', 1)[-1]}.{name}")
    addresses = sorted(entries)
    with open(f"/tmp/perf-{os.getpid()}.map", "w") as out:
        for index, address in enumerate(addresses):
            following = addresses[index + 1] if index + 1 < len(addresses) else address + 4096
            out.write(f"{address:x} {min(following - address, 1 << 20):x} {entries[address]}\n")
    return len(addresses)


def _replay(recording: Path, seconds: float, threads: int, frequency: int, data: Path) -> None:
    """The replay process: compile the recorded calls' kernels, map their symbols, then repeat the calls for
    ``seconds`` under ``perf record`` attached to this process (so the compile is not in the profile). Exits with
    status 2 where perf fails."""
    import importlib
    import signal

    set_threads(threads)
    calls = pickle.loads(recording.read_bytes())
    kernels = {(module, name): getattr(importlib.import_module(module), name) for module, name, _ in calls}
    for module, name, arguments in calls:  # compiles each kernel for its recorded types
        kernels[module, name](*fresh(arguments))
    mapped = _write_symbol_map()
    perf = subprocess.Popen(["perf", "record", "-q", "-F", str(frequency), "-p", str(os.getpid()), "-o", str(data)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)  # perf attaches
    began = time.perf_counter()
    rounds = 0
    while time.perf_counter() - began < seconds and perf.poll() is None:
        for module, name, arguments in calls:
            kernels[module, name](*fresh(arguments))
        rounds += 1
    elapsed = time.perf_counter() - began
    if perf.poll() is not None:  # perf stopped by itself: it could not profile this process
        print(perf.stderr.read().strip()[-2000:], file=sys.stderr)
        sys.exit(2)
    perf.send_signal(signal.SIGINT)
    perf.wait()
    print(f"replay: {len(calls)} calls, {mapped} compiled functions mapped, {rounds} rounds in {elapsed:.1f} s",
          file=sys.stderr, flush=True)


# --- the report -------------------------------------------------------------------------------------------------

def _perf_report(data: Path, fields: str) -> list[list[str]]:
    """The rows of ``perf report -F fields`` (no call graph), each ``[percent, field, ...]``."""
    result = subprocess.run(["perf", "report", "-i", str(data), "--stdio", "--no-children", "-F", fields, "-t", ";",
                             "-g", "none", "--percent-limit", "0"], capture_output=True, text=True, check=True)
    rows = []
    for line in result.stdout.splitlines():
        cells = [cell.strip() for cell in line.split(";")]
        if len(cells) == len(fields.split(",")) and cells[0].endswith("%"):
            rows.append([cells[0].rstrip("%"), *cells[1:]])
    return rows


def _dso_group(dso: str) -> str:
    if dso.startswith("[JIT]"):
        return "compiled code"
    if "libgomp" in dso or "libomp" in dso or "libiomp" in dso:
        return "OpenMP runtime"
    return "the rest (argument copies, Python, kernel)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_workload_arguments(parser)
    parser.add_argument("--seconds", type=float, default=15.0, help="how long the replay runs under perf")
    parser.add_argument("--frequency", type=int, default=2000, help="perf's samples a second")
    add_threads_argument(parser, 2)
    parser.add_argument("--json", type=Path, default=RESULTS / "kernel_profile.json")
    parser.add_argument("--replay", type=Path, help=argparse.SUPPRESS)  # the replay process: its recording
    parser.add_argument("--perf-data", type=Path, help=argparse.SUPPRESS)  # and where perf writes
    args = parser.parse_args()
    if args.replay is not None:
        _replay(args.replay, args.seconds, args.threads, args.frequency, args.perf_data)
        return
    if args.seconds <= 0:
        parser.error("--seconds must be positive")
    if shutil.which("perf") is None:
        print("kernel_profile: Linux `perf` was not found (install linux-perf / linux-tools); nothing profiled",
              file=sys.stderr)
        sys.exit(2)
    set_threads(args.threads)
    try:
        run_workload, what = workload(args)
    except ValueError as error:
        parser.error(str(error))
    calls = record(run_workload)
    print(f"{what}: {len(calls)} kernel calls recorded", flush=True)
    with tempfile.TemporaryDirectory(prefix="kernel_profile_") as scratch:
        folder = Path(scratch)
        recording = folder / "calls.pkl"
        recording.write_bytes(pickle.dumps(calls))
        data = folder / "perf.data"
        environment = {**os.environ, "NUMBA_CACHE_DIR": str(folder / "numba"), "SPNETS_GYM_QUIET_COMPILE": "1"}
        command = [sys.executable, str(Path(__file__).resolve()), "--replay", str(recording), "--perf-data", str(data),
                   "--seconds", str(args.seconds), "--frequency", str(args.frequency), "--threads", str(args.threads)]
        replay = subprocess.Popen(command, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, stderr = replay.communicate()
        symbol_map = Path(f"/tmp/perf-{replay.pid}.map")  # the replay's (perf report reads it), removed at the end
        try:
            if replay.returncode != 0:
                print(f"kernel_profile: the replay under `perf record` failed (exit {replay.returncode}); perf may "
                      f"not be allowed to profile this process (kernel.perf_event_paranoid):\n"
                      f"{stderr.strip()[-2000:]}", file=sys.stderr)
                sys.exit(2)
            print(stderr.strip(), flush=True)
            samples = _perf_report(data, "overhead,pid,dso,sym")
        finally:
            symbol_map.unlink(missing_ok=True)
    groups: Counter[str] = Counter()
    threads: dict[str, Counter[str]] = {}
    functions: Counter[str] = Counter()
    for percent, thread, dso, symbol in samples:
        group = _dso_group(dso)
        groups[group] += float(percent)
        threads.setdefault(thread.split(":")[0], Counter())[group] += float(percent)
        if dso.startswith("[JIT]"):
            functions[re.sub(r"^\[\.\]\s*", "", symbol)] += float(percent)
    by_thread = {("main thread" if tid == str(replay.pid) else f"worker {tid}"): {group: value / sum(shares.values())
                                                                                   for group, value in shares.items()}
                 for tid, shares in sorted(threads.items(), key=lambda item: int(item[0]))}
    compiled = sum(functions.values()) or 1.0
    rows = [{"function": name, "share": percent / compiled} for name, percent in functions.most_common()]
    table = markdown_table(["compiled function", "share of the compiled code's samples"],
                           [[row["function"], f"{row['share']:.1%}"] for row in rows[:SHOWN]])
    split = ", ".join(f"{name} {percent:.0f} %" for name, percent in groups.most_common())
    split += "".join(f"\n  {thread}: " + ", ".join(f"{name} {share:.0%}" for name, share in
                                                 sorted(shares.items(), key=lambda item: -item[1]))
                     for thread, shares in by_thread.items())
    print(f"{what}\nthe replay's samples: {split}\n{table}")
    write_results(args.json, {"args": {key: str(value) if isinstance(value, Path) else value
                                       for key, value in vars(args).items() if key not in ("replay", "perf_data")},
                              "workload": what, "kernel_calls": len(calls), "samples": dict(groups), "threads": by_thread,
                              "functions": rows}, markdown=f"{what}\n\nThe replay's samples: {split}\n\n{table}\n")


if __name__ == "__main__":
    main()
