"""The visibility graph of an obstacle field and its pruning (report §4.1, figs. 4.1-4.2).

Nodes are the box corners that lie in no obstacle's interior (and within the bounds),
plus the start and the goal. Two nodes are joined when the segment between them enters
no obstacle interior: it may run along an edge or pass exactly through a corner, but not
run along a *seam* where two boxes share an edge (free space is the closure of what the
boxes leave, DESIGN.md). Pruning (§4.1, fig. 4.2) drops every edge whose extension by a
small ε past a corner end enters an obstacle: such an edge can never be on a shortest path
unless that end is the start or the goal.

Exactness
---------
* A segment ``P + t (Q - P)``, ``t in [0, 1]``, enters the *open* box iff the
  Liang-Barsky clip against the open slabs leaves an interval of positive length. A
  length tolerance (``REL_TOL`` times the field's size: the field is first divided by a
  power of two near its largest coordinate, which is exact) absorbs the rounding of a
  segment that passes exactly through a corner; an axis-parallel component lying on a
  box's boundary line is decided by comparison, so running along an edge is allowed.
* A positive-length piece of a segment can lie in the interior of the *union* of boxes
  without entering any open box only by running along a seam (two boxes, one each side,
  sharing the edge); seams are found once per field (:func:`find_seams`).
* At a node ``v`` the boxes whose closure contains ``v`` are decided by direction alone:
  a segment leaving ``v`` enters such a box iff it enters immediately, which depends only
  on the signs of the direction's components (:func:`direction_blocked`). This decides,
  exactly and without a tolerance, both the boxes touching an edge's ends and the ε → 0
  limit of the pruning rule (an extension by a small enough ε meets only boxes that touch
  the corner).
* Every other box is found through an *angular index* of each source node: boxes are
  bucketed by the angular bins they cover (widened by a margin far above rounding) in
  order of distance. A segment ending before the nearest box of its bin is clear; one
  reaching past the far corner of a box spanning its whole bin (shrunk by the margin) is
  blocked; any other is clipped against its bin's boxes in rounds, nearest first, and is
  clear once the next box is farther than the segment is long. Boxes outside the bin
  cannot meet the segment, so this is the full test, only faster.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from dataclasses import field as dc_field

import numpy as np

from shovel.config.errors import InvalidField
from shovel.planning.coarse.field import Field, points_in_obstacles

#: Length tolerance of the segment test, relative to the field's scale.
REL_TOL = 1e-9

#: Boxes tested per segment in the first round (doubled every round).
FIRST_ROUND = 4

#: Upper bound on (segments x boxes) elements handled in one vectorized operation.
_BATCH_ELEMENTS = 1 << 21

#: Node rows per block when sorting boxes by distance (memory: rows x boxes).
_SOURCE_ROWS_ELEMENTS = 1 << 22


@dataclass(frozen=True)
class Adjacency:
    """Compressed sparse rows of a symmetric graph: the neighbours of node ``u`` are
    ``indices[indptr[u]:indptr[u + 1]]`` at distances ``lengths[...]``."""

    indptr: np.ndarray
    indices: np.ndarray
    lengths: np.ndarray

    def of(self, u: int) -> tuple[np.ndarray, np.ndarray]:
        """Neighbours of ``u`` and the edge lengths to them."""
        a, b = self.indptr[u], self.indptr[u + 1]
        return self.indices[a:b], self.lengths[a:b]


@dataclass
class VisibilityGraph:
    """A visibility graph (§4.1).

    Attributes
    ----------
    points : (N, 2) node coordinates; ``points[start]`` and ``points[goal]`` included.
    edges : (E, 2) int, ``i < j``, the edges kept (after pruning when ``pruned``).
    lengths : (E,) Euclidean edge lengths.
    start, goal : node indices of the start and the goal.
    edges_unpruned : number of edges before pruning (fig. 4.1a).
    unpruned : (E0, 2) the edges before pruning, when asked for (plots), else None.
    pruned : whether ``edges`` is the pruned graph (fig. 4.1b).
    """

    points: np.ndarray
    edges: np.ndarray
    lengths: np.ndarray
    start: int
    goal: int
    edges_unpruned: int
    unpruned: np.ndarray | None = None
    pruned: bool = True
    _adjacency: Adjacency | None = dc_field(default=None, repr=False, compare=False)

    @property
    def n_nodes(self) -> int:
        return int(self.points.shape[0])

    def neighbours(self) -> Adjacency:
        """The graph as compressed sparse rows (built once, cached)."""
        if self._adjacency is None:
            n = self.n_nodes
            u = np.concatenate([self.edges[:, 0], self.edges[:, 1]])
            v = np.concatenate([self.edges[:, 1], self.edges[:, 0]])
            w = np.concatenate([self.lengths, self.lengths])
            order = np.argsort(u, kind="stable")
            indptr = np.zeros(n + 1, dtype=np.int64)
            np.cumsum(np.bincount(u, minlength=n), out=indptr[1:])
            self._adjacency = Adjacency(indptr, v[order].astype(np.int64), w[order])
        return self._adjacency


@dataclass(frozen=True)
class Seams:
    """Seams of a 2D field: edges shared by two boxes lying on opposite sides of them.

    ``line[k]``, ``lo[k]``, ``hi[k]`` describe the seams on lines where coordinate ``k``
    is constant: the line's coordinate and the open interval ``(lo, hi)`` of the other
    coordinate it covers, sorted by ``line[k]``.
    """

    line: tuple[np.ndarray, np.ndarray]
    lo: tuple[np.ndarray, np.ndarray]
    hi: tuple[np.ndarray, np.ndarray]

    @property
    def count(self) -> int:
        return int(self.line[0].size + self.line[1].size)


def _expand_ranges(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges ``[left[i], right[i])`` return (owner i, position) for every element,
    in the order of the ranges."""
    counts = np.maximum(right - left, 0)
    owner = np.repeat(np.arange(left.size), counts)
    shift = left - (np.cumsum(counts) - counts)   # position = shift[owner] + element index
    return owner, shift[owner] + np.arange(owner.size)


