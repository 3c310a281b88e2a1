"""The rig as a Foxglove 3D scene: pure builders of ``foxglove.SceneUpdate`` messages.

Two topics, both ``foxglove.SceneUpdate`` (the schema the SDK ships, protobuf-encoded), in
the frame :data:`FRAME` whose coordinates are the field's own (a field unit is drawn as
one metre; a 2D field lies in the plane z = 0):

``/scene`` — what changes with a new field or a new plan (re-sent to each new client):
    ``bounds`` (the field's box as lines), ``obstacles`` (one cube per box: 2D boxes flat,
    :data:`FLAT` of the field's size thick; 3D boxes whole), ``route`` (the coarse plan's
    waypoint polyline, §4.2), ``route/smooth`` (the route with its turning arcs sampled,
    §4.3-4.5, when it has any) and ``goal`` (the target). Each message starts with an
    ``ALL`` deletion, so what it leaves out is gone (Foxglove applies deletions first).
``/scene/live`` — what the loop changes, at ``[viz] scene_rate``:
    ``bucket`` (the estimated position), ``prediction`` (the MPC's predicted outputs over
    its horizon, §5) and ``reference`` (the horizon's reference points, §7.1).

Sizes (the sphere of the bucket, the flat boxes) are fractions of the field's extent and
lines are drawn a fixed number of pixels wide, so any field's units show sensibly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

#: the frame every entity is drawn in: the field's coordinates
FRAME = "field"
#: the scene's topics and what is on them (module docstring)
STATIC_TOPIC = "/scene"
LIVE_TOPIC = "/scene/live"
#: thickness of a 2D field's boxes, as a fraction of the field's extent
FLAT = 0.01
#: the bucket's sphere and a reference point's, as fractions of the field's extent
BUCKET = 0.03
POINT = 0.012
#: line widths, pixels
ROUTE_PX = 3.0
EDGE_PX = 1.5

_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
OBSTACLE_RGBA = (0.85, 0.35, 0.15, 0.55)
BOUNDS_RGBA = (0.6, 0.6, 0.6, 1.0)
ROUTE_RGBA = (0.15, 0.45, 0.95, 1.0)
SMOOTH_RGBA = (0.1, 0.75, 0.35, 1.0)
GOAL_RGBA = (0.1, 0.75, 0.35, 0.9)
BUCKET_RGBA = (0.9, 0.1, 0.1, 1.0)
PREDICTION_RGBA = (0.8, 0.2, 0.8, 1.0)
REFERENCE_RGBA = (0.95, 0.8, 0.1, 0.9)


def _color(rgba: Sequence[float]) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def _xyz(p: Sequence[float]) -> tuple[float, float, float]:
    """A field point (2 or 3 coordinates) in the scene (z = 0 in the plane)."""
    return (float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0)


def _points(pts: Any) -> list[Point3]:
    return [Point3(x=x, y=y, z=z) for x, y, z in map(_xyz, np.asarray(pts, dtype=float))]


def _pose(center: Sequence[float]) -> Pose:
    x, y, z = _xyz(center)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY)


def _line(points: Any, rgba: Sequence[float], px: float,
          kind: LinePrimitiveLineType = LinePrimitiveLineType.LineStrip) -> LinePrimitive:
    return LinePrimitive(type=kind, pose=_pose((0.0, 0.0)), points=_points(points),
                         thickness=px, scale_invariant=True, color=_color(rgba))


def _sphere(center: Sequence[float], d: float, rgba: Sequence[float]) -> SpherePrimitive:
    return SpherePrimitive(pose=_pose(center), size=Vector3(x=d, y=d, z=d),
                           color=_color(rgba))


def _entity(eid: str, t_ns: int, **primitives: Any) -> SceneEntity:
    return SceneEntity(timestamp=Timestamp(int(t_ns) // 1_000_000_000,
                                           int(t_ns) % 1_000_000_000),
                       frame_id=FRAME, id=eid, **primitives)


def extent(field: Any, extra: Any = ()) -> float:
    """The size of the scene: the longest side of the field's bounds (else of the box
    around its obstacles and ``extra`` points); 1 for an empty, unbounded field."""
    if field is not None and field.bounds is not None:
        span = np.ptp(np.asarray(field.bounds, dtype=float), axis=0)
    else:
        parts = [np.asarray(p, dtype=float).reshape(-1, field.dim if field else 2)
                 for p in ([field.mins, field.maxs] if field is not None and field.n else [])]
        parts += [np.asarray(e, dtype=float).reshape(1, -1) for e in extra if e is not None]
        pts = np.concatenate(parts) if parts else np.zeros((0, 2))
        span = np.ptp(pts, axis=0) if len(pts) > 1 else np.zeros(1)
    size = float(np.max(span)) if np.size(span) else 0.0
    return size if np.isfinite(size) and size > 0 else 1.0


def box_edges(lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """The edges of the box ``[lo, hi]`` as point pairs for a ``LINE_LIST``: 4 in the
    plane, 12 in space."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    if len(lo) == 2:
        c = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        return np.stack([c, np.roll(c, -1, axis=0)], axis=1).reshape(-1, 2)
    corners = np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)])
    pairs = [(i, i | 1 << k) for i in range(8) for k in range(3) if not i >> k & 1]
    return corners[np.array(pairs).ravel()]


