"""Shared pieces of the ``shellfit`` command: the one-line-error parser, option validators,
``parse_frames``, output checks, ``emit``, JSON stdout, progress and interrupt-safe imports.

Only the standard library is imported here: ``shellfit --help`` and argument errors must not
pay for torch, scipy or trimesh.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import math
import os
import signal
import sys
import threading
from pathlib import Path

__all__ = [
    "CLIError",
    "Parser",
    "add_command",
    "finite",
    "positive",
    "nonneg",
    "positive_int",
    "nonneg_int",
    "int_at_least",
    "fraction",
    "parse_frames",
    "naming",
    "mesh_out",
    "out_dir",
    "emit",
    "check_finite",
    "progress_enabled",
    "log_progress",
    "sigint_blocked",
    "preload",
    "ready",
    "check_inputs",
    "json_stdout",
]

log = logging.getLogger("shellfit.cli")

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb")  # = shellfit.mesh.io.MESH_SUFFIXES (not imported: cheap)


class CLIError(Exception):
    """An error to report as one line with exit code 2."""


class Parser(argparse.ArgumentParser):
    """``ArgumentParser`` whose errors are one line (``PROG: error: MESSAGE (see PROG --help)``), exit 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ---------------------------------------------------------------- option validators (argparse types)
def _number(text: str, kind=float):
    try:
        x = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if kind is float and not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def finite(text: str) -> float:
    """A finite float (NaN and infinities refused)."""
    return _number(text)


def positive(text: str) -> float:
    """A finite float > 0."""
    x = _number(text)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return x


def nonneg(text: str) -> float:
    """A finite float >= 0."""
    x = _number(text)
    if x < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return x


def fraction(text: str) -> float:
    """A float in (0, 1]."""
    x = _number(text)
    if not 0 < x <= 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1], got {text!r}")
    return x


def int_at_least(low: int):
    """An argparse type: an integer >= ``low``."""
    def parse(text: str) -> int:
        x = _number(text, int)
        if x < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
        return x
    parse.__name__ = f"integer>={low}"
    return parse


positive_int = int_at_least(1)
nonneg_int = int_at_least(0)


def device_name(text: str) -> str:
    """A torch device spelling (``cpu``, ``cuda``, ``cuda:1``, ``mps``); availability is checked by
    :func:`solver_device` once torch is imported."""
    import re
    if not re.fullmatch(r"(cpu|cuda|mps|xpu)(:\d+)?", text):
        raise argparse.ArgumentTypeError(f"expected a device such as cpu, cuda or cuda:1, got {text!r}")
    return text


def add_solver_options(p) -> None:
    """``--device`` and ``--linear-solver`` of the shell-space solvers."""
    p.add_argument("--device", type=device_name, default="cpu",
                   help="where the energies and the Newton solves run (default cpu); any other device uses the "
                        "matrix-free Newton-CG solver")
    p.add_argument("--linear-solver", choices=["auto", "direct", "cg"], default="auto",
                   help="Newton's linear solver: sparse Cholesky (direct, CPU only) or matrix-free CG; "
                        "auto: direct on the CPU, cg elsewhere")


