"""The visibility graph of a 3D field of boxes: corners plus points along the edges.

Beyond the report (§8: "for mining purposes the planning should also be able to plan a
route through a 3D field"): the field spans the shovel's three axes and its obstacles are
axis-aligned boxes.

Why edge points
---------------
In the plane a shortest route among rectangles bends only at corners (§4.1). Among boxes
in space it bends on *edges*: the route over a wall goes straight over its top edge at
the point where the angle of arrival equals the angle of departure, which is almost never
a corner. The exact 3D problem is NP-hard in general (Canny and Reif, 1987), so the graph
here is the classic edge-subdivision approximation (Papadimitriou, 1985; Choi, Sellen and
Yap, 1994): its nodes are the start, the goal, every box corner and points along every
box edge, and its edges are the node pairs whose segment enters no obstacle.

Each edge (clipped to the bounds) of length ``L`` is cut into ``2**m`` equal pieces, the
fewest of length at most the spacing ``h`` (by default every edge into
:data:`DEFAULT_PIECES` pieces, a rule free of units). Dyadic cuts make the node sets
*nested*: halving ``h`` keeps every node and adds the midpoints, and every edge of the
coarse graph is an edge of the fine one (visibility and pruning are decided per pair), so
the route found can only get shorter.

The length error bound
----------------------
Let ``P*`` be a shortest route, of length ``L*``, with ``k`` bends in the interiors of box
edges (bends at corners cost nothing: corners are nodes). Move every such bend ``b_i``
along its edge to the nearest node ``b_i'``; the nodes on an edge are at most ``h`` apart,
so ``|b_i - b_i'| <= h / 2``. By the triangle inequality each of the two legs at ``b_i``
grows by at most ``|b_i - b_i'|``, so the moved route ``P'`` has length

    L(P') <= L* + sum_i 2 |b_i - b_i'| <= L* + k h.

When ``P'`` is a route of the graph (its legs are free and survive the pruning), the
route found, of length ``L_h``, satisfies

    L* <= L_h <= L* + k h,

the left inequality because every route of the graph is a free route. ``P'`` is free when
each leg of ``P*`` keeps more than ``h`` from every box it does not touch at its ends, and
at its ends touches only the boxes whose edges carry them: a leg wrapping round the edge
of a box ``B`` at ``b`` has, projected along the edge, the same image as the moved leg at
``b'`` (moving ``b`` along the edge does not move its projection), and that image does not
enter the projection of ``B`` — the moved leg does not enter ``B``. A leg lying in a face
and joining two parallel edges of it stays in the face. What the bound does *not* cover:
a leg that grazes another box (touches it without bending there) or lies in a face plane
and ends on an edge across that plane; moving its ends may make it enter the box, and the
graph then offers only a longer detour (or, if the only way is through such contacts, no
route at this spacing — a finer one may find it). See docs/field3d.md.

Exactness of the segment test
-----------------------------
Free space is the closure of what the boxes leave (DESIGN.md), so a segment is blocked
iff a piece of positive length lies in the interior of the *union* of the boxes.

* A segment that does not lie in a face plane of any box it touches can reach the union's
  interior only through open boxes (it meets every face plane in one point at most):
  Liang-Barsky clipping against the open boxes, with the length tolerance ``REL_TOL *
  field.scale()``, decides it; the boxes are tested in distance-ordered rounds (the 2D
  approach of the 2D module, :func:`_clear_by_pairs`).
* A segment lying in a face plane (a constant coordinate equal to a face coordinate of a
  box it touches) may run along a *seam*: between two boxes sharing a face, along the line
  where four boxes meet round a common edge, or between three boxes. It is cut at every
  point where it enters or leaves a closed box it touches; on each open piece the set of
  boxes containing the point, and the point's position in each (inside, on which face),
  is constant, so the orthant test of
  :func:`~shovel.planning.coarse.field.points_in_obstacles` at the piece's midpoint decides the
  whole piece exactly (:func:`runs_in_union_interior`). This handles every kind of seam,
  not only the face-overlap rectangle of two boxes.
* At a node the boxes containing it are decided by the signs of the direction alone
  (:func:`direction_blocked_3d`, 27 sign codes): the same orthant test on ``v + t d`` as
  ``t -> 0+``. This also gives the exact ε → 0 form of the report's ε-extension pruning
  (§4.1, fig. 4.2): an edge is dropped when its extension past an end other than the start
  or the goal enters the union's interior.

References
----------
C. H. Papadimitriou, "An algorithm for shortest-path motion in three dimensions",
Information Processing Letters 20 (1985) 259-263.
J. Choi, J. Sellen, C.-K. Yap, "Approximate Euclidean shortest path in 3-space",
Proc. 10th ACM Symposium on Computational Geometry (1994) 41-48.
J. Canny, J. Reif, "New lower bound techniques for robot motion planning problems",
Proc. 28th IEEE FOCS (1987) 49-60.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shovel.config.errors import InvalidField
from shovel.planning.coarse.field import Field, points_in_obstacles
from shovel.planning.coarse.visibility import (
    REL_TOL,
    VisibilityGraph,
    _expand_ranges,
    box_distances,
    points_in_bounds,
)

#: Pieces every box edge is cut into when no spacing is given ...
DEFAULT_PIECES = 4
#: ... halved (down to 1: corners only) while the edges would carry more points than this
#: (the pairs to test grow with the square of the node count).
DEFAULT_BUDGET = 4000
#: Most points the edges may carry: the pairs to test grow with the square of the node
#: count (10 000 nodes are 50 million pairs, minutes of work on two cores).
MAX_NODES = 10_000
#: Upper bound on (rows x columns) elements handled in one vectorized block.
_BLOCK_ELEMENTS = 1 << 21
#: Number of direction sign codes in 3D; ``code(-d) == N_CODES - 1 - code(d)``.
N_CODES = 27


@dataclass(frozen=True)
class Nodes3D:
    """Graph nodes: ``points[0]`` the start, ``points[1]`` the goal, then the free box
    corners and edge points. ``on_edge[i]`` marks points inside a box edge (not corners,
    not the start or the goal); ``spacing`` is the longest piece an edge was cut into
    (the ``h`` of the error bound), ``requested`` the spacing asked for (``None``: every
    edge in :data:`DEFAULT_PIECES` pieces, fewer in a large field), ``pieces`` the pieces
    of that default."""

    points: np.ndarray
    on_edge: np.ndarray
    spacing: float
    requested: float | None = None
    pieces: int = DEFAULT_PIECES

    def describe(self) -> str:
        """The spacing rule in words (for messages)."""
        if self.requested is None:
            if self.pieces == 1:
                return "corners only (a large field)"
            return f"each edge in {self.pieces} pieces, the longest {self.spacing:g}"
        if math.isinf(self.requested):
            return "corners only"
        return f"edge spacing {self.requested:g}"


def _containment_pairs(points: np.ndarray, mins: np.ndarray,
                       maxs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point index, box index) for every box whose closure contains the point."""
    pi, bi = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    step = max(1, _BLOCK_ELEMENTS // max(1, mins.shape[0]))
    for a in range(0, points.shape[0], step):
        p = points[a:a + step, None, :]
        r, c = np.nonzero(np.all((p >= mins[None]) & (p <= maxs[None]), axis=2))
        pi.append(r + a)
        bi.append(c)
    return np.concatenate(pi), np.concatenate(bi)


def _require_3d(field: Field) -> None:
    if field.dim != 3:
        raise InvalidField(f"{field.source}: expected a 3D field, this one is {field.dim}D")


def solid(field: Field) -> tuple[np.ndarray, np.ndarray]:
    """The boxes with an interior (a box flat on some axis never blocks anything)."""
    keep = np.all(field.maxs > field.mins, axis=1)
    return field.mins[keep], field.maxs[keep]


def check_spacing(spacing: float | None, field: Field) -> float | None:
    """The edge spacing asked for, validated: ``None`` (the default, every edge cut into
    :data:`DEFAULT_PIECES` pieces), a number > 0, or ``inf`` (corners only)."""
    if spacing is None:
        return None
    try:
        h = float(spacing)
    except (TypeError, ValueError):
        raise InvalidField(f"{field.source}: edge spacing must be a number, "
                           f"got {spacing!r}") from None
    if math.isnan(h) or h <= 0:
        raise InvalidField(f"{field.source}: edge spacing must be > 0 (inf: corners only), "
                           f"got {spacing!r}")
    return h


def edge_points(mins: np.ndarray, maxs: np.ndarray, bounds: np.ndarray | None,
                spacing: float | None,
                max_points: int = MAX_NODES) -> tuple[np.ndarray, float, int]:
    """Points along the 12 edges of every box, clipped to the bounds, dyadically spaced.

    Each edge piece within the bounds, of length ``L``, is cut into ``2**m`` equal pieces:
    the fewest with ``L / 2**m <= spacing``, or, when ``spacing`` is ``None``,
    :data:`DEFAULT_PIECES` (a rule free of units, fair to axes in different units; halved
    while the points would exceed :data:`DEFAULT_BUDGET`). The cut points and both ends
    (the box corners, or where the edge leaves the bounds) are returned, ``(P, 3)``,
    unsorted, possibly repeated, with the longest piece (the ``h`` of the error bound; 0
    without edges) and the default's pieces. Points are ``a (1 - t) + b t`` with
    ``t = i / 2**m``, so halving the spacing reproduces every point exactly (the node sets
    are nested).
    """
    if mins.shape[0] == 0:
        return np.zeros((0, 3)), 0.0, DEFAULT_PIECES
    starts, ends, axes = [], [], []
    for k in range(3):
        o1, o2 = [a for a in range(3) if a != k]
        for c1 in (mins, maxs):
            for c2 in (mins, maxs):
                a = np.empty_like(mins)
                a[:, o1], a[:, o2] = c1[:, o1], c2[:, o2]
                a[:, k] = mins[:, k]
                b = a.copy()
                b[:, k] = maxs[:, k]
                starts.append(a)
                ends.append(b)
                axes.append(np.full(mins.shape[0], k))
    a, b, axis = np.concatenate(starts), np.concatenate(ends), np.concatenate(axes)
    rows = np.arange(a.shape[0])
    if bounds is not None:
        lo_b, hi_b = bounds[0][axis], bounds[1][axis]
        a[rows, axis] = np.maximum(a[rows, axis], lo_b)
        b[rows, axis] = np.minimum(b[rows, axis], hi_b)
        inside = np.all((a >= bounds[0]) & (a <= bounds[1]) & (b >= bounds[0])
                        & (b <= bounds[1]), axis=1) & (a[rows, axis] <= b[rows, axis])
        a, b, axis = a[inside], b[inside], axis[inside]
    length = b[np.arange(a.shape[0]), axis] - a[np.arange(a.shape[0]), axis]
    default = DEFAULT_PIECES
    while default > 1 and length.size * (default + 1) > DEFAULT_BUDGET:
        default //= 2
    if spacing is None:
        pieces = np.full(length.shape, float(default))
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = length / spacing
        m = np.where(ratio > 1, np.ceil(np.log2(np.maximum(ratio, 1.0))), 0.0)
        pieces = np.power(2.0, np.minimum(m, 60.0))
        # log2 may round: make sure L / pieces <= spacing
        pieces = np.where(length / pieces > spacing, pieces * 2, pieces)
    total = float(np.sum(pieces + 1))
    if total > max_points:
        what = "its corners" if spacing is None else f"edge spacing {spacing:g}"
        cure = "use fewer boxes" if spacing is None or math.isinf(spacing) else \
            "use a larger --edge-spacing"
        raise InvalidField(f"{what} put {total:.0f} points on the box edges, more than the "
                           f"limit of {max_points} (the pairs to test grow with its "
                           f"square); {cure}")
    pieces = pieces.astype(np.int64)
    longest = float(np.max(length / pieces)) if length.size else 0.0
    owner, i = _expand_ranges(np.zeros_like(pieces), pieces + 1)
    t = (i / pieces[owner])[:, None]
    return a[owner] * (1.0 - t) + b[owner] * t, longest, default


def graph_nodes_3d(field: Field, start: np.ndarray, goal: np.ndarray,
                   spacing: float | None = None) -> Nodes3D:
    """Nodes of the 3D graph: start, goal, then the distinct box corners and edge points
    that lie within the closed bounds and in no obstacle's interior (union semantics)."""
    _require_3d(field)
    h = check_spacing(spacing, field)
    lo, hi = solid(field)
    pts, longest, default = edge_points(lo, hi, field.bounds, h)
    pts = np.unique(pts, axis=0) if pts.size else pts.reshape(0, 3)
    pts = pts[points_in_bounds(field, pts)]
    free = np.ones(pts.shape[0], dtype=bool)
    step = max(1, _BLOCK_ELEMENTS // max(1, lo.shape[0]))
    for a in range(0, pts.shape[0], step):
        free[a:a + step] = ~points_in_obstacles(lo, hi, pts[a:a + step])
    pts = pts[free]
    # a point is a corner when it is a corner of some box; else it lies inside an edge
    corner = np.zeros(pts.shape[0], dtype=bool)
    if pts.shape[0]:
        for a in range(0, pts.shape[0], step):
            p = pts[a:a + step, None, :]
            at_face = (p == lo[None]) | (p == hi[None])
            corner[a:a + step] = np.all(at_face, axis=2).any(axis=1)
    points = np.concatenate([np.asarray(start, float)[None], np.asarray(goal, float)[None],
                             pts])
    return Nodes3D(points=points, on_edge=np.concatenate([[False, False], ~corner]),
                   spacing=longest, requested=h, pieces=default)


# ---------------------------------------------------------------------------------------
# directions at a node


def direction_code_3d(d: np.ndarray) -> np.ndarray:
    """Index ``0..26`` of the sign pattern of 3D directions ``d`` (``26 - code`` for
    ``-d``)."""
    s = np.sign(d).astype(np.int64) + 1
    return s[..., 0] * 9 + s[..., 1] * 3 + s[..., 2]


def _required_masks() -> np.ndarray:
    """``(27, 8)`` bit masks: what a box containing the node must satisfy to cover orthant
    ``o`` around ``v + t d`` (``t -> 0+``) for sign code ``c``.

    Per axis ``k`` bit ``2k`` means the box reaches below the node (``v_k > lo_k``), bit
    ``2k + 1`` above it (``v_k < hi_k``). Moving with sign + along ``k`` the point is covered
    on both sides of it by a box reaching above ``v``; with sign - by a box reaching below;
    with sign 0 a box must reach to the side ``o_k`` of the orthant.
    """
    req = np.zeros((N_CODES, 8), dtype=np.int64)
    for c in range(N_CODES):
        signs = (c // 9 - 1, (c // 3) % 3 - 1, c % 3 - 1)
        for o in range(8):
            mask = 0
            for k in range(3):
                up = signs[k] > 0 or (signs[k] == 0 and (o >> k) & 1)
                mask |= 1 << (2 * k + (1 if up else 0))
            req[c, o] = mask
    return req


_REQUIRED = _required_masks()


def direction_blocked_3d(points: np.ndarray, mins: np.ndarray,
                         maxs: np.ndarray) -> np.ndarray:
    """For each point and direction sign code, whether a segment leaving the point in such
    a direction runs into the interior of the union of boxes at once.

    Only boxes whose closure contains the point matter, and for them the answer depends on
    the signs of the direction's components only: ``v + t d`` for small ``t > 0`` lies in
    the union's interior iff every one of the 8 orthants around it is covered by one of
    those boxes (the orthant test of :func:`~shovel.planning.coarse.field.points_in_obstacles`,
    taken to the limit). Seams through the point — two boxes sharing a face, four round a
    common edge — come out of the same test. The exact ε → 0 form of the report's
    ε-extension test (§4.1, fig. 4.2).

    Returns
    -------
    (N, 27) bool, indexed by :func:`direction_code_3d`.
    """
    n_pts = points.shape[0]
    table = np.zeros((n_pts, N_CODES), dtype=bool)
    pi, bi = _containment_pairs(points, mins, maxs)
    if not pi.size:
        return table
    v, lo, hi = points[pi], mins[bi], maxs[bi]
    bits = ((v > lo).astype(np.int64) << (2 * np.arange(3))).sum(axis=1) \
        + ((v < hi).astype(np.int64) << (2 * np.arange(3) + 1)).sum(axis=1)
    order = np.argsort(pi, kind="stable")
    pi, bits = pi[order], bits[order]
    first = np.concatenate([[0], np.nonzero(np.diff(pi))[0] + 1])
    # covered[pair, c, o] -> any over the pairs of a point -> all over the orthants
    for c in range(N_CODES):
        req = _REQUIRED[c]
        cov = (bits[:, None] & req[None, :]) == req[None, :]          # (pairs, 8)
        per_point = np.logical_or.reduceat(cov, first, axis=0)        # (points hit, 8)
        table[pi[first], c] = per_point.all(axis=1)
    return table


# ---------------------------------------------------------------------------------------
# segments


def _closed_clip(p: np.ndarray, d: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parameters ``[t0, t1]`` (within ``[0, 1]``) where ``p + t d`` lies in the closed box;
    ``t0 > t1`` when it does not meet it. Row-matched arrays ``(M, 3)``."""
    zero = d == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - p) * inv
        t2 = (hi - p) * inv
    t_lo = np.where(zero, np.where((lo <= p) & (p <= hi), -np.inf, np.inf),
                    np.minimum(t1, t2))
    t_hi = np.where(zero, np.where((lo <= p) & (p <= hi), np.inf, -np.inf),
                    np.maximum(t1, t2))
    return np.maximum(t_lo.max(axis=1), 0.0), np.minimum(t_hi.min(axis=1), 1.0)


def _in_face_candidates(p: np.ndarray, q: np.ndarray, mins: np.ndarray,
                        maxs: np.ndarray) -> np.ndarray:
    """Whether each segment lies in a face plane of a box whose closure it meets (then it
    may run along a seam without entering any open box)."""
    m = p.shape[0]
    out = np.zeros(m, dtype=bool)
    d = q - p
    for k in range(3):
        cand = np.nonzero(d[:, k] == 0)[0]
        if not cand.size:
            continue
        for faces in (mins, maxs):
            order = np.argsort(faces[:, k], kind="stable")
            coord = faces[order, k]
            c = p[cand, k]
            owner, pos = _expand_ranges(np.searchsorted(coord, c, side="left"),
                                        np.searchsorted(coord, c, side="right"))
            if not owner.size:
                continue
            seg, box = cand[owner], order[pos]
            t0, t1 = _closed_clip(p[seg], d[seg], mins[box], maxs[box])
            out[seg[t0 <= t1]] = True
    return out


def runs_in_union_interior(p: np.ndarray, q: np.ndarray, mins: np.ndarray,
                           maxs: np.ndarray, tol: float) -> np.ndarray:
    """Whether each segment has a piece longer than ``tol`` in the interior of the union of
    the closed boxes — exact, for any segment (used for those lying in face planes).

    The segment is cut at every parameter where it enters or leaves a closed box it meets;
    on each open piece the boxes containing the point and the point's position in each of
    them do not change (a coordinate that varies is strictly inside a box's extent between
    the cuts), so the orthant test at the piece's midpoint decides the whole piece. Only
    the (segment, box) pairs that meet are expanded: vectorized over pairs and pieces.
    """
    m = p.shape[0]
    out = np.zeros(m, dtype=bool)
    if m == 0 or mins.shape[0] == 0:
        return out
    d = q - p
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    n = mins.shape[0]
    seg_parts, box_parts, t0_parts, t1_parts = [], [], [], []
    rows = max(1, _BLOCK_ELEMENTS // n)
    lo_seg, hi_seg = np.minimum(p, q), np.maximum(p, q)
    for a in range(0, m, rows):
        sl = slice(a, min(m, a + rows))
        # only the pairs whose bounding boxes meet can meet
        s, b = np.nonzero(np.all((lo_seg[sl, None, :] <= maxs[None])
                                 & (hi_seg[sl, None, :] >= mins[None]), axis=2))
        s = s + a
        t0, t1 = _closed_clip(p[s], d[s], mins[b], maxs[b])
        meet = t0 <= t1
        seg_parts.append(s[meet])
        box_parts.append(b[meet])
        t0_parts.append(t0[meet])
        t1_parts.append(t1[meet])
    seg, box = np.concatenate(seg_parts), np.concatenate(box_parts)
    if not seg.size:
        return out
    t0, t1 = np.concatenate(t0_parts), np.concatenate(t1_parts)
    # cuts: 0 and 1 of every segment met by a box, and the pairs' clip ends
    segs_met = np.unique(seg)
    cut_seg = np.concatenate([segs_met, segs_met, seg, seg])
    cut_t = np.concatenate([np.zeros(segs_met.size), np.ones(segs_met.size), t0, t1])
    order = np.lexsort((cut_t, cut_seg))
    cut_seg, cut_t = cut_seg[order], cut_t[order]
    same = cut_seg[1:] == cut_seg[:-1]
    piece = np.nonzero(same & ((cut_t[1:] - cut_t[:-1]) * length[cut_seg[1:]] > tol))[0]
    if not piece.size:
        return out
    piece_seg = cut_seg[piece]
    mid_t = 0.5 * (cut_t[piece] + cut_t[piece + 1])
    mid = p[piece_seg] + mid_t[:, None] * d[piece_seg]
    # the boxes met by each piece's segment: pairs grouped by segment
    by_seg = np.argsort(seg, kind="stable")
    seg_sorted, box_sorted = seg[by_seg], box[by_seg]
    left = np.searchsorted(seg_sorted, piece_seg, side="left")
    right = np.searchsorted(seg_sorted, piece_seg, side="right")
    owner, pos = _expand_ranges(left, right)
    x, lo, hi = mid[owner], mins[box_sorted[pos]], maxs[box_sorted[pos]]
    contains = np.all((x >= lo) & (x <= hi), axis=1)
    above, below = x < hi, x > lo
    cover = np.zeros(owner.size, dtype=np.int64)
    for o in range(8):
        ok = contains.copy()
        for k in range(3):
            ok &= above[:, k] if (o >> k) & 1 else below[:, k]
        cover |= ok.astype(np.int64) << o
    starts = np.concatenate([[0], np.nonzero(np.diff(owner))[0] + 1])
    interior = np.bitwise_or.reduceat(cover, starts) == 255
    out[piece_seg[owner[starts][interior]]] = True
    return out


def segments_clear_3d(p: np.ndarray, q: np.ndarray, field: Field,
                      check_bounds: bool = True) -> np.ndarray:
    """Whether each segment ``p[i] -> q[i]`` enters no obstacle interior (and stays in the
    bounds) in a 3D field.

    Exact up to the length tolerance ``REL_TOL * field.scale()`` (module docstring):
    running along an edge or a face, or through a corner, is allowed; running along a seam
    (two boxes sharing a face, or four round an edge) is not.

    Parameters
    ----------
    p, q : (M, 3) segment ends.
    field : the obstacle field.
    check_bounds : also require both ends within the closed bounds (then the whole
        segment is, the bounds being convex).

    Returns
    -------
    (M,) bool.
    """
    _require_3d(field)
    p = np.atleast_2d(np.asarray(p, dtype=float))
    q = np.atleast_2d(np.asarray(q, dtype=float))
    tol = REL_TOL * field.scale()
    ok = np.ones(p.shape[0], dtype=bool)
    if check_bounds:
        ok &= points_in_bounds(field, p) & points_in_bounds(field, q)
    mins, maxs = solid(field)
    if mins.shape[0] == 0:
        return ok
    point = np.nonzero(ok & np.all(p == q, axis=1))[0]
    if point.size:
        ok[point] = ~points_in_obstacles(mins, maxs, p[point])
    idx = np.nonzero(ok)[0]
    ok[idx] = _clear_sorted(p[idx], q[idx], mins, maxs, tol)
    return ok


def _clear_sorted(p: np.ndarray, q: np.ndarray, mins: np.ndarray, maxs: np.ndarray,
                  tol: float) -> np.ndarray:
    """Open-box rounds (boxes by distance from each segment's start), then the exact seam
    test for the segments that lie in a face plane."""
    ok = np.ones(p.shape[0], dtype=bool)
    n = mins.shape[0]
    rows = max(1, _BLOCK_ELEMENTS // n)
    for a in range(0, p.shape[0], rows):
        sl = slice(a, a + rows)
        pa, qa = p[sl], q[sl]
        dist = box_distances(pa, mins, maxs)
        order = np.argsort(dist, axis=1)
        dist_sorted = np.take_along_axis(dist, order, axis=1)
        ptr = np.arange(pa.shape[0]) * n
        ok[sl] = _clear_by_pairs(pa, qa, ptr, ptr + n, order.ravel(), dist_sorted.ravel(),
                                 mins, maxs, tol)
    flat = np.nonzero(ok)[0]
    flat = flat[_in_face_candidates(p[flat], q[flat], mins, maxs)]
    if flat.size:
        ok[flat] = ~runs_in_union_interior(p[flat], q[flat], mins, maxs, tol)
    return ok


# ---------------------------------------------------------------------------------------
# the graph


def visibility_graph_3d(field: Field, start: np.ndarray, goal: np.ndarray,
                        spacing: float | None = None, prune: bool = True,
                        eps: float | None = None, keep_unpruned: bool = False,
                        count_unpruned: bool = True) -> tuple[VisibilityGraph, Nodes3D]:
    """The 3D visibility graph over box corners and edge points (module docstring).

    Parameters
    ----------
    field : a 3D field (already grown by any margin); start and goal must be free.
    start, goal : (3,) points.
    spacing : the edge spacing ``h`` (:func:`edge_points`); ``None`` cuts every edge in
        :data:`DEFAULT_PIECES` pieces, ``inf`` keeps the corners only.
    prune : drop the edges whose extension past an end other than the start or the goal
        enters an obstacle (§4.1, fig. 4.2; such an edge is on no shortest route).
    eps : ``None`` decides the limit ε → 0 exactly (:func:`direction_blocked_3d`); a number
        extends each edge by ``eps`` and tests the extension like any segment (the
        report's literal rule).
    keep_unpruned : also keep the edges before pruning (plots).
    count_unpruned : test every pair, so that ``edges_unpruned`` is exact; if False (and
        not ``keep_unpruned``) only the pairs that survive pruning are tested and
        ``edges_unpruned`` is -1.

    Returns
    -------
    (VisibilityGraph, Nodes3D)
    """
    _require_3d(field)
    nodes = graph_nodes_3d(field, start, goal, spacing)
    points = nodes.points
    n_pts = points.shape[0]
    tol = REL_TOL * field.scale()
    mins, maxs = solid(field)
    n_box = mins.shape[0]
    blocked = direction_blocked_3d(points, mins, maxs)
    bits = (blocked.astype(np.int64) << np.arange(N_CODES, dtype=np.int64)).sum(axis=1)
    terminal = np.zeros(n_pts, dtype=bool)
    terminal[:2] = True
    exact_prune = prune and eps is None
    test_all = count_unpruned or keep_unpruned or not exact_prune
    line_next = _next_on_lines(points)

    edges_all, kept_all = [], []
    rows_per_block = max(1, min(_BLOCK_ELEMENTS // max(1, n_pts),
                                (1 << 22) // max(1, n_box)))
    for a in range(0, n_pts - 1, rows_per_block):
        b = min(n_pts - 1, a + rows_per_block)
        pi, pj = points[a:b, None, :], points[None, a + 1:, :]
        code = direction_code_3d(pj - pi)
        back = N_CODES - 1 - code
        bi, bj = bits[a:b, None], bits[None, a + 1:]
        upper = np.arange(n_pts - a - 1)[None, :] >= np.arange(b - a)[:, None]
        cand = upper & ((bi >> code) & 1 == 0) & ((bj >> back) & 1 == 0)
        keep = (terminal[a:b, None] | ((bi >> back) & 1 == 0)) \
            & (terminal[None, a + 1:] | ((bj >> code) & 1 == 0))
        if not test_all:
            cand &= keep
        r, c = np.nonzero(cand)
        i, j, keep = a + r, a + 1 + c, keep[r, c]
        consecutive = _consecutive_on_lines(i, j, code[r, c], line_next)
        i, j, keep, r = i[consecutive], j[consecutive], keep[consecutive], r[consecutive]
        if not i.size:
            continue
        vis = np.ones(i.size, dtype=bool)
        if n_box:
            index = _direction_index(points[a:b], mins, maxs)
            vis = _clear_from_sources_3d(points[i], points[j], r, index, mins, maxs, tol)
            flat = np.nonzero(vis)[0]
            flat = flat[_in_face_candidates(points[i[flat]], points[j[flat]], mins, maxs)]
            if flat.size:
                vis[flat] = ~runs_in_union_interior(points[i[flat]], points[j[flat]],
                                                    mins, maxs, tol)
        edges_all.append(np.stack([i[vis], j[vis]], axis=1))
        kept_all.append(keep[vis])
    edges = np.concatenate(edges_all) if edges_all else np.zeros((0, 2), np.int64)
    kept = np.concatenate(kept_all) if kept_all else np.zeros(0, bool)

    if prune and eps is not None:
        kept = _keep_by_extension_3d(field, points, edges, terminal, float(eps))
    unpruned = edges if keep_unpruned else None
    n_unpruned = int(edges.shape[0]) if test_all else -1
    if prune:
        edges = edges[kept]
    d = points[edges[:, 1]] - points[edges[:, 0]]
    lengths = np.sqrt(np.einsum("ij,ij->i", d, d))
    graph = VisibilityGraph(points=points, edges=edges.astype(np.int64), lengths=lengths,
                            start=0, goal=1, edges_unpruned=n_unpruned, unpruned=unpruned,
                            pruned=prune)
    return graph, nodes


@dataclass(frozen=True)
class _DirectionIndex:
    """Boxes around a block of source nodes, bucketed by the directions they cover.

    Directions are binned on the six faces of a cube (the face of the largest component,
    then a ``CUBE_BINS x CUBE_BINS`` grid of the other two components divided by it).
    Group ``g = s * n_bins + bin`` lists, by increasing distance from source ``s``, the
    boxes that may be hit in that bin: ``members[start[g]:end[g]]``, ``member_dist``
    their distances, ``near_first[g]`` the nearest. Boxes touching a source are left out
    (:func:`direction_blocked_3d` decides them: a segment leaving a point of a convex box's
    closure enters the box at once or never).
    """

    start: np.ndarray
    end: np.ndarray
    members: np.ndarray
    member_dist: np.ndarray
    near_first: np.ndarray


#: Grid of direction bins on each face of the cube (6 * CUBE_BINS**2 bins a source).
CUBE_BINS = 16
#: Margin (in face coordinates, which lie in [-1, 1]) by which each box's range of bins is
#: widened: far above the rounding of the divisions, so the membership stays conservative.
_BIN_MARGIN = 1e-7


def _face_coordinates(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cube face ``0..5`` (``2k`` for ``+e_k``, ``2k + 1`` for ``-e_k``, ``k`` the axis of
    the largest ``|d_k|``) and the face coordinates ``d_a / |d_k|``, ``d_b / |d_k|``."""
    k = np.argmax(np.abs(d), axis=1)
    rows = np.arange(d.shape[0])
    dk = d[rows, k]
    a, b = (k + 1) % 3, (k + 2) % 3
    with np.errstate(divide="ignore", invalid="ignore"):
        u = d[rows, a] / np.abs(dk)
        v = d[rows, b] / np.abs(dk)
    face = 2 * k + (dk < 0)
    return face, np.nan_to_num(u), np.nan_to_num(v)


def _bin_of(u: np.ndarray) -> np.ndarray:
    u = np.clip(np.floor((u + 1.0) * (0.5 * CUBE_BINS)), 0, CUBE_BINS - 1)
    return np.nan_to_num(u).astype(np.int64)


def _direction_index(sources: np.ndarray, mins: np.ndarray,
                     maxs: np.ndarray) -> _DirectionIndex:
    """Build the :class:`_DirectionIndex` of ``sources`` (R, 3).

    For a cube face of axis ``k`` and sign ``s`` a box covers the directions whose face
    coordinates ``u = x_a / w``, ``v = x_b / w`` (``w = s x_k > 0``) it reaches; over the
    box ``w`` ranges in ``[m, M]`` and ``x_a`` in ``[a0, a1]``, so ``u`` ranges in
    ``[a0 / (M if a0 >= 0 else m), a1 / (m if a1 > 0 else M)]`` (unbounded when ``m = 0``),
    clipped to the face — a conservative rectangle of bins.
    """
    n_src = sources.shape[0]
    nb2 = CUBE_BINS * CUBE_BINS
    n_bins = 6 * nb2
    lo = mins[None, :, :] - sources[:, None, :]          # (R, n, 3)
    hi = maxs[None, :, :] - sources[:, None, :]
    gap = np.maximum(np.maximum(lo, -hi), 0.0)
    dist = np.sqrt(np.einsum("ijk,ijk->ij", gap, gap))
    src_all, box_all, bin_all = [], [], []
    for k in range(3):
        a, b = (k + 1) % 3, (k + 2) % 3
        for sign in (1.0, -1.0):
            face = 2 * k + (sign < 0)
            w_lo = np.minimum(sign * lo[..., k], sign * hi[..., k])
            w_hi = np.maximum(sign * lo[..., k], sign * hi[..., k])
            m, big = np.maximum(w_lo, 0.0), w_hi
            reach = (big > 0) & (dist > 0)
            ranges = []
            for c in (a, b):
                c0, c1 = lo[..., c], hi[..., c]
                with np.errstate(divide="ignore", invalid="ignore"):
                    u0 = np.where(c0 >= 0, c0 / big, np.where(m > 0, c0 / m, -np.inf))
                    u1 = np.where(c1 > 0, np.where(m > 0, c1 / m, np.inf), c1 / big)
                reach &= (u0 <= 1.0 + _BIN_MARGIN) & (u1 >= -1.0 - _BIN_MARGIN)
                ranges.append((_bin_of(np.maximum(u0, -2.0) - _BIN_MARGIN),
                               _bin_of(np.minimum(u1, 2.0) + _BIN_MARGIN)))
            s_idx, b_idx = np.nonzero(reach)
            if not s_idx.size:
                continue
            (ua, ub), (va, vb) = ((r0[s_idx, b_idx], r1[s_idx, b_idx]) for r0, r1 in ranges)
            nu, nv = ub - ua + 1, vb - va + 1
            owner, cell = _expand_ranges(np.zeros_like(nu), nu * nv)
            iu = ua[owner] + cell // nv[owner]
            iv = va[owner] + cell % nv[owner]
            src_all.append(s_idx[owner])
            box_all.append(b_idx[owner])
            bin_all.append(face * nb2 + iu * CUBE_BINS + iv)
    n_groups = n_src * n_bins
    if not src_all:
        empty = np.zeros(n_groups, dtype=np.int64)
        return _DirectionIndex(empty, empty, np.zeros(0, np.int64), np.zeros(0),
                               np.full(n_groups, np.inf))
    src, box, bins = (np.concatenate(v) for v in (src_all, box_all, bin_all))
    key = src * n_bins + bins
    member_dist = dist[src, box]
    order = np.lexsort((member_dist, key))
    key, box, member_dist = key[order], box[order], member_dist[order]
    counts = np.bincount(key, minlength=n_groups)
    end = np.cumsum(counts)
    start = end - counts
    near_first = np.full(n_groups, np.inf)
    full = counts > 0
    near_first[full] = member_dist[start[full]]
    return _DirectionIndex(start, end, box, member_dist, near_first)


def _clear_from_sources_3d(p: np.ndarray, q: np.ndarray, src_local: np.ndarray,
                           index: _DirectionIndex, mins: np.ndarray, maxs: np.ndarray,
                           tol: float) -> np.ndarray:
    """Whether segments from the indexed sources enter none of the open boxes not touching
    their source: clear at once when the segment ends before the nearest box of its
    direction bin, else tested in distance-ordered rounds against that bin's boxes."""
    d = q - p
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    face, u, v = _face_coordinates(d)
    g = src_local * (6 * CUBE_BINS * CUBE_BINS) + face * CUBE_BINS * CUBE_BINS \
        + _bin_of(u) * CUBE_BINS + _bin_of(v)
    clear = (length == 0) | (index.near_first[g] > length + tol)
    rest = np.nonzero(~clear)[0]
    clear[rest] = _clear_by_pairs(p[rest], q[rest], index.start[g[rest]],
                                  index.end[g[rest]], index.members, index.member_dist,
                                  mins, maxs, tol)
    return clear


def pairs_enter_open_boxes(p: np.ndarray, d: np.ndarray, length: np.ndarray,
                           lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    """Liang-Barsky clipping of row-matched (segment, box) pairs against the open boxes:
    whether ``p + t d``, ``t in [0, 1]``, runs inside box ``[lo, hi]`` (``lo < hi`` on every
    axis) for a length above ``tol``. ``(P, 3)`` arrays in, ``(P,)`` bool out.

    A zero component of ``d`` gives infinite parameters (or NaN when ``p`` lies on the
    box's face plane); ``fmin``/``fmax`` skip the NaN, so the slab of that axis is
    ``(-inf, inf)`` strictly inside it and empty on or outside its planes — the same
    exact decision as :func:`~shovel.planning.coarse.visibility._enters_open_boxes`.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - p) * inv
        t2 = (hi - p) * inv
    t_lo = np.fmin(t1, t2)
    t_hi = np.fmax(t1, t2)
    t_in = np.maximum(np.maximum(t_lo[:, 0], t_lo[:, 1]), np.maximum(t_lo[:, 2], 0.0))
    t_out = np.minimum(np.minimum(t_hi[:, 0], t_hi[:, 1]), np.minimum(t_hi[:, 2], 1.0))
    with np.errstate(invalid="ignore"):
        return (t_out - t_in) * length > tol


#: Boxes per segment tested in the first round of :func:`_clear_by_pairs`.
FIRST_PAIRS = 4


def _clear_by_pairs(p: np.ndarray, q: np.ndarray, ptr: np.ndarray, end: np.ndarray,
                    members: np.ndarray, member_dist: np.ndarray, mins: np.ndarray,
                    maxs: np.ndarray, tol: float) -> np.ndarray:
    """Whether each segment ``p -> q`` enters none of the open boxes
    ``members[ptr:end]`` (listed by increasing distance ``member_dist`` from ``p``).

    Like the 2D module's distance-ordered rounds, but on flat (segment, box)
    pairs without padding: the first round tests each segment's nearest
    :data:`FIRST_PAIRS` boxes, the second all the rest that are not farther from ``p``
    than the segment is long (no farther box can reach it).
    """
    m = p.shape[0]
    clear = np.ones(m, dtype=bool)
    if m == 0:
        return clear
    d = q - p
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    active = np.arange(m)
    ptr = ptr.astype(np.int64)
    end = end.astype(np.int64)
    for take in (FIRST_PAIRS, None):
        a_ptr, a_end = ptr[active], end[active]
        stop = a_end if take is None else np.minimum(a_end, a_ptr + take)
        hit = np.zeros(active.size, dtype=bool)
        chunk = max(1, _BLOCK_ELEMENTS // max(1, FIRST_PAIRS if take else 64))
        for c0 in range(0, active.size, chunk):
            sl = slice(c0, c0 + chunk)
            owner, pos = _expand_ranges(a_ptr[sl], stop[sl])
            seg = active[sl][owner]
            near = member_dist[pos] <= length[seg] + tol
            owner, pos, seg = owner[near], pos[near], seg[near]
            box = members[pos]
            enters = pairs_enter_open_boxes(p[seg], d[seg], length[seg], mins[box],
                                            maxs[box], tol)
            hit[c0 + owner[enters]] = True
        clear[active[hit]] = False
        if take is None:
            break
        more = ~hit & (stop < a_end)
        more[more] &= member_dist[np.minimum(stop[more], member_dist.size - 1)] \
            <= length[active[more]] + tol
        ptr[active] = stop
        active = active[more]
        if not active.size:
            break
    return clear


#: Sign codes of the directions along one axis only: ``_AXIS_CODE[k]`` is ``+e_k``.
_AXIS_CODE = (9 * 2 + 3 + 1, 9 + 3 * 2 + 1, 9 + 3 + 2)


def _next_on_lines(points: np.ndarray) -> np.ndarray:
    """``(3, N)``: for each axis ``k`` and node, the next node along ``+e_k`` on the same
    axis-parallel line (equal other coordinates), or -1."""
    n = points.shape[0]
    out = np.full((3, n), -1, dtype=np.int64)
    for k in range(3):
        o1, o2 = [a for a in range(3) if a != k]
        order = np.lexsort((points[:, k], points[:, o2], points[:, o1]))
        p = points[order]
        same = (p[1:, o1] == p[:-1, o1]) & (p[1:, o2] == p[:-1, o2])
        out[k, order[:-1][same]] = order[1:][same]
    return out


def _consecutive_on_lines(i: np.ndarray, j: np.ndarray, code: np.ndarray,
                          line_next: np.ndarray) -> np.ndarray:
    """Drop the axis-parallel pairs with another node between them: the route through
    that node has the same length, and its two pieces are edges whenever the pair is
    (they are parts of a free segment, and their extensions run along it)."""
    keep = np.ones(i.size, dtype=bool)
    for k, plus in enumerate(_AXIS_CODE):
        minus = N_CODES - 1 - plus
        along = np.nonzero(code == plus)[0]
        keep[along] = line_next[k, i[along]] == j[along]
        along = np.nonzero(code == minus)[0]
        keep[along] = line_next[k, j[along]] == i[along]
    return keep


def _keep_by_extension_3d(field: Field, points: np.ndarray, edges: np.ndarray,
                          terminal: np.ndarray, eps: float) -> np.ndarray:
    """The report's literal pruning: extend each edge by ``eps`` past each non-terminal
    end and keep it when neither extension enters an obstacle."""
    if not eps > 0:
        raise ValueError("eps must be > 0")
    keep = np.ones(edges.shape[0], dtype=bool)
    for end, other in ((0, 1), (1, 0)):
        e = np.nonzero(~terminal[edges[:, end]])[0]
        v, w = points[edges[e, end]], points[edges[e, other]]
        u = v - w
        norm = np.linalg.norm(u, axis=1)
        nz = norm > 0
        u = u[nz] / norm[nz, None]
        keep[e[nz]] &= segments_clear_3d(v[nz], v[nz] + eps * u, field, check_bounds=False)
    return keep
