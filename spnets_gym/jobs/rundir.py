"""Run folders: one object owns a job's output folder (config, metrics, summary, log, plots, videos, checkpoints).

Every job (:mod:`spnets_gym.jobs`: simulate, identify, preview, evaluate, train, perceive) writes through a
:class:`RunDir`, so every run folder has the same layout::

    runs/{name}/                 (or whatever --out names)
        config.yaml              the resolved config: every field, defaults included (spnets_gym.config.to_dict)
        log.txt                  the run's log (python logging under "spnets_gym"; also shown on stderr)
        metrics.jsonl            metric rows, one JSON object per line: the record that is read back
        metrics.csv              the same rows as CSV, for spreadsheets and pandas
        <stream>.jsonl / .csv    further metric streams (identify writes "history")
        summary.json             end-of-run summary
        *.png *.mp4 *.gif *.md   plots, videos, tables: flat, at the top level, so the results are one ``ls`` away
        checkpoints/<name>.pt    trainer state (``latest.pt`` for --resume)
        tensorboard/             the metric rows as TensorBoard events (``tensorboard --logdir runs/``)
        run.lock                 while a process uses the folder: its pid, host and start time

A new run starts only in an empty folder, or with ``force`` in an earlier run's folder, whose files it clears
first; a folder another live process holds (``run.lock``) is refused, a lock whose process is gone is taken over.
Temporary files that a killed write left behind are removed when a run folder is opened.

Metric rows are flat mappings of scalars (numbers, strings, bools, ``None``; NumPy scalars and
one-element tensors are converted). The CSV header is the keys in the order they first appear; a row
with a key that earlier rows lacked extends the header and the CSV is rewritten from the JSONL (once per
new key), and a key a row lacks is an empty cell. NaN and infinities are written as JSON's ``NaN`` /
``Infinity`` extensions, which Python's :mod:`json` and pandas read back.

JSON, YAML, text and checkpoint files are written atomically (temporary file + :func:`os.replace`);
metric rows are appended and flushed one at a time, and a torn last line (a crash mid-write) is
skipped when the rows are read back.

Trainers write no files: a job passes the trainer's rows to :meth:`RunDir.log_metrics` and saves the states it
hands over with :meth:`RunDir.save_checkpoint`, recording :meth:`RunDir.row_count` beside them, so that a resume
can :meth:`RunDir.truncate_metrics` back to the checkpoint (the train job, :mod:`spnets_gym.jobs.train`)::

    with RunDir.create(out, config=config) as run:                                   # a fresh run
        policy, state, _ = train_apg(spec, config.algorithm, on_metrics=run.log_metrics,
                                     on_checkpoint=lambda s: run.save_checkpoint(
                                         {"trainer_state": s, "metrics_rows": run.row_count()}))
    with RunDir.open(out) as run:                                                      # --resume / evaluate
        saved = run.load_checkpoint()
        run.truncate_metrics(saved["metrics_rows"])                                   # rows after it go
        train_apg(spec, config.algorithm, state=saved["trainer_state"], on_metrics=run.log_metrics)
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import io
import json
import logging
import os
import re
import shutil
import socket
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar, overload

import yaml

from spnets_gym.cache import atomic_path
from spnets_gym.config import ConfigError, from_dict, load_yaml_text, require_integers, require_numbers, to_dict

__all__ = ["RunConfig", "RunDir", "RunFolderError", "as_run_dir", "check_new_run_folder", "check_not_in_use",
           "load_checkpoint_file", "run_name"]

T = TypeVar("T")

#: The logger every RunDir writes to (module loggers ``spnets_gym.*`` propagate into it).
LOGGER_NAME = "spnets_gym"

_FILE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class RunFolderError(ConfigError):
    """A run folder cannot be used as asked: it holds another run, another process is using it, it is a file,
    or its files are damaged. The command line reports it as a usage error (exit 2)."""


#: The lock file of a run folder in use: the owner's pid, host and start time (JSON).
LOCK = "run.lock"
#: Files that mark a folder as a run folder (what ``--force`` may clear).
_RUN_FILES = ("config.yaml", "log.txt", "metrics.jsonl", "summary.json", "checkpoints")
#: A temporary file of :func:`spnets_gym.cache.atomic_path`: ``.<name>.<pid>.<12 hex><suffix>``.
_TEMPORARY = re.compile(r"^\..+\.(\d+)\.[0-9a-f]{12}(\.[A-Za-z0-9]+)?$")
#: Lock files this process holds: resolved folder -> how many open RunDirs use it.
_HELD: dict[Path, int] = {}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _lock_owner(folder: Path) -> dict[str, Any] | None:
    """The other live process that holds ``folder``'s lock, else ``None`` (no lock, ours, or a stale one)."""
    try:
        owner = json.loads((folder / LOCK).read_text(encoding="utf-8"))
        pid, host = int(owner["pid"]), str(owner["host"])
    except FileNotFoundError:
        return None
    except (ValueError, KeyError, TypeError, OSError):
        return None  # a torn or foreign lock file: stale
    if pid == os.getpid() or host != socket.gethostname() or not _pid_alive(pid):
        return None  # ours, another machine's (cannot be checked: taken over with a warning), or its process died
    return owner


