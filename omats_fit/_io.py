"""Safe file input and output.

* Output is atomic: a reader never sees a half-written file, and an existing
  file is replaced only by a complete new one. What is not a regular file is
  never replaced: a character device or FIFO (``--out /dev/null``) is written
  into, and anything else refused (:func:`special_kind`).
* Input is read only from regular files, up to a size: a link to
  ``/dev/zero`` or a FIFO would read without end, or block.
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path


def special_kind(path: Path) -> str | None:
    """What ``path`` is (following links) if it exists and is neither a
    regular file nor a folder: "a character device", "a FIFO (named pipe)"...;
    None otherwise."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    return _special_kind(mode)


def _special_kind(mode: int) -> str | None:
    for test, what in (
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return what
    return None


def streams_into(path: Path) -> bool:
    """Whether an output at ``path`` is written into rather than replaced: a
    character device (``/dev/null``, a terminal) or a FIFO. Replacing one
    would swap the node for a regular file (as root, ``/dev/null`` itself)."""
    return special_kind(path) in ("a character device", "a FIFO (named pipe)")


def copy_into(source: Path, target: Path) -> None:
    """Write ``source``'s bytes into the device or FIFO ``target`` (opened
    for writing, never truncated, created or renamed)."""
    with open(source, "rb") as src, open(target, "ab", buffering=0) as out:
        while chunk := src.read(1 << 20):
            out.write(chunk)


def read_regular_file(path: Path, limit: int, what: str) -> bytes:
    """The bytes of the regular file at ``path`` (links followed), at most
    ``limit`` of them; else an :class:`InputError` naming the file. Opened
    without blocking, so that a FIFO is named rather than waited on."""
    from ._diagnostics import Diagnostic, InputError, clip

    shown = clip(str(path), 200)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except (OSError, ValueError) as exc:
        raise InputError(Diagnostic("error", f"cannot read file: {getattr(exc, 'strerror', None) or exc}", shown)) from None
    with os.fdopen(fd, "rb") as handle:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise InputError(Diagnostic("error", "cannot read file: Is a directory", shown))
        if not stat.S_ISREG(mode):
            raise InputError(Diagnostic("error", f"not a regular file: it is {_special_kind(mode) or 'a special file'}; {what} must be a file", shown))
        try:
            data = handle.read(limit + 1)
        except OSError as exc:
            raise InputError(Diagnostic("error", f"cannot read file: {exc.strerror or exc}", shown)) from None
    if len(data) > limit:
        raise InputError(Diagnostic("error", f"{what} of more than {limit // (1 << 20)} MB is not read ({what} is at most {limit} bytes)", shown))
    return data


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then move it
    into place with ``os.replace``. On any failure ``path`` is left untouched.
    A character device or FIFO at ``path`` is written into instead
    (:func:`streams_into`); another special file is refused."""
    path = Path(path)
    if special_kind(path):
        if not streams_into(path):
            raise OSError(f"{path} is {special_kind(path)}, not a regular file: it is not replaced")
        with tempfile.TemporaryDirectory(prefix="omats-fit-") as folder:
            staged = Path(folder) / path.name
            write(staged)
            copy_into(staged, path)
        return
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent or ".")
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
