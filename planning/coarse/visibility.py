"""The visibility graph of an obstacle field and its pruning (report §4.1, figs. 4.1-4.2).

Nodes are the box corners that lie in no obstacle's interior (and within the bounds),
plus the start and the goal (in a 3D field also points along the box edges,
:mod:`.visibility3d`). Two nodes are joined when the segment between them enters no
obstacle interior: it may run along an edge or pass exactly through a corner, but not
run along a *seam* where two boxes share an edge (free space is the closure of what the
boxes leave, docs/reference.md). Pruning (§4.1, fig. 4.2) drops every edge whose extension by a
small ε past a corner end enters an obstacle: such an edge can never be on a shortest path
unless that end is the start or the goal.

This module holds what both dimensions share — the graph's skeleton
(:func:`visibility_graph`) and the segment test (:func:`segments_clear`), written once
over the box geometry of :mod:`.boxes` — and the plane's own pieces (:data:`PLANE`: the
corners as nodes, the angular index, the seams of the plane); :mod:`.visibility3d` holds
the space's.

Exactness
---------
* A segment ``P + t (Q - P)``, ``t in [0, 1]``, enters the *open* box iff the
  Liang-Barsky clip against the open slabs leaves an interval of positive length. A
  length tolerance (``REL_TOL`` times the field's size: the field is first divided by a
  power of two near its largest coordinate, which is exact) absorbs the rounding of a
  segment that passes exactly through a corner; an axis-parallel component lying on a
  box's boundary line is decided by comparison, so running along an edge is allowed.
* A positive-length piece of a segment can lie in the interior of the *union* of boxes
  without entering any open box only by running along a seam (in the plane two boxes,
  one each side, sharing the edge); seams are found once per field (:func:`find_seams`).
* At a node ``v`` the boxes whose closure contains ``v`` are decided by direction alone:
  a segment leaving ``v`` enters such a box iff it enters immediately, which depends only
  on the signs of the direction's components
  (:func:`~shovel.planning.coarse.boxes.direction_blocked`). This decides, exactly and
  without a tolerance, both the boxes touching an edge's ends and the ε → 0 limit of the
  pruning rule (an extension by a small enough ε meets only boxes that touch the corner).
* Every other box is found through an index of each source node
  (:class:`~shovel.planning.coarse.boxes.SourceIndex`; in the plane an *angular index*:
  boxes are bucketed by the angular bins they cover, widened by a margin far above
  rounding). A segment ending before the nearest box of its bin is clear; one reaching
  past the far corner of a box spanning its whole bin (shrunk by the margin) is blocked;
  any other is clipped against its bin's boxes in distance order, and is clear once the
  next box is farther than the segment is long. Boxes outside the bin cannot meet the
  segment, so this is the full test, only faster.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any, Callable

import numpy as np

from shovel.planning.coarse.boxes import (
    BLOCK_ELEMENTS,
    SourceIndex,
    bounds_as_boxes,
    clear_from_sources,
    clear_sorted,
    code_bits,
    direction_blocked,
    divided,
    expand_ranges,
    keep_by_extension,
    n_codes,
    pair_codes,
    points_in_bounds,
    power_of_two_scale,
    reach_table,
    solid_boxes,
    source_index,
)
from shovel.planning.coarse.field import Field, points_in_obstacles
from shovel.planning.coarse.space import space_of

#: Length tolerance of the segment test, relative to the field's scale.
REL_TOL = 1e-9

#: Most source rows per block of the graph's pairs: small blocks keep the (rows x nodes)
#: matrices in the cache (measured fastest in both dimensions, bench/planner*.py).
SOURCE_ROWS = 128

#: ``progress(phase, fraction)``: how far a long computation is (the CLI shows it,
#: ``daemon/cli/progress.py``); pure code only calls it.
Progress = Callable[[str, float], None]
#: The phase name of the graph's pairs.
GRAPH_PHASE = "visibility graph"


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
    points : (N, dim) node coordinates; ``points[start]`` and ``points[goal]`` included.
    edges : (E, 2) int, ``i < j``, the edges kept (after pruning when ``pruned``).
    lengths : (E,) Euclidean edge lengths.
    start, goal : node indices of the start and the goal.
    edges_unpruned : number of edges before pruning (fig. 4.1a).
    unpruned : (E0, 2) the edges before pruning, when asked for (plots), else None.
    pruned : whether ``edges`` is the pruned graph (fig. 4.1b).
    node_set : how the nodes were chosen where that needs saying (in a 3D field the
        :class:`~shovel.planning.coarse.visibility3d.Nodes3D` of the edge points), else
        None (the plane's corners).
    segment_test : the :class:`SegmentTest` the graph was built with (its field's scale,
        boxes and seams), for testing other segments on the same field.
    """

    points: np.ndarray
    edges: np.ndarray
    lengths: np.ndarray
    start: int
    goal: int
    edges_unpruned: int
    unpruned: np.ndarray | None = None
    pruned: bool = True
    node_set: Any = None
    segment_test: Any = dc_field(default=None, repr=False, compare=False)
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


