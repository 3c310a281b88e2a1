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
The segment test and the graph's skeleton are the plane's
(:func:`~shovel.planning.coarse.visibility.segments_clear`,
:func:`~shovel.planning.coarse.visibility.visibility_graph`); this module gives them the
space's pieces (:data:`SPACE`): the edge points as nodes, the direction index on the faces
of a cube, and the seams of space.

Free space is the closure of what the boxes leave (docs/reference.md), so a segment is blocked
iff a piece of positive length lies in the interior of the *union* of the boxes.

* A segment that does not lie in a face plane of any box it touches can reach the union's
  interior only through open boxes (it meets every face plane in one point at most):
  Liang-Barsky clipping against the open boxes, with the length tolerance ``REL_TOL *
  field.scale()``, decides it; the boxes are tested in distance-ordered rounds
  (:func:`~shovel.planning.coarse.boxes.clear_by_rounds`, as in the plane).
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
  (:func:`~shovel.planning.coarse.boxes.direction_blocked`, 27 sign codes): the same
  orthant test on ``v + t d`` as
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
from dataclasses import dataclass, replace
from dataclasses import field as dc_field
from functools import partial
from typing import Any

import numpy as np

from shovel.config.errors import InvalidField
from shovel.planning.coarse.boxes import (
    BLOCK_ELEMENTS,
    SourceIndex,
    closed_clip,
    direction_blocked,
    expand_ranges,
    n_codes,
    points_in_bounds,
    solid_boxes,
    source_index,
)
from shovel.planning.coarse.field import Field, points_in_obstacles
from shovel.planning.coarse.visibility import GraphPieces

#: Pieces every box edge is cut into when no spacing is given ...
DEFAULT_PIECES = 4
#: ... halved (down to 1: corners only) while the edges would carry more points than this
#: (the pairs to test grow with the square of the node count).
DEFAULT_BUDGET = 4000
#: Most points the edges may carry: the pairs to test grow with the square of the node
#: count (10 000 nodes are 50 million pairs, minutes of work on two cores).
MAX_NODES = 10_000
#: Number of direction sign codes in 3D; ``code(-d) == N_CODES - 1 - code(d)``.
N_CODES = n_codes(3)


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
    owner, i = expand_ranges(np.zeros_like(pieces), pieces + 1)
    t = (i / pieces[owner])[:, None]
    return a[owner] * (1.0 - t) + b[owner] * t, longest, default