def _check_folder_path(folder: Path) -> None:
    for part in (folder, *folder.parents):
        if part.exists() and not part.is_dir():
            raise RunFolderError(f"--out {folder}: {part} is a file, not a folder")


def check_not_in_use(folder: str | Path) -> None:
    """Raise a :class:`RunFolderError` if another live process holds ``folder``'s ``run.lock``."""
    owner = _lock_owner(Path(folder)) if Path(folder).is_dir() else None
    if owner is not None:
        raise RunFolderError(f"{folder} is in use by process {owner['pid']} (since {owner.get('started', '?')}); "
                             f"wait for it to end, or remove {Path(folder) / LOCK} if that process is not a run")


def check_new_run_folder(folder: str | Path, *, force: bool = False) -> None:
    """Raise a :class:`RunFolderError` if a new run cannot start in ``folder``: it (or a parent) is a file, another
    process uses it, or it is not empty (without ``force``; with it, only a run folder may be cleared)."""
    folder = Path(folder)
    _check_folder_path(folder)
    if not folder.is_dir():
        return
    check_not_in_use(folder)
    entries = [entry for entry in folder.iterdir() if entry.name != LOCK]
    if not entries:
        return
    if not force:
        raise RunFolderError(f"{folder} is not empty (it holds {', '.join(sorted(e.name for e in entries)[:4])}"
                             f"{', ...' if len(entries) > 4 else ''}): --resume goes on with the run there, --force "
                             f"replaces it, or choose another --out")
    if not any((folder / name).exists() for name in _RUN_FILES):
        raise RunFolderError(f"{folder} is not empty and holds no run; --force clears only run folders "
                             f"(with a config.yaml or log.txt): choose another --out")


def run_name(*parts: object, timestamp: bool = True) -> str:
    """A CleanRL-style run name: the parts joined by ``"__"``, then the Unix time (``pouring__apg__0__1718000000``).

    Raises:
        ValueError: no part, or a part that is empty or contains a path separator.
    """
    names = [str(part) for part in parts]
    if timestamp:
        names.append(str(int(time.time())))
    if not names or any(not n or "/" in n or "\\" in n for n in names):
        raise ValueError(f"run name parts must be non-empty and free of path separators, got {list(parts)}")
    return "__".join(names)


