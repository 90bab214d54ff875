"""Names the command line needs before it knows which command runs, kept free
of heavy imports (JAX, Mitsuba, scikit-image) so that ``--help``, ``--version``
and ``check`` start fast. The modules that use them import them from here."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

#: optimistix least-squares solvers, by their command-line names.
SOLVER_NAMES = ("lm", "gn", "dogleg", "bfgs")
#: Longest image side the fit renders at, by default.
DEFAULT_RESOLUTION = 128
#: The rig `convert` renders OMATS1 materials in (package data).
CONVERT_RIG = Path(str(files("omats_fit") / "data" / "convert_rig.toml"))
