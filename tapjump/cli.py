"""The ``tapjump`` console command.

Each stage package contributes its subcommands through a private ``_cli``
module exposing ``register(subparsers)``.  Those modules import only
:mod:`argparse` at module level, so ``tapjump --help`` stays fast; the heavy
imports (numba, dask, ...) happen inside the command that needs them.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import PackageNotFoundError, version

#: Modules that register subcommands, in the order they appear in ``--help``.
COMMAND_MODULES = (
    "tapjump.acquisition._cli",
    "tapjump.simulation.simulator._cli",
    "tapjump.simulation.render._cli",
    "tapjump.tracking._cli",
    "tapjump.analysis._cli",
    "tapjump.validation._cli",
    "tapjump.validation.paper._cli",
)


def _version() -> str:
    try:
        return version("tapjump")
    except PackageNotFoundError:  # running from a source tree without install
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog="tapjump",
        description=(
            "Track beads in confocal tap sequences of granular packings, find the rare jumps, "
            "simulate the tapping model and validate against exact ground truth."
        ),
    )
    parser.add_argument("--version", action="version", version=f"tapjump {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # stage not built yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tapjump`` command; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    import warnings

    from tapjump.errors import TapjumpError

    plain = warnings.formatwarning

    def _format(message, category, filename, lineno, line=None):
        if category.__name__ == "AccuracyWarning":   # the tracker's scene warnings: one readable line each
            return f"tapjump {args.command}: warning: {message}\n"
        return plain(message, category, filename, lineno, line)

    warnings.formatwarning = _format
    try:
        rc = args.func(args)
    except TapjumpError as exc:
        print(f"tapjump {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tapjump {args.command}: interrupted; finished work is kept.", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = plain
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover - python -m tapjump.cli
    sys.exit(main())
