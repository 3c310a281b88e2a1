"""Turning limits in the coarse planner: turning circles and turning ellipses (§4.3–4.5).

A straight-line route may turn at a corner more sharply than a slow machine can follow
(§4.3, fig. 4.4). The report, after Kuwata [1], describes the path around a corner node
by three circles of the minimum turning radius (§4.3.1, fig. 4.5): the machine leaves the
straight connection at the *leave point*, follows the *leave circle*, the *corner circle*
and the *comeback circle*, and returns to the next connection at the *comeback point*.

The geometry used here (all of it in the *normalized plane*, see below, where every
turning shape is the unit circle), for a route ``j → i → k`` turning round the obstacle
corner ``i``::

                 leave circle    corner circle (centred on the node i)
                     .--.          .-----.          .--.  comeback circle
      j ───────────●'    '.      .'   R   '.      .'    '●─────────── k
                   L      '-.  .'           '.  .-'      E
                  leave      '-T      i      T'-'     comeback point
                  point        '      ┌──────       (on the connection i → k)
                                      │ obstacle

* The **corner circle** of node ``i`` is centred on the node. The machine goes round
  the obstacle corner on it, one turning radius away from the corner, turning towards
  the obstacle. (A fillet tangent to both legs, cutting the corner, is no option: at an
  obstacle corner it lies inside the obstacle.)
* The **leave circle** turns the other way; it is tangent to the connection from ``j``,
  which it leaves at the **leave point** ``L``, and to the corner circle at ``T``. The
  **comeback circle** likewise joins the corner circle to the connection towards ``k``
  at the **comeback point** ``E``. Both points lie √3 radii from the node (the centres of
  the leave or comeback circle and of the corner circle are two radii apart, one radius
  off the line), and a turn of ``θ`` round the corner runs ``π/3`` on the leave circle,
  ``2π/3 + θ`` on the corner circle and ``π/3`` on the comeback circle.
* The corner circle depends on the node alone, and is split at the **reference point**
  ``R``, where it crosses the corner's outward bisector, into the part belonging to the
  connection in and the part belonging to the connection out. The *state* of a node is
  the node with its sense of turning round it (each convex corner can be rounded either
  way), i.e. with the heading at ``R``. Whatever the route before a state, the route
  after it starts the same way, so the cost-to-go of a state is well defined and the
  search of §4.4 is exact over this family of routes.

The connection ``j → i`` is *feasible* (§4.4 step 7b and §4.3.1) iff (i) the leave point
lies between ``j`` and ``i``, (ii) the arcs along the corner and leave circles (and the
comeback circle of ``j``'s turn) enter no obstacle and stay within the bounds — decided
exactly by :func:`arcs_enter_boxes` — and (iii) the comeback point of ``j``'s turn and the
leave point of ``i``'s turn do not overlap on the connection. The start and the goal have
no turn: the machine sets off along the first connection and arrives along the last.

**Turning ellipses** (§4.5). An axis with maximum velocity ``v`` and acceleration ``a``
needs the stopping distance ``v² / (2a)``; these distances are the semi-axes ``(sx, sy)``
of the turning ellipse. Scaling the plane by ``diag(1/sx, 1/sy)`` maps that ellipse to the
unit circle and every axis-aligned rectangle to an axis-aligned rectangle. The map is
affine, so it preserves lines, tangency, incidence, the order of points along a line and
ratios of lengths along a line: the three-circle construction and the feasibility tests
(i)–(iii) done with unit circles in the scaled plane are exactly the ones for ellipses in
the true plane. Only lengths change: a straight piece of direction ``d`` (scaled plane)
has true length ``|d ∘ (sx, sy)|`` per unit, and a unit-circle arc from angle ``φ0`` to
``φ1`` becomes an elliptic arc of true length ``|sy (E(φ1|m) - E(φ0|m))|`` with
``m = 1 - sx²/sy²`` (the incomplete elliptic integral of the second kind), so the search
minimizes true lengths. A turning circle of radius ``r`` is the case ``sx = sy = r``. The
corner ellipse is centred on the node; its reference point lies on the bisector of the
*scaled* corner, i.e. ``(±sx, ±sy)/√2`` from the node in the true plane.

In both dimensions
------------------
The turning shape (:class:`TurnShape`, :func:`turn_shape`) and the smooth route's
lengths, samples and clearance (:func:`segment_lengths`, :func:`sample_route`,
:func:`route_enters_obstacles`) are written here once for a 2D and a 3D field; what
differs in space (the ellipsoid's limits, arcs in a tilted plane, the search without
corner states) is in :mod:`.turning3d`, chosen by :mod:`.space`.

References
----------
[1] Y. Kuwata, "Real-time Trajectory Design for Unmanned Aerial Vehicles using Receding
    Horizon Control", PhD thesis, MIT, 2003 (the three turning circles and the modified
    Dijkstra's algorithm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from shovel.config.errors import InvalidConfig, NoPath
from shovel.planning.coarse.boxes import bounds_as_boxes
from shovel.planning.coarse.search import dijkstra
from shovel.planning.coarse.space import space_of
from shovel.planning.coarse.visibility import Adjacency

TWO_PI = 2.0 * math.pi
_SNAP = 1e-12  # angles within this of a full turn are a zero turn (mod 2π rounding)

#: The four quadrants around a point, as sign pairs; index q ↔ QUADRANTS[q].
QUADRANTS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)


# ---------------------------------------------------------------------------------------
# turning shapes


@dataclass(frozen=True)
class TurnShape:
    """The turning limit: a circle of radius ``r`` or an axis-aligned ellipse (§4.3, §4.5);
    in a 3D field a sphere or an ellipsoid.

    ``semi_axes`` are one per axis of the field, in field units; a circle has them equal.
    """

    semi_axes: tuple[float, ...]
    kind: str = "circle"

    @property
    def scale(self) -> np.ndarray:
        return np.asarray(self.semi_axes, dtype=float)

    @property
    def is_circle(self) -> bool:
        return len(set(self.semi_axes)) == 1

    def describe(self) -> str:
        if self.kind == "circle":
            return f"turning radius {self.semi_axes[0]:g}"
        name = space_of(len(self.semi_axes)).ellipse
        return f"turning {name} with semi-axes " + " x ".join(f"{v:g}" for v in self.semi_axes)

    def to_json(self) -> dict:
        if self.kind == "circle":
            return {"turn": "circle", "radius": float(self.semi_axes[0])}
        return {"turn": "ellipse", "semi_axes": [float(v) for v in self.semi_axes]}


def stopping_semi_axes(vx: float, ax: float, vy: float, ay: float) -> tuple[float, float]:
    """Semi-axes ``(vx²/(2ax), vy²/(2ay))`` of the turning ellipse (§4.5): each axis's
    stopping distance from its maximum velocity at its maximum deceleration."""
    vals = [vx, ax, vy, ay]
    for name, v in zip(("VX", "AX", "VY", "AY"), vals, strict=True):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InvalidConfig(f"axis limit {name} must be a finite number > 0, got {v!r}")
    return (vx * vx / (2.0 * ax), vy * vy / (2.0 * ay))


def turn_shape(radius: float = 0.0, turn: str = "circle", axis_limits: Any = None,
               dim: int = 2) -> TurnShape | None:
    """The :class:`TurnShape` a planning request asks for, or ``None`` for straight lines.

    ``turn="circle"`` uses ``radius`` (0 means no turning limit); ``turn="ellipse"`` uses
    ``axis_limits``: in the plane ``(vx, ax, vy, ay)`` (maximum velocity and acceleration
    of the two plane axes, in field units) or the semi-axes ``(sx, sy)`` directly
    (:func:`ellipse_semi_axes`); in a 3D field (``dim=3``) six numbers or three semi-axes
    (:func:`~shovel.planning.coarse.turning3d.ellipsoid_semi_axes`).
    """
    if turn not in ("circle", "ellipse"):
        raise InvalidConfig(f"turn must be 'circle' or 'ellipse', got {turn!r}")
    if turn == "circle":
        r = float(radius)
        if not math.isfinite(r) or r < 0:
            raise InvalidConfig(f"turning radius must be a finite number >= 0, got {radius!r}")
        return TurnShape((r,) * dim, "circle") if r > 0 else None
    return TurnShape(space_of(dim).turn_ellipse(radius, axis_limits), "ellipse")


def ellipse_semi_axes(radius: float, axis_limits: Any) -> tuple[float, float]:
    """The turning ellipse's semi-axes from ``axis_limits`` = ``(vx, ax, vy, ay)``
    (:func:`stopping_semi_axes`) or ``(sx, sy)``; ``radius`` is not used (§4.5)."""
    if axis_limits is None:
        raise InvalidConfig("turn 'ellipse' needs the axis limits (VX AX VY AY)")
    lim = [float(v) for v in axis_limits]
    if len(lim) == 4:
        return stopping_semi_axes(*lim)
    if len(lim) == 2 and all(math.isfinite(v) and v > 0 for v in lim):
        return (lim[0], lim[1])
    raise InvalidConfig(f"axis limits must be VX AX VY AY (all > 0), got {axis_limits!r}")


# ---------------------------------------------------------------------------------------
# exact arc versus rectangle


def arcs_enter_boxes(centers: np.ndarray, radii: np.ndarray, start_angles: np.ndarray,
                     sweeps: np.ndarray, senses: np.ndarray, mins: np.ndarray,
                     maxs: np.ndarray, tol: float = 0.0,
                     return_witness: bool = False) -> Any:
    """Whether each circular arc enters the open interior of any axis-aligned box.

    An arc of the circle ``centers[k], radii[k]`` starts at angle ``start_angles[k]`` and
    sweeps ``sweeps[k] >= 0`` radians in the sense ``senses[k]`` (+1 counter-clockwise,
    -1 clockwise). The test is exact: the circle meets a box's four edge lines in at most
    eight points, which cut the arc into sub-arcs that each lie wholly inside or wholly
    outside the open box, so the arc enters the box iff the midpoint of one of those
    sub-arcs is inside. A point counts as inside only if it is deeper than ``tol`` (so an
    arc touching a box at a corner, or tangent to an edge, does not enter it).
    Vectorized over (arc, box) pairs, after a k-d tree and bounding-box filter
    (:func:`_candidate_pairs`).

    Returns a boolean array ``(A,)``; with ``return_witness`` also an ``(A, 2)`` array of
    a point of each entering arc inside a box (NaN for the others).
    """
    centers = np.asarray(centers, dtype=float).reshape(-1, 2)
    count = centers.shape[0]
    radii = np.broadcast_to(np.asarray(radii, dtype=float), (count,))
    start_angles = np.broadcast_to(np.asarray(start_angles, dtype=float), (count,))
    sweeps = np.minimum(np.broadcast_to(np.asarray(sweeps, dtype=float), (count,)), TWO_PI)
    senses = np.broadcast_to(np.asarray(senses, dtype=float), (count,))
    mins = np.asarray(mins, dtype=float).reshape(-1, 2)
    maxs = np.asarray(maxs, dtype=float).reshape(-1, 2)
    hit = np.zeros(count, dtype=bool)
    witness = np.full((count, 2), np.nan) if return_witness else None
    active = np.nonzero(sweeps > 0)[0]
    if active.size == 0 or mins.shape[0] == 0:
        return (hit, witness) if return_witness else hit
    ia, ib = _candidate_pairs(centers[active], radii[active], mins + tol, maxs - tol)
    for begin in range(0, ia.size, 1_000_000):
        a = active[ia[begin:begin + 1_000_000]]
        bx = ib[begin:begin + 1_000_000]
        inside, points = _pairs_enter(centers[a], radii[a], start_angles[a], sweeps[a],
                                      senses[a], mins[bx], maxs[bx], tol)
        hit[a[inside]] = True
        if return_witness:
            witness[a[inside]] = points[inside]
    return (hit, witness) if return_witness else hit


def _candidate_pairs(c: np.ndarray, r: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(circle, box) pairs whose bounding boxes overlap (open boxes ``lo``..``hi``).

    A circle can only meet a box whose centre is within ``r + half-diagonal`` of its
    centre: those pairs come from a k-d tree of the box centres (scipy's
    ``cKDTree.sparse_distance_matrix``), with the largest radius and half-diagonal.
    Boxes much larger than the typical one would make that distance long: they are
    paired with every circle instead.
    """
    from scipy.spatial import cKDTree

    half = 0.5 * np.hypot(hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1])
    big = half > 8.0 * float(np.median(half)) + 2.0 * float(r.max())
    pairs_a, pairs_b = [], []
    bi = np.nonzero(big)[0]
    if bi.size:
        pairs_a.append(np.repeat(np.arange(c.shape[0]), bi.size))
        pairs_b.append(np.tile(bi, c.shape[0]))
    reg = np.nonzero(~big)[0]
    if reg.size:
        reach = float(r.max()) + float(half[reg].max()) * (1.0 + 1e-9) + 1e-12
        near = cKDTree(c).sparse_distance_matrix(cKDTree(0.5 * (lo[reg] + hi[reg])), reach,
                                                 output_type="ndarray")
        pairs_a.append(near["i"].astype(np.int64))
        pairs_b.append(reg[near["j"]])
    if not pairs_a:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pa, pb = np.concatenate(pairs_a), np.concatenate(pairs_b)
    ca, ra = c[pa], r[pa]
    keep = ((ca[:, 0] - ra < hi[pb, 0]) & (ca[:, 0] + ra > lo[pb, 0])
            & (ca[:, 1] - ra < hi[pb, 1]) & (ca[:, 1] + ra > lo[pb, 1]))
    return pa[keep], pb[keep]


