"""Every command-line tool answers bad usage with one `error:` line and exit 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

CASES = {
    "mac-run": (["--ticks", "x"], "--ticks"),
    "mac-export": (["--bogus"], "--bogus"),
    "mac-train": (["--arch", "rnn_lstm"], "--data"),
    "mac-sil": (["eval", "--expert", "--track", "mini_monaco", "--laps", "0"], "--laps"),
    "mac-bench": (["ping"], "--bridge"),
}
MODULES = {
    "mac-run": "mac_runtime.cli",
    "mac-export": "export.cli",
    "mac-train": "training.cli",
    "mac-sil": "sim_harness.cli",
    "mac-bench": "firmware_bridge.bench",
}


@pytest.mark.parametrize("tool", sorted(CASES))
def test_bad_usage_is_one_line_and_exit_2(tool: str) -> None:
    arguments, named = CASES[tool]
    result = subprocess.run(
        [sys.executable, "-m", MODULES[tool], *arguments],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and named in lines[0]
    assert lines[0].endswith("--help")