def find_seams(mins: np.ndarray, maxs: np.ndarray) -> Seams:
    """All seams of a 2D field, vectorized over matching box pairs.

    A seam on the line ``coordinate k == c`` is a pair of boxes A, B with
    ``A.min[k] == B.max[k] == c``, both of positive extent along ``k``, whose extents
    along the other axis overlap in an open interval of positive length. A path may not
    run along a seam (the union of the two boxes covers both sides of it).
    """
    lines, los, his = [], [], []
    for k in (0, 1):
        o = 1 - k
        thick = np.nonzero(maxs[:, k] > mins[:, k])[0]
        order = thick[np.argsort(maxs[thick, k], kind="stable")]
        sorted_hi = maxs[order, k]
        a_lo = mins[thick, k]
        left = np.searchsorted(sorted_hi, a_lo, side="left")
        right = np.searchsorted(sorted_hi, a_lo, side="right")
        owner, pos = _expand_ranges(left, right)
        a, b = thick[owner], order[pos]
        s_lo = np.maximum(mins[a, o], mins[b, o])
        s_hi = np.minimum(maxs[a, o], maxs[b, o])
        keep = s_lo < s_hi
        c, s_lo, s_hi = mins[a[keep], k], s_lo[keep], s_hi[keep]
        srt = np.lexsort((s_lo, c))
        lines.append(c[srt])
        los.append(s_lo[srt])
        his.append(s_hi[srt])
    return Seams(tuple(lines), tuple(los), tuple(his))


def direction_code(d: np.ndarray) -> np.ndarray:
    """Index ``0..8`` of the sign pattern ``(sign dx, sign dy)`` of 2D directions ``d``.

    The code of ``-d`` is ``8 - code(d)``.
    """
    s = np.sign(d).astype(np.int64) + 1
    return s[..., 0] * 3 + s[..., 1]


