"""Layering that reads from the file tree: drivers/ sits below the estimators and the simulator, and
the segmenter interface does not import its own backends."""

import ast
import pathlib
import subprocess
import sys

import pytest

from companion.recording_map import builtin_map, recording_coastline_map
from drivers.recording import Recording, RecordingMeta

ROOT = pathlib.Path(__file__).resolve().parents[1]
FORBIDDEN_IN_DRIVERS = (
    "companion.sim",
    "companion.lidar",
    "companion.vision",
    "companion.daemon",
    "companion.inputs",
    "companion.workers",
)
SEGMENT = ROOT / "companion" / "vision" / "segment"


def imported_modules(path: pathlib.Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


@pytest.mark.parametrize("path", sorted((ROOT / "drivers").glob("*.py")), ids=lambda p: p.name)
def test_drivers_import_nothing_above_them(path):
    bad = sorted(n for n in imported_modules(path) if any(_within(n, f) for f in FORBIDDEN_IN_DRIVERS))
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_segment_base_imports_none_of_its_backends():
    segment = "companion.vision.segment"
    imports = {n for n in imported_modules(SEGMENT / "base.py") if _within(n, segment)}
    assert imports == set(), f"segment/base.py imports {imports}"
    backends = {p.stem for p in SEGMENT.glob("*.py")} - {"__init__", "base", "factory"}
    for backend in backends:  # the backends import base, never the factory or each other
        names = {n for n in imported_modules(SEGMENT / f"{backend}.py") if _within(n, segment)}
        others = {n for n in names if not _within(n, f"{segment}.base")}
        assert not others, f"segment/{backend}.py imports {others}"


def test_importing_the_segmenter_interface_loads_no_backend():
    code = (
        "import sys, companion.vision.segment.base, companion.vision.segment as s; "
        "assert callable(s.get_segmenter); "
        "print(sorted(m for m in sys.modules if m.startswith('companion.vision.segment.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    loaded = ast.literal_eval(out.stdout.strip())
    assert loaded == ["companion.vision.segment.base", "companion.vision.segment.factory"]


def _recording(tmp_path, map_path: str) -> Recording:
    meta = RecordingMeta(
        origin={"lat_deg": 21.5975, "lon_deg": -158.104},
        seed=1,
        duration_s=10.0,
        t0_s=0.0,
        map={"path": map_path, "resolution_m": 1.0},
    )
    return Recording(tmp_path, meta)


def test_the_driver_leaves_a_builtin_map_to_its_caller(tmp_path):
    rec = _recording(tmp_path, "builtin:kaneohe-short")
    with pytest.raises(ValueError, match="built-in map"):
        rec.coastline_map()
    seen = []
    assert rec.coastline_map(lambda *args: seen.append(args) or "map") == "map"
    assert seen == [("kaneohe-short", 1, 10.0)]


def test_a_builtin_map_is_resolved_from_its_preset(tmp_path):
    cmap = recording_coastline_map(_recording(tmp_path, "builtin:kaneohe-short"))
    again = builtin_map("kaneohe-short", 1, 10.0)
    assert cmap.land.any() and (cmap.land == again.land).all()
