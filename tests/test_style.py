"""The code style of the package is checked like its behaviour: ruff (SB3's settings) and mypy."""

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run_tool(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_ruff_check_passes():
    result = run_tool("ruff", "check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.slow
def test_mypy_passes(tmp_path):
    # a cold cache: about 45 s on an idle 2-core machine, several times that next to other jobs
    result = run_tool("mypy", "sb3_epr", "benchmarks", "--cache-dir", str(tmp_path / "mypy_cache"), timeout=1800)
    assert result.returncode == 0, result.stdout + result.stderr
