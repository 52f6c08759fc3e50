"""Finding an ArduPilot Rover SITL binary and running the harness beside it in a private network
namespace (SITL binds TCP 5760-5763 on every interface). Shared by tests/test_sitl.py and
bench/bench_sitl.py.

The binary: ARDUPILOT_SITL, else `../shared/sitl/ardurover` beside the checkout. Its defaults:
ARDUPILOT_DEFAULTS (comma-separated), else rover.parm and motorboat.parm beside the binary.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SHARED_SITL = ROOT.parent / "shared" / "sitl"


class SitlUnavailable(Exception):
    """No SITL binary, or no way to isolate it, on this machine (the message says which)."""


@dataclass(frozen=True)
class Sitl:
    binary: str  # absolute path of ardurover
    defaults: str  # comma-separated absolute paths of its default parameter files ('' for none)
    netns: tuple[str, ...]  # the command prefix that gives a private network namespace


def netns_command() -> tuple[str, ...]:
    """`unshare -n` (root), else `unshare -rn` (an unprivileged user namespace)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        raise SitlUnavailable("unshare/ip not available for a private network namespace")
    errors = []
    for cmd in (("unshare", "-n"), ("unshare", "-rn")):
        probe = subprocess.run([*cmd, "true"], capture_output=True, check=False)
        if probe.returncode == 0:
            return cmd
        errors.append(probe.stderr.decode().strip())
    raise SitlUnavailable(f"cannot create a network namespace: {'; '.join(errors)}")


def find_sitl() -> Sitl:
    binary = os.environ.get("ARDUPILOT_SITL") or (
        str(SHARED_SITL / "ardurover") if (SHARED_SITL / "ardurover").exists() else ""
    )
    if not binary:
        raise SitlUnavailable(
            f"ARDUPILOT_SITL is not set and {SHARED_SITL}/ardurover does not exist (an ardurover SITL "
            "binary built outside the repo)"
        )
    binary = str(Path(binary).resolve())
    if not os.access(binary, os.X_OK):
        raise SitlUnavailable(f"ARDUPILOT_SITL={binary} is not an executable")
    names = os.environ.get("ARDUPILOT_DEFAULTS")
    if names is None:
        beside = [Path(binary).with_name(n) for n in ("rover.parm", "motorboat.parm")]
        defaults = ",".join(str(p) for p in beside) if all(p.exists() for p in beside) else ""
    else:
        defaults = ",".join(str(Path(n).resolve()) for n in names.split(",") if n)
    return Sitl(binary, defaults, netns_command())


def run_harness(sitl: Sitl, out: Path, options: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    """`python -m companion.sitl.harness` in its own network namespace, writing its report to `out`."""
    harness = (
        f"ip link set lo up && exec {sys.executable} -m companion.sitl.harness --ardurover {sitl.binary} "
        f"--defaults '{sitl.defaults}' --out {out} {' '.join(options)}"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [*sitl.netns, "sh", "-c", harness], env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )
