"""The habits CI keeps: ruff lint and format (pyproject's [tool.ruff]) on the whole tree, and mypy on
companion/ and drivers/ with no error beyond .ci/mypy-baseline.json (.ci/typecheck.py)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)


@pytest.fixture(scope="module")
def ruff() -> str:
    path = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if path is None:
        pytest.skip("ruff is not installed (pip install -e '.[dev]')")
    return path


def test_ruff_lint_is_clean(ruff):
    proc = _run(ruff, "check", "--output-format", "concise", ".")
    assert proc.returncode == 0, proc.stdout[-4000:]


def test_ruff_format_is_clean(ruff):
    proc = _run(ruff, "format", "--check", ".")
    assert proc.returncode == 0, f"run `ruff format .`:\n{proc.stdout[-4000:]}"


def test_no_new_type_errors():
    pytest.importorskip("mypy", reason="mypy is not installed (pip install -e '.[dev]')")
    proc = _run(sys.executable, ".ci/typecheck.py")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