def _pairs_enter(c, r, phi0, sweep, sense, lo, hi, tol):
    """Exact test of arc k against box k, for matched arrays of pairs (see above)."""
    qx = (np.stack([lo[:, 0], hi[:, 0]]) - c[:, 0]) / r          # cos φ on x = x0, x1
    qy = (np.stack([lo[:, 1], hi[:, 1]]) - c[:, 1]) / r          # sin φ on y = y0, y1
    ax = np.arccos(np.clip(qx, -1.0, 1.0))
    ay = np.arcsin(np.clip(qy, -1.0, 1.0))
    angles = np.concatenate([ax, -ax, ay, math.pi - ay])          # (8, P)
    real = np.concatenate([np.abs(qx) <= 1, np.abs(qx) <= 1,
                           np.abs(qy) <= 1, np.abs(qy) <= 1])
    tau = np.mod(sense * (angles - phi0), TWO_PI)                # position along the arc
    tau = np.where(real & (tau <= sweep), tau, np.nan)
    cuts = np.sort(np.concatenate([np.zeros((1, c.shape[0])), sweep[None, :], tau]), axis=0)
    mids = 0.5 * (cuts[:-1] + cuts[1:])                          # NaN past the last cut
    phi = phi0 + sense * mids
    px = c[:, 0] + r * np.cos(phi)
    py = c[:, 1] + r * np.sin(phi)
    inside = ((px > lo[:, 0] + tol) & (px < hi[:, 0] - tol)
              & (py > lo[:, 1] + tol) & (py < hi[:, 1] - tol))   # NaN compares False
    any_inside = inside.any(axis=0)
    first = np.argmax(inside, axis=0)
    cols = np.arange(c.shape[0])
    points = np.stack([px[first, cols], py[first, cols]], axis=1)
    return any_inside, points


def arcs_leave_bounds(centers: np.ndarray, radii: Any, start_angles: np.ndarray,
                      sweeps: np.ndarray, senses: np.ndarray, bounds: np.ndarray | None,
                      tol: float = 0.0) -> np.ndarray:
    """Whether each arc (as in :func:`arcs_enter_boxes`) leaves the closed ``bounds``
    ``[[x0, y0], [x1, y1]]`` by more than ``tol`` — exact: an arc's extreme coordinates
    are at its ends or at the circle's extreme points (angles 0, π/2, π, 3π/2) on it."""
    centers = np.asarray(centers, dtype=float).reshape(-1, 2)
    count = centers.shape[0]
    sweeps = np.broadcast_to(np.asarray(sweeps, dtype=float), (count,))
    if bounds is None or count == 0:
        return np.zeros(count, dtype=bool)
    radii = np.broadcast_to(np.asarray(radii, dtype=float), (count,))
    (x0, y0), (x1, y1) = bounds
    out = np.zeros(count, dtype=bool)
    # only circles reaching past the bounds can leave them
    k = np.nonzero((sweeps > 0) & ((centers[:, 0] - radii < x0 - tol)
                                   | (centers[:, 0] + radii > x1 + tol)
                                   | (centers[:, 1] - radii < y0 - tol)
                                   | (centers[:, 1] + radii > y1 + tol)))[0]
    if k.size == 0:
        return out
    c, r = centers[k], radii[k]
    phi0 = np.broadcast_to(np.asarray(start_angles, dtype=float), (count,))[k]
    sweeps = np.broadcast_to(np.asarray(sweeps, dtype=float), (count,))[k]
    senses = np.broadcast_to(np.asarray(senses, dtype=float), (count,))[k]
    quarter = np.arange(4)[:, None] * (math.pi / 2)
    on_arc = np.mod(senses * (quarter - phi0), TWO_PI) <= sweeps
    ang = np.concatenate([phi0[None], (phi0 + senses * sweeps)[None],
                          np.where(on_arc, quarter, phi0)])          # (6, K)
    x = c[:, 0] + r * np.cos(ang)
    y = c[:, 1] + r * np.sin(ang)
    out[k] = ((x.min(0) < x0 - tol) | (x.max(0) > x1 + tol)
              | (y.min(0) < y0 - tol) | (y.max(0) > y1 + tol))
    return out


# ---------------------------------------------------------------------------------------
# corner circles, comeback circles, leave circles


