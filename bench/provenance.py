"""What every bench JSON records about its run: the commit (with '+dirty' for uncommitted changes),
the UTC date and the machine, which bench/report.py prints beside the figures."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def git_commit() -> str | None:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False).stdout.strip()

    commit = git("rev-parse", "--short", "HEAD")
    if not commit:
        return None
    return commit + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def provenance() -> dict:
    """{"commit", "date", "machine"} of this run."""
    return {
        "commit": git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
    }


def stamped(result: dict) -> dict:
    """The bench's result with its provenance first (keys it already has are kept)."""
    return {**provenance(), **result}


def write_stamped(path: Path, result: dict) -> None:
    """Write the stamped result as JSON to path (folders made) and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(stamped(result), indent=2))
    print(f"wrote {path}")
