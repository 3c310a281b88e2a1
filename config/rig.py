"""The rig file (``config/rig.toml``): its own tables, and :class:`RigConfig` with them all.

:func:`load_config` reads the file (and the one it ``extends``); :func:`parse_config`
reads every table strictly with :func:`~shovel.config.validate.read_table`: the rig's
own here (``[rig]``, ``[plane]``, ``[axes.NAME]``, ``[models]``, ``[field]``,
``[limits]``), the components' in :mod:`shovel.config.settings` (``[driver]`` and its
back ends, ``[daemon]``, ``[log]``, ``[bus]``, ``[viz]``, ``[mpc]``, ``[ident]``). A key or
a table that names nothing is refused with its name and the allowed ones.
Paths in the file are resolved relative to the file's folder, except ``[field] path``,
which (docs/reference.md) is relative to the project folder that holds ``config/``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any

from shovel.config.errors import InvalidConfig
from shovel.config.settings import (
    DRIVER_TABLES,
    BusConfig,
    DaemonConfig,
    DriverConfig,
    IdentSettings,
    LogConfig,
    MPCConfig,
    VizConfig,
    ident_table,
)
from shovel.config.validate import (
    integer,
    number,
    read_table,
    read_toml,
    refuse_unknown,
    setting,
    short_repr,
    text,
)

#: the largest magnitude of a count or a unit conversion in ``[axes.NAME]``
MAX_AXIS_VALUE = 1e15


@dataclass(frozen=True, kw_only=True)
class RigTable:
    """``[rig]``: the rig's name and the loop's step."""

    name: str = setting("rt100", text, forbid="/*?$# \x00", empty=False)
    """the rig's name in the Zenoh keys (``shovel/NAME/...``), a plain name; rt100"""
    step: float = setting(0.03, number, lo=0.001, hi=1.0, unit="s")
    """s, the loop's and the MPC's step (App. C: 0.03)"""


def _plane_axes(v: Any, what: str) -> tuple[str, ...]:
    if not isinstance(v, list | tuple) or len(v) not in (2, 3) or \
            not all(isinstance(a, str) for a in v) or len(set(v)) != len(v):
        raise InvalidConfig(f"{what} must name 2 (or 3) distinct axes, got {short_repr(v)}")
    return tuple(v)


@dataclass(frozen=True, kw_only=True)
class PlaneTable:
    """``[plane]``: the axes that span the planning plane (§4.3), or space (§8)."""

    axes: tuple[str, ...] = setting(("shoulder", "z"), _plane_axes)
    """2 (or 3) distinct ``[axes.NAME]``; field files are in their engineering units"""


@dataclass(frozen=True, kw_only=True)
class AxisConfig:
    """``[axes.NAME]``: one axis's encoder range, units and limits (App. B)."""

    name: str
    """the axis (the table's name)"""
    counts_min: int = setting(MISSING, integer, lo=-int(MAX_AXIS_VALUE), hi=int(MAX_AXIS_VALUE))
    """counts at the lower end-stop (required)"""
    counts_max: int = setting(MISSING, integer, lo=-int(MAX_AXIS_VALUE), hi=int(MAX_AXIS_VALUE))
    """counts at the upper end-stop, above ``counts_min`` (required)"""
    units: str = setting("counts", text)
    """the engineering unit of the field's coordinates on this axis; counts"""
    units_per_count: float = setting(1.0, number, lo=0.0, lo_open=True, cap=MAX_AXIS_VALUE)
    """engineering units per count; 1"""
    max_velocity: float = setting(MISSING, number, lo=0.0, lo_open=True, cap=MAX_AXIS_VALUE)
    """units/s (required): the turning ellipse (§4.5) and the reference spacing (§7.1)"""
    max_acceleration: float = setting(MISSING, number, lo=0.0, lo_open=True,
                                      cap=MAX_AXIS_VALUE)
    """units/s² (required)"""
    zero_counts: float = setting(0.0, number, cap=MAX_AXIS_VALUE)
    """the reading (counts) at which the engineering value is 0, e.g. the z axis's bottom
    end-stop, so that field coordinates read as height above it; 0"""
    home_counts: int | None = setting(None, integer, lo=-int(MAX_AXIS_VALUE),
                                      hi=int(MAX_AXIS_VALUE))
    """counts where homing (``shovel cmd home``) leaves the axis; default 0, where the
    RT100 reference's homing leaves it (always kept 50 counts inside the end-stops)"""

    def check(self, where: str) -> None:
        if not self.counts_min < self.counts_max:
            raise InvalidConfig(f"{where}: counts_min must be below counts_max")

    def to_units(self, counts: float) -> float:
        return (counts - self.zero_counts) * self.units_per_count

    def to_counts(self, value: float) -> float:
        return value / self.units_per_count + self.zero_counts


@dataclass(frozen=True, kw_only=True)
class ModelsTable:
    """``[models]``: the model file (App. D)."""

    path: str = setting("models/rt100.toml", text)
    """relative to the rig file; models/rt100.toml"""