def convex_corners(points: np.ndarray, mins: np.ndarray, maxs: np.ndarray) -> np.ndarray:
    """For each point and quadrant, whether the point is a convex corner of the obstacles
    (the union of the closed boxes) with the obstacle in that quadrant.

    Quadrant ``q`` (signs ``QUADRANTS[q]``) is *blocked* at ``p`` when a box covers a
    neighbourhood of ``p`` within that quadrant (exact comparisons, no tolerance). ``p``
    is a convex corner towards ``q`` when ``q`` is blocked and the two quadrants sharing
    an edge with it are free; the opposite quadrant may be blocked too (two boxes meeting
    corner to corner). Returns ``(N, 4)`` bool.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if mins.shape[0] == 0:
        return np.zeros((points.shape[0], 4), dtype=bool)
    px, py = points[:, None, 0], points[:, None, 1]
    x0, y0, x1, y1 = mins[None, :, 0], mins[None, :, 1], maxs[None, :, 0], maxs[None, :, 1]
    right = (x0 <= px) & (px < x1)   # a box reaches to the right of p (x-wise)
    left = (x0 < px) & (px <= x1)
    up = (y0 <= py) & (py < y1)
    down = (y0 < py) & (py <= y1)
    blocked = np.stack([(right & up).any(1), (left & up).any(1),
                        (left & down).any(1), (right & down).any(1)], axis=1)
    # quadrants sharing an edge with q: q ± 1 (mod 4)
    return blocked & ~np.roll(blocked, 1, axis=1) & ~np.roll(blocked, -1, axis=1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _left(v: np.ndarray) -> np.ndarray:
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def _rotate(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    ca, sa = np.cos(angle), np.sin(angle)
    return np.stack([ca * v[..., 0] - sa * v[..., 1], sa * v[..., 0] + ca * v[..., 1]], axis=-1)


def _angle_mod(a: np.ndarray) -> np.ndarray:
    a = np.mod(a, TWO_PI)
    return np.where(a > TWO_PI - _SNAP, 0.0, a)


@dataclass
class HalfTurns:
    """The turn out of a node onto a connection, in the normalized plane (unit circles).

    The machine passes the reference point ``ref`` (on the corner circle about the node
    ``p``, on the corner's outward bisector) with heading ``h``, turns ``alpha`` on the
    corner circle (sense ``sense``) to the tangent point ``tangent``, then ``beta`` the
    other way on the comeback circle (centre ``comeback_center``) to the comeback point
    ``comeback``, at distance ``s`` from the node along the connection.
    ``valid`` is false where that needs more than half a turn on either circle.
    """

    p: np.ndarray
    ref: np.ndarray
    sense: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    s: np.ndarray
    comeback_center: np.ndarray
    tangent: np.ndarray
    comeback: np.ndarray
    valid: np.ndarray

    @property
    def corner_center(self) -> np.ndarray:
        return self.p

    def arcs(self) -> tuple[np.ndarray, ...]:
        """The corner and comeback arcs as ``(centers, start_angles, sweeps, senses)``,
        corner arcs first (rows ``0..H-1``) then comeback arcs (rows ``H..2H-1``)."""
        a0 = np.arctan2(*(self.ref - self.p).T[::-1])
        b0 = np.arctan2(*(self.tangent - self.comeback_center).T[::-1])
        return (np.concatenate([self.p, self.comeback_center]),
                np.concatenate([a0, b0]),
                np.concatenate([self.alpha, self.beta]),
                np.concatenate([self.sense, -self.sense]))


def half_turns(p: np.ndarray, u: np.ndarray, h: np.ndarray, d: np.ndarray) -> HalfTurns:
    """Place the corner circle and the comeback circle at nodes (§4.4 step 4, fig. 4.5).

    Unit turning circles (the normalized plane). For each row: node ``p``, the corner's
    inward bisector ``u`` (unit, into the obstacle), the heading ``h = ±perp(u)`` at the
    reference point ``R = p - u`` and the unit direction ``d`` of the connection leaving
    the node. The corner circle is centred on the node; turning ``α`` on it from ``R``
    (sense ``κ = sign(h × u)``, round the obstacle) reaches ``T = p - R(κα) u``; the
    comeback circle, centre ``c' = p - 2 R(κα) u`` (tangent to the corner circle at
    ``T``), turns ``β`` the other way to ``E = c' + κ perp(d)``. ``E`` lies on the
    connection, ``d × (E - p) = 0``, iff ``sin(ψ + κα) = κ/2`` (``ψ`` the angle from
    ``d`` to ``u``); the root with ``E`` ahead of the node is ``ψ + κα = 5κπ/6``, where
    ``s = (E - p)·d = √3``: the comeback point is always √3 radii from the node. The
    heading condition gives ``β = α - κδ`` (``δ`` the angle from ``h`` to ``d``); β is the
    comeback circle's fixed 60° plus ``κδ``-dependent rest, so a turn of ``θ`` round the
    corner costs ``2π/3 + θ`` on the corner circle and ``π/3`` on each of the leave and
    comeback circles. Turns needing more than half a turn on a circle are marked invalid.

    The leave circle and leave point of the turn *into* a node are this construction for
    the time-reversed state (heading ``-h``) on the connection back to the predecessor.
    """
    p, u, h, d = (np.asarray(v, dtype=float).reshape(-1, 2) for v in (p, u, h, d))
    kappa = np.sign(_cross(h, u))
    psi = np.arctan2(_cross(d, u), _dot(d, u))
    delta = np.arctan2(_cross(h, d), _dot(h, d))
    alpha = _angle_mod(5.0 * math.pi / 6.0 - kappa * psi)
    beta = _angle_mod(alpha - kappa * delta)
    ru = _rotate(u, kappa * alpha)
    tangent = p - ru
    c2 = p - 2.0 * ru
    e = c2 + kappa[:, None] * _left(d)
    s = _dot(e - p, d)
    valid = (alpha <= math.pi + 1e-12) & (beta <= math.pi + 1e-12) & (s > 0)
    return HalfTurns(p=p, ref=p - u, sense=kappa, alpha=alpha, beta=beta, s=s,
                     comeback_center=c2, tangent=tangent, comeback=e, valid=valid)


# ---------------------------------------------------------------------------------------
# lengths in the true plane


def arc_lengths(scale: np.ndarray, start_angles: np.ndarray, sweeps: np.ndarray,
                senses: np.ndarray) -> np.ndarray:
    """True-plane lengths of normalized-plane unit-circle arcs mapped by ``diag(scale)``.

    A circle (``sx == sy == r``) gives ``r * sweep``; an ellipse gives the elliptic arc
    length ``|sy (E(φ1|m) - E(φ0|m))|``, ``m = 1 - sx²/sy²`` (scipy's ``ellipeinc``).
    """
    sx, sy = float(scale[0]), float(scale[1])
    sweeps = np.asarray(sweeps, dtype=float)
    if sx == sy:
        return sx * sweeps
    from scipy.special import ellipeinc

    m = 1.0 - (sx * sx) / (sy * sy)
    phi0 = np.asarray(start_angles, dtype=float)
    phi1 = phi0 + np.asarray(senses, dtype=float) * sweeps
    return np.abs(sy * (ellipeinc(phi1, m) - ellipeinc(phi0, m)))


# ---------------------------------------------------------------------------------------
# the modified reverse Dijkstra (§4.4)


@dataclass
class TurningRoute:
    """A route found with turning limits: the coarse waypoints and the smooth route."""

    nodes: list[int]                 # visibility-graph nodes, start ... goal
    waypoints: np.ndarray            # (K, 2) the straight-line route through those nodes
    length: float                    # length of the straight-line route
    segments: list[dict]             # the smooth route (docs/reference.md segments)
    smooth_length: float             # its length
    shape: TurnShape
    states: int = 0                  # search states (node, heading)
    transitions: int = 0             # directed (state, state) connections examined
    feasible: int = 0                # of them feasible


@dataclass
class StateGraph:
    """The search graph of the modified Dijkstra: states with their feasible connections,
    in the form :func:`~shovel.planning.coarse.search.dijkstra` searches (``neighbours()``)."""

    adjacency: Adjacency

    @property
    def n_nodes(self) -> int:
        return int(self.adjacency.indptr.size - 1)

    def neighbours(self) -> Adjacency:
        return self.adjacency


@dataclass
class States:
    """The search states of §4.4: a node with its sense of turning round it.

    A convex corner has two states, one heading each way round it at the reference point
    (``u`` the corner's inward bisector, ``h`` the heading, in the normalized plane); the
    start and the goal have one free state each (``u`` and ``h`` NaN). States are sorted
    by node: those of node ``n`` are ``offset[n] .. offset[n] + count[n] - 1``; ``flip[k]``
    is the state of the same corner with the opposite heading (time reversal).
    """

    node: np.ndarray
    u: np.ndarray
    h: np.ndarray
    free: np.ndarray
    flip: np.ndarray
    count: np.ndarray
    offset: np.ndarray
    start: int
    goal: int


@dataclass
class Connections:
    """The directed connections of the graph (each edge both ways, ``e`` and ``rev[e]``)
    and one *half-turn row* per (state at the tail, connection): the turn out of that
    state onto the connection (§4.4 step 4), with ``ok`` (feasible on its own: it fits,
    within half a turn a circle, and its arcs enter no obstacle and stay in the bounds,
    step 7 (ii)), ``s`` (where it rejoins the connection, from the tail, normalized units)
    and ``arc_length`` (true length of its arcs). Free states' rows do not turn."""

    tail: np.ndarray
    head: np.ndarray
    rev: np.ndarray
    true_len: np.ndarray
    unit_len: np.ndarray
    per_unit: np.ndarray
    row_start: np.ndarray
    row_edge: np.ndarray
    turn_rows: np.ndarray
    turns: HalfTurns
    ok: np.ndarray
    s: np.ndarray
    arc_length: np.ndarray


@dataclass
class TurningGraph:
    """The state graph of the modified reverse Dijkstra (§4.4), built before the search.

    Transition ``t`` goes from state ``frm[t]`` at the tail of connection ``edge[t]`` to
    state ``to[t]`` at its head, turning out of ``frm[t]`` by half-turn row ``out_row[t]``
    and into ``to[t]`` by row ``in_row[t]`` (the time-reversed turn out of ``to[t]``'s
    flip onto the reversed connection), at true cost ``cost[t]``. Only the feasible
    transitions are kept, sorted by ``to`` (the search runs backwards, from heads to
    tails); ``search`` is the :class:`StateGraph` of them reversed.
    """

    pts: np.ndarray
    scale: np.ndarray
    states: States
    connections: Connections
    frm: np.ndarray
    to: np.ndarray
    out_row: np.ndarray
    in_row: np.ndarray
    edge: np.ndarray
    cost: np.ndarray
    ptr: np.ndarray
    examined: int

    @property
    def search(self) -> StateGraph:
        return StateGraph(Adjacency(self.ptr, self.frm, self.cost))


def turning_dijkstra(graph: Any, field_: Any, shape: TurnShape) -> TurningRoute:
    """The modified Dijkstra algorithm of §4.4, searching from the goal back to the start.

    ``graph`` is a visibility graph (``points``, ``edges``, ``lengths``, ``start``,
    ``goal``) of the field ``field_`` (already grown by any margin); ``shape`` the turning
    circle or ellipse. The steps of §4.4 map onto the code as follows:

    1–2. the goal is the first current node; its neighbours' labels become their
         distance to the goal, with the goal as their successor;
    3.   the unfixed state with the smallest label becomes the current one;
    4.   its corner circle and comeback circle are those of :func:`half_turns`
         (the corner circle is centred on the node, the comeback circle depends on the
         connection to the successor);
    5–6. its label is fixed; the search ends when the start is fixed (or nothing is left);
    7.   for every unfixed visible state ``j``: the leave circle and leave point of the
         connection ``j → i`` are placed, and the label of ``j`` is updated (with ``i``
         recorded as its successor towards the goal) only if the connection is feasible
         — (i) the leave point between the nodes, (ii) no arc entering an obstacle or
         leaving the bounds, (iii) ``j``'s comeback point and ``i``'s leave point not
         overlapping — and shorter through ``i``.

    A *state* is a node with its heading (each convex corner can be rounded either way);
    the start and the goal have one state each and no turn. The geometry of every
    connection does not depend on the labels, so it is computed for all connections at
    once, vectorized, before the labels are set; the label-setting itself is
    :func:`~shovel.planning.coarse.search.dijkstra`, run from the goal state on the
    :class:`StateGraph` of feasible connections reversed (so its labels are costs-to-go
    and its predecessors are successors towards the goal). The cost of a connection is
    the true length of the smooth route along it.

    The work is in three phases: :func:`build_state_graph` (the states, every connection's
    turns and their feasibility), :func:`search_states` (the label-setting) and
    :func:`route_of` (the chain of states back to a route).

    Raises :class:`NoPath` naming the turning limit when no feasible route exists.
    """
    tg = build_state_graph(graph, field_, shape)
    back, smooth = search_states(tg, field_, shape)
    return route_of(tg, graph, back, smooth, shape)


def build_state_graph(graph: Any, field_: Any, shape: TurnShape) -> TurningGraph:
    """Phase 1 of :func:`turning_dijkstra`: the state graph of §4.4, in the normalized
    plane (the turning shape the unit circle): the states (:func:`corner_states`), every
    connection's half turns and whether they fit (:func:`connection_turns`, step 4 and
    step 7 (ii)), and the transitions between states with their feasibility and cost
    (:func:`transitions`, step 7 (i) and (iii)). None of it depends on the labels, so all
    of it is computed before the search, vectorized."""
    scale = shape.scale
    pts = np.asarray(graph.points, dtype=float) / scale           # normalized plane
    extent = float(max(1.0, np.abs(pts).max()))
    tol = 1e-9 * extent
    bounds = None if field_.bounds is None else field_.bounds / scale
    mins, maxs = field_.mins / scale, field_.maxs / scale
    bmins, bmaxs = bounds_as_boxes(bounds, 4.0 + extent, 2)
    # outside the bounds counts as an obstacle for finding the convex corners
    states = corner_states(pts, np.concatenate([mins, bmins]), np.concatenate([maxs, bmaxs]),
                           int(graph.start), int(graph.goal))
    conns = connection_turns(graph, pts, scale, states, mins, maxs, bounds, tol)
    return transitions(pts, scale, states, conns, tol)


def corner_states(pts: np.ndarray, mins: np.ndarray, maxs: np.ndarray, start: int,
                  goal: int) -> States:
    """The :class:`States` of §4.4: two per convex corner (:func:`convex_corners`), one
    for the start and one for the goal."""
    n_nodes = pts.shape[0]
    corners = convex_corners(pts, mins, maxs)
    corners[[start, goal]] = False
    node_idx, quad_idx = np.nonzero(corners)
    u = QUADRANTS[quad_idx] * math.sqrt(0.5)
    st_node = np.concatenate([np.repeat(node_idx, 2), [start, goal]])
    st_u = np.concatenate([np.repeat(u, 2, axis=0), np.full((2, 2), np.nan)])
    h_cw = _left(u)                                # heading with the obstacle on the right
    st_h = np.concatenate([np.stack([h_cw, -h_cw], axis=1).reshape(-1, 2),
                           np.full((2, 2), np.nan)])
    order = np.argsort(st_node, kind="stable")
    st_node, st_u, st_h = st_node[order], st_u[order], st_h[order]
    free = np.isnan(st_u[:, 0])
    # (the two headings of a corner were emitted together, and the stable sort keeps them
    # adjacent among the corner states; start and goal have no corner states)
    flip = np.arange(st_node.size)
    pair = np.nonzero(~free)[0]
    flip[pair[0::2]], flip[pair[1::2]] = pair[1::2], pair[0::2]
    ns = np.bincount(st_node, minlength=n_nodes)
    return States(node=st_node, u=st_u, h=st_h, free=free, flip=flip, count=ns,
                  offset=np.concatenate([[0], np.cumsum(ns)[:-1]]),
                  start=int(np.nonzero((st_node == start) & free)[0][0]),
                  goal=int(np.nonzero((st_node == goal) & free)[0][0]))


def connection_turns(graph: Any, pts: np.ndarray, scale: np.ndarray, states: States,
                     mins: np.ndarray, maxs: np.ndarray, bounds: np.ndarray | None,
                     tol: float) -> Connections:
    """The :class:`Connections` of the graph: for every state at the tail of every
    directed connection, the corner and comeback circles of the turn onto it
    (:func:`half_turns`, §4.4 step 4) and whether its arcs stay clear (step 7 (ii),
    :func:`arcs_enter_boxes` and :func:`arcs_leave_bounds`, exact)."""
    edges = np.asarray(graph.edges, dtype=np.int64).reshape(-1, 2)
    n_edges = edges.shape[0]
    tail = np.concatenate([edges[:, 0], edges[:, 1]])
    head = np.concatenate([edges[:, 1], edges[:, 0]])
    true_len = np.concatenate([graph.lengths, graph.lengths]).astype(float)
    vec = pts[head] - pts[tail]
    unit_len = np.hypot(vec[:, 0], vec[:, 1])
    dirs = vec / np.where(unit_len > 0, unit_len, 1.0)[:, None]
    per_unit = np.hypot(dirs[:, 0] * scale[0], dirs[:, 1] * scale[1])  # true length / unit
    rows_per = states.count[tail]
    row_start = np.concatenate([[0], np.cumsum(rows_per)[:-1]])
    n_rows = int(rows_per.sum())
    row_edge = np.repeat(np.arange(2 * n_edges), rows_per)
    row_state = states.offset[tail[row_edge]] + (np.arange(n_rows) - row_start[row_edge])

    row_ok = np.ones(n_rows, dtype=bool)
    row_s = np.zeros(n_rows)
    row_len = np.zeros(n_rows)
    ht_rows = np.nonzero(~states.free[row_state])[0]
    ht = half_turns(pts[tail[row_edge[ht_rows]]], states.u[row_state[ht_rows]],
                    states.h[row_state[ht_rows]], dirs[row_edge[ht_rows]])
    ok = ht.valid & (ht.s <= unit_len[row_edge[ht_rows]] + tol)
    centers, a0, sweeps, senses = ht.arcs()
    check = np.concatenate([ok, ok])
    hits = np.zeros(2 * ht_rows.size, dtype=bool)
    sel = np.nonzero(check)[0]
    hits[sel] = (arcs_enter_boxes(centers[sel], 1.0, a0[sel], sweeps[sel], senses[sel],
                                  mins, maxs, tol)
                 | arcs_leave_bounds(centers[sel], 1.0, a0[sel], sweeps[sel], senses[sel],
                                     bounds, tol))
    ok &= ~hits[:ht_rows.size] & ~hits[ht_rows.size:]
    lengths = arc_lengths(scale, a0, sweeps, senses)
    row_ok[ht_rows] = ok
    row_s[ht_rows] = ht.s
    row_len[ht_rows] = lengths[:ht_rows.size] + lengths[ht_rows.size:]
    rev = np.concatenate([np.arange(n_edges, 2 * n_edges), np.arange(n_edges)])
    return Connections(tail=tail, head=head, rev=rev, true_len=true_len, unit_len=unit_len,
                       per_unit=per_unit, row_start=row_start, row_edge=row_edge,
                       turn_rows=ht_rows, turns=ht, ok=row_ok, s=row_s, arc_length=row_len)


def transitions(pts: np.ndarray, scale: np.ndarray, states: States, conns: Connections,
                tol: float) -> TurningGraph:
    """The :class:`TurningGraph`: every transition (state ``j`` at the tail) -> (state
    ``i`` at the head) along a connection, kept when feasible (§4.4 step 7: both half
    turns fit, (ii), and ``j``'s comeback point and ``i``'s leave point do not overlap on
    the connection, (i) and (iii)), with the true length of the smooth route along it as
    its cost (straight piece plus both half turns' arcs)."""
    ns, st_off, tail, head = states.count, states.offset, conns.tail, conns.head
    tr_from, tr_to, tr_out, tr_in, tr_edge = [], [], [], [], []
    for kj in range(int(ns.max(initial=0))):
        for ki in range(int(ns.max(initial=0))):
            e = np.nonzero((ns[tail] > kj) & (ns[head] > ki))[0]
            sj = st_off[tail[e]] + kj
            si = st_off[head[e]] + ki
            keep = (sj != states.goal) & (si != states.start)
            e, sj, si = e[keep], sj[keep], si[keep]
            out_row = conns.row_start[e] + kj
            fi = states.flip[si]
            in_row = conns.row_start[conns.rev[e]] + (fi - st_off[head[e]])
            tr_from.append(sj)
            tr_to.append(si)
            tr_out.append(out_row)
            tr_in.append(in_row)
            tr_edge.append(e)
    tr_from, tr_to, tr_out, tr_in, tr_edge = (np.concatenate(v) if v else np.zeros(0, int)
                                              for v in (tr_from, tr_to, tr_out, tr_in,
                                                        tr_edge))
    row_ok, row_s = conns.ok, conns.s
    feasible = (row_ok[tr_out] & row_ok[tr_in]
                & (row_s[tr_out] + row_s[tr_in] <= conns.unit_len[tr_edge] + tol))
    cost = (conns.arc_length[tr_out] + conns.arc_length[tr_in] + conns.true_len[tr_edge]
            - (row_s[tr_out] + row_s[tr_in]) * conns.per_unit[tr_edge])
    n_transitions = int(tr_from.size)
    f = np.nonzero(feasible)[0]
    # in-transitions of each state (the search runs backwards, from heads to tails)
    by_head = f[np.argsort(tr_to[f], kind="stable")]
    tr_from, tr_to, tr_out, tr_in, tr_edge, cost = (
        v[by_head] for v in (tr_from, tr_to, tr_out, tr_in, tr_edge, cost))
    ptr = np.searchsorted(tr_to, np.arange(states.node.size + 1))
    return TurningGraph(pts=pts, scale=scale, states=states, connections=conns, frm=tr_from,
                        to=tr_to, out_row=tr_out, in_row=tr_in, edge=tr_edge, cost=cost,
                        ptr=ptr, examined=n_transitions)


def search_states(tg: TurningGraph, field_: Any, shape: TurnShape) -> tuple[list[int], float]:
    """Phase 2 of :func:`turning_dijkstra`: §4.4 steps 1-8, Dijkstra's label-setting
    (:func:`~shovel.planning.coarse.search.dijkstra`) from the goal state over the
    feasible transitions reversed. The labels are costs-to-go and the predecessors of the
    reversed search are the successors towards the goal: returns the states from the
    start back to the goal and the smooth route's length. Raises :class:`NoPath` naming
    the turning limit."""
    try:
        back, smooth = dijkstra(tg.search, tg.states.goal, tg.states.start)
    except NoPath:
        raise NoPath(f"{field_.source}: no route can be followed with the "
                     f"{shape.describe()}: on every route some corner cannot be turned "
                     f"with it (its turning circles would enter an obstacle or leave the "
                     f"bounds, or two turns would overlap on a connection); a smaller "
                     f"turning limit may pass") from None
    return back, smooth


def route_of(tg: TurningGraph, graph: Any, back: list[int], smooth: float,
             shape: TurnShape) -> TurningRoute:
    """Phase 3 of :func:`turning_dijkstra`: the route of §4.4 step 8 from the chain of
    states the search found — the transitions between consecutive states (one per pair:
    one edge per node pair), the nodes they visit and the smooth route along them
    (docs/reference.md segments, :func:`_segments`)."""
    route_states = back[::-1]
    chain = []
    for a, b in zip(route_states[:-1], route_states[1:], strict=True):
        row = tg.ptr[b] + int(np.nonzero(tg.frm[tg.ptr[b]:tg.ptr[b + 1]] == a)[0][0])
        chain.append(row)
    conns = tg.connections
    nodes = [int(graph.start)] + [int(conns.head[tg.edge[t]]) for t in chain]
    waypoints = np.asarray(graph.points, dtype=float)[nodes]
    segments = _segments(chain, tg, shape)
    return TurningRoute(
        nodes=nodes, waypoints=waypoints,
        length=float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))),
        segments=segments, smooth_length=smooth, shape=shape, states=tg.states.node.size,
        transitions=tg.examined, feasible=int(tg.frm.size))