def graph_nodes_3d(field: Field, start: np.ndarray, goal: np.ndarray,
                   spacing: float | None = None) -> Nodes3D:
    """Nodes of the 3D graph: start, goal, then the distinct box corners and edge points
    that lie within the closed bounds and in no obstacle's interior (union semantics)."""
    h = check_spacing(spacing, field)
    lo, hi = solid_boxes(field.mins, field.maxs)
    pts, longest, default = edge_points(lo, hi, field.bounds, h)
    pts = np.unique(pts, axis=0) if pts.size else pts.reshape(0, 3)
    pts = pts[points_in_bounds(field, pts)]
    free = np.ones(pts.shape[0], dtype=bool)
    step = max(1, BLOCK_ELEMENTS // max(1, lo.shape[0]))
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
# seams: segments in face planes


def _face_orders(mins: np.ndarray, maxs: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per axis ``k`` and side (the ``mins``, then the ``maxs`` faces): the boxes in the
    order of that face's coordinate, and the sorted coordinates."""
    out = []
    for k in range(3):
        for faces in (mins, maxs):
            order = np.argsort(faces[:, k], kind="stable")
            out.append((order, faces[order, k]))
    return out


def _in_face_candidates(p: np.ndarray, q: np.ndarray, mins: np.ndarray,
                        maxs: np.ndarray, orders: list | None = None) -> np.ndarray:
    """Whether each segment lies in a face plane of a box whose closure it meets (then it
    may run along a seam without entering any open box). ``orders``: the field's
    :func:`_face_orders`, if already sorted."""
    m = p.shape[0]
    out = np.zeros(m, dtype=bool)
    d = q - p
    orders = _face_orders(mins, maxs) if orders is None else orders
    for k in range(3):
        cand = np.nonzero(d[:, k] == 0)[0]
        if not cand.size:
            continue
        for order, coord in orders[2 * k:2 * k + 2]:
            c = p[cand, k]
            owner, pos = expand_ranges(np.searchsorted(coord, c, side="left"),
                                        np.searchsorted(coord, c, side="right"))
            if not owner.size:
                continue
            seg, box = cand[owner], order[pos]
            t0, t1 = closed_clip(p[seg], d[seg], mins[box], maxs[box])
            out[seg[t0 <= t1]] = True
    return out


def runs_in_union_interior(p: np.ndarray, q: np.ndarray, mins: np.ndarray,
                           maxs: np.ndarray, tol: float, seams_only: bool = False
                           ) -> np.ndarray:
    """Whether each segment has a piece longer than ``tol`` in the interior of the union of
    the closed boxes — exact, for any segment (used for those lying in face planes).
    ``seams_only``: only where two or more closed boxes meet the segment (False for the
    others: a segment that meets one box only is in the union's interior only inside that
    box's open interior, which the open-box test decides; this spares the cutting for
    the common case of a leg along one box's face).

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
    rows = max(1, BLOCK_ELEMENTS // n)
    lo_seg, hi_seg = np.minimum(p, q), np.maximum(p, q)
    for a in range(0, m, rows):
        sl = slice(a, min(m, a + rows))
        # only the pairs whose bounding boxes meet can meet
        s, b = np.nonzero(np.all((lo_seg[sl, None, :] <= maxs[None])
                                 & (hi_seg[sl, None, :] >= mins[None]), axis=2))
        if seams_only:       # meeting two boxes needs two overlapping bounding boxes
            two = np.bincount(s, minlength=sl.stop - sl.start)[s] >= 2
            s, b = s[two], b[two]
            if not s.size:
                continue
        s = s + a
        t0, t1 = closed_clip(p[s], d[s], mins[b], maxs[b])
        meet = t0 <= t1
        seg_parts.append(s[meet])
        box_parts.append(b[meet])
        t0_parts.append(t0[meet])
        t1_parts.append(t1[meet])
    if not seg_parts:
        return out
    seg, box = np.concatenate(seg_parts), np.concatenate(box_parts)
    t0, t1 = np.concatenate(t0_parts), np.concatenate(t1_parts)
    if seams_only and seg.size:
        shared = np.bincount(seg, minlength=m)[seg] >= 2
        seg, box, t0, t1 = seg[shared], box[shared], t0[shared], t1[shared]
    if not seg.size:
        return out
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
    owner, pos = expand_ranges(left, right)
    x, lo, hi = mid[owner], mins[box_sorted[pos]], maxs[box_sorted[pos]]
    contains = np.all((x >= lo) & (x <= hi), axis=1)
    above, below = x < hi, x > lo
    cover = np.zeros(owner.size, dtype=np.int64)
    dim = p.shape[1]
    for o in range(2 ** dim):
        ok = contains.copy()
        for k in range(dim):
            ok &= above[:, k] if (o >> k) & 1 else below[:, k]
        cover |= ok.astype(np.int64) << o
    starts = np.concatenate([[0], np.nonzero(np.diff(owner))[0] + 1])
    interior = np.bitwise_or.reduceat(cover, starts) == (1 << 2 ** dim) - 1
    out[piece_seg[owner[starts][interior]]] = True
    return out


@dataclass(frozen=True)
class FaceSeams:
    """The seams of a 3D field (``seams`` of the space's :class:`GraphPieces
    <shovel.planning.coarse.visibility.GraphPieces>`): a segment lying in a face plane of
    a box it meets may run in the union's interior without entering any open box (between
    two boxes sharing a face, four round a common edge, three...); those segments are
    decided exactly by :func:`runs_in_union_interior`."""

    mins: np.ndarray
    maxs: np.ndarray
    orders: list = dc_field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "orders", _face_orders(self.mins, self.maxs))

    def blocked(self, p: np.ndarray, q: np.ndarray, tol: float) -> np.ndarray:
        """Whether each segment runs along a seam for a length above ``tol``."""
        out = np.zeros(p.shape[0], dtype=bool)
        flat = np.nonzero(_in_face_candidates(p, q, self.mins, self.maxs, self.orders))[0]
        if flat.size:
            out[flat] = runs_in_union_interior(p[flat], q[flat], self.mins, self.maxs, tol,
                                               seams_only=True)
        return out


# ---------------------------------------------------------------------------------------
# the direction index and the pairs along lines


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


def _cube_bin(d: np.ndarray) -> np.ndarray:
    """The direction bin ``0 .. 6 CUBE_BINS**2 - 1`` of each direction ``d`` (M, 3)."""
    face, u, v = _face_coordinates(d)
    return face * CUBE_BINS * CUBE_BINS + _bin_of(u) * CUBE_BINS + _bin_of(v)


def _direction_index(sources: np.ndarray, mins: np.ndarray, maxs: np.ndarray,
                     directions: np.ndarray | None = None) -> SourceIndex:
    """The :class:`~shovel.planning.coarse.boxes.SourceIndex` of ``sources`` (R, 3) by
    direction bins on the six faces of a cube (the face of the largest component, then a
    ``CUBE_BINS x CUBE_BINS`` grid of the other two components divided by it); boxes
    touching a source are left out (a segment leaving a point of a convex box's closure
    enters the box at once or never: ``direction_blocked`` decides them). ``directions``
    is not used (every box reaching the face is kept).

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
            owner, cell = expand_ranges(np.zeros_like(nu), nu * nv)
            iu = ua[owner] + cell // nv[owner]
            iv = va[owner] + cell % nv[owner]
            src_all.append(s_idx[owner])
            box_all.append(b_idx[owner])
            bin_all.append(face * nb2 + iu * CUBE_BINS + iv)
    n_groups = n_src * n_bins
    if not src_all:
        return source_index(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0),
                            n_groups, n_bins, _cube_bin)
    src, box, bins = (np.concatenate(v) for v in (src_all, box_all, bin_all))
    key = src * n_bins + bins
    member_dist = dist[src, box]
    order = np.lexsort((member_dist, key))
    return source_index(key[order], box[order], member_dist[order], n_groups, n_bins,
                        _cube_bin)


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


def _space_nodes(field: Field, start: np.ndarray, goal: np.ndarray, spacing: float | None,
                 scale: float) -> tuple[np.ndarray, np.ndarray, Nodes3D]:
    """``nodes`` of the space's :class:`~shovel.planning.coarse.visibility.GraphPieces`:
    the corners and edge points of :func:`graph_nodes_3d` (``spacing`` in field units, the
    field divided by ``scale``), with their direction table and their :class:`Nodes3D` in
    field units."""
    h = check_spacing(spacing, field)
    nodes = graph_nodes_3d(field, start, goal, None if h is None else h / scale)
    mins, maxs = solid_boxes(field.mins, field.maxs)
    blocked = direction_blocked(nodes.points, mins, maxs)
    true = replace(nodes, points=nodes.points * scale, spacing=nodes.spacing * scale,
                   requested=None if nodes.requested is None else nodes.requested * scale)
    return nodes.points, blocked, true


def _line_filter(points: np.ndarray) -> Any:
    """``pair_filter`` of the space's
    :class:`~shovel.planning.coarse.visibility.GraphPieces`: :func:`_consecutive_on_lines`
    of the graph's points."""
    return partial(_consecutive_on_lines, line_next=_next_on_lines(points))


#: The space's pieces of the visibility graph.
SPACE = GraphPieces(nodes=_space_nodes, index=_direction_index, max_sources=1 << 30,
                    seams=FaceSeams, pair_filter=_line_filter)