def solver_device(args):
    """``(torch.device, linear_solver)`` from ``--device`` / ``--linear-solver``; a device that this
    machine lacks, or ``direct`` off the CPU, is a :class:`CLIError`."""
    import torch

    dev = torch.device(args.device)
    backend = {"cuda": torch.cuda, "mps": getattr(torch.backends, "mps", None),
               "xpu": getattr(torch, "xpu", None)}.get(dev.type)
    if dev.type != "cpu":
        if backend is None or not backend.is_available():
            raise CLIError(f"--device {args.device}: no {dev.type} device is available on this machine")
        if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
            raise CLIError(f"--device {args.device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    solver = args.linear_solver
    if solver == "auto":
        solver = "direct" if dev.type == "cpu" else "cg"
    if solver == "direct" and dev.type != "cpu":
        raise CLIError(f"--linear-solver direct: the sparse Cholesky runs on the CPU only; use cg with --device {args.device}")
    return dev, solver


def parse_frames(text):
    """``--frames`` value: ``"a:b:step"`` (Python slice, any part optional, negatives count from
    the end) or ``"i"`` (one frame) -> ``slice`` or None.

    Examples
    --------
    >>> parse_frames("10:20:2")
    slice(10, 20, 2)
    >>> parse_frames("-5:")
    slice(-5, None, None)
    >>> parse_frames("3")
    slice(3, 4, None)
    """
    if text is None:
        return None
    parts = str(text).split(":")
    if len(parts) > 3:
        raise ValueError(f"--frames: expected a:b:step, got {text!r}")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ValueError(f"--frames: expected integers a:b:step, got {text!r}") from None
    if len(vals) == 1:
        if vals[0] is None:
            raise ValueError(f"--frames: expected a frame index or a:b:step, got {text!r}")
        return slice(vals[0], vals[0] + 1 if vals[0] != -1 else None)
    if len(vals) == 3 and vals[2] is not None and vals[2] <= 0:
        raise ValueError(f"--frames: step must be positive, got {vals[2]}")
    return slice(*vals)


def frames_type(text: str) -> str:
    """argparse type for ``--frames``: checked with :func:`parse_frames`, kept as text."""
    try:
        parse_frames(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("--frames: ", "")) from None
    return text


def join_dash_values(argv: list[str], options=("--frames",)) -> list[str]:
    """``--frames -5:-5`` -> ``--frames=-5:-5`` (argparse would take ``-5:-5`` for an option)."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in options and i + 1 < len(argv) and argv[i + 1].startswith("-") and argv[i + 1][1:2] in "0123456789:":
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


# ---------------------------------------------------------------- parsers
def _common_parent() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("output")
    g.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                   help="more logging on stderr (-v info, -vv debug)")
    g.add_argument("-q", "--quiet", action="count", default=argparse.SUPPRESS, help="only errors on stderr")
    g.add_argument("--progress", action="store_true", default=argparse.SUPPRESS,
                   help="show a progress bar on stderr even when it is not a terminal")
    return p


_PARENT = None


def add_command(sub, name: str, imports=("torch", "trimesh"), inputs=(), **kwargs) -> argparse.ArgumentParser:
    """``sub.add_parser(name, ...)`` with the shared ``-v/-q/--progress`` options.

    ``imports`` are the third-party modules the command needs: the handler calls :func:`ready`
    after its cheap checks, which imports them with SIGINT blocked. ``inputs`` name the arguments
    holding input paths: ``main`` checks that they exist before the handler runs (fast errors).
    """
    global _PARENT
    if _PARENT is None:
        _PARENT = _common_parent()
    p = sub.add_parser(name, parents=[_PARENT], **kwargs)
    p.set_defaults(imports=tuple(imports), inputs=tuple(inputs), command_name=name, _parser=p)
    return p


def check_inputs(args) -> None:
    """Every path in the arguments named by ``args.inputs`` exists (FileNotFoundError naming it)."""
    for dest in getattr(args, "inputs", ()):
        val = getattr(args, dest, None)
        for v in (val if isinstance(val, (list, tuple)) else [val]):
            if v is not None and not Path(v).exists():
                positional = not any(o.startswith("-") for o in _option_strings(args, dest))
                raise FileNotFoundError(f"file not found: {v}" if positional else
                                        f"--{dest.replace('_', '-')}: file not found: {v}")


def _option_strings(args, dest) -> list:
    parser = getattr(args, "_parser", None)
    if parser is None:
        return [] if dest in ("meshes", "model", "mesh", "file", "scans", "a", "b", "ref", "deformed",
                              "results_dir") else ["--" + dest]
    return next((a.option_strings for a in parser._actions if a.dest == dest), [])


def ready(args) -> None:
    """Import the command's heavy third-party modules (``args.imports``) with SIGINT blocked."""
    preload(getattr(args, "imports", ()))


# ---------------------------------------------------------------- inputs and outputs
@contextlib.contextmanager
def naming(path, what: str = ""):
    """Errors raised while reading ``path`` name it: ``PATH: message`` (unless the message already
    does), as one line; e.g. a truncated ``.npz`` raises ``BadZipFile`` without a file name."""
    import zipfile

    try:
        yield
    except FileNotFoundError:
        raise
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, KeyError):
            msg = f"missing key {msg}"
        if str(path) in msg or Path(str(path)).name in msg:
            raise
        raise CLIError(f"{path}: {(what + ': ') if what else ''}{msg}") from exc


# ---------------------------------------------------------------- outputs
def mesh_out(path, option: str = "--out") -> Path:
    """Check an output mesh path before any work: a mesh suffix, not an existing folder."""
    p = Path(path)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise CLIError(f"{option} {p}: cannot write a triangle mesh as "
                       f"{p.suffix or 'a file without suffix'!r}; use one of {', '.join(MESH_SUFFIXES)}")
    if p.is_dir():
        raise CLIError(f"{option} {p}: is an existing folder, expected a mesh file")
    _check_parent(p, option)
    return p


def file_out(path, suffixes, option: str = "--out") -> Path:
    """Check an output file path before any work: one of ``suffixes``, not an existing folder."""
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise CLIError(f"{option} {p}: expected a file ending in {' or '.join(suffixes)}")
    if p.is_dir():
        raise CLIError(f"{option} {p}: is an existing folder, expected a file")
    _check_parent(p, option)
    return p


def _check_parent(p: Path, option: str) -> None:
    """The nearest existing ancestor of ``p`` must be a writable folder."""
    q = p.parent if str(p.parent) else Path(".")
    while not q.exists() and q != q.parent:
        q = q.parent
    if not q.is_dir():
        raise CLIError(f"{option} {p}: {q} is a file, not a folder")
    if not os.access(q, os.W_OK | os.X_OK):
        raise CLIError(f"{option} {p}: permission denied (cannot write in {q})")