def _segments(chain: list[int], tg: TurningGraph, shape: TurnShape) -> list[dict]:
    """The smooth route of a chain of transitions as segment objects (docs/reference.md)."""
    conns, pts, scale = tg.connections, tg.pts, tg.scale
    tr_out, tr_in, tr_edge, tail, head = tg.out_row, tg.in_row, tg.edge, conns.tail, conns.head
    ht_rows, ht = conns.turn_rows, conns.turns
    where = np.full(conns.row_edge.size, -1, dtype=np.int64)
    where[ht_rows] = np.arange(ht_rows.size)
    pieces: list[tuple] = []   # ("line", P, Q) | ("arc", C, P, Q, sense, a0, sweep), unit plane

    def turn_arcs(row: int) -> list[tuple]:
        k = where[row]
        if k < 0:
            return []
        out = []
        c, c2 = ht.p[k], ht.comeback_center[k]
        p, t, e = ht.ref[k], ht.tangent[k], ht.comeback[k]
        kap = float(ht.sense[k])
        if ht.alpha[k] > 0:
            out.append(("arc", c, p, t, kap, float(ht.alpha[k])))
        if ht.beta[k] > 0:
            out.append(("arc", c2, t, e, -kap, float(ht.beta[k])))
        return out

    for t in chain:
        e = tr_edge[t]
        out_arcs = turn_arcs(int(tr_out[t]))
        in_arcs = [("arc", a[1], a[3], a[2], -a[4], a[5]) for a in turn_arcs(int(tr_in[t]))]
        in_arcs.reverse()
        a = out_arcs[-1][3] if out_arcs else pts[tail[e]]
        b = in_arcs[0][2] if in_arcs else pts[head[e]]
        pieces.extend(out_arcs)
        if np.hypot(*(b - a)) > 0:
            pieces.append(("line", a, b))
        pieces.extend(in_arcs)
    # the corner arcs before and after a node lie on one circle: join them
    merged: list[tuple] = []
    for pc in pieces:
        if (merged and pc[0] == "arc" and merged[-1][0] == "arc"
                and np.allclose(pc[1], merged[-1][1], atol=1e-12, rtol=0)
                and pc[4] == merged[-1][4] and merged[-1][5] + pc[5] < TWO_PI - 1e-9):
            prev = merged.pop()
            merged.append(("arc", prev[1], prev[2], pc[3], prev[4], prev[5] + pc[5]))
        else:
            merged.append(pc)
    segs = []
    for pc in merged:
        if pc[0] == "line":
            segs.append({"type": "line", "from": (pc[1] * scale).tolist(),
                         "to": (pc[2] * scale).tolist()})
        elif shape.kind == "circle":
            segs.append({"type": "arc", "center": (pc[1] * scale).tolist(),
                         "radius": float(scale[0]), "from": (pc[2] * scale).tolist(),
                         "to": (pc[3] * scale).tolist(), "ccw": bool(pc[4] > 0)})
        else:
            segs.append({"type": "ellipse_arc", "center": (pc[1] * scale).tolist(),
                         "semi_axes": [float(v) for v in scale],
                         "from": (pc[2] * scale).tolist(), "to": (pc[3] * scale).tolist(),
                         "ccw": bool(pc[4] > 0)})
    return segs