def _containment_pairs(points: np.ndarray, mins: np.ndarray,
                       maxs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point index, box index) for every box whose closure contains the point."""
    pi, bi = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    step = max(1, _SOURCE_ROWS_ELEMENTS // max(1, mins.shape[0]))
    x0, y0, x1, y1 = mins[None, :, 0], mins[None, :, 1], maxs[None, :, 0], maxs[None, :, 1]
    for a in range(0, points.shape[0], step):
        px, py = points[a:a + step, 0, None], points[a:a + step, 1, None]
        r, c = np.nonzero((px >= x0) & (px <= x1) & (py >= y0) & (py <= y1))
        pi.append(r + a)
        bi.append(c)
    return np.concatenate(pi), np.concatenate(bi)


def direction_blocked(points: np.ndarray, mins: np.ndarray, maxs: np.ndarray,
                      seams: Seams) -> np.ndarray:
    """For each point and each direction sign pattern, whether a segment leaving the point
    in such a direction enters the interior of the union of boxes immediately.

    Only the boxes whose closure contains the point (and the seams through it) can be
    entered immediately, and for those the answer depends only on the signs of the
    direction's components: a box is entered iff on every axis the point is strictly
    inside the box's extent, or on its lower face moving up, or on its upper face moving
    down. This is the exact ε → 0 form of the report's ε-extension test (§4.1, fig. 4.2).

    Returns
    -------
    (N, 9) bool, indexed by :func:`direction_code`.
    """
    n_pts = points.shape[0]
    table = np.zeros((n_pts, 9), dtype=bool)
    pi, bi = _containment_pairs(points, mins, maxs)
    if pi.size:
        v, lo, hi = points[pi], mins[bi], maxs[bi]
        thick = lo < hi
        inner = (lo < v) & (v < hi)
        at_lo = (v == lo) & thick
        at_hi = (v == hi) & thick
        # ok[:, k, s + 1]: moving with sign s along axis k keeps the point in the open slab
        ok = np.stack([inner | at_hi, inner, inner | at_lo], axis=2)
        enters = (ok[:, 0, :, None] & ok[:, 1, None, :]).reshape(-1, 9)
        np.logical_or.at(table, pi, enters)
    for k in (0, 1):
        o = 1 - k
        line, s_lo, s_hi = seams.line[k], seams.lo[k], seams.hi[k]
        if not line.size:
            continue
        left = np.searchsorted(line, points[:, k], side="left")
        right = np.searchsorted(line, points[:, k], side="right")
        owner, pos = _expand_ranges(left, right)
        x = points[owner, o]
        plus = (s_lo[pos] <= x) & (x < s_hi[pos])
        minus = (s_lo[pos] < x) & (x <= s_hi[pos])
        # direction along axis o only: sign on k is 0 (index 1)
        for sign, hit in ((1, plus), (-1, minus)):
            s = [1, 1]
            s[o] = sign + 1
            code = s[0] * 3 + s[1]
            np.logical_or.at(table[:, code], owner[hit], True)
    return table


def _enters_open_boxes(p: np.ndarray, d: np.ndarray, length: np.ndarray,
                       lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    """Liang-Barsky against open boxes: whether ``p + t d``, ``t in [0, 1]``, enters.

    ``p``, ``d``: (M, 1, 2); ``length``: (M, 1); ``lo``, ``hi``: (M, K, 2) or (1, K, 2).
    Returns (M, K) bool: the clipped interval is longer than ``tol``.

    A zero direction component needs no special case: its slab parameters are -inf and
    +inf when the segment lies strictly inside the slab (no constraint), both +inf or
    both -inf when outside (empty), and NaN when it lies on the slab's boundary plane;
    ``maximum``/``minimum`` propagate the NaN and the final comparison is then False —
    a segment running along a box's face never enters it.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy = 1.0 / d[..., 0], 1.0 / d[..., 1]
        px, py = p[..., 0], p[..., 1]
        ax, bx = (lo[..., 0] - px) * ix, (hi[..., 0] - px) * ix
        ay, by = (lo[..., 1] - py) * iy, (hi[..., 1] - py) * iy
        t_in = np.maximum(np.maximum(np.minimum(ax, bx), np.minimum(ay, by)), 0.0)
        t_out = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), 1.0)
        return (t_out - t_in) * length > tol


