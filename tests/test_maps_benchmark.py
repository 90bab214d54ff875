"""benchmarks/maps.py's results table: a partial rerun (``--cases``) replaces its own rows only."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import maps as bench  # noqa: E402


def test_a_partial_rerun_replaces_only_its_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "HERE", tmp_path)
    header = ["| case | PSNR |", "|---|---|"]
    first, studio = bench.CASES[0].name, bench.CASES[7].name
    (tmp_path / "results_maps.md").write_text("# Title\n\nprose before\n")
    bench._write(results=header + [f"| {studio} | 28.8 |", f"| {first} | 46.4 |"])
    bench._write(results=header + [f"| {studio} | 37.3 |"])
    text = (tmp_path / "results_maps.md").read_text()
    assert text.startswith(bench.TABLE_START)  # a file without the table gets it on top, its text kept below
    assert "prose before" in text
    table = text.partition(bench.TABLE_START)[2].partition(bench.TABLE_END)[0].strip().splitlines()
    assert table == header + [f"| {first} | 46.4 |", f"| {studio} | 37.3 |"]  # in CASES' order, the old row replaced