# ---------------------------------------------------------------------------------------
# the per-dimension pieces and the skeleton written once over them


@dataclass(frozen=True)
class GraphPieces:
    """What the visibility graph does differently in the plane and in space (the rest is
    :func:`visibility_graph` and :func:`segments_clear`, written once).

    Attributes
    ----------
    nodes : ``(field, start, goal, spacing, scale) -> (points, blocked, node_set)``: the
        nodes of the field (divided by ``scale``), start and goal first, with their
        :func:`~shovel.planning.coarse.boxes.direction_blocked` table and what
        :attr:`VisibilityGraph.node_set` reports (in field units).
    index : ``(sources, mins, maxs, directions) -> SourceIndex`` of a block of sources;
        ``directions`` are the bit sets of the direction codes tested from each.
    max_sources : the most sources one index may hold.
    seams : ``(mins, maxs) -> seams`` whose ``blocked(p, q, tol)`` says which segments
        run along a seam (in the union's interior, entering no open box).
    pair_filter : ``points -> (i, j, code) -> keep`` or None: candidate pairs to leave
        out before testing (in space the axis-parallel pairs with a node between them).
    """

    nodes: Callable[..., tuple[np.ndarray, np.ndarray, Any]]
    index: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], SourceIndex]
    max_sources: int
    seams: Callable[[np.ndarray, np.ndarray], Any]
    pair_filter: Callable[[np.ndarray], Callable[..., np.ndarray]] | None = None


def segments_clear(p: np.ndarray, q: np.ndarray, field: Field, check_bounds: bool = True,
                   seams: Any = None) -> np.ndarray:
    """Whether each segment ``p[i] -> q[i]`` enters no obstacle interior (and stays in bounds).

    Exact up to a length tolerance of ``REL_TOL`` times the field's size: running along an edge
    (or a face) or through a corner is allowed, running along a seam is not (§4.1,
    docs/reference.md). Vectorized: boxes are sorted by distance from each segment's start and
    tested in rounds (module docstring). Any dimension. For many calls on one field,
    :class:`SegmentTest` finds the field's scale, solid boxes and seams once.

    Parameters
    ----------
    p, q : (M, dim) segment ends.
    field : the obstacle field.
    check_bounds : also require both ends within the closed bounds (then, the bounds
        being convex, the whole segment is).
    seams : the field's seams if already computed (``seams`` of :class:`GraphPieces`).

    Returns
    -------
    (M,) bool.
    """
    p = np.atleast_2d(np.asarray(p, dtype=float))
    q = np.atleast_2d(np.asarray(q, dtype=float))
    test = SegmentTest.of(field, p, q, seams=seams)
    return test.scaled(p / test.scale, q / test.scale, check_bounds)