def obstacle_cubes(field: Any, size: float) -> list[CubePrimitive]:
    """One cube per obstacle box: centre and size of the box (2D: ``FLAT * size`` thick,
    centred on z = 0)."""
    lo, hi = np.asarray(field.mins, dtype=float), np.asarray(field.maxs, dtype=float)
    centers, sizes = (lo + hi) / 2.0, hi - lo
    flat = FLAT * size
    color = _color(OBSTACLE_RGBA)
    out = []
    for c, s in zip(centers, sizes, strict=True):
        sx, sy, sz = float(s[0]), float(s[1]), float(s[2]) if len(s) > 2 else flat
        out.append(CubePrimitive(pose=_pose(c), size=Vector3(x=sx, y=sy, z=sz), color=color))
    return out


def sample_smooth(plan: dict) -> np.ndarray | None:
    """The route with its turning arcs (the plan's ``segments``, docs/reference.md § Route
    segments) sampled about 400 points along its length; None when every segment is a line."""
    segments = plan.get("segments") or []
    if not segments or all(s.get("type") == "line" for s in segments):
        return None
    from shovel.planning.coarse.turning import sample_route

    dim = len(plan["waypoints"][0])
    total = float(plan.get("smooth_length") or plan.get("length") or 0.0)
    return sample_route(segments, max(total, 1e-9) / 400.0, dim)


def static_scene(field: Any, plan: dict | None, t_ns: int,
                 target: Sequence[float] | None = None) -> SceneUpdate:
    """The ``/scene`` update: the field (bounds, obstacles) and, with ``plan`` (the JSON
    of an accepted plan: ``waypoints``, ``segments``...), its route and goal."""
    size = extent(field)
    ents = []
    if field is not None and field.bounds is not None:
        b = np.asarray(field.bounds, dtype=float)
        ents.append(_entity("bounds", t_ns, lines=[_line(box_edges(b[0], b[1]), BOUNDS_RGBA,
                                                         EDGE_PX,
                                                         LinePrimitiveLineType.LineList)]))
    if field is not None and field.n:
        ents.append(_entity("obstacles", t_ns, cubes=obstacle_cubes(field, size)))
    if plan is not None:
        wp = np.asarray(plan["waypoints"], dtype=float)
        ents.append(_entity("route", t_ns, lines=[_line(wp, ROUTE_RGBA, ROUTE_PX)]))
        smooth = sample_smooth(plan)
        if smooth is not None:
            ents.append(_entity("route/smooth", t_ns,
                                lines=[_line(smooth, SMOOTH_RGBA, ROUTE_PX)]))
        goal = wp[-1] if target is None else target
        ents.append(_entity("goal", t_ns, spheres=[_sphere(goal, BUCKET * size, GOAL_RGBA)]))
    return SceneUpdate(deletions=[SceneEntityDeletion(type=SceneEntityDeletionType.All)],
                       entities=ents)


def live_scene(plane: Sequence[float], predicted: Any, reference: Any, size: float,
               t_ns: int) -> SceneUpdate:
    """The ``/scene/live`` update: the bucket at ``plane``, the MPC's ``predicted``
    outputs ``(Np, d)`` (None: no line) and the ``reference`` points ``(Np, d)``."""
    ents = [_entity("bucket", t_ns, spheres=[_sphere(plane, BUCKET * size, BUCKET_RGBA)])]
    pred = None if predicted is None else np.asarray(predicted, dtype=float)
    if pred is not None and pred.ndim == 2 and len(pred):
        line = np.concatenate([np.asarray(plane, dtype=float)[None, :pred.shape[1]], pred])
        ents.append(_entity("prediction", t_ns, lines=[_line(line, PREDICTION_RGBA,
                                                             ROUTE_PX)]))
    ref = np.asarray(reference if reference is not None else [], dtype=float)
    spheres = [_sphere(p, POINT * size, REFERENCE_RGBA) for p in ref] if ref.ndim == 2 else []
    ents.append(_entity("reference", t_ns, spheres=spheres))
    # the line is left out when there is no prediction: drop the last one drawn
    deletions = [] if len(ents) == 3 else [
        SceneEntityDeletion(type=SceneEntityDeletionType.MatchingId, id="prediction")]
    return SceneUpdate(deletions=deletions, entities=ents)
