"""The command line: exit codes and messages of the contract."""

import subprocess
import sys
from pathlib import Path

import pytest

from omats_fit.cli import main

EXAMPLES = Path(__file__).parent.parent / "examples" / "materials"


def test_check_valid_examples(capsys):
    assert main(["check", *map(str, sorted(EXAMPLES.glob("*.mat")))]) == 0
    assert capsys.readouterr().out == ""


def test_check_reports_one_line_per_problem(tmp_path, capsys):
    bad = tmp_path / "bad.mat"
    bad.write_text("dif 2 0 0\nunknown_key 1\ntex image any x\n")
    good = tmp_path / "good.mat"
    good.write_text("dif 1 1 1\n")
    assert main(["check", str(good), str(bad)]) == 1
    out, err = capsys.readouterr()
    assert out.splitlines() == [
        f"{bad}:1:5: error: 'dif': R = 2 is outside [0, 1]",
        f"{bad}:3:11: error: file type 'any' was removed in OMATS 2.2; use png or jpg",
    ]
    assert err.splitlines() == [f"{bad}:2:1: warning: unknown key 'unknown_key' (kept as it is)"]


def test_check_missing_file(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nope.mat")]) == 1
    assert "nope.mat:1:1: error: cannot read file" in capsys.readouterr().out


def test_usage_error_exits_2():
    with pytest.raises(SystemExit) as exc:
        main(["check"])
    assert exc.value.code == 2


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "omats_fit", "check", str(EXAMPLES / "chrome.mat")], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