@dataclass(frozen=True)
class SegmentTest:
    """:func:`segments_clear` on one field, with the field divided by its power-of-two
    scale (:func:`~shovel.planning.coarse.boxes.power_of_two_scale`), its solid boxes and
    its seams found once: the visibility graph's test, kept on the graph for the 3D slide
    (:attr:`VisibilityGraph.segment_test`), which tests its moved legs with it."""

    original: Field
    field: Field            # divided by scale
    scale: float
    tol: float
    mins: np.ndarray
    maxs: np.ndarray
    seams: Any

    @classmethod
    def of(cls, field: Field, *points: np.ndarray, seams: Any = None) -> SegmentTest:
        """The test of ``field`` at the scale that covers it and ``points`` (``seams``:
        the field's, if already computed, used when the scale is 1)."""
        scale = power_of_two_scale(field, *points)
        if scale != 1.0:
            field_s, seams = divided(field, scale), None
        else:
            field_s = field
        mins, maxs = solid_boxes(field_s.mins, field_s.maxs)
        if seams is None:
            seams = bounded_seams(space_of(field.dim).visibility, field_s, mins, maxs)
        return cls(original=field, field=field_s, scale=scale,
                   tol=REL_TOL * field_s.scale(), mins=mins, maxs=maxs, seams=seams)

    def __call__(self, p: np.ndarray, q: np.ndarray, check_bounds: bool = True) -> np.ndarray:
        """:func:`segments_clear` of ``p -> q`` (field units) on this field."""
        p = np.atleast_2d(np.asarray(p, dtype=float))
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if p.size and max(float(np.abs(p).max()), float(np.abs(q).max())) >= self.scale:
            return segments_clear(p, q, self.original, check_bounds)   # beyond the scale
        return self.scaled(p / self.scale, q / self.scale, check_bounds)

    def scaled(self, p: np.ndarray, q: np.ndarray, check_bounds: bool = True) -> np.ndarray:
        """The test of ``p -> q`` given already divided by :attr:`scale`."""
        field = self.field
        ok = np.ones(p.shape[0], dtype=bool)
        if check_bounds:
            ok &= points_in_bounds(field, p) & points_in_bounds(field, q)
        mins, maxs = self.mins, self.maxs
        if mins.shape[0] == 0:
            return ok
        point = np.nonzero(ok & np.all(p == q, axis=1))[0]  # a point lies in an interior or not
        if point.size:
            ok[point] = ~points_in_obstacles(mins, maxs, p[point])
        idx = np.nonzero(ok)[0]
        ok[idx] = clear_sorted(p[idx], q[idx], mins, maxs, self.tol)
        idx = np.nonzero(ok)[0]
        ok[idx] = ~self.seams.blocked(p[idx], q[idx], self.tol)
        return ok


def bounded_seams(pieces: GraphPieces, field: Field, mins: np.ndarray,
                  maxs: np.ndarray) -> Any:
    """The seams of the boxes ``mins, maxs`` and of the field's bounds taken as walls (the
    slabs outside them, :func:`~shovel.planning.coarse.boxes.bounds_as_boxes`): an obstacle
    flush with a bound seals the passage along it as a seam between two obstacles does,
    instead of leaving a path of zero width along the bound (issue 14)."""
    if field.bounds is None:
        return pieces.seams(mins, maxs)
    bmins, bmaxs = bounds_as_boxes(field.bounds, field.scale(), field.dim)
    return pieces.seams(np.vstack([mins, bmins]), np.vstack([maxs, bmaxs]))


