"""The layout of docs/layout.md holds: every subpackage installs, the forward
model installs as ``omats_fit.forward`` (not as a top-level ``forward``), and
imports between subpackages run one way."""

from __future__ import annotations

import importlib.util
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _layout_graph():
    spec = importlib.util.spec_from_file_location("layout_graph", ROOT / "scripts" / "layout_graph.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_subpackage_is_installed_and_forward_under_the_package_name():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "omats_fit").rglob("__init__.py")}
    assert set(setuptools["packages"]) == folders | {"omats_fit.data", "omats_fit.forward"}
    assert setuptools["package-dir"] == {"omats_fit.forward": "forward"}


def test_imports_between_subpackages_run_one_way():
    graph = _layout_graph()
    edges, lines = graph.graph(ROOT)
    floor = graph.floors(edges, lines)
    against = sorted((a, b) for a, targets in edges.items() for b in targets if floor[b] >= floor[a])
    assert against == []
    assert edges.get("forward/", set()) == set()  # the forward model imports nothing of omats_fit
    assert edges["common/"] == set()  # the shared infrastructure neither
