"""Draw the package's import graph: one box per subpackage (or per module of a
flat package), stacked so that each box stands above what it imports.

    python scripts/layout_graph.py [ROOT] [OUT.png]

ROOT is a checkout (default: this one). Imports inside functions count too;
``omats_fit/__init__.py`` (the public face, which re-exports everything) does
not. docs/img/layout_before.png and layout_after.png are its pictures of the
commits before and after the layout of docs/layout.md.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path


def unit_of(root: Path, module: str) -> str:
    """The box a module is drawn in: its subpackage, else the module itself."""
    parts = module.split(".")
    if parts[1:2] == ["forward"]:
        return "forward/"
    if len(parts) > 1 and (root / "omats_fit" / parts[1]).is_dir():
        return parts[1] + "/"
    return parts[1] if len(parts) > 1 else "omats_fit"


def module_files(root: Path) -> dict[str, Path]:
    files = {}
    for path in sorted((root / "omats_fit").rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    for path in sorted((root / "forward").glob("*.py")):
        files["omats_fit.forward" + ("" if path.stem == "__init__" else "." + path.stem)] = path
    return files


def imported(module: str, path: Path) -> set[str]:
    """The modules of omats_fit (and forward) that ``module`` imports."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found |= {f"{target}.{a.name}" for a in node.names} | {target}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
    return {("omats_fit." + t) if t.split(".")[0] == "forward" else t for t in found}


def graph(root: Path) -> tuple[dict[str, set[str]], dict[str, int]]:
    files = module_files(root)
    edges, lines = defaultdict(set), defaultdict(int)
    for module, path in files.items():
        if module == "omats_fit" or module.endswith("__main__") or "data" in module.split("."):
            continue
        unit = unit_of(root, module)
        lines[unit] += len(path.read_text().splitlines())
        for target in imported(module, path):
            if target in files and target != "omats_fit" and unit_of(root, target) != unit:
                edges[unit].add(unit_of(root, target))
    return edges, dict(lines)


def floors(edges: dict[str, set[str]], units) -> dict[str, int]:
    """1 + the highest floor of what a unit imports (a cycle counts once)."""
    floor: dict[str, int] = {}

    def visit(unit, path=()):
        if unit not in floor:
            below = [visit(b, path + (unit,)) for b in edges.get(unit, ()) if b not in path]
            floor[unit] = 1 + max(below, default=0)
        return floor[unit]

    for unit in units:
        visit(unit)
    return floor


def draw(root: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges, lines = graph(root)
    floor = floors(edges, lines)
    rows = defaultdict(list)
    for unit in sorted(lines, key=lambda u: (-lines[u], u)):
        rows[floor[unit]].append(unit)
    width = max(len(r) for r in rows.values())
    fig, ax = plt.subplots(figsize=(max(8, 1.9 * width), 1.1 * len(rows) + 1))
    at = {}
    for f, units in rows.items():
        for i, unit in enumerate(units):
            at[unit] = ((i + 0.5) * width / len(units), f)
    for a, targets in edges.items():
        for b in targets:
            (x0, y0), (x1, y1) = at[a], at[b]
            up = y1 >= y0  # an import of a unit on the same floor or above: a cycle's
            ax.annotate("", xy=(x1, y1 + 0.18), xytext=(x0, y0 - 0.18),
                        arrowprops=dict(arrowstyle="->", lw=0.8, color="tab:red" if up else "0.55",
                                        connectionstyle="arc3,rad=0.15" if up else "arc3"))
    for unit, (x, y) in at.items():
        ax.text(x, y, f"{unit}\n{lines[unit]} lines", ha="center", va="center", fontsize=8,
                bbox=dict(boxstyle="round", fc="tab:blue" if unit.endswith("/") else "white", alpha=0.25))
    cycles = sum(1 for a, t in edges.items() for b in t if floor[b] >= floor[a])
    ax.set_title(f"{len(lines)} boxes, {sum(len(t) for t in edges.values())} imports between them, "
                 f"{cycles} against the flow (red)", fontsize=10)
    ax.set_xlim(0, width)
    ax.set_ylim(0.4, max(rows) + 0.6)
    ax.axis("off")
    fig.savefig(out, dpi=110, bbox_inches="tight")


if __name__ == "__main__":
    root = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent.parent).resolve()
    draw(root, Path(sys.argv[2] if len(sys.argv) > 2 else "layout.png"))
