"""Hostile input, round two (issue 24): device files, oversized files and
values, standard input, and the smaller sharp edges. Each test fails without
its fix; none touches a real device node (FIFOs are made in tmp_path)."""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path

import pytest

from omats_fit import load_material, parse_material
from omats_fit._diagnostics import clip
from omats_fit._matfile import MAX_MAT_BYTES
from omats_fit.cli import main


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


# -- reading .mat files -------------------------------------------------------


def test_a_fifo_is_not_a_regular_file_and_is_not_waited_on(tmp_path):
    result = load_material(_fifo(tmp_path / "pipe.mat"))  # would block for ever if opened for reading
    assert not result.ok
    assert "not a regular file" in result.errors[0].message and "FIFO" in result.errors[0].message


def test_a_link_to_a_fifo_is_refused_like_the_fifo(tmp_path):
    link = tmp_path / "link.mat"
    link.symlink_to(_fifo(tmp_path / "pipe"))
    assert "not a regular file" in load_material(link).errors[0].message


def test_a_mat_file_over_the_size_cap_is_not_read(tmp_path):
    big = tmp_path / "big.mat"
    with open(big, "wb") as f:
        f.truncate(MAX_MAT_BYTES + 1)  # sparse: no 16 MB written
    result = load_material(big)
    assert not result.ok and "16 MB" in result.errors[0].message


def test_check_dash_reads_standard_input(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"roughness 2\n")))
    assert main(["check", "-"]) == 1
    assert capsys.readouterr().out.startswith("<stdin>:1:11: error: 'roughness'")


def test_check_of_a_fifo_says_not_a_regular_file(tmp_path, capsys):
    assert main(["check", str(_fifo(tmp_path / "p.mat"))]) == 1
    assert "not a regular file" in capsys.readouterr().out


# -- what messages quote ------------------------------------------------------


def test_a_huge_value_is_quoted_in_part():
    result = parse_material("roughness " + "9" * 1_000_000 + "x\n" + "k" * 1_000_000 + " 1\n")
    assert len(result.diagnostics) == 2
    assert all(len(d.message) < 200 for d in result.diagnostics), [len(d.message) for d in result.diagnostics]
    assert "(1000001 characters)" in result.diagnostics[0].message


def test_an_integer_of_thousands_of_digits_is_an_error_not_a_crash():
    # int() refuses strings of more than 4300 digits with a ValueError.
    result = parse_material("sndabsorb " + "1" * 5000 + " 100 0.5\n")
    assert not result.ok and "positive integer" in result.errors[0].message


def test_clip_keeps_short_text_and_cuts_long_text():
    assert clip("abc") == "abc"
    assert clip("x" * 81).startswith("x" * 77 + "...") and "81 characters" in clip("x" * 81)
