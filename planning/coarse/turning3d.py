"""Turning limits in a 3D field: the turning sphere and the stopping-distance ellipsoid.

The 3D counterpart of :mod:`.turning` (report §4.3-4.5). Each axis ``k`` with maximum
velocity ``v_k`` and acceleration ``a_k`` needs the stopping distance ``s_k = v_k² /
(2 a_k)``; these are the semi-axes of the *turning ellipsoid* (a sphere of radius ``r``
for ``--radius r``). Scaling space by ``diag(1/s)`` maps the ellipsoid to the unit sphere
and every axis-aligned box to an axis-aligned box; the map is linear, so it keeps lines,
planes, tangency, incidence and the order of points on a line. Feasibility is decided in
the scaled space with unit circles, lengths are measured in the true space.

The turn at a node
------------------
A route ``j → i → k`` bends at node ``i`` in the plane of its two legs. In that plane the
turn is the three-circle construction of §4.3.1 (fig. 4.5) exactly as the 2D planner
places it (:mod:`.turning`): the *corner circle* is centred on the node (the machine goes
round the obstacle's edge one radius away from it), the *leave circle* joins it to the
leg from ``j`` at the *leave point* ``L`` and the *comeback circle* to the leg towards ``k``
at the *comeback point* ``E``. With unit circles both points lie √3 from the node, and a
bend by the angle ``θ`` runs ``π/3`` on the leave circle, ``2π/3 + θ`` on the corner
circle and ``π/3`` on the comeback circle (in the leg plane, with ``d_in``, ``d_out`` the
unit leg directions and ``n`` the in-plane normal towards the inside of the bend: leave
centre ``i - √3 d_in - n``, comeback centre ``i + √3 d_out - n_out``). A node passed
straight on (``θ = 0``, e.g. a point along an edge the route runs on) needs no turn.

Why not a fillet: the sphere tangent to both legs (cutting the corner) lies inside the
obstacle whenever the route bends round a box edge, since the box fills the inside of the
bend there; the corner circle round the node is the construction that can be feasible.

The search (§4.4)
-----------------
The report's modified Dijkstra, from the goal back to the start: the node with the
smallest label is fixed together with its successor towards the goal; for each unfixed
neighbour ``j`` the turn at ``i`` (legs ``j → i`` and ``i → succ(i)``) is placed and the
connection is accepted only if (i) the leave point lies between ``j`` and ``i``, (ii) the
leave, corner and comeback arcs enter no box and stay within the bounds — an exact
arc-versus-box test (:func:`arcs_enter_boxes_3d`) — and (iii) the comeback point of
``i``'s turn and the leave point of the next turn do not overlap on ``i → succ(i)``. The
label is the true length of the smooth route from the node to the goal. Unlike the 2D
planner, whose search states are (corner, sense of turning) and are exact over that family
of routes, a 3D bend's plane depends on both legs, so the state of a node would be a
direction in space: here, as in the report, each node keeps one successor, which is a
heuristic (a route the search does not find may exist).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shovel.config.errors import InvalidConfig, NoPath
from shovel.planning.coarse.boxes import bounds_as_boxes, solid_boxes
from shovel.planning.coarse.search import Labels, label_setting
from shovel.planning.coarse.turning import TurnShape, sample_distances

SQRT3 = math.sqrt(3.0)
TWO_PI = 2.0 * math.pi
#: A bend smaller than this (radians) is passed straight on: no turn.
STRAIGHT = 1e-9


def _positive(values: Any, names: tuple[str, ...]) -> list[float]:
    out = []
    for name, v in zip(names, values, strict=True):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise InvalidConfig(f"axis limit {name} must be a number, got {v!r}") from None
        if not (math.isfinite(f) and f > 0):
            raise InvalidConfig(f"axis limit {name} must be a finite number > 0, got {v!r}")
        out.append(f)
    return out


def ellipsoid_semi_axes(radius: float, axis_limits: Any) -> tuple[float, float, float]:
    """The turning ellipsoid's semi-axes (for
    :func:`~shovel.planning.coarse.turning.turn_shape` in a 3D field): from
    ``axis_limits`` = ``(v1, a1, v2, a2, v3, a3)`` (maximum velocity and acceleration of
    the three axes, field units), whose stopping distances ``v² / (2 a)`` they are, or the
    semi-axes ``(s1, s2, s3)`` directly. A radius is refused (the size is the limits')."""
    if radius:
        raise InvalidConfig("turn 'ellipse' takes its size from the axis limits, not a radius")
    if axis_limits is None:
        raise InvalidConfig("turn 'ellipse' in a 3D field needs the axis limits "
                            "(V1 A1 V2 A2 V3 A3)")
    lim = list(axis_limits)
    if len(lim) == 6:
        v = _positive(lim, ("V1", "A1", "V2", "A2", "V3", "A3"))
        return tuple(v[2 * k] ** 2 / (2.0 * v[2 * k + 1]) for k in range(3))  # type: ignore
    if len(lim) == 3:
        return tuple(_positive(lim, ("S1", "S2", "S3")))  # type: ignore[return-value]
    raise InvalidConfig(f"axis limits in a 3D field are V1 A1 V2 A2 V3 A3 (six numbers) "
                        f"or three semi-axes, got {len(lim)} numbers")


# ---------------------------------------------------------------------------------------
# arcs in space


@dataclass(frozen=True)
class Arcs:
    """Unit-circle arcs in the scaled space: the point at parameter ``τ in [0, sweep]`` is
    ``c + cos φ u + sin φ w`` with ``φ = phi0 + sense τ`` (``u``, ``w`` orthonormal)."""

    c: np.ndarray
    u: np.ndarray
    w: np.ndarray
    phi0: np.ndarray
    sweep: np.ndarray
    sense: np.ndarray

    def point(self, tau: np.ndarray) -> np.ndarray:
        phi = self.phi0 + self.sense * tau
        return self.c + np.cos(phi)[:, None] * self.u + np.sin(phi)[:, None] * self.w

    def __len__(self) -> int:
        return int(self.c.shape[0])

    def take(self, idx: np.ndarray) -> Arcs:
        return Arcs(self.c[idx], self.u[idx], self.w[idx], self.phi0[idx], self.sweep[idx],
                    self.sense[idx])


def arcs_enter_boxes_3d(arcs: Arcs, mins: np.ndarray, maxs: np.ndarray,
                        tol: float = 0.0) -> np.ndarray:
    """Whether each unit-circle arc in space enters the open interior of any box.

    Exact, as in 2D (:func:`~shovel.planning.coarse.turning.arcs_enter_boxes`): on axis ``k`` the
    circle's coordinate is ``c_k + R_k cos(φ - ψ_k)``, so it crosses each of a box's six
    face planes at most twice; those crossings cut the arc into pieces that lie wholly
    inside or wholly outside the open box, and the arc enters the box iff the midpoint of
    a piece is inside (deeper than ``tol``). Vectorized over (arc, box) pairs after a
    bounding-box filter. Returns ``(A,)`` bool.
    """
    n_arcs = len(arcs)
    hit = np.zeros(n_arcs, dtype=bool)
    if n_arcs == 0 or mins.shape[0] == 0:
        return hit
    reach = np.hypot(arcs.u, arcs.w)                           # (A, 3) R_k
    lo_in, hi_in = mins + tol, maxs - tol
    chunk = max(1, 2_000_000 // mins.shape[0])
    for a0 in range(0, n_arcs, chunk):
        sl = slice(a0, a0 + chunk)
        c, r = arcs.c[sl], reach[sl]
        near = np.all((c[:, None, :] - r[:, None, :] < hi_in[None])
                      & (c[:, None, :] + r[:, None, :] > lo_in[None]), axis=2)
        ia, ib = np.nonzero(near)
        if not ia.size:
            continue
        ia = ia + a0
        inside = _pairs_enter_3d(arcs.take(ia), reach[ia], mins[ib], maxs[ib], tol)
        hit[ia[inside]] = True
    return hit


def _pairs_enter_3d(arcs: Arcs, reach: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    tol: float) -> np.ndarray:
    """The exact test of arc ``p`` against box ``p`` for matched (arc, box) pairs."""
    psi = np.arctan2(arcs.w, arcs.u)                           # (P, 3)
    cuts = [np.zeros(len(arcs)), arcs.sweep]
    for bound in (lo, hi):
        with np.errstate(divide="ignore", invalid="ignore"):
            q = (bound - arcs.c) / reach
        real = np.abs(q) <= 1
        delta = np.arccos(np.clip(q, -1.0, 1.0))
        for sign in (1.0, -1.0):
            phi = psi + sign * delta
            tau = np.mod(arcs.sense[:, None] * (phi - arcs.phi0[:, None]), TWO_PI)
            ok = real & (tau <= arcs.sweep[:, None])
            cuts += list(np.where(ok, tau, np.nan).T)
    cut = np.sort(np.stack(cuts), axis=0)                      # NaN sort last
    mid = 0.5 * (cut[:-1] + cut[1:])                           # (13, P)
    phi = arcs.phi0[None, :] + arcs.sense[None, :] * mid
    pts = (arcs.c[None] + np.cos(phi)[..., None] * arcs.u[None]
           + np.sin(phi)[..., None] * arcs.w[None])            # (13, P, 3)
    with np.errstate(invalid="ignore"):
        inside = np.all((pts > lo[None] + tol) & (pts < hi[None] - tol), axis=2)
    return inside.any(axis=0)


def ellipse_arc_lengths(scale: np.ndarray, arcs: Arcs) -> np.ndarray:
    """True lengths of scaled-space arcs mapped back by ``diag(scale)``.

    The image of ``cos φ u + sin φ w`` is ``cos φ A + sin φ B`` with ``A = S u``,
    ``B = S w``: an ellipse whose principal axes ``a1 ⟂ a2`` follow from rotating the
    parameter by ``ψ`` (``tan 2ψ = 2 A·B / (|A|² - |B|²)``), and whose arc length is an
    incomplete elliptic integral of the second kind (scipy's ``ellipeinc``). A sphere
    gives ``r * sweep`` exactly.
    """
    scale = np.asarray(scale, dtype=float)
    if np.all(scale == scale[0]):
        return scale[0] * arcs.sweep
    from scipy.special import ellipeinc

    A, B = arcs.u * scale, arcs.w * scale
    aa, bb, ab = (np.einsum("ij,ij->i", x, y) for x, y in ((A, A), (B, B), (A, B)))
    psi = 0.5 * np.arctan2(2.0 * ab, aa - bb)
    a1 = np.cos(psi)[:, None] * A + np.sin(psi)[:, None] * B
    a2 = -np.sin(psi)[:, None] * A + np.cos(psi)[:, None] * B
    n1, n2 = np.linalg.norm(a1, axis=1), np.linalg.norm(a2, axis=1)
    # speed² = n1² sin²(φ') + n2² cos²(φ'), φ' = φ - ψ; put the larger one on cos² so the
    # parameter m = 1 - small² / large² of E(φ | m) lies in [0, 1]
    swap = n1 > n2
    small, large = np.where(swap, n2, n1), np.where(swap, n1, n2)
    shift = psi + np.where(swap, 0.5 * math.pi, 0.0)
    m = 1.0 - (small / large) ** 2
    f0 = arcs.phi0 - shift
    f1 = f0 + arcs.sense * arcs.sweep
    return np.abs(large * (ellipeinc(f1, m) - ellipeinc(f0, m)))


# ---------------------------------------------------------------------------------------
# the turn at a node


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


@dataclass(frozen=True)
class Turns:
    """The turns at one node ``p`` for several incoming legs (scaled space, unit circles).

    Rows are the incoming directions ``d_in``; ``d_out`` is shared. ``straight`` rows pass
    the node without turning (no arcs). ``arcs`` holds, for the turning rows in order, the
    leave, corner and comeback arcs (rows ``3 t``, ``3 t + 1``, ``3 t + 2``).
    """

    straight: np.ndarray
    theta: np.ndarray
    leave: np.ndarray          # leave points (T, 3), turning rows only
    comeback: np.ndarray       # comeback points (T, 3)
    arcs: Arcs


def place_turns(p: np.ndarray, d_in: np.ndarray, d_out: np.ndarray) -> Turns:
    """Place the leave, corner and comeback circles at node ``p`` (§4.3.1, fig. 4.5) for
    legs arriving along ``d_in`` (rows, unit) and leaving along ``d_out`` (unit), in the
    plane of the two legs (module docstring)."""
    cos_t = np.clip(d_in @ d_out, -1.0, 1.0)
    theta = np.arccos(cos_t)
    straight = theta <= STRAIGHT
    t = np.nonzero(~straight)[0]
    di, ct, th = d_in[t], cos_t[t], theta[t]
    n = _unit(d_out[None, :] - ct[:, None] * di)               # inside of the bend
    n_out = _unit(-di + ct[:, None] * d_out[None, :])
    leave = p - SQRT3 * di
    comeback = np.broadcast_to(p + SQRT3 * d_out, leave.shape).copy()
    c_leave = leave - n
    c_back = comeback - n_out
    count = t.size
    third = math.pi / 3.0
    centers = np.stack([c_leave, np.broadcast_to(p, (count, 3)), c_back], axis=1)
    phi0 = np.stack([np.full(count, 0.5 * math.pi), np.full(count, 7.0 * math.pi / 6.0),
                     th + 5.0 * math.pi / 6.0], axis=1)
    sweep = np.stack([np.full(count, third), 2.0 * third + th, np.full(count, third)],
                     axis=1)
    sense = np.tile(np.array([-1.0, 1.0, -1.0]), (count, 1))
    arcs = Arcs(centers.reshape(-1, 3), np.repeat(di, 3, axis=0), np.repeat(n, 3, axis=0),
                phi0.ravel(), sweep.ravel(), sense.ravel())
    return Turns(straight=straight, theta=theta, leave=leave, comeback=comeback, arcs=arcs)


# ---------------------------------------------------------------------------------------
# the modified reverse Dijkstra (§4.4)


@dataclass
class TurningRoute3D:
    """A route found with a turning limit in 3D: the coarse waypoints and the smooth route."""

    nodes: list[int]
    waypoints: np.ndarray
    length: float
    segments: list[dict]
    smooth_length: float
    shape: TurnShape
    connections: int = 0            # connections examined
    feasible: int = 0               # of them accepted
    cost_to_go: np.ndarray | None = field(default=None, repr=False)


def turning_dijkstra_3d(graph: Any, field_: Any, shape: TurnShape) -> TurningRoute3D:
    """The modified Dijkstra algorithm of §4.4 in 3D, from the goal back to the start.

    ``graph`` is the 3D visibility graph of ``field_`` (already grown by any margin);
    ``shape`` the turning sphere or ellipsoid. Steps of §4.4: (1-2) the goal's neighbours
    are labelled with their distance to it; (3, 5) the unfixed node of smallest label is
    fixed with its successor; (4, 7) for each unfixed neighbour the turn at the current
    node is placed in the plane of the two legs (:func:`place_turns`) and the connection
    accepted only if feasible ((i)-(iii), module docstring) and shorter; (6, 8) until the
    start is fixed. The loop is :func:`~shovel.planning.coarse.search.label_setting`,
    relaxing by :class:`_TurnOffers`; each step's connections are tested together,
    vectorized. Raises :class:`NoPath` naming the turning limit.
    """
    scale = shape.scale
    pts = np.asarray(graph.points, dtype=float) / scale
    start, goal = int(graph.start), int(graph.goal)
    extent = float(max(1.0, np.abs(pts).max()))
    lo, hi = solid_boxes(field_.mins, field_.maxs)
    bmins, bmaxs = bounds_as_boxes(None if field_.bounds is None else field_.bounds / scale,
                                   4.0 + extent, 3)
    offers = _TurnOffers(pts=pts, scale=scale, goal=goal, tol=1e-9 * extent,
                         mins=np.concatenate([lo / scale, bmins]),
                         maxs=np.concatenate([hi / scale, bmaxs]), adj=graph.neighbours())
    labels = label_setting(pts.shape[0], goal, start, offers)
    if not labels.fixed[start]:
        raise NoPath(f"{field_.source}: no route can be followed with the "
                     f"{shape.describe()}: every connected route needs a tighter turn than "
                     f"it allows, or its turns would enter an obstacle or overlap (a "
                     f"smaller turning limit, or a finer --edge-spacing, may pass)")
    chain = [start]
    while chain[-1] != goal:
        chain.append(int(labels.pred[chain[-1]]))
    segments = _segments(chain, pts, scale, shape, offers.turn_of)
    waypoints = np.asarray(graph.points, dtype=float)[chain]
    return TurningRoute3D(
        nodes=chain, waypoints=waypoints,
        length=float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))),
        segments=segments, smooth_length=float(labels.dist[start]), shape=shape,
        connections=offers.examined, feasible=offers.accepted, cost_to_go=labels.dist)