# ---------------------------------------------------------------------------------------
# the smooth route (2D and 3D): lengths, samples, exact clearance; drawing (2D)


def _arc_params(seg: dict) -> tuple[np.ndarray, np.ndarray, float, float, float]:
    """``(center, semi_axes, start angle, sweep, sense)`` of an arc or ellipse_arc segment,
    angles being parametric (those of the normalized plane's unit circle)."""
    c = np.asarray(seg["center"], dtype=float)
    ab = (np.asarray([seg["radius"]] * 2, dtype=float) if seg["type"] == "arc"
          else np.asarray(seg["semi_axes"], dtype=float))
    p = (np.asarray(seg["from"], dtype=float) - c) / ab
    q = (np.asarray(seg["to"], dtype=float) - c) / ab
    sense = 1.0 if seg["ccw"] else -1.0
    a0, a1 = math.atan2(p[1], p[0]), math.atan2(q[1], q[0])
    sweep = (sense * (a1 - a0)) % TWO_PI
    if sweep > TWO_PI - 1e-9:
        sweep = 0.0
    return c, ab, a0, sweep, sense


def segment_lengths(segments: list[dict]) -> np.ndarray:
    """True lengths of route segments (lines, circular arcs, elliptic arcs), 2D or 3D."""
    out = np.zeros(len(segments))
    for k, seg in enumerate(segments):
        if seg["type"] == "line":
            out[k] = math.dist(seg["from"], seg["to"])
        else:
            out[k] = space_of(len(seg["from"])).arc_length(seg)
    return out


