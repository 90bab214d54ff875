"""Where a command writes: every output is checked before the work starts, and
a run's files appear together at the end or not at all.

* :class:`OutputPlan` refuses an output that is one of the run's inputs or
  another of its outputs (by resolved path), and one whose folder cannot be
  created or written, naming the path the user gave.
* :class:`Staging` writes each file beside its final place and moves them all
  into place at the end, so a failed or interrupted run leaves nothing behind
  (and an older file of the same name untouched).
* Only regular files are replaced: an output that is a character device or a
  FIFO (``--out /dev/null``) is written into at the end, one that is a block
  device or a socket is refused, and so is a read-only file.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from ._diagnostics import InputError
from ._io import copy_into, special_kind, streams_into


class UsageError(Exception):
    """A command line that cannot work, found after parsing: exit 2."""


class OutputError(Exception):
    """An output that cannot be written: exit 1, printed as ``PATH: error: message``."""

    def __init__(self, path: Path | str, message: str):
        self.path, self.message = str(path), message
        super().__init__(f"{path}: error: {message}")


def names_a_folder(text: str) -> bool:
    """Whether a path as typed ends in a separator (``out/``): a folder."""
    return text.endswith(("/", os.sep))


def writable_folder(folder: Path, shown: Path | str) -> None:
    """Refuse unless ``folder`` is a writable folder, or can be created in one.
    A file is created in the nearest existing folder and removed again (asking
    ``os.access`` misses read-only file systems, and root passes it anywhere);
    ``shown`` is the output named in the message."""
    existing = Path(folder)
    while not existing.exists() and existing != existing.parent:
        if existing.is_symlink():  # a dangling link
            raise OutputError(shown, f"cannot create folder {existing}: it is a broken symbolic link")
        existing = existing.parent
    if not existing.is_dir():
        raise OutputError(shown, f"cannot create a folder there: {existing} is a file, not a folder")
    try:
        handle, probe = tempfile.mkstemp(prefix=".omats-fit-probe.", dir=existing)
        os.close(handle)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(shown, f"cannot write to the folder {existing}: {exc.strerror or exc}") from None


def _read_only(path: Path) -> bool:
    """Whether the existing file at ``path`` is read-only: no write bit set
    (root may write it anyway, so ``os.access`` alone would not say), or not
    writable by this user."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not mode & 0o222 or not os.access(path, os.W_OK)


class OutputPlan:
    """The files of one run: its inputs, and its outputs checked one by one."""

    def __init__(self, inputs: Iterable[tuple[Path, str]] = ()):
        self.inputs: dict[Path, str] = {}
        self.outputs: dict[Path, str] = {}
        for path, what in inputs:
            self.add_input(path, what)

    def add_input(self, path: Path | None, what: str) -> None:
        if path is not None:
            self.inputs.setdefault(Path(path).resolve(), what)

    def output(self, path: Path | str, what: str) -> Path:
        """Check one output file (``what`` names it, e.g. ``--out x.mat``);
        returns its path."""
        path = Path(path)
        key = path.resolve()
        if key in self.inputs:
            raise UsageError(f"{what} would overwrite {self.inputs[key]} ({path}); choose another path")
        if key in self.outputs:
            raise UsageError(f"{what} and {self.outputs[key]} are the same file ({path}); choose another path")
        if path.is_dir():
            raise UsageError(f"{what} is a folder ({path}); give a file name")
        kind = special_kind(path)
        if kind and not streams_into(path):
            raise UsageError(f"{what} is {kind}, not a regular file, and would not be replaced ({path}); choose a file")
        if kind:  # a device or FIFO is written into, in place: its folder (/dev) need not be writable
            self.outputs[key] = what
            return path
        if _read_only(path):
            raise OutputError(path, "the file is read-only, and is not replaced; make it writable or choose another path")
        writable_folder(path.parent, path)
        self.outputs[key] = what
        return path

    def file(self, text: str, option: str) -> Path:
        """Check an output file given on the command line as ``option text``."""
        if names_a_folder(text):
            raise UsageError(f"{option} {text}: a path ending in '/' names a folder; give a file name")
        return self.output(Path(text), f"{option} {text}")


class Staging:
    """Files written under temporary names beside their final paths, moved into
    place by :meth:`commit`; on any exception (Ctrl-C included) they and the
    folders made for them are removed.

    ``with Staging() as s: write_material(s.path(out), m); ...; s.commit()``
    """

    def __init__(self):
        self.moves: list[tuple[Path, Path]] = []
        self.temporary: list[Path] = []
        self.made: list[Path] = []

    def __enter__(self) -> Staging:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        for folder in self.temporary:
            shutil.rmtree(folder, ignore_errors=True)
        if exc is not None:
            for folder in reversed(self.made):
                try:
                    folder.rmdir()  # only if still empty
                except OSError:
                    pass

    def _make_folder(self, folder: Path) -> None:
        missing = []
        while not folder.exists() and folder != folder.parent:
            missing.append(folder)
            folder = folder.parent
        for m in reversed(missing):
            m.mkdir()
            self.made.append(m)

    def path(self, final: Path) -> Path:
        """Where to write ``final`` for now (the same file name, in a hidden
        folder beside it; for a device or FIFO, in the temporary folder)."""
        final = Path(final)
        if streams_into(final):
            folder = Path(tempfile.mkdtemp(prefix="omats-fit-", suffix=".partial"))
            self.temporary.append(folder)
            self.moves.append((folder / final.name, final))
            return folder / final.name
        try:
            self._make_folder(final.parent)
            folder = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
        except OSError as exc:
            raise OutputError(final, f"cannot write: {exc.strerror}") from None
        self.temporary.append(folder)
        self.moves.append((folder / final.name, final))
        return folder / final.name

    def write(self, final: Path, write: Callable[[Path], object]) -> Path:
        """``write(path)`` to the staged path of ``final``; an error names ``final``."""
        staged = self.path(final)
        try:
            write(staged)
        except OSError as exc:
            raise OutputError(final, f"cannot write: {exc.strerror or exc}") from None
        except InputError as exc:
            raise OutputError(final, exc.diagnostics[0].message) from None
        return final

    def commit(self) -> None:
        """Move every staged file into place."""
        for staged, final in self.moves:
            try:
                if streams_into(final):
                    copy_into(staged, final)  # never replaced: /dev/null stays a device
                else:
                    os.replace(staged, final)
            except OSError as exc:
                raise OutputError(final, f"cannot write: {exc.strerror}") from None
        self.moves = []