def _plain_config(config: Any) -> Any:
    """A YAML-ready form of a dataclass, or of a mapping whose values may be dataclasses."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return to_dict(config)
    if isinstance(config, Mapping):
        return {str(key): _plain_config(value) for key, value in config.items()}
    if isinstance(config, (list, tuple)):
        return [_plain_config(value) for value in config]
    return config


def _scalar(key: str, value: Any) -> bool | int | float | str | None:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    item = getattr(value, "item", None)  # NumPy scalars and arrays, torch tensors
    if callable(item):
        try:
            value = item()
        except (ValueError, RuntimeError):
            shape = tuple(getattr(value, "shape", ()))
            raise ValueError(f"metric {key!r} must be a scalar; got an array of shape {shape}") from None
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
    raise ValueError(f"metric {key!r} must be a number, string, bool or None; got {type(value).__name__} {value!r}")


def _csv_cell(value: Any) -> Any:
    return "" if value is None else value


@dataclass(frozen=True)
class RunConfig:
    """The ``run`` section of a job's config (trainers, perception).

    Attributes:
        name: folder name under ``runs/`` when ``--out`` is not given (``None``: the job's own default name).
        threads: torch threads (``None``: torch's default).
        time_limit_s: trainers only: a wall-clock budget [s] for training. Training ends at the end of the first
            update (an APG iteration, an SB3 rollout or gradient step) that finishes past it — with a checkpoint,
            as at the end of the iteration budget — and the final evaluation runs as usual (it is not counted).
            The clock starts when the trainer is called, so a start-state pool and periodic evaluations count; a
            resumed run gets the budget again. ``None``: the trainer's own budget only. Comparisons at equal
            wall-clock set this and a budget the clock always reaches first.
    """

    name: str | None = None
    threads: int | None = None
    time_limit_s: float | None = None

    def __post_init__(self) -> None:
        require_integers(self, ("threads",), minimum=1, allow_none=True)
        if self.time_limit_s is not None:
            require_numbers(self, ("time_limit_s",), minimum=0.0, strict=True)


class RunDir:
    """The output folder of one run (layout in the module docstring).

    Make one with :meth:`create` (a new run) or :meth:`open` (an existing run, to resume or evaluate);
    use it as a context manager, or call :meth:`close`, so that its log handlers are removed.

    Attributes:
        path: the run folder.
        logger: a logger whose records go to ``log.txt`` (and the console if asked).
    """

    CONFIG = "config.yaml"
    SUMMARY = "summary.json"
    LOG = "log.txt"
    CHECKPOINTS = "checkpoints"
    METRICS = "metrics"

    def __init__(self, path: str | Path, *, resume: bool, console: bool = True,
                 log_level: int = logging.INFO) -> None:
        """Prefer :meth:`create` and :meth:`open`. ``resume=False`` starts every metric stream and the log afresh."""
        self.path = Path(path)
        _check_folder_path(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock()
        self._remove_stale_temporaries()
        self._resume = resume
        self._headers: dict[str, list[str]] = {}  # stream -> CSV header, once the stream is in use
        self._rows: dict[str, int] = {}           # stream -> rows written
        self._handlers: list[logging.Handler] = []
        self._closed = False
        self._tensorboard: Any = None  # the SummaryWriter once a row is logged; False: the package is missing
        package = logging.getLogger(LOGGER_NAME)
        self._previous_level = package.level
        if package.getEffectiveLevel() > log_level:
            package.setLevel(log_level)
        file_handler = logging.FileHandler(self.path / self.LOG, mode="a" if resume else "w", encoding="utf-8")
        file_handler.setFormatter(logging.Formatter(_FILE_FORMAT))
        file_handler.setLevel(log_level)
        self._handlers.append(file_handler)
        # One console handler however many runs are open (nested runs would print every line twice).
        if console and not any(getattr(h, "_spnets_gym_console", False) for h in package.handlers):
            console_handler = logging.StreamHandler()  # stderr: stdout stays free for a command's JSON output
            console_handler.setFormatter(logging.Formatter("%(message)s"))
            console_handler.setLevel(log_level)
            console_handler._spnets_gym_console = True  # type: ignore[attr-defined]
            self._handlers.append(console_handler)
        for handler in self._handlers:
            package.addHandler(handler)
        self.logger = logging.getLogger(f"{LOGGER_NAME}.run")

    def _lock(self) -> None:
        """Take the folder's lock file, or raise :class:`RunFolderError` if another live process holds it."""
        key = self.path.resolve()
        self._lock_key = key
        if key in _HELD:
            _HELD[key] += 1
            return
        record = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                             "started": time.strftime("%Y-%m-%d %H:%M:%S")})
        stale = False
        for _ in range(3):
            try:  # O_EXCL: of two processes starting at once, one gets the lock
                handle = os.open(self.path / LOCK, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                check_not_in_use(self.path)
                (self.path / LOCK).unlink(missing_ok=True)  # stale: its process is gone
                stale = True
                continue
            with os.fdopen(handle, "w", encoding="utf-8") as lock:
                lock.write(record)
            break
        else:
            raise RunFolderError(f"{self.path}: could not take {LOCK}")
        _HELD[key] = 1
        if stale:
            logging.getLogger(LOGGER_NAME).warning("%s: took over a stale lock (its process is gone)", self.path)

    def _unlock(self) -> None:
        key = getattr(self, "_lock_key", None)
        if key is None or key not in _HELD:
            return
        _HELD[key] -= 1
        if _HELD[key] == 0:
            del _HELD[key]
            with contextlib.suppress(OSError):
                (self.path / LOCK).unlink()

    def _remove_stale_temporaries(self) -> None:
        """Remove the temporary files of writes that a killed process left (their pid is gone)."""
        for folder in (self.path, self.path / self.CHECKPOINTS):
            if not folder.is_dir():
                continue
            for entry in folder.iterdir():
                match = _TEMPORARY.match(entry.name)
                if match and entry.is_file() and not _pid_alive(int(match.group(1))):
                    with contextlib.suppress(OSError):
                        entry.unlink()

    # ------------------------------------------------------------------------------------------ creating
    @classmethod
    def create(cls, out: str | Path | None = None, *, name: str | None = None, root: str | Path = "runs",
               config: Any = None, console: bool = True, log_level: int = logging.INFO,
               force: bool = False) -> RunDir:
        """Start a new run in ``out``, or in ``root/name`` when ``out`` is not given.

        The folder may exist if it is empty; a folder that holds files is refused (an earlier run's files would
        be left beside the new run's), unless ``force``, which first removes every file of the earlier run. A
        folder another live process uses (its ``run.lock``) is refused either way.

        Args:
            out: the run folder (the command line's ``--out``).
            name: the run's name under ``root`` (see :func:`run_name`), when ``out`` is ``None``.
            root: the folder of named runs.
            config: written to ``config.yaml`` at once (see :meth:`write_config`).
            console: also show the log on stderr.
            log_level: the lowest level that is logged.
            force: clear an earlier run's folder instead of refusing it.

        Raises:
            ValueError: neither ``out`` nor ``name`` is given, or ``name`` is not a plain folder name.
            RunFolderError: ``out`` is not empty (without ``force``), is a file, or another process uses it.
        """
        if out is None:
            if not name or "/" in name or "\\" in name or name in (".", ".."):
                raise ValueError(f"RunDir.create needs out= or a plain folder name=, got out=None, name={name!r}")
            out = Path(root) / name
        check_new_run_folder(out, force=force)
        folder = Path(out)
        cleared = folder.is_dir() and any(entry.name != LOCK for entry in folder.iterdir())
        if cleared:  # force: the earlier run's files go first, so none of them is left beside the new run's
            for entry in folder.iterdir():
                if entry.name != LOCK:
                    shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
        run = cls(out, resume=False, console=console, log_level=log_level)
        try:
            if cleared:
                run.logger.info("--force: cleared the earlier run in %s", run.path)
            if config is not None:
                run.write_config(config)
        except BaseException:
            run.close()
            raise
        return run

    @classmethod
    def open(cls, path: str | Path, *, console: bool = True, log_level: int = logging.INFO) -> RunDir:
        """Reopen an existing run folder to read it back or go on with it (``--resume``, ``evaluate``).

        Metric rows and log lines are appended to the existing ones.

        Raises:
            FileNotFoundError: ``path`` is not a folder.
        """
        if not Path(path).is_dir():
            raise FileNotFoundError(f"no run folder at {path}")
        return cls(path, resume=True, console=console, log_level=log_level)

    def close(self) -> None:
        """Detach and close the log handlers (idempotent). Files written stay."""
        if self._closed:
            return
        package = logging.getLogger(LOGGER_NAME)
        for handler in self._handlers:
            package.removeHandler(handler)
            handler.close()
        package.setLevel(self._previous_level)
        if self._tensorboard:
            self._tensorboard.close()
        self._unlock()
        self._closed = True

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, *exc_info: object) -> None:
        if isinstance(exc_info[1], Exception):  # the traceback itself goes to the console as usual
            self.logger.error("run failed: %s: %s", getattr(exc_info[0], "__name__", exc_info[0]), exc_info[1])
        self.close()

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    @property
    def name(self) -> str:
        """The run folder's name."""
        return self.path.name

    @property
    def resumed(self) -> bool:
        """Whether this run was reopened (:meth:`open`) rather than started (:meth:`create`).

        A trainer resumes from :meth:`load_checkpoint` only then: a new run in an old folder must not pick
        up that folder's stale checkpoint.
        """
        return self._resume

    # ------------------------------------------------------------------------------------------- files
    def file(self, name: str | Path) -> Path:
        """The path of ``name`` inside the run folder (its parent folders are created)."""
        path = self.path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def plot_path(self, name: str) -> Path:
        """Where a plot called ``name`` (e.g. ``"errors.png"``) goes: the top level of the run folder."""
        return self.file(name)

    def video_path(self, name: str) -> Path:
        """Where a video called ``name`` (e.g. ``"falling_block.mp4"``) goes: the top level of the run folder."""
        return self.file(name)

    def subdir(self, name: str) -> Path:
        """A sub-folder of the run (created), for jobs that write many files.

        Example: ``RecordVideo(env, video_folder=str(run.subdir("videos")))``.
        """
        path = self.path / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def write_text(self, name: str | Path, text: str) -> Path:
        """Write a text file in the run folder atomically; returns its path."""
        with atomic_path(self.file(name)) as tmp:
            tmp.write_text(text, encoding="utf-8")
        return self.path / name

    def write_bytes(self, name: str | Path, data: bytes) -> Path:
        """Write a binary file in the run folder atomically; returns its path."""
        with atomic_path(self.file(name)) as tmp:
            tmp.write_bytes(data)
        return self.path / name

    def write_json(self, name: str | Path, data: Any) -> Path:
        """Write ``data`` as indented JSON in the run folder atomically; returns its path."""
        return self.write_text(name, json.dumps(data, indent=2) + "\n")

    def read_json(self, name: str | Path) -> Any:
        """Read a JSON file of the run folder."""
        return json.loads((self.path / name).read_text(encoding="utf-8"))

    # ------------------------------------------------------------------------------------------ config
    def write_config(self, config: Any) -> Path:
        """Write the resolved config to ``config.yaml``: a config dataclass, or a mapping of sections whose
        values may be dataclasses (``{"env": env_config, "trainer": trainer_config}``). Returns the path."""
        data = _plain_config(config)
        return self.write_text(self.CONFIG, yaml.safe_dump(data, sort_keys=False))

    @overload
    def read_config(self, cls: None = None, *, section: str | None = None) -> dict[str, Any]: ...
    @overload
    def read_config(self, cls: type[T], *, section: str | None = None) -> T: ...

    def read_config(self, cls: type[T] | None = None, *, section: str | None = None) -> T | dict[str, Any]:
        """The config written by :meth:`write_config`: a plain mapping, or the dataclass ``cls`` built from it
        (or from its top-level ``section``) with :func:`spnets_gym.config.from_dict`'s checks.

        Raises:
            FileNotFoundError: the run has no ``config.yaml``.
            spnets_gym.config.ConfigError: the file does not fit ``cls``, or ``section`` is missing.
        """
        path = self.path / self.CONFIG
        if not path.is_file():
            raise FileNotFoundError(f"run {self.path} has no {self.CONFIG}")
        data = load_yaml_text(path.read_text(encoding="utf-8")) or {}
        if section is not None:
            if not isinstance(data, Mapping) or section not in data:
                sections = sorted(data) if isinstance(data, Mapping) else []
                raise ConfigError(f"{path}: no section {section!r}; sections: {sections}")
            data = data[section]
        return data if cls is None else from_dict(cls, data)

    # ----------------------------------------------------------------------------------------- metrics
    def jsonl_path(self, stream: str = METRICS) -> Path:
        """The JSONL file of a metric stream."""
        return self.path / f"{self._check_stream(stream)}.jsonl"

    def csv_path(self, stream: str = METRICS) -> Path:
        """The CSV file of a metric stream."""
        return self.path / f"{self._check_stream(stream)}.csv"

    @staticmethod
    def _check_stream(stream: str) -> str:
        if not stream or not stream.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"metric stream names are letters, digits, '_' and '-', got {stream!r}")
        return stream

    def _start_stream(self, stream: str) -> None:
        if stream in self._headers:
            return
        if self._resume:
            rows = self.read_metrics(stream)
            self._headers[stream] = self._header_of(rows)
            self._rows[stream] = len(rows)
            # Both files are rewritten from the rows that parse: a torn last line goes, and the CSV follows
            # the JSONL (a crash may have left them apart).
            self.write_text(f"{stream}.jsonl", "".join(json.dumps(row) + "\n" for row in rows))
            self._write_csv(stream, rows)
        else:
            self.jsonl_path(stream).write_text("", encoding="utf-8")
            self.csv_path(stream).write_text("", encoding="utf-8")
            self._headers[stream] = []
            self._rows[stream] = 0

    @staticmethod
    def _header_of(rows: list[dict[str, Any]]) -> list[str]:
        header: dict[str, None] = {}
        for row in rows:
            header.update(dict.fromkeys(row))
        return list(header)

    def _write_csv(self, stream: str, rows: list[dict[str, Any]]) -> None:
        header = self._headers[stream]
        buffer = io.StringIO()
        if header:
            writer = csv.DictWriter(buffer, fieldnames=header, restval="", lineterminator="\n")
            writer.writeheader()
            writer.writerows({k: _csv_cell(v) for k, v in row.items()} for row in rows)
        self.write_text(f"{stream}.csv", buffer.getvalue())

    def log_metrics(self, row: Mapping[str, Any], *, stream: str = METRICS) -> None:
        """Append one row to ``<stream>.jsonl`` and ``<stream>.csv`` (flushed at once).

        Args:
            row: metric name -> scalar (number, string, bool or ``None``; NumPy scalars and one-element
                tensors are converted). A name that earlier rows lacked extends the CSV header.
            stream: which metric stream (``"metrics"`` unless a job keeps several).

        Raises:
            ValueError: an empty row, a name that is not a non-empty string, or a value that is not a scalar.
        """
        if not isinstance(row, Mapping) or not row:
            raise ValueError(f"a metric row must be a non-empty mapping, got {row!r}")
        clean: dict[str, Any] = {}
        for key, value in row.items():
            if not isinstance(key, str) or not key:
                raise ValueError(f"metric names must be non-empty strings, got {key!r}")
            clean[key] = _scalar(key, value)
        self._start_stream(stream)
        with self.jsonl_path(stream).open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(clean) + "\n")
        self._tensorboard_row(stream, clean)
        self._rows[stream] += 1
        header = self._headers[stream]
        new = [key for key in clean if key not in header]
        if new:
            header.extend(new)
            self._write_csv(stream, self.read_metrics(stream))  # rare: rewrite with the wider header
            return
        with self.csv_path(stream).open("a", encoding="utf-8", newline="") as handle:
            csv.DictWriter(handle, fieldnames=header, restval="", lineterminator="\n").writerow(
                {k: _csv_cell(v) for k, v in clean.items()})

    def _tensorboard_row(self, stream: str, row: Mapping[str, Any]) -> None:
        """The row's numbers as TensorBoard scalars in ``tensorboard/`` (if the package is installed), at the row's
        ``timesteps``, ``iteration`` or ``step`` (else its index in the stream); other streams' tags start with
        the stream's name."""
        writer = self._tensorboard_writer()
        if writer is None:
            return
        step = next((row[key] for key in ("timesteps", "iteration", "step") if isinstance(row.get(key), int)),
                    self._rows[stream])  # this row's index: the count is raised after the row is written
        prefix = "" if stream == self.METRICS else f"{stream}/"
        for key, value in row.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and key not in ("timesteps", "iteration",
                                                                                              "step"):
                writer.add_scalar(prefix + key, value, step)
        writer.flush()

    def _tensorboard_writer(self) -> Any:
        if self._tensorboard is False:
            return None
        if self._tensorboard is None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # the tensorboard package is missing: no events, everything else as usual
                self._tensorboard = False
                return None
            # A new run replaces the folder's events (a resumed one appends: TensorBoard shows the steps it redid
            # after the resumed checkpoint twice, as it does for any restarted run).
            folder = self.path / "tensorboard"
            if not self._resume and folder.is_dir():
                shutil.rmtree(folder)
            self._tensorboard = SummaryWriter(log_dir=str(folder))
        return self._tensorboard

    def read_metrics(self, stream: str = METRICS) -> list[dict[str, Any]]:
        """The rows of a metric stream, in order (``[]`` if it was never written). A torn last line is skipped.

        Raises:
            ValueError: a line other than the last is not valid JSON (the file was edited or corrupted).
        """
        path = self.jsonl_path(stream)
        if not path.is_file():
            return []
        lines = path.read_text(encoding="utf-8").splitlines()
        rows = []
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as error:
                if number == len(lines):
                    self.logger.warning("%s: skipped a torn last line (%s)", path, error)
                    break
                raise RunFolderError(f"{path}:{number}: not a JSON row ({error}); the file was edited or damaged: "
                                     f"fix or delete that line, or start a new run") from None
        return rows

    def row_count(self, stream: str = METRICS) -> int:
        """How many rows the stream holds (what a checkpoint records to :meth:`truncate_metrics` back to)."""
        if stream in self._rows:
            return self._rows[stream]
        return len(self.read_metrics(stream))

    def truncate_metrics(self, rows: int, *, stream: str = METRICS) -> None:
        """Keep only the first ``rows`` rows of a stream (both files, rewritten atomically).

        Raises:
            ValueError: ``rows`` is negative or more than the stream holds.
        """
        existing = self.read_metrics(stream)
        if isinstance(rows, bool) or not isinstance(rows, int) or not 0 <= rows <= len(existing):
            raise ValueError(f"rows must be an integer in [0, {len(existing)}] for stream {stream!r}, got {rows!r}")
        kept = existing[:rows]
        self.write_text(f"{stream}.jsonl", "".join(json.dumps(row) + "\n" for row in kept))
        self._headers[stream] = self._header_of(kept)
        self._rows[stream] = rows
        self._write_csv(stream, kept)

    # ----------------------------------------------------------------------------------------- summary
    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        """Write ``summary.json`` atomically; returns its path."""
        return self.write_json(self.SUMMARY, dict(summary))

    def read_summary(self) -> dict[str, Any]:
        """The run's ``summary.json``.

        Raises:
            FileNotFoundError: the run wrote no summary (it is still going, or it failed).
        """
        path = self.path / self.SUMMARY
        if not path.is_file():
            raise FileNotFoundError(f"run {self.path} has no {self.SUMMARY}")
        return self.read_json(self.SUMMARY)

    # ------------------------------------------------------------------------------------- checkpoints
    def checkpoint_path(self, name: str = "latest") -> Path:
        """``checkpoints/<name>.pt`` (the folder is created)."""
        if not name or "/" in name or "\\" in name or name in (".", ".."):
            raise ValueError(f"checkpoint names are plain file names, got {name!r}")
        return self.subdir(self.CHECKPOINTS) / f"{name}.pt"

    def has_checkpoint(self, name: str = "latest") -> bool:
        """Whether ``checkpoints/<name>.pt`` exists."""
        return (self.path / self.CHECKPOINTS / f"{name}.pt").is_file()

    def save_checkpoint(self, state: Mapping[str, Any], name: str = "latest") -> Path:
        """Save ``state`` (state dicts, counters, RNG states) with :func:`torch.save` atomically; returns the path."""
        import torch

        path = self.checkpoint_path(name)
        with atomic_path(path) as tmp:
            torch.save(dict(state), tmp)
        return path

    def load_checkpoint(self, name: str = "latest", *, map_location: Any = "cpu",
                        weights_only: bool = True) -> dict[str, Any]:
        """Load ``checkpoints/<name>.pt``.

        Args:
            map_location: where tensors go (:func:`torch.load`).
            weights_only: refuse arbitrary pickled objects (tensors, containers, numbers and strings load).

        Raises:
            FileNotFoundError: no such checkpoint.
            RunFolderError: the file is truncated, empty or not a checkpoint.
        """
        path = self.path / self.CHECKPOINTS / f"{name}.pt"
        if not path.is_file():
            raise FileNotFoundError(f"run {self.path} has no checkpoint {name!r} ({path})")
        return load_checkpoint_file(path, map_location=map_location, weights_only=weights_only)