@dataclass
class _TurnOffers:
    """The relaxation of the 3D modified Dijkstra (§4.4 steps 4 and 7), for
    :func:`~shovel.planning.coarse.search.label_setting`: the labels a fixed node ``i``
    offers its unfixed neighbours ``j`` through the turn at ``i`` (legs ``j → i`` and
    ``i → succ(i)``, the search's predecessor of ``i``), infinite where the turn is not
    feasible. Accepted offers record the straight room left after ``j``'s turn and the
    turn's arcs (``turn_of[(j, i)]``, None where ``i`` is passed straight or is the goal).
    """

    pts: np.ndarray
    scale: np.ndarray
    goal: int
    tol: float
    mins: np.ndarray
    maxs: np.ndarray
    adj: Any
    turn_of: dict = field(default_factory=dict)
    examined: int = 0       # connections examined
    accepted: int = 0       # of them feasible

    def __post_init__(self) -> None:
        # straight room after each node (scaled) before an arc
        self.ahead = np.zeros(self.pts.shape[0])

    def __call__(self, i: int, lab: float, labels: Labels) -> tuple[Any, ...]:
        pts, scale, tol, ahead = self.pts, self.scale, self.tol, self.ahead
        nbr, _ = self.adj.of(i)
        js = nbr[~labels.fixed[nbr]]
        self.examined += js.size
        vec = pts[i] - pts[js]
        dist = np.linalg.norm(vec, axis=1)
        ok = dist > 0
        js, vec, dist = js[ok], vec[ok], dist[ok]
        d_in = vec / dist[:, None]
        true_len = np.linalg.norm(vec * scale, axis=1)
        feasible = np.ones(js.size, dtype=bool)
        cand = lab + true_len
        if i == self.goal:
            room = dist
            turns = t = None
        else:
            k = int(labels.pred[i])
            out = pts[k] - pts[i]
            d_out = out / np.linalg.norm(out)
            turns = place_turns(pts[i], d_in, d_out)
            t = np.nonzero(~turns.straight)[0]
            room = dist + ahead[i]
            if t.size:
                # (i) leave point between j and i; (iii) comeback before the next turn
                fits = (dist[t] >= SQRT3 - tol) & (ahead[i] >= SQRT3 - tol)
                # (ii) every arc of a turn lies within 3 (scaled) of the node
                gap = np.maximum(np.maximum(self.mins - pts[i], pts[i] - self.maxs), 0.0)
                near = np.einsum("ij,ij->i", gap, gap) <= (3.0 + tol) ** 2
                enter = arcs_enter_boxes_3d(turns.arcs, self.mins[near], self.maxs[near],
                                            tol).reshape(-1, 3)
                feasible[t] = fits & ~enter.any(axis=1)
                arc_len = ellipse_arc_lengths(scale, turns.arcs).reshape(-1, 3).sum(axis=1)
                cut = SQRT3 * (np.linalg.norm(d_in[t] * scale, axis=1)
                               + np.linalg.norm(d_out * scale))
                cand[t] = lab + true_len[t] - cut + arc_len
                room[t] = dist[t] - SQRT3
        self.accepted += int(feasible.sum())

        def accepted(better: np.ndarray) -> None:
            b = np.nonzero(better)[0]
            ahead[js[b]] = room[b]
            if turns is None:
                return
            where = np.full(js.size, -1)
            where[t] = np.arange(t.size)
            for jj in b.tolist():
                r = int(where[jj])
                self.turn_of[(int(js[jj]), i)] = None if r < 0 else (
                    turns.arcs.take(np.arange(3 * r, 3 * r + 3)), turns.leave[r],
                    turns.comeback[r])

        return js, np.where(feasible, cand, np.inf), accepted