def visibility_graph(field: Field, start: np.ndarray, goal: np.ndarray, prune: bool = True,
                     eps: float | None = None, keep_unpruned: bool = False,
                     count_unpruned: bool = True, spacing: float | None = None,
                     progress: Progress | None = None) -> VisibilityGraph:
    """The visibility graph of ``field`` with ``start`` and ``goal`` (§4.1, fig. 4.1).

    Parameters
    ----------
    field : the obstacle field (already grown by any margin); start and goal must be free.
    start, goal : (dim,) points.
    prune : drop the edges that can never be on a shortest path (§4.1, fig. 4.2): those
        whose extension past a corner end (not the start or goal) enters an obstacle.
    eps : length of that extension. ``None`` (default) decides the limit ε → 0 exactly
        (:func:`~shovel.planning.coarse.boxes.direction_blocked`); a number extends each
        edge by ``eps`` and tests the extension like any segment, as the report does
        (then a gap narrower than ``eps`` next to a corner can prune an edge wrongly).
    keep_unpruned : also keep the edge list before pruning (for plots, fig. 4.1a).
    count_unpruned : test every pair, so that ``edges_unpruned`` is the exact size of the
        graph before pruning. If False (and not ``keep_unpruned``), only the pairs that
        survive pruning are tested and ``edges_unpruned`` is ``-1`` (unknown).
    spacing : in a 3D field the spacing of the points along the box edges
        (:func:`~shovel.planning.coarse.visibility3d.edge_points`); unused in the plane,
        where shortest routes bend only at corners.
    progress : called ``progress("visibility graph", fraction)`` after each block of
        source rows, with the fraction of the node pairs done (for a long 3D plan).

    Returns
    -------
    VisibilityGraph
    """
    pieces = space_of(field.dim).visibility
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    test = SegmentTest.of(field, start, goal)
    scale, field, mins, maxs = test.scale, test.field, test.mins, test.maxs
    start, goal = start / scale, goal / scale
    eps = None if eps is None else float(eps) / scale
    points, blocked, node_set = pieces.nodes(field, start, goal, spacing, scale)
    seams = test.seams
    terminal = np.zeros(points.shape[0], dtype=bool)
    terminal[:2] = True
    test_all = count_unpruned or keep_unpruned or not (prune and eps is None)
    edges, kept = _visible_pairs(points, blocked, terminal, mins, maxs, seams,
                                 test.tol, pieces, test_all, progress)
    if prune and eps is not None:
        kept = keep_by_extension(points, edges, terminal, eps,
                                 lambda p, q: test.scaled(p, q, check_bounds=False))
    unpruned = edges if keep_unpruned else None
    n_unpruned = int(edges.shape[0]) if test_all else -1
    if prune:
        edges = edges[kept]
    d = points[edges[:, 1]] - points[edges[:, 0]]
    lengths = np.sqrt(np.einsum("ij,ij->i", d, d)) * scale
    return VisibilityGraph(points=points * scale, edges=edges.astype(np.int64),
                           lengths=lengths, start=0, goal=1, edges_unpruned=n_unpruned,
                           unpruned=unpruned, pruned=prune, node_set=node_set,
                           segment_test=test)


