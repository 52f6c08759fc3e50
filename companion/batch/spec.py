"""A batch SPEC.yaml: recordings x estimators x parameter overrides, expanded into cells.

    recordings: [recs/*, /data/fleet/boat-2]   # recording directories or globs, relative to the spec
    estimators: [coastal-kiss, kiss-icp]       # modes, or {name, mode, set: {dotted key: value}}
    config: config.yaml                        # base config (optional; its estimator.coastal_kiss)
    duration_s: 60                             # replay only the first N seconds (optional)
    imu: false                                 # feed the recordings' IMU stream too
    grid:                                      # every combination of the values ...
      estimator.coastal_kiss.pose_factor_every: [5, 10, 20]
    cases:                                     # ... or these combinations (not both)
      - {estimator.coastal_kiss.pose_factor_every: 5}
    metric: T_xy_m                             # plotted against each swept parameter
    cpus_per_cell: 1                           # each cell's Ray CPU request

Each override is validated against the real Config before anything runs (a typo names the key, a
bad value its limit). Only `estimator.coastal_kiss.*` reaches a replay, so other keys are refused.
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from companion.config import (
    CoastalKissConfig,
    Config,
    ConfigError,
    InputError,
    failure_reason,
    load_config,
    validate_model,
)

PREFIX = "estimator.coastal_kiss."
Mode = Literal["coastal-kiss", "kiss-icp", "water-plane"]  # companion.replay.MODES
Metric = Literal[  # companion.eval.metrics.evaluate's
    "T_xy_m", "T_z_m", "T_xyz_m", "R_deg", "T_xy_max_m", "T_xy_mean_m", "rpe_trans_m", "rpe_rot_deg"
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EstimatorVariant(_Strict):
    """A named estimator: a mode with its own overrides (e.g. stock KISS-ICP: prediction_window 1)."""

    name: str = Field(pattern=r"^[A-Za-z0-9._-]+$")
    mode: Mode
    set: dict[str, Any] = {}


class BatchSpec(_Strict):
    recordings: list[str] = Field(min_length=1)
    estimators: list[Mode | EstimatorVariant] = Field(min_length=1)
    config: Path | None = None
    duration_s: float | None = Field(None, gt=0)
    imu: bool = False
    grid: dict[str, list[Any]] = {}
    cases: list[dict[str, Any]] = []
    metric: Metric = "T_xy_m"
    cpus_per_cell: float = Field(1.0, gt=0)

    @model_validator(mode="after")
    def _consistent(self) -> BatchSpec:
        if self.grid and self.cases:
            raise ValueError("give grid or cases, not both")
        empty = [key for key, values in self.grid.items() if not values]
        if empty:
            raise ValueError(f"grid {empty[0]}: no values")
        names = [v if isinstance(v, str) else v.name for v in self.estimators]
        if len(names) != len(set(names)):
            raise ValueError(f"estimator names must be unique, got {names}")
        return self


@dataclass(frozen=True)
class Cell:
    """One replay + eval: a recording, a named estimator and its effective config."""

    recording: str
    estimator: str
    params: dict[str, Any]  # the swept overrides (dotted key -> value) that made this cell
    config: CoastalKissConfig
    duration_s: float | None = None
    imu: bool = False
    id: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "id", cell_id(self))

    def describe(self) -> dict:
        """What cell.json records: enough to rerun the cell by hand."""
        return {
            "id": self.id,
            "recording": self.recording,
            "estimator": self.estimator,
            "params": self.params,
            "duration_s": self.duration_s,
            "imu": self.imu,
            "coastal_kiss": self.config.model_dump(mode="json"),
        }


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.=+-]+", "-", text).strip("-")


def cell_id(cell: Cell) -> str:
    """`<recording>_<estimator>[_<key>=<value>...]_<hash8>`: readable, and the hash of everything the
    cell's result depends on (recording path, estimator config, duration, imu) keeps it unique and
    stable across runs; a changed base config gives new ids, never a stale skip."""
    identity = json.dumps([cell.recording, cell.config.model_dump(mode="json"), cell.duration_s, cell.imu])
    digest = hashlib.sha1(identity.encode()).hexdigest()[:8]
    params = [f"{key.rsplit('.', 1)[-1]}={value}" for key, value in cell.params.items()]
    return "_".join(_slug(part)[:40] for part in (Path(cell.recording).name, cell.estimator, *params, digest))


def override(data: dict, key: str, value: Any) -> None:
    """Set the dotted key in a nested config dict; a key through a value (not a section) is refused."""
    *sections, leaf = key.split(".")
    for i, name in enumerate(sections):
        data = data.setdefault(name, {})
        if not isinstance(data, dict):
            raise InputError(f"{key}: {'.'.join(sections[: i + 1])} is a value, not a section")
    data[leaf] = value


def effective_config(base: dict, overrides: dict[str, Any], mode: str, source: str) -> CoastalKissConfig:
    """The Coastal-KISS config of one cell: base config dict + overrides, validated as a whole Config."""
    for key in overrides:
        if not key.startswith(PREFIX):
            raise InputError(f"{source}: {key}: only {PREFIX}* keys reach a replay")
        if key == PREFIX + "mode":
            raise InputError(f"{source}: {key}: the mode is set by estimators:, not overridden")
    data = json.loads(json.dumps(base))  # a deep copy
    for key, value in overrides.items():
        try:
            override(data, key, value)
        except InputError as exc:
            raise InputError(f"{source}: {exc}") from None
    return validate_model(Config, data, source).estimator.coastal_kiss.model_copy(update={"mode": mode})


def parameter_sets(spec: BatchSpec) -> list[dict[str, Any]]:
    """The swept overrides of each cell: the grid's product, the cases, or one empty set."""
    if spec.grid:
        keys = list(spec.grid)
        return [dict(zip(keys, values)) for values in itertools.product(*spec.grid.values())]
    return [dict(case) for case in spec.cases] or [{}]