def _segments(chain: list[int], pts: np.ndarray, scale: np.ndarray, shape: TurnShape,
              turn_of: dict) -> list[dict]:
    """The smooth route along ``chain`` as segment objects (docs/reference.md; true coordinates).

    A 3D arc adds ``normal`` and ``sweep``: in the space divided by the semi-axes it is a
    unit circle about ``center``, swept by ``sweep`` radians from ``from`` to ``to``
    counter-clockwise about the unit vector ``normal`` (``ccw`` is then always true)."""
    segs: list[dict] = []
    pos = pts[chain[0]]
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        turn = turn_of.get((a, b))
        # the turn at node b for the leg a -> b (None: b is the goal or passed straight)
        if turn is None:
            continue
        arcs, leave, comeback = turn
        if np.linalg.norm(leave - pos) > 0:
            segs.append(_line(pos, leave, scale))
        for r in range(3):
            segs.append(_arc(arcs.take(np.array([r])), scale, shape))
        pos = comeback
    end = pts[chain[-1]]
    if np.linalg.norm(end - pos) > 0:
        segs.append(_line(pos, end, scale))
    return segs


def _line(p: np.ndarray, q: np.ndarray, scale: np.ndarray) -> dict:
    return {"type": "line", "from": (p * scale).tolist(), "to": (q * scale).tolist()}