def _visible_pairs(points: np.ndarray, blocked: np.ndarray, terminal: np.ndarray,
                   mins: np.ndarray, maxs: np.ndarray, seams: Any, tol: float,
                   pieces: GraphPieces, test_all: bool,
                   progress: Progress | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The visible node pairs ``(i, j)``, ``i < j``, in order, and whether each survives the
    exact pruning (its ends' direction tables), block by block of source rows.

    A pair is a candidate when the segment leaves neither end into a box touching it
    (direction codes ``code`` at ``i``, ``top - code`` at ``j``); it survives the pruning
    when its extension past each non-terminal end does not enter one either. With
    ``test_all`` False only the survivors are tested.
    """
    n_pts, dim = points.shape
    n_box = mins.shape[0]
    top = n_codes(dim) - 1
    bits = code_bits(blocked)
    pair_filter = None if pieces.pair_filter is None else pieces.pair_filter(points)
    rows_per_block = max(1, min((2 * BLOCK_ELEMENTS) // max(1, n_box),
                                (2 * BLOCK_ELEMENTS) // max(1, n_pts), SOURCE_ROWS,
                                pieces.max_sources))
    edges_all, kept_all = [], []
    total_pairs = max(1, n_pts * (n_pts - 1) // 2)
    for a in range(0, n_pts - 1, rows_per_block):
        b = min(n_pts - 1, a + rows_per_block)
        if progress is not None:      # the pairs of the rows before this block are done
            progress(GRAPH_PHASE, 1.0 - (n_pts - a) * (n_pts - a - 1) / 2 / total_pairs)
        # pairs (i, j), i in rows [a, b), j > i, as a (rows, columns a+1 ...) matrix
        code = pair_codes(points[a:b, None, :], points[None, a + 1:, :])
        back = top - code
        bi, bj = bits[a:b, None], bits[None, a + 1:]
        upper = np.arange(n_pts - a - 1)[None, :] >= np.arange(b - a)[:, None]
        cand = upper & ((bi >> code) & 1 == 0) & ((bj >> back) & 1 == 0)
        keep = (terminal[a:b, None] | ((bi >> back) & 1 == 0)) \
            & (terminal[None, a + 1:] | ((bj >> code) & 1 == 0))
        if not test_all:
            cand &= keep
        r, c = np.nonzero(cand)
        i, j, keep, code = a + r, a + 1 + c, keep[r, c], code[r, c]
        if pair_filter is not None:
            sel = pair_filter(i, j, code)
            i, j, keep, code, r = i[sel], j[sel], keep[sel], code[sel], r[sel]
        if not i.size:
            continue
        vis = np.ones(i.size, dtype=bool)
        if n_box:
            width = top + 1
            used = np.bincount(r * width + code, minlength=(b - a) * width) > 0
            index = pieces.index(points[a:b], mins, maxs, code_bits(used.reshape(-1, width)))
            vis = clear_from_sources(points[i], points[j], r, index, mins, maxs, tol)
            sel = np.nonzero(vis)[0]
            vis[sel] = ~seams.blocked(points[i[sel]], points[j[sel]], tol)
        edges_all.append(np.stack([i[vis], j[vis]], axis=1))
        kept_all.append(keep[vis])
    edges = np.concatenate(edges_all) if edges_all else np.zeros((0, 2), np.int64)
    kept = np.concatenate(kept_all) if kept_all else np.zeros(0, bool)
    if progress is not None:
        progress(GRAPH_PHASE, 1.0)
    return edges, kept


# ---------------------------------------------------------------------------------------
# the plane's pieces: corners, seams, the angular index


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

    def blocked(self, p: np.ndarray, q: np.ndarray, tol: float) -> np.ndarray:
        """Whether each axis-parallel segment runs along a seam for a length above ``tol``."""
        out = np.zeros(p.shape[0], dtype=bool)
        for k in (0, 1):
            o = 1 - k
            line = self.line[k]
            cand = np.nonzero((p[:, k] == q[:, k]) & (p[:, o] != q[:, o]))[0]
            if not line.size or not cand.size:
                continue
            c = p[cand, k]
            owner, pos = expand_ranges(np.searchsorted(line, c, side="left"),
                                       np.searchsorted(line, c, side="right"))
            seg = cand[owner]
            a = np.minimum(p[seg, o], q[seg, o])
            b = np.maximum(p[seg, o], q[seg, o])
            overlap = np.minimum(b, self.hi[k][pos]) - np.maximum(a, self.lo[k][pos])
            out[seg[overlap > tol]] = True
        return out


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
        owner, pos = expand_ranges(left, right)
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


def pseudo_angle(d: np.ndarray) -> np.ndarray:
    """A cheap strictly increasing function of ``atan2(dy, dx)`` onto ``[0, 4)``.

    Opposite directions differ by exactly 2, so an angular width below pi is a
    pseudo-angular width below 2. Zero vectors give NaN.
    """
    return _pseudo_angle_xy(d[..., 0], d[..., 1])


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


#: Direction codes that can reach a box, by the box's position (``reach_table``).
_REACH = reach_table(2)


def _angle_bin(d: np.ndarray) -> np.ndarray:
    """The angular bin ``0 .. ANGLE_BINS - 1`` of each direction ``d`` (M, 2)."""
    nb = ANGLE_BINS
    k = np.floor(pseudo_angle(d) / (4.0 / nb))
    return np.where(np.isfinite(k), k, 0).astype(np.int64) % nb


def _angular_index(sources: np.ndarray, mins: np.ndarray, maxs: np.ndarray,
                   directions: np.ndarray) -> SourceIndex:
    """The angular :class:`~shovel.planning.coarse.boxes.SourceIndex` of ``sources``
    (R, 2), R * ANGLE_BINS <= 2**16: group ``s * ANGLE_BINS + k`` lists the boxes that
    meet angular bin ``k`` as seen from source ``s``, and ``far_spanning`` the nearest far
    corner of a box covering the whole bin.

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
    state = 3 * np.where(lx >= 0, 2, np.where(hx <= 0, 0, 1)).astype(np.uint8) \
        + np.where(ly >= 0, 2, np.where(hy <= 0, 0, 1)).astype(np.uint8)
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
    owner, k = expand_ranges(k_lo, k_hi + 1)   # keeps the distance order of the pairs
    key = s[owner] * nb + k % nb
    n_groups = n_src * nb
    perm = np.argsort(key.astype(np.uint16) if n_groups <= 1 << 16 else key, kind="stable")
    owner = owner[perm]                # stable: distance order within each group
    # bins a box covers whole (shrunk by the margin): beyond its far corner, blocked
    span_lo = np.ceil((a_min + _ANGLE_MARGIN) * inv_width).astype(np.int64)
    span_hi = np.floor((a_max - _ANGLE_MARGIN) * inv_width).astype(np.int64) - 1
    spans = np.nonzero(span_hi >= span_lo)[0]
    o2, k2 = expand_ranges(span_lo[spans], span_hi[spans] + 1)
    far_spanning = np.full(n_groups, np.inf)
    np.minimum.at(far_spanning, s[spans[o2]] * nb + k2 % nb, far[spans[o2]])
    return source_index(key[perm], box[owner], near[owner], n_groups, nb, _angle_bin,
                        far_spanning)


#: Direction codes of the four diagonal directions: a point is in the interior of the
#: union of boxes iff segments leaving it in all four enter it (every open quadrant
#: around it is covered by a box touching it), as in ``field.points_in_obstacles``.
_DIAGONALS = [0, 2, 6, 8]


def graph_nodes(field: Field, start: np.ndarray,
                goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Node coordinates in the plane and their
    :func:`~shovel.planning.coarse.boxes.direction_blocked` table: start, goal, then the
    distinct box corners that lie in no obstacle's interior (union semantics) and within
    the closed bounds (§4.1)."""
    lo, hi = field.mins, field.maxs
    corners = np.concatenate([lo, hi, np.stack([lo[:, 0], hi[:, 1]], axis=1),
                              np.stack([hi[:, 0], lo[:, 1]], axis=1)])
    corners = np.unique(corners, axis=0) if corners.size else corners.reshape(0, 2)
    corners = corners[points_in_bounds(field, corners)]
    points = np.concatenate([np.asarray(start, float)[None], np.asarray(goal, float)[None],
                             corners])
    blocked = direction_blocked(points, lo, hi)
    free = ~blocked[:, _DIAGONALS].all(axis=1)
    free[:2] = True  # the caller has checked the start and the goal
    return points[free], blocked[free]


def _plane_nodes(field: Field, start: np.ndarray, goal: np.ndarray, spacing: Any,
                 scale: float) -> tuple[np.ndarray, np.ndarray, None]:
    """``nodes`` of the plane's :class:`GraphPieces`: the corners (routes bend only there,
    so no edge points are needed: ``spacing`` is unused)."""
    points, blocked = graph_nodes(field, start, goal)
    return points, blocked, None


#: The plane's pieces of the visibility graph.
PLANE = GraphPieces(nodes=_plane_nodes, index=_angular_index,
                    max_sources=(1 << 16) // ANGLE_BINS, seams=find_seams)