def out_dir(args, command: str, legacy=None, option: str = "--out") -> Path:
    """Check an output folder before any work (see :func:`shellfit.io.files.check_out_dir`)."""
    from shellfit.io.files import check_out_dir

    p = Path(getattr(args, option.lstrip("-").replace("-", "_")))
    try:
        check_out_dir(p, command, overwrite=getattr(args, "overwrite", False), option=option, legacy=legacy)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    _check_parent(p / "x", option)
    return p


def check_finite(payload, what: str = "result") -> None:
    """Refuse a payload holding NaN or infinity (before anything is written)."""
    from shellfit.io.files import find_nonfinite

    hit = find_nonfinite(payload)
    if hit:
        raise CLIError(f"{what} is not finite ({hit} is NaN or infinite); nothing written")


def emit(args, payload: dict, text_lines: list[str] | None = None) -> None:
    """The command's result: strict JSON on stdout with ``--json`` (printed by ``main`` once the
    command is done), else the human-readable lines. A NaN or infinity is refused (CLIError)."""
    from shellfit.io.files import dumps_json

    check_finite(payload)
    if getattr(args, "json", False):
        args._json_text = dumps_json(payload)
        return
    for line in text_lines if text_lines is not None else [f"{k}: {v}" for k, v in payload.items()]:
        print(line)


# ---------------------------------------------------------------- progress
def progress_enabled(args) -> bool:
    """A progress bar: with ``--progress``, or when stderr is a terminal and not ``-q``."""
    if getattr(args, "quiet", 0):
        return False
    if getattr(args, "progress", False):
        return True
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


class _BarHandler(logging.Handler):
    def __init__(self, bar):
        super().__init__(logging.INFO)
        self.bar = bar

    def emit(self, record):
        try:
            self.bar.update(1)
            self.bar.set_postfix_str(record.getMessage()[:70], refresh=True)  # few records: always shown
        except Exception:  # a progress bar never fails the job
            pass


@contextlib.contextmanager
def log_progress(args, desc: str):
    """A tqdm bar on stderr ticking on the library's INFO log records (its existing hook), shown
    when :func:`progress_enabled`; a no-op otherwise."""
    if not progress_enabled(args):
        yield None
        return
    from tqdm.auto import tqdm

    bar = tqdm(desc=desc, unit="step", file=sys.stderr, leave=False, dynamic_ncols=True)
    lib = logging.getLogger("shellfit")
    handler = _BarHandler(bar)
    old = lib.level
    if lib.getEffectiveLevel() > logging.INFO:
        lib.setLevel(logging.INFO)
        handler.setLevel(logging.INFO)
        # records below the user's level reach only the bar, not the terminal
        root_filter = _BelowFilter(logging.getLogger().level)
        for h in logging.getLogger().handlers:
            h.addFilter(root_filter)
    else:
        root_filter = None
    lib.addHandler(handler)
    try:
        yield bar
    finally:
        lib.removeHandler(handler)
        lib.setLevel(old)
        if root_filter is not None:
            for h in logging.getLogger().handlers:
                h.removeFilter(root_filter)
        bar.close()


class _BelowFilter(logging.Filter):
    def __init__(self, level):
        super().__init__()
        self.level = level

    def filter(self, record):
        return record.levelno >= self.level


# ---------------------------------------------------------------- interrupts and imports
@contextlib.contextmanager
def sigint_blocked():
    """Hold SIGINT back (it is delivered, as KeyboardInterrupt, right after the block): third-party
    imports such as trimesh's optional ones catch BaseException and would swallow it."""
    can = hasattr(signal, "pthread_sigmask") and threading.current_thread() is threading.main_thread()
    if can:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if can:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def preload(modules) -> None:
    """Import third-party ``modules`` with SIGINT blocked (missing optional ones are skipped:
    the command reports them with the pip extra when it needs them)."""
    with sigint_blocked():
        for name in modules:
            try:
                importlib.import_module(name)
            except ImportError:
                pass


def _fflush_c() -> None:
    try:
        import ctypes
        ctypes.CDLL(None).fflush(None)
    except Exception:  # not on every platform
        pass


@contextlib.contextmanager
def json_stdout(enabled: bool):
    """With ``--json``: for the duration of the command, file descriptor 1 is a copy of 2 (C libraries
    such as CHOLMOD print warnings on fd 1) and ``sys.stdout`` is ``sys.stderr``; yields the real
    stdout, on which ``main`` prints the JSON afterwards."""
    if not enabled:
        yield sys.stdout
        return
    real = sys.stdout
    try:
        real.flush()
    except (OSError, ValueError):
        pass
    saved = None
    try:
        saved = os.dup(1)
        os.dup2(2, 1)
    except OSError:
        saved = None
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield real
    finally:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        _fflush_c()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)