def load_checkpoint_file(path: str | Path, *, map_location: Any = "cpu", weights_only: bool = True,
                         mmap: bool = False) -> dict[str, Any]:
    """:func:`torch.load` of a checkpoint file; a truncated, empty or foreign file is a :class:`RunFolderError`.
    ``mmap``: map the tensors' storage instead of reading it (for a look at the file's small entries)."""
    import pickle
    import zipfile

    import torch

    try:
        saved = torch.load(path, map_location=map_location, weights_only=weights_only, mmap=mmap)
    except OSError as error:
        if error.errno != errno.EINVAL:  # torch's zip reader on a torn archive; other OSErrors are the machine's
            raise
        raise RunFolderError(f"{path} is not a readable checkpoint (truncated: {error})") from None
    except (EOFError, RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError) as error:
        raise RunFolderError(f"{path} is not a readable checkpoint (truncated, empty or not a torch file: "
                             f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})") from None
    if not isinstance(saved, dict):
        raise RunFolderError(f"{path} is not a checkpoint of spnets-gym (it holds a {type(saved).__name__})")
    return saved


@contextlib.contextmanager
def as_run_dir(out: str | Path | RunDir, *, config: Any = None, console: bool = True,
               force: bool = False) -> Iterator[RunDir]:
    """``out`` itself if it is a :class:`RunDir` (the caller closes it), else a new run there, closed on exit.

    Lets a job take either a folder or an open run: ``def run_job(config, out: str | Path | RunDir)``.
    ``config`` is written in either case; ``force`` clears an earlier run's folder (:meth:`RunDir.create`).
    """
    if isinstance(out, RunDir):
        if config is not None:
            out.write_config(config)
        yield out
        return
    with RunDir.create(out, config=config, console=console, force=force) as run:
        yield run