def _arc(arc: Arcs, scale: np.ndarray, shape: TurnShape) -> dict:
    start = arc.point(np.zeros(1))[0]
    end = arc.point(arc.sweep)[0]
    normal = np.cross(arc.u[0], arc.w[0]) * arc.sense[0]
    seg: dict = {"center": (arc.c[0] * scale).tolist()}
    if shape.kind == "circle":
        seg = {"type": "arc", **seg, "radius": float(scale[0])}
    else:
        seg = {"type": "ellipse_arc", **seg, "semi_axes": [float(v) for v in scale]}
    seg.update({"from": (start * scale).tolist(), "to": (end * scale).tolist(),
                "normal": normal.tolist(), "sweep": float(arc.sweep[0]), "ccw": True})
    return seg


# ---------------------------------------------------------------------------------------
# the smooth route (turning.segment_lengths, sample_route, route_enters_obstacles): arcs
# back from JSON, their lengths, samples and exact clearance


def arc_from_segment(seg: dict) -> tuple[Arcs, np.ndarray]:
    """The scaled-space :class:`Arcs` (one row) of a 3D arc segment, and its scale."""
    scale = (np.full(3, float(seg["radius"])) if seg["type"] == "arc"
             else np.asarray(seg["semi_axes"], dtype=float))
    c = np.asarray(seg["center"], dtype=float) / scale
    u = np.asarray(seg["from"], dtype=float) / scale - c
    u = u / np.linalg.norm(u)
    normal = np.asarray(seg["normal"], dtype=float)
    w = np.cross(normal, u)
    return Arcs(c[None], u[None], w[None], np.zeros(1), np.array([float(seg["sweep"])]),
                np.ones(1)), scale


