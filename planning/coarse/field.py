"""Obstacle fields: parsing, validation, growing, and the point-in-obstacle predicate.

The format is the contract of docs/reference.md ("Obstacle field file")::

    {"name": "narrow-passage",
     "bounds": [xmin, ymin, xmax, ymax],
     "obstacles": [{"min": [x0, y0], "max": [x1, y1]}, ...],
     "start": [x, y], "goal": [x, y]}

``bounds``, ``start`` and ``goal`` are optional. A 3D field has three-element ``min``,
``max``, ``start``, ``goal`` and six-element ``bounds``. Obstacles are closed
axis-aligned boxes; free space is the closure of what they leave, so a point on a seam
where two boxes share a face is *not* free, while the single point where two boxes meet
corner to corner is.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from shovel.config.errors import GoalInObstacle, InvalidField, OutOfBounds, StartInObstacle
from shovel.config.validate import number, short_repr

AXIS_NAMES = ("x", "y", "z")
_TOP_KEYS = {"name", "bounds", "obstacles", "start", "goal", "description"}
_OBSTACLE_KEYS = {"min", "max", "name"}

#: Default limit on the number of obstacles a field may hold (the daemon's is in config).
MAX_OBSTACLES = 20_000
#: Largest coordinate magnitude accepted: beyond it, differences and cross products of
#: coordinates in the geometry could overflow to infinity (and NaN) instead of failing.
MAX_COORDINATE = 1e12
#: A non-zero turning radius below this fraction of the field's size is under the
#: geometry's resolution (within ~50 rounding errors of the size: its circles round away,
#: "no route" where a larger one plans): refused, as 0 means no turning limit
RADIUS_RESOLUTION = 1e-14


@dataclass(frozen=True)
class Field:
    """An obstacle field of axis-aligned boxes in ``dim`` (2 or 3) dimensions.

    ``mins``/``maxs`` are ``(n, dim)`` arrays of the closed boxes; ``bounds`` is a
    ``(2, dim)`` array ``[lo, hi]`` or ``None`` for an unbounded field.
    """

    name: str
    mins: np.ndarray
    maxs: np.ndarray
    bounds: np.ndarray | None = None
    start: np.ndarray | None = None
    goal: np.ndarray | None = None
    source: str = "<field>"
    margin: float = 0.0

    @property
    def dim(self) -> int:
        return int(self.mins.shape[1])

    @property
    def n(self) -> int:
        return int(self.mins.shape[0])

    def grown(self, margin: float) -> Field:
        """Every box grown by ``margin`` on each side (report §6, fig. 6.1).

        Grown boxes may overlap; the bounds are not grown.
        """
        margin = float(margin)
        if not math.isfinite(margin) or margin < 0:
            raise InvalidField(f"{self.source}: margin must be a finite number >= 0, got {margin}")
        if margin == 0:
            return self
        return replace(self, mins=self.mins - margin, maxs=self.maxs + margin,
                       margin=self.margin + margin)

    def with_endpoints(self, start: Any = None, goal: Any = None) -> Field:
        """The field with ``start``/``goal`` replaced where given (validated like the file's)."""
        s = self.start if start is None else _point(start, self.dim, self.source, "start")
        g = self.goal if goal is None else _point(goal, self.dim, self.source, "goal")
        return replace(self, start=s, goal=g)

    def scale(self) -> float:
        """A length scale of the field (for relative tolerances)."""
        pts = [self.mins, self.maxs]
        if self.bounds is not None:
            pts.append(self.bounds)
        for p in (self.start, self.goal):
            if p is not None:
                pts.append(p[None, :])
        allp = np.concatenate([np.atleast_2d(p) for p in pts if np.size(p)], axis=0) \
            if any(np.size(p) for p in pts) else np.zeros((1, self.dim))
        return float(max(1.0, np.max(np.abs(allp))))

    def to_json(self) -> dict:
        """The field as a JSON-able object in the contract's format."""
        out: dict[str, Any] = {"name": self.name}
        if self.bounds is not None:
            out["bounds"] = [float(v) for v in np.concatenate([self.bounds[0], self.bounds[1]])]
        out["obstacles"] = [{"min": [float(v) for v in lo], "max": [float(v) for v in hi]}
                            for lo, hi in zip(self.mins, self.maxs, strict=True)]
        if self.start is not None:
            out["start"] = [float(v) for v in self.start]
        if self.goal is not None:
            out["goal"] = [float(v) for v in self.goal]
        return out


def field_digest(field: Field) -> str:
    """The field's identity: sha256 (hex) of its JSON form (:meth:`Field.to_json`) written
    canonically (sorted keys, no spaces, shortest round-trip floats), so the same field
    has the same digest wherever it was loaded or sent from."""
    import hashlib
    import json

    text = json.dumps(field.to_json(), sort_keys=True, separators=(",", ":"),
                      allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _keys(keys: list[str]) -> str:
    return short_repr(", ".join(k[:40] for k in keys[:10]), 200)


def _vector(v: Any, dim: int | None, where: str) -> np.ndarray:
    if isinstance(v, np.ndarray) and v.ndim == 1:  # a point from our own code (daemon, sim)
        v = v.tolist()
    if not isinstance(v, (list, tuple)):
        raise InvalidField(f"{where}: expected a list of numbers, got {type(v).__name__}")
    if dim is not None and len(v) != dim:
        raise InvalidField(f"{where}: expected {dim} numbers, got {len(v)}")
    if len(v) not in (2, 3):
        raise InvalidField(f"{where}: expected 2 or 3 numbers, got {len(v)}")
    return np.asarray([number(x, f"{where}: element {k}", cap=MAX_COORDINATE,
                              cap_name="coordinate magnitude", error=InvalidField)
                       for k, x in enumerate(v)], dtype=float)


def check_radius(v: Any, what: str = "radius", field: Field | None = None,
                 error: type = InvalidField) -> float:
    """A turning radius checked as a coordinate is (a finite number, at most
    :data:`MAX_COORDINATE`) and >= 0; with ``field``, a non-zero one below
    :data:`RADIUS_RESOLUTION` times the field's size is refused too (0: no turning limit)."""
    r = number(v, what, lo=0.0, cap=MAX_COORDINATE, cap_name="coordinate magnitude",
               error=error)
    if field is not None and 0.0 < r < RADIUS_RESOLUTION * field.scale():
        raise error(f"{what} {r:g} is below the planner's resolution "
                    f"({RADIUS_RESOLUTION:g} x the field's size {field.scale():g}): give 0 "
                    f"for no turning limit, or at least "
                    f"{RADIUS_RESOLUTION * field.scale():.3g}")
    return r


def _point(v: Any, dim: int, source: str, what: str) -> np.ndarray:
    return _vector(v, dim, f"{source}: {what}")


def parse_field(obj: Any, source: str = "<field>", max_obstacles: int = MAX_OBSTACLES,
                default_name: str = "field") -> Field:
    """Validate a decoded JSON field object and return a :class:`Field`.

    Raises :class:`InvalidField` naming ``source`` and the offending obstacle for any
    malformed input, :class:`OutOfBounds` for a start or goal outside ``bounds``.
    """
    if not isinstance(obj, dict):
        raise InvalidField(f"{source}: a field must be a JSON object, got {type(obj).__name__}")
    unknown = sorted(str(k) for k in obj if k not in _TOP_KEYS)
    if unknown:
        raise InvalidField(f"{source}: unknown key(s) {_keys(unknown)}; "
                           f"allowed: {', '.join(sorted(_TOP_KEYS))}")
    name = obj.get("name", default_name)
    if not isinstance(name, str) or len(name) > 200:
        raise InvalidField(f"{source}: name must be a string of at most 200 characters")
    if "obstacles" not in obj:
        raise InvalidField(f"{source}: missing key 'obstacles'")
    obstacles = obj["obstacles"]
    if not isinstance(obstacles, list):
        raise InvalidField(f"{source}: 'obstacles' must be a list")
    if len(obstacles) > max_obstacles:
        raise InvalidField(f"{source}: {len(obstacles)} obstacles exceed the limit of "
                           f"{max_obstacles}")

    dim: int | None = None
    bounds = None
    if obj.get("bounds") is not None:
        b = obj["bounds"]
        if not isinstance(b, list) or len(b) not in (4, 6):
            raise InvalidField(f"{source}: bounds must be [xmin, ymin, xmax, ymax] "
                               f"(or six numbers in 3D)")
        dim = len(b) // 2
        lo = _vector(b[:dim], dim, f"{source}: bounds")
        hi = _vector(b[dim:], dim, f"{source}: bounds")
        for k in range(dim):
            if not lo[k] < hi[k]:
                raise InvalidField(f"{source}: bounds: {AXIS_NAMES[k]}min {lo[k]:g} is not "
                                   f"below {AXIS_NAMES[k]}max {hi[k]:g}")
        bounds = np.stack([lo, hi])

    mins, maxs = [], []
    for i, ob in enumerate(obstacles):
        where = f"{source}: obstacle {i}"
        if not isinstance(ob, dict):
            raise InvalidField(f"{where}: must be an object with 'min' and 'max'")
        if isinstance(ob.get("name"), str):
            where += f" ({ob['name'][:60]})"
        bad = sorted(str(k) for k in ob if k not in _OBSTACLE_KEYS)
        if bad:
            raise InvalidField(f"{where}: unknown key(s) {_keys(bad)}")
        if "min" not in ob or "max" not in ob:
            raise InvalidField(f"{where}: needs both 'min' and 'max'")
        lo = _vector(ob["min"], dim, f"{where}: min")
        dim = len(lo)
        hi = _vector(ob["max"], dim, f"{where}: max")
        for k in range(dim):
            if lo[k] > hi[k]:
                raise InvalidField(f"{where}: min {lo[k]:g} > max {hi[k]:g} on axis "
                                   f"{AXIS_NAMES[k]}")
            if lo[k] == hi[k]:   # a box without interior blocks nothing: never silently
                raise InvalidField(f"{where}: zero extent on axis {AXIS_NAMES[k]} (min = "
                                   f"max = {lo[k]:g}): it would block nothing; give it a "
                                   f"thickness")
        mins.append(lo)
        maxs.append(hi)

    start = goal = None
    if obj.get("start") is not None:
        start = _vector(obj["start"], dim, f"{source}: start")
        dim = len(start)
    if obj.get("goal") is not None:
        goal = _vector(obj["goal"], dim, f"{source}: goal")
        dim = len(goal)
    if dim is None:
        dim = 2
    field = Field(
        name=name,
        mins=np.asarray(mins, dtype=float).reshape(-1, dim),
        maxs=np.asarray(maxs, dtype=float).reshape(-1, dim),
        bounds=bounds, start=start, goal=goal, source=source,
    )
    for what, p in (("start", start), ("goal", goal)):
        if p is not None:
            check_in_bounds(field, p, what)
    return field


def resolve_field_path(name_or_path: str | Path) -> Path:
    """A field argument is a path, or the name of a file in ``config/fields/``."""
    from shovel.config import FIELDS_DIR

    p = Path(name_or_path)
    if p.exists():
        return p
    for cand in (FIELDS_DIR / p.name, FIELDS_DIR / f"{p.name}.json"):
        if cand.is_file() and p.parent == Path("."):
            return cand
    return p


def load_field(path: str | Path, max_obstacles: int = MAX_OBSTACLES,
               max_bytes: int = 64 * 1024 * 1024) -> Field:
    """Read and validate a field file (a path or a name in ``config/fields/``)."""
    p = resolve_field_path(path)
    source = str(path)
    try:
        size = p.stat().st_size
        if size > max_bytes:
            raise InvalidField(f"{source}: file of {size} bytes exceeds {max_bytes}")
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise InvalidField(f"{source}: no such file (nor a field of that name in "
                           f"config/fields/)") from None
    except IsADirectoryError:
        raise InvalidField(f"{source}: is a directory, not a field file") from None
    except PermissionError:
        raise InvalidField(f"{source}: permission denied") from None
    except UnicodeDecodeError as e:
        raise InvalidField(f"{source}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise InvalidField(f"{source}: cannot read ({e.strerror})") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise InvalidField(f"{source}: not valid JSON: {e.msg} at line {e.lineno} column "
                           f"{e.colno}") from None
    except RecursionError:
        raise InvalidField(f"{source}: JSON nested too deeply") from None
    except ValueError as e:  # raised by _reject_constant
        raise InvalidField(f"{source}: {e}") from None
    return parse_field(obj, source=source, max_obstacles=max_obstacles, default_name=p.stem)


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a valid number in a field")


def check_in_bounds(field: Field, p: np.ndarray, what: str) -> None:
    """Raise :class:`OutOfBounds` if ``p`` lies outside the field's closed bounds."""
    if field.bounds is None:
        return
    lo, hi = field.bounds
    outside = np.nonzero((p < lo) | (p > hi))[0]
    if outside.size:
        k = int(outside[0])
        raise OutOfBounds(f"{field.source}: {what} {_fmt(p)} is outside the bounds on axis "
                          f"{AXIS_NAMES[k]} ([{lo[k]:g}, {hi[k]:g}])")


def points_in_obstacles(mins: np.ndarray, maxs: np.ndarray, points: np.ndarray,
                        tol: float = 0.0) -> np.ndarray:
    """For each point, whether it lies in the interior of the *union* of the boxes.

    Exact for axis-aligned boxes: near a point ``p`` the boxes that contain ``p`` cover
    orthant cones, so ``p`` is interior to the union iff every one of the ``2**dim`` open
    orthants around ``p`` is covered by a closed box containing ``p``. This treats a
    seam between two boxes sharing a face as blocked and a corner-to-corner contact as
    free, as docs/reference.md requires. Vectorized over ``(points, boxes)``.

    Returns a boolean array of shape ``(len(points),)``.
    """
    points = np.atleast_2d(np.asarray(points, dtype=float))
    if mins.shape[0] == 0:
        return np.zeros(points.shape[0], dtype=bool)
    p = points[:, None, :]
    lo, hi = mins[None, :, :], maxs[None, :, :]
    contains = np.all((p >= lo - tol) & (p <= hi + tol), axis=2)  # (P, n)
    ext_pos = p < hi - tol   # box extends past p in + direction, per axis (P, n, d)
    ext_neg = p > lo + tol
    dim = points.shape[1]
    inside = np.ones(points.shape[0], dtype=bool)
    for orthant in range(2 ** dim):
        cover = contains.copy()
        for k in range(dim):
            cover &= ext_pos[:, :, k] if (orthant >> k) & 1 else ext_neg[:, :, k]
        inside &= cover.any(axis=1)
    return inside


def first_obstacle_containing(field: Field, p: np.ndarray) -> int | None:
    """Index of a box whose closed extent contains ``p`` if ``p`` is not free, else None."""
    if not points_in_obstacles(field.mins, field.maxs, p[None, :])[0]:
        return None
    hit = np.nonzero(np.all((p >= field.mins) & (p <= field.maxs), axis=1))[0]
    return int(hit[0]) if hit.size else None


def check_endpoints(field: Field, start: np.ndarray, goal: np.ndarray) -> None:
    """Raise the typed error for a start or goal out of bounds or inside an obstacle."""
    check_in_bounds(field, start, "start")
    check_in_bounds(field, goal, "goal")
    for what, p, err in (("start", start, StartInObstacle), ("goal", goal, GoalInObstacle)):
        k = first_obstacle_containing(field, p)
        if k is not None:
            lo, hi = field.mins[k], field.maxs[k]
            grown = f" (grown by margin {field.margin:g})" if field.margin else ""
            raise err(f"{field.source}: {what} {_fmt(p)} lies inside obstacle {k} "
                      f"[{_fmt(lo)} .. {_fmt(hi)}]{grown}")


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:g}" for v in p) + ")"
