"""An output path a command cannot use is one line and exit 2 before any work, never a traceback at the first
write (or, for --json, after the whole evaluation ran and its results were lost)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from vlnav_testing import vlnav

CASES = [
    (["record", "--run", "x", "--out", "{file}"], "--out {file}: it is a file, not a directory"),
    (["pipeline", "--model", "tiny-siglip", "--out", "{file}"], "--out {file}: it is a file, not a directory"),
    (
        ["pipeline", "--model", "tiny-siglip", "--out", "{file}/run"],
        "--out {file}/run: {file} is a file, not a directory",
    ),
    (
        ["evaluate", "--driver", "expert", "--episodes", "1", "--out", "{file}"],
        "--out {file}: it is a file, not a directory",
    ),
    (
        ["evaluate", "--driver", "expert", "--episodes", "1", "--json", "{dir}"],
        "--json {dir}: it is a directory, not a file",
    ),
    (["expert", "evaluate", "--episodes", "1", "--json", "{dir}"], "--json {dir}: it is a directory, not a file"),
    (["bench", "encoder", "--json", "{dir}"], "--json {dir}: it is a directory, not a file"),
    (["bench", "--json", "{file}/b.json"], "--json {file}/b.json: {file} is a file, not a directory"),
]


@pytest.mark.parametrize(("argv", "line"), CASES, ids=[" ".join(a[:2]) + " " + a[-2] for a, _ in CASES])
def test_an_unusable_output_is_one_line_before_any_work(tmp_path: Path, argv: list[str], line: str) -> None:
    file, folder = tmp_path / "a-file", tmp_path / "a-dir"
    file.write_text("kept\n")
    folder.mkdir()
    names = {"file": str(file), "dir": str(folder)}
    t0 = time.monotonic()
    proc = vlnav(*(a.format(**names) for a in argv), check=False, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == f"error: {line.format(**names)}", proc.stderr
    assert "Traceback" not in proc.stderr
    assert time.monotonic() - t0 < 30  # refused at once, not after an evaluation or a benchmark
    assert file.read_text() == "kept\n" and not any(folder.iterdir())  # nothing written over or into
