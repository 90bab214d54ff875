"""Which materials a batch converts: the ``.mat`` files named, where each one's
output goes, and which outputs are finished already (a resumed batch skips them)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..common.constants import CONVERT_RIG


@dataclass(frozen=True)
class Job:
    """One material to convert: its input, its output, and how."""

    source: str
    out: str
    rig: str = str(CONVERT_RIG)
    time_limit: float | None = None
    library: tuple[str, ...] = ()  # roots for qualified image names (--library)


def failed_entry(source: str, out: str | None, *errors: str) -> dict:
    """The batch report's entry of a material that did not convert."""
    return {"file": source, "out": out, "status": "failed", "errors": list(errors), "time_s": 0.0}


def is_mat_file(path: Path) -> bool:
    """A ``.mat`` file, the suffix in any case (``.MAT`` from old catalogues)."""
    return path.suffix.lower() == ".mat"


def gather_inputs(paths: Iterable[str | Path]) -> tuple[list[Path], list[dict]]:
    """The ``.mat`` files named or found (not recursively) in the named
    directories, and a failed entry for each name that is neither."""
    files, problems = [], []
    for name in paths:
        path = Path(name)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and is_mat_file(p))
            if not found:
                problems.append(failed_entry(str(path), None, "no .mat files in this directory"))
            files += found
        elif path.is_file():
            files.append(path)
        else:
            problems.append(failed_entry(str(path), None, "no such file or directory"))
    return files, problems


def complete_output(path: Path) -> bool:
    """Whether ``path`` is a finished conversion: a valid ``.mat`` file with
    ``metallic`` and ``roughness``, as every conversion writes."""
    from ..mat.matfile import load_material

    if not path.is_file():
        return False
    result = load_material(path, textures=False)
    return result.ok and result.material.metallic is not None and result.material.roughness is not None


def plan_jobs(
    files: Sequence[Path], out_dir: Path, previous: dict, *, rig: str | Path, time_limit: float | None, library: Sequence[str | Path]
) -> tuple[list[Job], list[dict]]:
    """The jobs of ``files`` (each into ``out_dir``, same name), and the
    entries of those that are not converted: refused (an output that would
    overwrite an input, or another input's), or skipped, a complete output
    being there already (its entry from the ``previous`` report kept)."""
    jobs, entries, seen = [], [], {}
    for f in files:
        out = out_dir / f.name
        if f.name in seen:
            entries.append(failed_entry(str(f), str(out), f"another input ({seen[f.name]}) has the same name: one would overwrite the other"))
            continue
        seen[f.name] = f
        if out.resolve() == f.resolve():
            entries.append(failed_entry(str(f), str(out), "--out-dir would overwrite this input; choose another directory"))
        elif complete_output(out):
            entry = {**previous.get(str(f), {}), "file": str(f), "out": str(out), "status": "skipped", "errors": []}
            entry.setdefault("notes", []).append("a complete output exists: skipped (delete it to convert again)")
            entries.append(entry)
        else:
            jobs.append(Job(str(f), str(out), str(rig), time_limit, tuple(str(d) for d in library)))
    return jobs, entries
