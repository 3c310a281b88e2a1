"""Loading the rig configuration (``config/rig.toml``).

The typed core (rig name, step, plane axes, per-axis ranges and limits, paths) is
validated here; back-end and subsystem sections (``[driver.*]``, ``[mpc]``, ``[bus]``,
``[log]``, ...) are kept as plain tables for the module that owns them.
Paths in the file are resolved relative to the file's folder, except ``[field] path``,
which (as in DESIGN.md) is relative to the project folder that holds ``config/``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shovel.config.errors import InvalidConfig
from shovel.config.validate import read_toml, short_repr


@dataclass(frozen=True)
class AxisConfig:
    name: str
    counts_min: int
    counts_max: int
    units: str
    units_per_count: float
    max_velocity: float
    max_acceleration: float
    #: the reading (counts) at which the engineering value is 0, e.g. the z axis's bottom
    #: end-stop, so that field coordinates read as height above it
    zero_counts: float = 0.0

    def to_units(self, counts: float) -> float:
        return (counts - self.zero_counts) * self.units_per_count

    def to_counts(self, value: float) -> float:
        return value / self.units_per_count + self.zero_counts


@dataclass(frozen=True)
class Limits:
    """``[limits]``: what the daemon accepts from the bus, refused with a reason beyond.

    ``max_request_bytes`` caps a goal, field or command payload before it is decoded;
    ``max_json_depth`` its nesting (a valid request is at most 5 deep); ``max_obstacles``
    the obstacles of a field sent inline or named in a request.
    """

    max_request_bytes: int = 256 * 1024
    max_json_depth: int = 16
    max_obstacles: int = 2000


@dataclass(frozen=True)
class RigConfig:
    path: Path
    name: str
    step: float
    plane: tuple[str, ...]
    axes: dict[str, AxisConfig]
    models_path: Path
    field_path: Path | None
    sections: dict[str, Any] = field(default_factory=dict)
    limits: Limits = field(default_factory=Limits)

    def section(self, name: str) -> dict:
        v = self.sections.get(name, {})
        if not isinstance(v, dict):
            raise InvalidConfig(f"{self.path}: [{name}] must be a table")
        return v


def default_config_path() -> Path:
    from shovel.config import CONFIG_DIR

    return CONFIG_DIR / "rig.toml"


def _num(tbl: dict, key: str, where: str, default: Any = None, positive: bool = False) -> float:
    v = tbl.get(key, default)
    if v is None:
        raise InvalidConfig(f"{where}: missing {key}")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InvalidConfig(f"{where}: {key} must be a finite number, got {short_repr(v)}")
    try:
        f = float(v)
    except OverflowError:  # an integer beyond the float range
        raise InvalidConfig(f"{where}: {key} is too large, got {short_repr(v)}") from None
    if not math.isfinite(f) or abs(f) > 1e15:
        raise InvalidConfig(f"{where}: {key} must be a finite number of at most 1e15, "
                            f"got {short_repr(v)}")
    if positive and not f > 0:
        raise InvalidConfig(f"{where}: {key} must be > 0, got {short_repr(v)}")
    return f


def _limits(tbl: Any, where: str) -> Limits:
    if not isinstance(tbl, dict):
        raise InvalidConfig(f"{where}: [limits] must be a table")
    d = Limits()
    ranges = {"max_request_bytes": (64, 1 << 30), "max_json_depth": (2, 200),
              "max_obstacles": (1, 1_000_000)}
    out = {}
    for key, (lo, hi) in ranges.items():
        v = tbl.get(key, getattr(d, key))
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise InvalidConfig(f"{where}: [limits] {key} must be an integer in {lo} .. {hi}, "
                                f"got {short_repr(v)}")
        out[key] = v
    unknown = sorted(str(k) for k in tbl if k not in ranges)
    if unknown:
        raise InvalidConfig(f"{where}: [limits] unknown key(s) {short_repr(', '.join(unknown))}; "
                            f"allowed: {', '.join(ranges)}")
    return Limits(**out)


def parse_config(data: dict, path: Path) -> RigConfig:
    where = str(path)
    rig = data.get("rig", {})
    if not isinstance(rig, dict):
        raise InvalidConfig(f"{where}: [rig] must be a table")
    name = rig.get("name", "rt100")
    if not isinstance(name, str) or not name or any(c in name for c in "/*?$# "):
        raise InvalidConfig(f"{where}: rig.name must be a plain name (no / * ? $ # or spaces)")
    step = _num(rig, "step", f"{where}: [rig]", 0.03, positive=True)
    if not 0.001 <= step <= 1.0:
        raise InvalidConfig(f"{where}: rig.step {step} s is outside 0.001 .. 1 s")
    axes_tbl = data.get("axes", {})
    if not isinstance(axes_tbl, dict) or not axes_tbl:
        raise InvalidConfig(f"{where}: needs [axes.NAME] tables")
    axes: dict[str, AxisConfig] = {}
    for ax, t in axes_tbl.items():
        w = f"{where}: [axes.{ax}]"
        if not isinstance(t, dict):
            raise InvalidConfig(f"{w}: must be a table")
        lo, hi = _num(t, "counts_min", w), _num(t, "counts_max", w)
        if not lo < hi:
            raise InvalidConfig(f"{w}: counts_min must be below counts_max")
        axes[ax] = AxisConfig(
            name=ax, counts_min=int(lo), counts_max=int(hi), units=str(t.get("units", "counts")),
            units_per_count=_num(t, "units_per_count", w, 1.0, positive=True),
            max_velocity=_num(t, "max_velocity", w, positive=True),
            max_acceleration=_num(t, "max_acceleration", w, positive=True),
            zero_counts=_num(t, "zero_counts", w, 0.0))
    plane_tbl = data.get("plane", {})
    plane_axes = plane_tbl.get("axes", ["shoulder", "z"]) if isinstance(plane_tbl, dict) else ()
    plane = tuple(plane_axes) if isinstance(plane_axes, list) else ()
    if len(plane) not in (2, 3) or not all(isinstance(a, str) for a in plane) \
            or len(set(plane)) != len(plane):
        raise InvalidConfig(f"{where}: plane.axes must name 2 (or 3) distinct axes")
    for ax in plane:
        if ax not in axes:
            raise InvalidConfig(f"{where}: plane axis {ax!r} has no [axes.{ax}] table")
    base = path.parent
    models = data.get("models", {})
    mp = models.get("path", "models/rt100.toml") if isinstance(models, dict) else None
    if not isinstance(mp, str):
        raise InvalidConfig(f"{where}: models.path must be a string")
    field_tbl = data.get("field", {})
    fp = field_tbl.get("path") if isinstance(field_tbl, dict) else None
    field_path = None
    if fp is not None:
        if not isinstance(fp, str) or "\x00" in fp:
            raise InvalidConfig(f"{where}: field.path must be a string (without NUL)")
        field_path = _project_path(path, fp)
    if "\x00" in mp:
        raise InvalidConfig(f"{where}: models.path holds a NUL character")
    known = {"rig", "axes", "plane", "models", "field", "limits"}
    return RigConfig(path=path, name=name, step=step, plane=plane, axes=axes,
                     models_path=(base / mp).resolve(), field_path=field_path,
                     sections={k: v for k, v in data.items() if k not in known},
                     limits=_limits(data.get("limits", {}), where))


def _project_path(config_path: Path, p: str) -> Path:
    """``config/fields/x.json`` relative to the folder holding ``config/`` (or absolute)."""
    q = Path(p)
    if q.is_absolute():
        return q
    for root in (config_path.parent.parent, config_path.parent, Path.cwd()):
        if (root / q).exists():
            return (root / q).resolve()
    return (config_path.parent.parent / q).resolve()


def load_config(path: str | Path | None = None) -> RigConfig:
    p = Path(path) if path is not None else default_config_path()
    return parse_config(_read_config(p), p.resolve())


def _read_config(p: Path, depth: int = 0) -> dict:
    """The decoded TOML of ``p``, with any ``extends`` resolved (:func:`_extend`)."""
    data = read_toml(p, "configuration file")
    return _extend(data, p, depth)


def _extend(data: dict, path: Path, depth: int) -> dict:
    """``extends = "base.toml"`` (relative to the file): the base's tables with this file's
    keys merged over them, table by table (``config/rig3d.toml`` is ``rig.toml`` with three
    plane axes)."""
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str) or "\x00" in base:
        raise InvalidConfig(f"{path}: extends must be the path of a configuration file")
    if depth >= 8:
        raise InvalidConfig(f"{path}: extends nests more than 8 files deep")

    def merge(into: dict, over: dict) -> dict:
        for k, v in over.items():
            into[k] = merge(dict(into[k]), v) if isinstance(v, dict) and \
                isinstance(into.get(k), dict) else v
        return into

    return merge(_read_config(path.parent / base, depth + 1), data)
