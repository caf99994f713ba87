"""Provenance of result files: every file under ``experiments/results/`` is written through here.

A result file records the command that wrote it, the commit of the repository it ran from (and
whether ``shellfit/`` had uncommitted changes), the machine and its load average at the start and
at the end of the run, and the wall / CPU seconds of the process so far::

    from experiments._record import Run

    run = Run()                               # at the start of main(): load and clocks now
    ...
    run.write_json(out / "result.json", payload)   # payload + {"provenance": {...}}, atomically

``Run.provenance()`` gives the same record for files that are not JSON (e.g. a CSV written beside
a JSON summary, or a ``provenance.json`` inside an archive).
"""
from __future__ import annotations

import functools
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "experiments" / "results"

__all__ = ["REPO", "RESULTS", "Run", "code_version", "command_line", "load_average", "machine", "write_json",
           "jsonable"]


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """``{"git_commit": HEAD, "library_modified": bool}`` of the repository the experiment runs from.

    ``library_modified``: uncommitted changes under ``shellfit/`` at the first call, which the commit
    alone does not describe. Read once per process and cached: a commit made while a long run is
    going on does not change the code that run has loaded. ``"unknown"`` where git is not available.
    """
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              timeout=20, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "shellfit"], cwd=REPO,
                               capture_output=True, text=True, timeout=20, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": "unknown", "library_modified": None}
    return {"git_commit": head, "library_modified": bool(dirty)}


def command_line(argv: list[str] | None = None) -> str:
    """The command that runs this process, as typed from the repository root.

    A module run with ``python -m experiments.x`` is written that way (``sys.argv[0]`` is then the
    file path); ``argv`` replaces the arguments (for a ``main(argv)`` called from Python)."""
    args = sys.argv[1:] if argv is None else list(argv)
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None and spec.name:
        name = spec.name[:-len(".__main__")] if spec.name.endswith(".__main__") else spec.name
        head = ["python", "-m", name]
    else:
        prog = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path("python")
        try:
            prog = prog.resolve().relative_to(REPO)
        except ValueError:
            pass
        head = ["python", str(prog)]
    return " ".join(shlex.quote(a) for a in head + [str(a) for a in args])


def load_average() -> list[float] | None:
    """1, 5 and 15 minute load averages (``None`` where the platform has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine() -> dict:
    """Platform, Python / torch versions, CPU count and torch threads."""
    out = {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count()}
    torch = sys.modules.get("torch")
    if torch is not None:
        out["torch"] = torch.__version__
        out["torch_threads"] = torch.get_num_threads()
    return out


class Run:
    """One run of an experiment script: load and clocks at the start, provenance at every write.

    Parameters
    ----------
    argv : list of str, optional
        The script's arguments (default ``sys.argv[1:]``), for the recorded command.
    """

    def __init__(self, argv: list[str] | None = None):
        self.command = command_line(argv)
        self.started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self.load_start = load_average()
        code_version()  # the commit at the start: a commit made while the run goes on is not what it runs
        self._t0, self._c0 = time.perf_counter(), time.process_time()

    def provenance(self) -> dict:
        """``command``, ``git_commit``, ``library_modified``, ``started`` / ``written`` (UTC),
        ``load_average_start`` / ``load_average_end`` (1, 5, 15 min), ``wall_seconds`` and
        ``cpu_seconds`` of the process since the start, and ``machine``."""
        return {"command": self.command, **code_version(), "started": self.started,
                "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "load_average_start": self.load_start, "load_average_end": load_average(),
                "wall_seconds": round(time.perf_counter() - self._t0, 3),
                "cpu_seconds": round(time.process_time() - self._c0, 3), "machine": machine()}

    def write_json(self, path, payload: dict) -> Path:
        """Write ``payload`` plus its ``provenance`` to ``path`` atomically (a reader never sees half a file)."""
        if not isinstance(payload, dict):
            raise ValueError(f"payload: expected a dict, got {type(payload).__name__}")
        return write_json(path, {**payload, "provenance": self.provenance()})


def write_json(path, payload) -> Path:
    """``json.dump`` of ``payload`` (tensors and arrays as lists) to ``path`` through a temporary file
    and ``os.replace``; parent folders are created. Prefer :meth:`Run.write_json` for result files."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(payload, fh, indent=2, default=jsonable)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def jsonable(x):
    """JSON form of tensors, arrays and numpy scalars (anything else: ``str``)."""
    if hasattr(x, "detach") and hasattr(x, "tolist"):  # torch.Tensor, without importing torch
        return x.detach().cpu().tolist()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return str(x)
