"""The ``tapjump`` console command.

Each stage package contributes its subcommands through a private ``_cli``
module exposing ``register(subparsers)``.  Those modules import only
:mod:`argparse` at module level, so ``tapjump --help`` stays fast; the heavy
imports (numba, dask, ...) happen inside the command that needs them.
"""

from __future__ import annotations

import argparse
import importlib
import re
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


_NEGATIVE = re.compile(r"^-\d[\d.eE+-]*(,[-\d.eE+]*)*$")


def _join_negative_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--voxel-um -24,12,12`` -> ``--voxel-um=-24,12,12``, so that the option's own check reports the value.

    argparse takes a token like ``-24,12,12`` for an option and says only
    "expected one argument"; joined, the value reaches its parser.
    """
    takes_value = set()
    for action in parser._actions:
        for sub in getattr(action, "choices", None) or {}:
            if isinstance(sub, str) and isinstance(action.choices[sub], argparse.ArgumentParser):
                for a in action.choices[sub]._actions:
                    if a.nargs is None and a.option_strings:
                        takes_value.update(a.option_strings)
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok in takes_value and i + 1 < len(argv) and _NEGATIVE.match(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tapjump`` command; returns the process exit code."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(_join_negative_values(parser, argv))
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    import warnings

    from tapjump.errors import TapjumpError, notes_to

    plain = warnings.formatwarning

    def _format(message, category, filename, lineno, line=None):
        if category.__name__ == "AccuracyWarning":   # the tracker's scene warnings: one readable line each
            return f"tapjump {args.command}: warning: {message}\n"
        return plain(message, category, filename, lineno, line)

    warnings.formatwarning = _format
    try:
        with notes_to(lambda m: print(f"tapjump {args.command}: note: {m}", file=sys.stderr)):
            rc = args.func(args)
    except TapjumpError as exc:
        print(f"tapjump {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:   # a path that cannot be read or written: the file, the problem and the fix
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"tapjump {args.command}: error: {where}{exc.strerror or exc}. Fix: check the path, that it is "
              "the kind of file or folder the command expects, and its permissions", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tapjump {args.command}: interrupted; finished work is kept.", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = plain
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover - python -m tapjump.cli
    sys.exit(main())