def arc_segment_length_3d(seg: dict) -> float:
    """True length of a 3D arc or ellipse_arc segment (:func:`ellipse_arc_lengths`)."""
    arc, scale = arc_from_segment(seg)
    return float(ellipse_arc_lengths(scale, arc)[0])


def _dense(seg: dict, per_radian: int = 96) -> np.ndarray:
    if seg["type"] == "line":
        return np.array([seg["from"], seg["to"]], dtype=float)
    arc, scale = arc_from_segment(seg)
    n = max(2, int(math.ceil(arc.sweep[0] * per_radian)) + 1)
    tau = np.linspace(0.0, arc.sweep[0], n)
    rows = arc.take(np.zeros(n, dtype=np.int64))
    return rows.point(tau) * scale


def sample_route_3d(segments: list[dict], spacing: float) -> np.ndarray:
    """:func:`~shovel.planning.coarse.turning.sample_route` in space: the smooth 3D route
    sampled every ``spacing`` of arc length (measured on a fine polyline of each arc), its
    start and end included. Returns ``(K, 3)``; ``segments`` not empty, ``spacing``
    checked."""
    pts = np.concatenate([_dense(s) for s in segments])
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(steps)])
    total = float(cum[-1])
    at = np.append(sample_distances(total, spacing), total)
    return np.stack([np.interp(at, cum, pts[:, k]) for k in range(3)], axis=1)


def arc_segments_enter_3d(arcs: list[dict], field_: Any) -> np.ndarray:
    """Whether each 3D arc segment enters an obstacle's interior or leaves the bounds —
    exact: :func:`arcs_enter_boxes_3d` in the arc's scaled space, the bounds as slabs."""
    tol = 1e-9 * field_.scale()
    lo, hi = solid_boxes(field_.mins, field_.maxs)
    out = np.zeros(len(arcs), dtype=bool)
    for k, seg in enumerate(arcs):
        arc, scale = arc_from_segment(seg)
        reach = 4.0 + (float(np.abs(field_.bounds / scale).max())
                       if field_.bounds is not None else 0.0)
        bmins, bmaxs = bounds_as_boxes(None if field_.bounds is None
                                       else field_.bounds / scale, reach, 3)
        mins = np.concatenate([lo / scale, bmins])
        maxs = np.concatenate([hi / scale, bmaxs])
        out[k] = bool(arcs_enter_boxes_3d(arc, mins, maxs, tol / float(scale.min()))[0])
    return out