def swept_keys(spec: BatchSpec) -> list[str]:
    """The dotted keys the grid or the cases vary, in the order given."""
    return list(dict.fromkeys(key for params in parameter_sets(spec) for key in params))


def expand_recordings(patterns: list[str], base_dir: Path, source: str) -> list[str]:
    """Recording paths of the patterns (globs relative to base_dir), in order, without repeats; a
    pattern that matches nothing is an error. A path that is not a recording fails its own cells."""
    found: list[str] = []
    for pattern in patterns:
        full = os.path.abspath(base_dir / pattern)  # absolute: a cluster node opens it as given
        matches = sorted(glob.glob(full)) if glob.has_magic(full) else [full] if Path(full).exists() else []
        if not matches:
            raise InputError(f"{source}: recordings: {pattern!r} matches nothing (relative to {base_dir})")
        found += [m for m in matches if m not in found]
    return found


def expand(spec: BatchSpec, base_dir: Path, source: str) -> list[Cell]:
    """Every cell, recordings outermost; each cell's config validated (ConfigError naming the key)."""
    base = load_config(base_dir / spec.config if spec.config else None).model_dump(mode="json")
    recordings = expand_recordings(spec.recordings, base_dir, source)
    cells = []
    for recording, estimator, params in itertools.product(recordings, spec.estimators, parameter_sets(spec)):
        if isinstance(estimator, str):
            name, mode, fixed = estimator, estimator, {}
        else:
            name, mode, fixed = estimator.name, estimator.mode, estimator.set
        config = effective_config(base, {**fixed, **params}, mode, source)
        cells.append(Cell(recording, name, params, config, spec.duration_s, spec.imu))
    ids = [cell.id for cell in cells]
    if len(ids) != len(set(ids)):
        raise InputError(f"{source}: two cells are the same (a recording or a case given twice)")
    return cells


def parse_spec(data: Any, source: str) -> BatchSpec:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a batch spec is a mapping (recordings, estimators, ...)")
    return validate_model(BatchSpec, data, source)


def load_spec(path: Path) -> tuple[BatchSpec, list[Cell]]:
    """Read, validate and expand SPEC.yaml (paths in it are relative to its folder)."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"{path}: cannot read the batch spec: {failure_reason(exc, path)}") from None
    spec = parse_spec(data, str(path))
    return spec, expand(spec, Path(path).parent, str(path))
