"""``omats-fit check``: validate ``.mat`` files."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _check_stdin(args: argparse.Namespace):
    """``check -``: the material on standard input (texture images are
    looked for in the current folder and under --library), at most as much as a file."""
    from ..mat.matfile import MAX_MAT_BYTES, parse_material_bytes

    data = sys.stdin.buffer.read(MAX_MAT_BYTES + 1)
    if len(data) > MAX_MAT_BYTES:
        return None
    return parse_material_bytes(data, Path("<stdin>"), library=args.library, strict_images=args.strict)


def _cmd_check(args: argparse.Namespace) -> int:
    from ..mat.matfile import MAX_MAT_BYTES, load_material

    status = 0
    for path in args.files:
        result = load_material(path, library=args.library, strict_images=args.strict) if path != "-" else _check_stdin(args)
        if result is None:
            print(f"<stdin>: error: more than {MAX_MAT_BYTES} bytes; a .mat file is at most that", file=sys.stderr)
            status = 1
            continue
        for diagnostic in sorted(result.diagnostics, key=lambda d: (d.line, d.col)):
            print(diagnostic)  # errors and warnings on one stream, in file order
        if not result.ok:
            status = 1
    return status