@dataclass(frozen=True, kw_only=True)
class FieldTable:
    """``[field]``: the field the daemon starts with."""

    path: str | None = setting(None, text)
    """relative to the folder that holds ``config/`` (or absolute); default no field"""


@dataclass(frozen=True, kw_only=True)
class Limits:
    """``[limits]``: what the daemon accepts from the bus, refused with a reason beyond."""

    max_request_bytes: int = setting(256 * 1024, integer, lo=64, hi=1 << 30)
    """bytes of a goal, field or command payload, before it is decoded; 262144"""
    max_json_depth: int = setting(16, integer, lo=2, hi=200)
    """nesting of that JSON (a valid request is at most 5 deep); 16"""
    max_obstacles: int = setting(2000, integer, lo=1, hi=1_000_000)
    """obstacles of a field sent inline or named in a request; 2000"""
    max_route_work: int = setting(2_000_000, integer, lo=1, hi=1_000_000_000)
    """sampled route legs x field obstacles a goal's corridors may cost (about 1 s of the
    planner process's time per million here); a goal beyond is refused with
    ``route_too_complex``; 2000000"""


@dataclass(frozen=True)
class RigConfig:
    """The whole rig file, typed: the rig's own tables and every component's settings."""

    path: Path
    name: str
    step: float
    plane: tuple[str, ...]
    axes: dict[str, AxisConfig]
    models_path: Path
    field_path: Path | None
    limits: Limits = field(default_factory=Limits)
    driver: DriverConfig = field(default_factory=DriverConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    log: LogConfig = field(default_factory=LogConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    viz: VizConfig = field(default_factory=VizConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    ident: IdentSettings = field(default_factory=IdentSettings)


#: the tables of a rig file, each read by its settings class
TABLES = {"rig": RigTable, "plane": PlaneTable, "axes": None, "models": ModelsTable,
          "field": FieldTable, "limits": Limits, "driver": DriverConfig,
          "daemon": DaemonConfig, "log": LogConfig, "bus": BusConfig, "viz": VizConfig,
          "mpc": MPCConfig,
          "ident": None}


def default_config_path() -> Path:
    from shovel.config import CONFIG_DIR

    return CONFIG_DIR / "rig.toml"


def _axes(tbl: Any, where: str) -> dict[str, AxisConfig]:
    if not isinstance(tbl, Mapping) or not tbl:
        raise InvalidConfig(f"{where}: needs [axes.NAME] tables")
    return {str(ax): read_table(AxisConfig, t, f"{where}: [axes.{ax}]", name=str(ax))
            for ax, t in tbl.items()}


def parse_config(data: dict, path: Path) -> RigConfig:
    """The rig configuration from the decoded file ``data`` (read from ``path``)."""
    where = str(path)
    refuse_unknown(data, list(TABLES), where, "table(s)")
    t = {k: read_table(cls, data.get(k, {}), f"{where}: [{k}]")
         for k, cls in TABLES.items() if cls is not None}
    axes = _axes(data.get("axes", {}), where)
    plane = t["plane"].axes
    for ax in plane:
        if ax not in axes:
            raise InvalidConfig(f"{where}: plane axis {ax!r} has no [axes.{ax}] table")
    _check_driver_axes(t["driver"], axes, where)
    for kind in ("can", "canopen"):
        channels = data.get("driver", {}).get(kind, {}).get("channels", {})
        refuse_unknown(channels, list(axes), f"{where}: [driver.{kind}.channels]",
                       "axis name(s)")
    fp = t["field"].path
    return RigConfig(path=path, name=t["rig"].name, step=t["rig"].step, plane=plane,
                     axes=axes, models_path=(path.parent / t["models"].path).resolve(),
                     field_path=None if fp is None else _project_path(path, fp),
                     limits=t["limits"], driver=t["driver"], daemon=t["daemon"],
                     log=t["log"], bus=t["bus"], viz=t["viz"], mpc=t["mpc"],
                     ident=ident_table(data.get("ident", {}), f"{where}: [ident]",
                                       tuple(axes)))


def _check_driver_axes(driver: DriverConfig, axes: Mapping[str, AxisConfig],
                       where: str) -> None:
    """The controller drives every ``[axes.NAME]`` axis, so a back end's ``axes`` list
    must name each of them, and nothing else (a missing one crashed the controller)."""
    for kind in DRIVER_TABLES:
        listed = getattr(driver.backend(kind), "axes", None)
        if listed is None:
            continue
        missing = [a for a in axes if a not in listed]
        unknown = [a for a in listed if a not in axes]
        if missing or unknown:
            why = (f"lacks {', '.join(missing)}" if missing else "") + \
                ("; " if missing and unknown else "") + \
                (f"names {', '.join(unknown)}, which has no [axes] table" if unknown else "")
            raise InvalidConfig(f"{where}: [driver.{kind}] axes {why}: the controller drives "
                                f"every configured axis ({', '.join(axes)}); list them all, "
                                f"or leave axes out")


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