def arc_segment_length(seg: dict) -> float:
    """True length of a plane arc or ellipse_arc segment."""
    _, ab, a0, sweep, sense = _arc_params(seg)
    return float(arc_lengths(ab, np.array([a0]), np.array([sweep]), np.array([sense]))[0])


def _points_along(seg: dict, dist: np.ndarray) -> np.ndarray:
    """Points of one segment at the given true arc-length distances from its start."""
    if seg["type"] == "line":
        p, q = np.asarray(seg["from"], dtype=float), np.asarray(seg["to"], dtype=float)
        n = math.dist(p, q)
        t = dist / n if n > 0 else np.zeros_like(dist)
        return p + t[:, None] * (q - p)
    c, ab, a0, sweep, sense = _arc_params(seg)
    total = arc_segment_length(seg)
    t = dist / total * sweep if total > 0 else np.zeros_like(dist)
    if ab[0] != ab[1]:
        # invert the elliptic arc length by Newton's method (speed between min and max ab)
        for _ in range(8):
            phi = a0 + sense * t
            err = arc_lengths(ab, np.full_like(t, a0), t, np.full_like(t, sense)) - dist
            speed = np.hypot(ab[0] * np.sin(phi), ab[1] * np.cos(phi))
            t = np.clip(t - err / speed, 0.0, sweep)
    phi = a0 + sense * t
    return c + np.stack([ab[0] * np.cos(phi), ab[1] * np.sin(phi)], axis=1)


