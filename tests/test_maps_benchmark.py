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


def test_the_curved_and_real_photo_sections_survive_a_speed_rerun_and_each_other(tmp_path, monkeypatch):
    from benchmarks import maps_curved, maps_psm

    for module in (bench, maps_curved, maps_psm):
        monkeypatch.setattr(module, "HERE", tmp_path)
    (tmp_path / "results_maps.md").write_text("# Title\n\n## Speed\n\nold speed\n")
    row = f"| {maps_curved.CASES[1].name} | 39.9 |"
    maps_curved.write_rows([row])
    maps_psm.write_section("owl", ["owl: 0.43"])
    maps_psm.write_section("rock", ["rock: 0.5"])
    maps_psm.write_section("owl", ["owl: 0.42"])
    bench._write(speed_lines=["new speed"])
    text = (tmp_path / "results_maps.md").read_text()
    assert row in text and "owl: 0.42" in text and "rock: 0.5" in text and "owl: 0.43" not in text
    assert "new speed" in text and "old speed" not in text
    assert text.index(row) < text.index("owl: 0.42") < text.index("## Speed")


def test_photometric_stereo_recovers_a_lambertian_sphere_s_normals_and_shape():
    """The real-photo benchmark's geometry: normals from eight lights and the
    height field integrated from them, on a synthetic Lambertian hemisphere."""
    import numpy as np

    from benchmarks import maps_psm

    n = 64
    y, x = np.mgrid[0:n, 0:n]
    u, v = (x + 0.5 - n / 2) / (0.4 * n), (n / 2 - y - 0.5) / (0.4 * n)  # radius 0.4 n pixels
    mask = u**2 + v**2 < 0.9
    normals = np.dstack([u, v, np.sqrt(np.clip(1 - u**2 - v**2, 0, 1))])
    lights = np.array([[np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)]
                       for t, p in zip(np.radians([20, 20, 20, 20, 40, 40, 40, 40]), np.radians([0, 90, 180, 270, 45, 135, 225, 315]))])
    photos = np.clip(np.einsum("lk,hwk->lhw", lights, normals), 0, None)[..., None] * [0.6, 0.5, 0.4] * mask[..., None]
    found = maps_psm.lambertian_normals(photos, mask, lights)
    angle = np.degrees(np.arccos(np.clip(np.sum(found[mask] * normals[mask], axis=1), -1, 1)))
    assert np.percentile(angle, 95) < 1.0, np.percentile(angle, 95)
    z = maps_psm.heights(found, mask)
    truth = 0.4 * n * normals[..., 2]
    # Frankot-Chellappa on a masked, non-periodic field: the shape within a tenth of its relief.
    relief = (z - z[mask].mean()) - (truth - truth[mask].mean())
    assert np.sqrt(np.mean(relief[mask] ** 2)) < 0.1 * np.ptp(truth[mask])
