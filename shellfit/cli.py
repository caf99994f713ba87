"""The ``shellfit`` command.

Each subpackage contributes its subcommands through a small ``_cli`` module with a
``register(subparsers)`` function; handlers import their heavy dependencies lazily so that
``shellfit --help`` stays fast. Bad input (missing file, mismatched topology, degenerate mesh,
a solver that fails) ends with a one-line message on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys

__all__ = ["main", "build_parser", "CLIError", "emit"]

# modules that provide ``register(subparsers)``; order = order in ``--help``
COMMAND_MODULES = [
    "shellfit.shell._cli",        # energy
    "shellfit.geodesic._cli",     # geodesic, mean
    "shellfit.stats._cli",        # build-model, project, demo
    "shellfit.correspondence._cli",  # match
    "shellfit.body._cli",         # body, c3d
    "shellfit.fitting._cli",      # fit-mocap, edit, estimate-shape
    "viewer._cli",                # render, grid, report
]


class CLIError(Exception):
    """An error to report as one line with exit code 2."""


def emit(args, payload: dict, text_lines: list[str] | None = None) -> None:
    """Print ``payload`` as JSON when ``--json`` was given, else the human-readable lines."""
    if getattr(args, "json", False):
        print(json.dumps(payload, indent=2, default=float))
    else:
        for line in text_lines if text_lines is not None else [f"{k}: {v}" for k, v in payload.items()]:
            print(line)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="shellfit",
        description="Non-rigid 3D shape variation with discrete shells: energies, geodesics, "
                    "Shell PCA/PGA, correspondence, body models and fitting.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and name.startswith(exc.name):
                continue  # that subpackage is not part of this build
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except (CLIError, ValueError, FileNotFoundError, RuntimeError, OSError, KeyError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"shellfit {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
