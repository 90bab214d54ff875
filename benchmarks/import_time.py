"""Start-up: how long a fresh process takes to import what a fit needs.

    .venv/bin/python -m benchmarks.import_time [--repeats N] [--python LABEL=PATH ...]

Each module is imported in ``N`` fresh processes (NumPy already imported for
the others, so each row is that module's own cost), timed inside the process
with ``time.perf_counter``; medians are reported. ``--python`` adds
interpreters to compare side by side, e.g. a scratch venv with another
version of one library; a module it lacks is shown as "-". The last two rows
time a process's first solver step, with empty caches and with an earlier
run's (the compiled and the traced steps: ``omats_fit/fitting/steps.py``). Results
go to ``benchmarks/results_import.md``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: (label, code run before the timer, code timed).
MODULES = [
    ("numpy", "", "import numpy"),
    ("ml_dtypes", "import numpy", "import ml_dtypes"),
    ("jax", "import numpy", "import jax"),
    ("drjit + mitsuba (variant set)", "import numpy", "import mitsuba as mi; mi.set_variant('llvm_ad_rgb')"),
    # scikit-image loads its submodules on first use: the row times one call.
    # A fit imports it only for photos it resizes.
    ("skimage.transform (with a first resize)", "import numpy", "import skimage.transform; skimage.transform.resize_local_mean(numpy.zeros((4, 4)), (2, 2))"),
    ("matplotlib (Agg)", "import numpy", "import matplotlib; matplotlib.use('Agg'); import matplotlib.pyplot"),
    # With the process settings a fit applies (JAX's float64 and cache, the
    # LAPACK bindings: omats_fit.common.config), which importing no longer does.
    ("everything a fit imports", "", "from omats_fit import forward; import omats_fit.capture.photos; forward.use_variant(); import omats_fit.fitting.common_fit, omats_fit.report.report; omats_fit.configure()"),
    ("the command line alone (--help, check)", "", "import omats_fit.cli"),
]
#: A process's first solve, after its imports (code run before the timer,
#: code timed): one Levenberg-Marquardt step of a QR-reduced 7-parameter
#: problem, as a fit's first. With empty caches it traces the step (importing
#: optimistix) and XLA compiles it; with an earlier run's it loads both.
FIRST_SOLVE = (
    # configure() runs before the timer: the row "everything a fit imports"
    # counts it, and with it the LAPACK bindings that JAX's CPU kernels load
    # at the first solve (without the rest of scipy.linalg: omats_fit.common.config).
    "import numpy as np\nimport omats_fit\nfrom omats_fit.fitting import solve as _solve\nomats_fit.configure()\nrows = np.vstack([np.eye(7), np.ones((1, 7))])",
    "_solve.solve(lambda t: (rows @ t - 1.0, rows), np.zeros(7), max_steps=1, reduce=True)",
)
FIRST_SOLVES = ("first solve, caches empty (its step traced and compiled)", "first solve, with an earlier run's caches")


def time_import(python: str, before: str, code: str, env: dict | None = None) -> float | None:
    """Seconds ``code`` takes in a fresh ``python`` after ``before``; None if it fails."""
    script = f"{before}\nimport time\nt = time.perf_counter()\n{code}\nprint('SECONDS', time.perf_counter() - t)"
    done = subprocess.run([python, "-c", script], capture_output=True, text=True, cwd=ROOT, env=env)
    lines = [line for line in done.stdout.splitlines() if line.startswith("SECONDS ")]
    return float(lines[-1].split()[1]) if done.returncode == 0 and lines else None


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--python", action="append", default=[], metavar="LABEL=PATH", help="another interpreter to compare")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_import.md")
    args = parser.parse_args(argv)
    pythons = [("this venv", sys.executable)] + [tuple(p.split("=", 1)) for p in args.python]
    versions = {}
    for label, python in pythons:
        probe = "import numpy; print(numpy.__version__)\ntry:\n import ml_dtypes; print(ml_dtypes.__version__)\nexcept ImportError: print('-')"
        versions[label] = subprocess.run([python, "-c", probe], capture_output=True, text=True).stdout.split()
    rows = []

    def row(name: str, measure) -> None:
        """A table row: ``measure(python)`` gives one run's seconds (None if it failed)."""
        cells = []
        for _, python in pythons:
            times = [measure(python) for _ in range(args.repeats)]
            ok = [t for t in times if t is not None]
            cells.append(f"{statistics.median(ok):.3f}" if len(ok) == len(times) else "-")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
        print(rows[-1], flush=True)

    for name, before, code in MODULES:
        row(name, lambda python: time_import(python, before, code))

    def first_solve(python: str, folder: str) -> float | None:
        return time_import(python, *FIRST_SOLVE, env={**os.environ, "JAX_COMPILATION_CACHE_DIR": folder})

    with tempfile.TemporaryDirectory() as scratch:
        row(FIRST_SOLVES[0], lambda python: first_solve(python, tempfile.mkdtemp(dir=scratch)))
        filled = {python: tempfile.mkdtemp(dir=scratch) for _, python in pythons}
        for python, folder in filled.items():
            first_solve(python, folder)
        row(FIRST_SOLVES[1], lambda python: first_solve(python, filled[python]))
    head = " | ".join(f"{label} (NumPy {v[0]}, ml_dtypes {v[1]})" if len(v) == 2 else label for (label, _), v in zip(pythons, versions.values()))
    text = "\n".join([
        "# Start-up: import times",
        "",
        f"`.venv/bin/python -m benchmarks.import_time --repeats {args.repeats}"
        + "".join(f' --python "{label}={python}"' for label, python in pythons[1:]) + "` (seconds, medians of fresh processes; "
        f"2 shared cores, 1-min load {os.getloadavg()[0]:.2f}, {time.strftime('%Y-%m-%d %H:%M')}).",
        "",
        f"| import | {head} |",
        "|---|" + "---:|" * len(pythons),
        *rows,
        "",
    ])
    args.out.write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
