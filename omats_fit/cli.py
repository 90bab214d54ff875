"""The ``omats-fit`` command line (contract in ``shared/DESIGN.md``).

Exit codes: 0 success, 1 invalid input (a message names the file and the
problem), 2 usage error. A user's mistake never shows a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ._diagnostics import InputError
from ._matfile import load_material

COMMANDS = ("fit", "render", "convert", "check")


def _cmd_check(args: argparse.Namespace) -> int:
    status = 0
    for path in args.files:
        result = load_material(path)
        for diagnostic in result.diagnostics:
            print(diagnostic, file=sys.stdout if diagnostic.severity == "error" else sys.stderr)
        if not result.ok:
            status = 1
    return status


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="omats-fit",
        description="Fit OMATS2 materials to photos of a known sample, render and convert OFML materials.",
        epilog="'omats-fit PHOTOS_DIR --out OUT.mat' is short for 'omats-fit fit PHOTOS_DIR --out OUT.mat'.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    check = sub.add_parser("check", help="validate .mat files; exit 1 if any is invalid")
    check.add_argument("files", nargs="+", metavar="FILE.mat")
    check.set_defaults(run=_cmd_check)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in COMMANDS and not argv[0].startswith("-"):
        argv.insert(0, "fit")  # the main job needs no sub-command
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except InputError as exc:
        for diagnostic in exc.diagnostics:
            print(diagnostic, file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("omats-fit: interrupted", file=sys.stderr)
        return 130