def sample_route(segments: list[dict], spacing: float, dim: int | None = None) -> np.ndarray:
    """The smooth route sampled every ``spacing`` of arc length, start and end included.

    ``(K, dim)``; ``dim`` is the segments' (2 when there are none and it is not given).
    In the plane the points are at distances ``0, ds, 2 ds, ...`` along the whole route
    (true lengths, elliptic arcs inverted numerically), plus the route's last point
    (:func:`sample_plane_route`); in space the arcs are measured on a fine polyline
    (:func:`~shovel.planning.coarse.turning3d.sample_route_3d`).
    """
    spacing = float(spacing)
    if not math.isfinite(spacing) or spacing <= 0:
        raise InvalidConfig(f"sample spacing must be a finite number > 0, got {spacing!r}")
    if dim is None:
        dim = len(segments[0]["from"]) if segments else 2
    if not segments:
        return np.zeros((0, dim))
    return space_of(dim).sampler(segments, spacing)


def sample_distances(total: float, spacing: float) -> np.ndarray:
    """``0, ds, 2 ds, ...`` below ``total``: where a route of that length is sampled."""
    if total / spacing > 10_000_000:
        raise InvalidConfig(f"sample spacing {spacing:g} gives more than 10 million points "
                            f"on a route of length {total:g}")
    return np.arange(0.0, total, spacing)


def sample_plane_route(segments: list[dict], spacing: float) -> np.ndarray:
    """:func:`sample_route` in the plane (``segments`` not empty, ``spacing`` checked)."""
    lengths = segment_lengths(segments)
    at = sample_distances(float(lengths.sum()), spacing)
    ends = np.cumsum(lengths)
    which = np.minimum(np.searchsorted(ends, at, side="right"), len(segments) - 1)
    starts = ends - lengths
    out = np.empty((at.size + 1, 2))
    for k in np.unique(which).tolist():
        sel = np.nonzero(which == k)[0]
        out[sel] = _points_along(segments[k], np.clip(at[sel] - starts[k], 0, lengths[k]))
    out[-1] = segments[-1]["to"]
    return out


def route_enters_obstacles(segments: list[dict], field_: Any) -> np.ndarray:
    """For each segment of a smooth route, whether it enters an obstacle's interior or
    leaves the bounds — exact: lines by the visibility graph's segment test, arcs by the
    exact arc-versus-box tests of their dimension (in the plane :func:`arc_segments_enter`,
    in space :func:`~shovel.planning.coarse.turning3d.arc_segments_enter_3d`)."""
    from shovel.planning.coarse.visibility import segments_clear

    out = np.zeros(len(segments), dtype=bool)
    lines = [k for k, s in enumerate(segments) if s["type"] == "line"]
    if lines:
        p = np.array([segments[k]["from"] for k in lines], dtype=float)
        q = np.array([segments[k]["to"] for k in lines], dtype=float)
        out[lines] = ~segments_clear(p, q, field_)
    arcs = [k for k, s in enumerate(segments) if s["type"] != "line"]
    if arcs:
        out[arcs] = space_of(field_.dim).arcs_enter([segments[k] for k in arcs], field_)
    return out


def arc_segments_enter(arcs: list[dict], field_: Any) -> np.ndarray:
    """Whether each plane arc segment enters an obstacle or leaves the bounds:
    :func:`arcs_enter_boxes` and :func:`arcs_leave_bounds` in the plane scaled to make
    an elliptic arc a circle."""
    tol = 1e-9 * field_.scale()
    out = np.zeros(len(arcs), dtype=bool)
    for k, seg in enumerate(arcs):
        c, ab, a0, sweep, sense = _arc_params(seg)
        t = tol / float(ab.min())
        out[k] = bool(arcs_enter_boxes(c / ab, 1.0, a0, sweep, sense, field_.mins / ab,
                                       field_.maxs / ab, t)[0]
                      or arcs_leave_bounds(c / ab, 1.0, a0, sweep, sense,
                                           None if field_.bounds is None
                                           else field_.bounds / ab, t)[0])
    return out


def draw_smooth_route(ax: Any, segments: list[dict], color: str = "tab:red") -> None:
    """Draw the turning circles (dashed) and the smooth route (solid) on matplotlib axes."""
    from matplotlib.patches import Ellipse

    seen: set[tuple] = set()
    for seg in segments:
        if seg["type"] == "line":
            continue
        c, ab, *_ = _arc_params(seg)
        key = (round(float(c[0]), 12), round(float(c[1]), 12))
        if key in seen:
            continue
        seen.add(key)
        ax.add_patch(Ellipse(tuple(c), 2 * ab[0], 2 * ab[1], fill=False, ls="--", lw=0.6,
                             ec="0.45", zorder=2))
    if segments:
        dense = sample_route(segments, max(segment_lengths(segments).sum() / 2000, 1e-12))
        ax.plot(dense[:, 0], dense[:, 1], "-", color=color, lw=1.8, zorder=4,
                label="smooth route")