def _clear_by_rounds(p: np.ndarray, q: np.ndarray, ptr: np.ndarray, end: np.ndarray,
                     members: np.ndarray, member_dist: np.ndarray, mins: np.ndarray,
                     maxs: np.ndarray, tol: float) -> np.ndarray:
    """Whether each segment ``p -> q`` enters none of the open boxes ``members[ptr:end]``.

    ``members[ptr[i]:end[i]]`` lists the boxes to test for segment ``i`` by increasing
    distance ``member_dist`` from ``p[i]``. Segments are tested in rounds against their
    next ``K`` boxes (``K`` doubling); a segment is clear as soon as its next box is
    farther than the segment is long, blocked at its first hit.
    """
    m = p.shape[0]
    clear = np.zeros(m, dtype=bool)
    if m == 0:
        return clear
    d = q - p
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    # the sentinel box (index n) is degenerate, with an empty interior: never entered
    sentinel = np.zeros((1, p.shape[1]))
    lo_ext = np.concatenate([mins, sentinel])
    hi_ext = np.concatenate([maxs, sentinel])
    n_members = member_dist.size
    member_dist = np.concatenate([member_dist, [np.inf]])
    members = np.concatenate([members, [mins.shape[0]]])
    active = np.arange(m)
    ptr = ptr.astype(np.int64).copy()
    k = FIRST_ROUND
    while active.size:
        pt, en = ptr[active], end[active]
        done = (pt >= en) | (member_dist[np.minimum(pt, n_members)] > length[active] + tol)
        clear[active[done]] = True
        active, pt, en = active[~done], pt[~done], en[~done]
        if not active.size:
            break
        hit = np.zeros(active.size, dtype=bool)
        batch = max(1, _BATCH_ELEMENTS // k)
        offs = np.arange(k)
        for a in range(0, active.size, batch):
            sl = slice(a, a + batch)
            idx = pt[sl, None] + offs[None, :]
            boxes = members[np.where(idx < en[sl, None], idx, n_members)]
            seg = active[sl]
            hit[sl] = _enters_open_boxes(p[seg, None, :], d[seg, None, :],
                                         length[seg, None], lo_ext[boxes], hi_ext[boxes],
                                         tol).any(axis=1)
        ptr[active] += k
        active = active[~hit]
        k = min(2 * k, 1024)
    return clear


def pseudo_angle(d: np.ndarray) -> np.ndarray:
    """A cheap strictly increasing function of ``atan2(dy, dx)`` onto ``[0, 4)``.

    Opposite directions differ by exactly 2, so an angular width below pi is a
    pseudo-angular width below 2. Zero vectors give NaN.
    """
    return _pseudo_angle_xy(d[..., 0], d[..., 1])


@dataclass(frozen=True)
class _AngularIndex:
    """Boxes around a block of source nodes, bucketed by the angle they cover.

    Group ``g = s * ANGLE_BINS + k`` lists (by increasing distance) the boxes that meet
    angular bin ``k`` as seen from source ``s``: ``members[start[g]:end[g]]``.
    ``near_first[g]`` is the distance of the nearest of them; ``far_spanning[g]`` the
    smallest farthest-corner distance of a box that covers the whole bin, beyond which
    every segment in the bin is blocked.
    """

    start: np.ndarray
    end: np.ndarray
    members: np.ndarray
    member_dist: np.ndarray
    near_first: np.ndarray
    far_spanning: np.ndarray


#: Angular bins (of pseudo-angle, :func:`pseudo_angle`) around each source node.
ANGLE_BINS = 128
#: Margin (pseudo-angle units) by which box intervals are widened for membership and
#: shrunk for spanning; far above the rounding of the angles, so both stay exact.
_ANGLE_MARGIN = 1e-5


def _pseudo_angle_xy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`pseudo_angle` of the vectors ``(x, y)``, in their own precision:
    ``r = y / (|x| + |y|)`` in [-1, 1] on the right half, ``2 - r`` on the left."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = y / (np.abs(x) + np.abs(y))
    two, four = r.dtype.type(2), r.dtype.type(4)
    t = np.where(x >= 0, r, two - r)
    return np.where(t < 0, t + four, t)


def _silhouette(lx: np.ndarray, ly: np.ndarray, hx: np.ndarray,
                hy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pseudo-angular interval ``[a, b]`` (``b - a < 2``, ``b`` possibly above 4) covered
    by boxes ``[lx, hx] x [ly, hy]`` given relative to a viewpoint outside each closed box.

    The interval runs counterclockwise from one silhouette corner to the other. On each
    axis the box lies on the + side of the viewpoint (``lo > 0``), on the - side
    (``hi < 0``) or level with it; the corners are, by case (x side, y side):
    (+, +): (hi, lo) to (lo, hi); (+, level): (lo, lo) to (lo, hi); (+, -): (lo, lo) to
    (hi, hi); (level, +): (hi, lo) to (lo, lo); (level, -): (lo, hi) to (hi, hi);
    (-, +): (hi, hi) to (lo, lo); (-, level): (hi, hi) to (hi, lo); (-, -): (lo, hi) to
    (hi, lo).
    """
    px, mx = lx > 0, hx < 0     # box on the + / - side along x
    py, my = ly > 0, hy < 0
    a1 = _pseudo_angle_xy(np.where(py | (mx & ~my), hx, lx), np.where(mx | (~px & my), hy, ly))
    a2 = _pseudo_angle_xy(np.where(my | (mx & ~py), hx, lx), np.where(px | (~mx & my), hy, ly))
    return a1, np.where(a2 < a1, a2 + a2.dtype.type(4), a2)


def _reach_table() -> np.ndarray:
    """For a box's position relative to a viewpoint, as ``3 * xs + ys`` with ``s = 0``
    (box at or beyond the viewpoint's coordinate: ``lo >= 0``), 2 (``hi <= 0``) or 1
    (straddling), the 9-bit set of direction codes whose rays can enter it."""
    signs = {0: (2,), 1: (0, 1, 2), 2: (0,)}   # direction sign + 1 per state
    table = np.zeros(9, dtype=np.uint16)
    for xs in range(3):
        for ys in range(3):
            for sx in signs[xs]:
                for sy in signs[ys]:
                    table[3 * xs + ys] |= 1 << (3 * sx + sy)
    return table


_REACH = _reach_table()


def _angular_index(sources: np.ndarray, mins: np.ndarray, maxs: np.ndarray,
                   directions: np.ndarray) -> _AngularIndex:
    """Build the :class:`_AngularIndex` of ``sources`` (R, 2); R * ANGLE_BINS < 2**16.

    ``directions`` (R,) are 9-bit sets of the direction codes of the segments to be
    tested from each source; boxes no such segment can reach are left out.
    """
    n_src, n_box = sources.shape[0], mins.shape[0]
    nb = ANGLE_BINS
    # (R, n) matrices: every box relative to every source
    px, py = sources[:, 0, None], sources[:, 1, None]
    lx, hx = mins[None, :, 0] - px, maxs[None, :, 0] - px
    ly, hy = mins[None, :, 1] - py, maxs[None, :, 1] - py
    gx = np.maximum(np.maximum(lx, -hx), 0.0)
    gy = np.maximum(np.maximum(ly, -hy), 0.0)
    dist = np.sqrt(gx * gx + gy * gy)
    # boxes touching a source are decided by direction_blocked; empty ones never block;
    # nor do boxes on the side of the source no segment from it goes to
    state = 3 * np.where(lx >= 0, 0, np.where(hx <= 0, 2, 1)).astype(np.uint8) \
        + np.where(ly >= 0, 0, np.where(hy <= 0, 2, 1)).astype(np.uint8)
    reach = (_REACH[state] & directions[:, None]) != 0
    solid = np.all(maxs > mins, axis=1)
    dist = np.where(reach & (dist > 0) & solid[None, :], dist, np.inf)
    order = np.argsort(dist, axis=1)
    flat = (order + (np.arange(n_src) * n_box)[:, None]).ravel()
    flat = flat[np.isfinite(dist.ravel()[flat])]
    s, box = np.divmod(flat, n_box)
    near = dist.ravel()[flat]
    lx, hx, ly, hy = lx.ravel()[flat], hx.ravel()[flat], ly.ravel()[flat], hy.ravel()[flat]
    far = np.sqrt(np.maximum(lx * lx, hx * hx) + np.maximum(ly * ly, hy * hy))
    # angles in single precision: rounded relative to the (exact) box offsets, so their
    # error stays ~1e-7 at any distance, far below _ANGLE_MARGIN
    f4 = np.float32
    a_min, a_max = _silhouette(lx.astype(f4), ly.astype(f4), hx.astype(f4), hy.astype(f4))
    inv_width = nb / 4.0
    k_lo = np.floor((a_min - _ANGLE_MARGIN) * inv_width).astype(np.int64)
    k_hi = np.floor((a_max + _ANGLE_MARGIN) * inv_width).astype(np.int64)
    owner, k = _expand_ranges(k_lo, k_hi + 1)   # keeps the distance order of the pairs
    key = s[owner] * nb + k % nb
    n_groups = n_src * nb
    counts = np.bincount(key, minlength=n_groups)
    perm = np.argsort(key.astype(np.uint16) if n_groups <= 1 << 16 else key, kind="stable")
    owner = owner[perm]                # stable: distance order within each group
    end = np.cumsum(counts)
    start = end - counts
    member_dist = near[owner]
    near_first = np.full(n_groups, np.inf)
    full = counts > 0
    near_first[full] = member_dist[start[full]]
    # bins a box covers whole (shrunk by the margin): beyond its far corner, blocked
    span_lo = np.ceil((a_min + _ANGLE_MARGIN) * inv_width).astype(np.int64)
    span_hi = np.floor((a_max - _ANGLE_MARGIN) * inv_width).astype(np.int64) - 1
    spans = np.nonzero(span_hi >= span_lo)[0]
    o2, k2 = _expand_ranges(span_lo[spans], span_hi[spans] + 1)
    far_spanning = np.full(n_groups, np.inf)
    np.minimum.at(far_spanning, s[spans[o2]] * nb + k2 % nb, far[spans[o2]])
    return _AngularIndex(start, end, box[owner], member_dist, near_first, far_spanning)


def _clear_from_sources(p: np.ndarray, q: np.ndarray, src_local: np.ndarray,
                        index: _AngularIndex, mins: np.ndarray, maxs: np.ndarray,
                        tol: float) -> np.ndarray:
    """Whether segments from the indexed sources enter none of the boxes not touching
    their source: decided in one comparison when the segment ends before the nearest box
    of its angular bin, or beyond a box that spans the bin; else tested in rounds."""
    d = q - p
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    nb = ANGLE_BINS
    k = np.floor(pseudo_angle(d) / (4.0 / nb))
    k = np.where(np.isfinite(k), k, 0).astype(np.int64) % nb
    g = src_local * nb + k
    clear = (length == 0) | (index.near_first[g] > length + tol)
    blocked = ~clear & (length > index.far_spanning[g] + tol)
    rest = np.nonzero(~clear & ~blocked)[0]
    clear[rest] = _clear_by_rounds(p[rest], q[rest], index.start[g[rest]],
                                   index.end[g[rest]], index.members, index.member_dist,
                                   mins, maxs, tol)
    return clear


def box_distances(points: np.ndarray, mins: np.ndarray, maxs: np.ndarray) -> np.ndarray:
    """(P, n) Euclidean distance from each point to each closed box."""
    p = points[:, None, :]
    gap = np.maximum(np.maximum(mins[None] - p, p - maxs[None]), 0.0)
    return np.sqrt(np.einsum("ijk,ijk->ij", gap, gap))


def _on_seams(p: np.ndarray, q: np.ndarray, seams: Seams, tol: float) -> np.ndarray:
    """Whether each axis-parallel segment runs along a seam for a length above ``tol``."""
    out = np.zeros(p.shape[0], dtype=bool)
    for k in (0, 1):
        o = 1 - k
        line = seams.line[k]
        cand = np.nonzero((p[:, k] == q[:, k]) & (p[:, o] != q[:, o]))[0]
        if not line.size or not cand.size:
            continue
        c = p[cand, k]
        owner, pos = _expand_ranges(np.searchsorted(line, c, side="left"),
                                    np.searchsorted(line, c, side="right"))
        seg = cand[owner]
        a = np.minimum(p[seg, o], q[seg, o])
        b = np.maximum(p[seg, o], q[seg, o])
        overlap = np.minimum(b, seams.hi[k][pos]) - np.maximum(a, seams.lo[k][pos])
        out[seg[overlap > tol]] = True
    return out


def points_in_bounds(field: Field, pts: np.ndarray) -> np.ndarray:
    """Whether each point lies within the field's closed bounds (any dimension)."""
    if field.bounds is None:
        return np.ones(pts.shape[0], dtype=bool)
    return np.all((pts >= field.bounds[0]) & (pts <= field.bounds[1]), axis=1)


def require_2d(field: Field) -> None:
    """Raise :class:`InvalidField` unless the field is 2D (the planner's plane)."""
    if field.dim != 2:
        raise InvalidField(f"{field.source}: the planner works in a 2D plane; this field is "
                           f"{field.dim}D (report §8 leaves 3D planning to future work)")


def _power_of_two_scale(field: Field, *points: np.ndarray) -> float:
    """A power of two at or just above the largest coordinate magnitude (1 if all zero).

    The planner works on the field divided by it: the division is exact, so every
    equality the exactness arguments rely on survives, squares neither overflow nor
    underflow, and the length tolerance is relative to the field's size."""
    parts = [field.mins, field.maxs, *points]
    parts += [v for v in (field.bounds, field.start, field.goal) if v is not None]
    m = max((float(np.max(np.abs(v))) for v in parts if np.size(v)), default=0.0)
    return float(np.ldexp(1.0, int(np.frexp(m)[1]))) if m > 0 else 1.0


def _divided(field: Field, scale: float) -> Field:
    if scale == 1.0:
        return field
    def div(v: np.ndarray | None) -> np.ndarray | None:
        return None if v is None else v / scale

    return replace(field, mins=field.mins / scale, maxs=field.maxs / scale,
                   bounds=div(field.bounds), start=div(field.start), goal=div(field.goal),
                   margin=field.margin / scale)


def segments_clear(p: np.ndarray, q: np.ndarray, field: Field, check_bounds: bool = True,
                   seams: Seams | None = None) -> np.ndarray:
    """Whether each segment ``p[i] -> q[i]`` enters no obstacle interior (and stays in bounds).

    Exact up to a length tolerance of ``REL_TOL`` times the field's size: running along an edge
    or through a corner is allowed, running along a seam is not (§4.1, DESIGN.md).
    Vectorized: boxes are sorted by distance from each segment's start and tested in
    rounds (module docstring).

    Parameters
    ----------
    p, q : (M, 2) segment ends.
    field : the obstacle field.
    check_bounds : also require both ends within the closed bounds (then, the bounds
        being convex, the whole segment is).
    seams : the field's seams if already computed (:func:`find_seams`).

    Returns
    -------
    (M,) bool.
    """
    if field.dim == 3:  # a 3D field (docs/field3d.md): the same contract, in space
        from shovel.planning.coarse.visibility3d import segments_clear_3d

        return segments_clear_3d(p, q, field, check_bounds=check_bounds)
    require_2d(field)
    p = np.atleast_2d(np.asarray(p, dtype=float))
    q = np.atleast_2d(np.asarray(q, dtype=float))
    scale = _power_of_two_scale(field, p, q)
    if scale != 1.0:
        field, p, q, seams = _divided(field, scale), p / scale, q / scale, None
    tol = REL_TOL * field.scale()
    ok = np.ones(p.shape[0], dtype=bool)
    if check_bounds:
        ok &= points_in_bounds(field, p) & points_in_bounds(field, q)
    if field.n == 0:
        return ok
    seams = find_seams(field.mins, field.maxs) if seams is None else seams
    ok &= ~_on_seams(p, q, seams, tol)
    point = np.nonzero(ok & np.all(p == q, axis=1))[0]  # a point lies in an interior or not
    if point.size:
        ok[point] = ~points_in_obstacles(field.mins, field.maxs, p[point])
    rows_per_block = max(1, _SOURCE_ROWS_ELEMENTS // field.n)
    for a in range(0, p.shape[0], rows_per_block):
        sl = slice(a, a + rows_per_block)
        idx = np.nonzero(ok[sl])[0]
        if not idx.size:
            continue
        pa, qa = p[sl][idx], q[sl][idx]
        dist = box_distances(pa, field.mins, field.maxs)
        order = np.argsort(dist, axis=1)
        dist_sorted = np.take_along_axis(dist, order, axis=1)
        ptr = np.arange(idx.size) * field.n
        clear = _clear_by_rounds(pa, qa, ptr, ptr + field.n, order.ravel(),
                                 dist_sorted.ravel(), field.mins, field.maxs, tol)
        ok[a + idx[~clear]] = False
    return ok


#: Direction codes of the four diagonal directions: a point is in the interior of the
#: union of boxes iff segments leaving it in all four enter it (every open quadrant
#: around it is covered by a box touching it), as in ``field.points_in_obstacles``.
_DIAGONALS = [0, 2, 6, 8]


def graph_nodes(field: Field, start: np.ndarray, goal: np.ndarray,
                seams: Seams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Node coordinates and their :func:`direction_blocked` table: start, goal, then the
    distinct box corners that lie in no obstacle's interior (union semantics) and within
    the closed bounds (§4.1)."""
    require_2d(field)
    lo, hi = field.mins, field.maxs
    seams = find_seams(lo, hi) if seams is None else seams
    corners = np.concatenate([lo, hi, np.stack([lo[:, 0], hi[:, 1]], axis=1),
                              np.stack([hi[:, 0], lo[:, 1]], axis=1)])
    corners = np.unique(corners, axis=0) if corners.size else corners.reshape(0, 2)
    corners = corners[points_in_bounds(field, corners)]
    points = np.concatenate([np.asarray(start, float)[None], np.asarray(goal, float)[None],
                             corners])
    blocked = direction_blocked(points, lo, hi, seams)
    free = ~blocked[:, _DIAGONALS].all(axis=1)
    free[:2] = True  # the caller has checked the start and the goal
    return points[free], blocked[free]


def visibility_graph(field: Field, start: np.ndarray, goal: np.ndarray, prune: bool = True,
                     eps: float | None = None, keep_unpruned: bool = False,
                     count_unpruned: bool = True) -> VisibilityGraph:
    """The visibility graph of ``field`` with ``start`` and ``goal`` (§4.1, fig. 4.1).

    Parameters
    ----------
    field : the obstacle field (already grown by any margin); start and goal must be free.
    start, goal : (2,) points.
    prune : drop the edges that can never be on a shortest path (§4.1, fig. 4.2): those
        whose extension past a corner end (not the start or goal) enters an obstacle.
    eps : length of that extension. ``None`` (default) decides the limit ε → 0 exactly
        (:func:`direction_blocked`); a number extends each edge by ``eps`` and tests the
        extension like any segment, as the report does (then a gap narrower than ``eps``
        next to a corner can prune an edge wrongly).
    keep_unpruned : also keep the edge list before pruning (for plots, fig. 4.1a).
    count_unpruned : test every pair, so that ``edges_unpruned`` is the exact size of the
        graph before pruning. If False (and not ``keep_unpruned``), only the pairs that
        survive pruning are tested and ``edges_unpruned`` is ``-1`` (unknown).

    Returns
    -------
    VisibilityGraph
    """
    require_2d(field)
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    scale = _power_of_two_scale(field, start, goal)
    field, start, goal = _divided(field, scale), start / scale, goal / scale
    eps = None if eps is None else float(eps) / scale
    mins, maxs = field.mins, field.maxs
    seams = find_seams(mins, maxs)
    points, blocked = graph_nodes(field, start, goal, seams)
    n_pts = points.shape[0]
    tol = REL_TOL * field.scale()
    terminal = np.zeros(n_pts, dtype=bool)
    terminal[:2] = True
    exact_prune = prune and eps is None
    test_all = count_unpruned or keep_unpruned or not exact_prune

    edges_all, kept_all = [], []
    rows_per_block = max(1, _SOURCE_ROWS_ELEMENTS // max(1, field.n))
    rows_per_block = min(rows_per_block, max(1, (1 << 22) // max(1, n_pts)),
                         (1 << 16) // ANGLE_BINS)
    bits = (blocked.astype(np.uint16) << np.arange(9, dtype=np.uint16)).sum(axis=1)
    bits = bits.astype(np.uint16)
    for a in range(0, n_pts - 1, rows_per_block):
        b = min(n_pts - 1, a + rows_per_block)
        # pairs (i, j), i in rows [a, b), j > i, as a (rows, columns a+1 ...) matrix
        pi, pj = points[a:b, None, :], points[None, a + 1:, :]
        gt, lt = pj > pi, pj < pi
        code = 3 * (1 + gt[..., 0].astype(np.uint8) - lt[..., 0]) \
            + (1 + gt[..., 1].astype(np.uint8) - lt[..., 1])
        back = 8 - code
        bi, bj = bits[a:b, None], bits[None, a + 1:]
        upper = np.arange(n_pts - a - 1)[None, :] >= np.arange(b - a)[:, None]
        cand = upper & ((bi >> code) & 1 == 0) & ((bj >> back) & 1 == 0)
        keep = (terminal[a:b, None] | ((bi >> back) & 1 == 0)) \
            & (terminal[None, a + 1:] | ((bj >> code) & 1 == 0))
        if not test_all:
            cand &= keep
        r, c = np.nonzero(cand)
        i, j, keep, code = a + r, a + 1 + c, keep[r, c], code[r, c]
        if not i.size:
            continue
        vis = np.ones(i.size, dtype=bool)
        along = np.nonzero(code % 2 == 1)[0]   # axis-parallel: may run along a seam
        vis[along] = ~_on_seams(points[i[along]], points[j[along]], seams, tol)
        if field.n:
            used = np.bincount(r * 9 + code, minlength=(b - a) * 9).reshape(-1, 9) > 0
            directions = (used.astype(np.uint16) << np.arange(9, dtype=np.uint16)).sum(1)
            index = _angular_index(points[a:b], mins, maxs, directions.astype(np.uint16))
            sel = np.nonzero(vis)[0]
            vis[sel] = _clear_from_sources(points[i[sel]], points[j[sel]], r[sel], index,
                                           mins, maxs, tol)
        edges_all.append(np.stack([i[vis], j[vis]], axis=1))
        kept_all.append(keep[vis])
    edges = np.concatenate(edges_all) if edges_all else np.zeros((0, 2), np.int64)
    kept = np.concatenate(kept_all) if kept_all else np.zeros(0, bool)

    if prune and eps is not None:
        kept = _keep_by_extension(field, points, edges, terminal, float(eps), seams)
    unpruned = edges if keep_unpruned else None
    n_unpruned = int(edges.shape[0]) if test_all else -1
    if prune:
        edges = edges[kept]
    d = points[edges[:, 1]] - points[edges[:, 0]]
    lengths = np.sqrt(np.einsum("ij,ij->i", d, d)) * scale
    points = points * scale
    return VisibilityGraph(points=points, edges=edges.astype(np.int64), lengths=lengths,
                           start=0, goal=1, edges_unpruned=n_unpruned, unpruned=unpruned,
                           pruned=prune)


def _keep_by_extension(field: Field, points: np.ndarray, edges: np.ndarray,
                       terminal: np.ndarray, eps: float, seams: Seams) -> np.ndarray:
    """The report's literal pruning: extend each edge by ``eps`` past each non-terminal end
    and keep it when neither extension enters an obstacle."""
    if not eps > 0:
        raise ValueError("eps must be > 0")
    keep = np.ones(edges.shape[0], dtype=bool)
    for end, other in ((0, 1), (1, 0)):
        e = np.nonzero(~terminal[edges[:, end]])[0]
        v, w = points[edges[e, end]], points[edges[e, other]]
        u = v - w
        norm = np.linalg.norm(u, axis=1)
        nz = norm > 0  # a zero-length edge (a terminal on a corner) has no extension
        u = u[nz] / norm[nz, None]
        keep[e[nz]] &= segments_clear(v[nz], v[nz] + eps * u, field, check_bounds=False,
                                      seams=seams)
    return keep
