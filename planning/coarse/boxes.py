"""Axis-aligned boxes in any dimension: the geometry the coarse planner is built on.

One module for the plane (report §4.1) and for space (§8): every function here works on
``(n, dim)`` arrays of closed boxes ``[mins, maxs]`` for ``dim`` 2 or 3, and the
visibility graphs of both (:mod:`.visibility`, :mod:`.visibility3d`) and the turning
searches (:mod:`.turning`, :mod:`.turning3d`) call it. Free space is the closure of
what the boxes leave (docs/reference.md): a point is blocked iff it lies in the interior of
their *union*.

Directions
----------
The sign pattern of a direction ``d``, one of ``-, 0, +`` per axis, is its *code*
``sum_k (sign d_k + 1) 3**(dim - 1 - k)`` (:func:`direction_code`), ``0 .. 3**dim - 1``;
the code of ``-d`` is ``3**dim - 1 - code(d)``. A segment leaving a point ``v`` of a box's
closure enters the box at once or never, and which one depends on the code alone
(:func:`direction_blocked`): this decides exactly, without a tolerance, the boxes
touching an edge's ends and the ε → 0 limit of the report's ε-extension pruning (§4.1,
fig. 4.2).

Segments against open boxes
---------------------------
A segment ``P + t (Q - P)``, ``t in [0, 1]``, enters an open box iff the Liang-Barsky
clip against the open slabs leaves an interval longer than a length tolerance
(:func:`enters_open_boxes`). Boxes are tested in distance order from the segment's
start, and a segment is clear once the next box is farther than it is long
(:func:`clear_by_rounds`); a per-source index of the boxes by direction
(:class:`SourceIndex`) narrows that list for the visibility graph.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

#: Upper bound on (rows x columns) elements handled in one vectorized block.
BLOCK_ELEMENTS = 1 << 21

#: Boxes per segment tested in the first round of :func:`clear_by_rounds`.
FIRST_ROUND = 4


def expand_ranges(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges ``[left[i], right[i])`` return (owner i, position) for every element,
    in the order of the ranges."""
    counts = np.maximum(right - left, 0)
    owner = np.repeat(np.arange(left.size), counts)
    shift = left - (np.cumsum(counts) - counts)   # position = shift[owner] + element index
    return owner, shift[owner] + np.arange(owner.size)


# ---------------------------------------------------------------------------------------
# boxes, bounds and scale


def solid_boxes(mins: np.ndarray, maxs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boxes with an interior (a box flat on some axis never blocks anything)."""
    keep = np.all(maxs > mins, axis=1)
    return mins[keep], maxs[keep]


def box_distances(points: np.ndarray, mins: np.ndarray, maxs: np.ndarray) -> np.ndarray:
    """(P, n) Euclidean distance from each point to each closed box."""
    p = points[:, None, :]
    gap = np.maximum(np.maximum(mins[None] - p, p - maxs[None]), 0.0)
    return np.sqrt(np.einsum("ijk,ijk->ij", gap, gap))


def points_in_bounds(field: Any, pts: np.ndarray) -> np.ndarray:
    """Whether each point lies within the field's closed bounds."""
    if field.bounds is None:
        return np.ones(pts.shape[0], dtype=bool)
    return np.all((pts >= field.bounds[0]) & (pts <= field.bounds[1]), axis=1)


def bounds_as_boxes(bounds: np.ndarray | None, reach: float,
                    dim: int) -> tuple[np.ndarray, np.ndarray]:
    """``2 dim`` slabs covering the outside of ``bounds`` out to ``reach`` beyond them (the
    one below and the one above each axis in turn), so that "stays within the closed
    bounds" becomes "enters none of these boxes". ``bounds`` is ``[lo, hi]`` or None."""
    if bounds is None:
        return np.zeros((0, dim)), np.zeros((0, dim))
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    outer_lo, outer_hi = lo - reach, hi + reach
    mins, maxs = [], []
    for k in range(lo.size):
        for side in (lo, hi):
            a, b = outer_lo.copy(), outer_hi.copy()
            if side is lo:
                b[k] = lo[k]
            else:
                a[k] = hi[k]
            mins.append(a)
            maxs.append(b)
    return np.array(mins), np.array(maxs)


def power_of_two_scale(field: Any, *points: np.ndarray) -> float:
    """A power of two at or just above the largest coordinate magnitude (1 if all zero).

    The planner works on the field divided by it: the division is exact, so every
    equality the exactness arguments rely on survives, squares neither overflow nor
    underflow, and the length tolerance is relative to the field's size."""
    parts = [field.mins, field.maxs, *points]
    parts += [v for v in (field.bounds, field.start, field.goal) if v is not None]
    m = max((float(np.max(np.abs(v))) for v in parts if np.size(v)), default=0.0)
    return float(np.ldexp(1.0, int(np.frexp(m)[1]))) if m > 0 else 1.0


def divided(field: Any, scale: float) -> Any:
    """The field with every coordinate (and the margin) divided by ``scale``."""
    if scale == 1.0:
        return field

    def div(v: np.ndarray | None) -> np.ndarray | None:
        return None if v is None else v / scale

    return replace(field, mins=field.mins / scale, maxs=field.maxs / scale,
                   bounds=div(field.bounds), start=div(field.start), goal=div(field.goal),
                   margin=field.margin / scale)


# ---------------------------------------------------------------------------------------
# direction codes and the tables over them


def n_codes(dim: int) -> int:
    """Number of direction sign codes in ``dim`` dimensions, ``3**dim``."""
    return 3 ** dim


def direction_code(d: np.ndarray) -> np.ndarray:
    """Index ``0 .. 3**dim - 1`` of the sign pattern of directions ``d`` (``..., dim``);
    the code of ``-d`` is ``3**dim - 1 - code(d)``."""
    s = np.sign(d).astype(np.int64) + 1
    code = s[..., 0]
    for k in range(1, d.shape[-1]):
        code = code * 3 + s[..., k]
    return code


def pair_codes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`direction_code` of ``b - a`` by comparisons (broadcast), as ``uint8``."""
    code = None
    for k in range(a.shape[-1]):
        ak, bk = a[..., k], b[..., k]
        s = (bk > ak).astype(np.uint8)   # sign + 1, in place: 0, 1 or 2
        s += 1
        s -= bk < ak
        if code is None:
            code = s
        else:
            code *= 3
            code += s
    return code


def code_bits(table: np.ndarray) -> np.ndarray:
    """Rows of a ``(N, 3**dim)`` bool table as bit sets (bit ``c`` for code ``c``)."""
    width = table.shape[1]
    dtype = np.uint16 if width <= 16 else np.int64
    return (table.astype(dtype) << np.arange(width, dtype=dtype)).sum(axis=1).astype(dtype)


def sign_patterns(dim: int) -> np.ndarray:
    """``(3**dim, dim)`` the signs ``-1, 0, 1`` of every code, row ``c`` for code ``c``."""
    c = np.arange(n_codes(dim))
    return np.stack([(c // 3 ** (dim - 1 - k)) % 3 - 1 for k in range(dim)], axis=1)


def reach_table(dim: int) -> np.ndarray:
    """For a box's position relative to a viewpoint, coded like a direction per axis with
    sign ``+`` for a box at or beyond the viewpoint's coordinate (``lo >= 0``), ``-`` for
    one at or before it (``hi <= 0``) and ``0`` for one straddling it: the bit set of the
    direction codes whose rays can enter it (the sign along each axis must point
    towards the box, or be anything when it straddles)."""
    signs = sign_patterns(dim)
    state, direction = signs[:, None, :], signs[None, :, :]
    ok = np.all((state == 0) | (state == direction), axis=2)   # (states, codes)
    return code_bits(ok)


def orthant_masks(dim: int) -> np.ndarray:
    """``(3**dim, 2**dim)`` bit masks: what a box containing the node must satisfy to cover
    orthant ``o`` around ``v + t d`` (``t -> 0+``) for sign code ``c``.

    Per axis ``k`` bit ``2k`` means the box reaches below the node (``v_k > lo_k``), bit
    ``2k + 1`` above it (``v_k < hi_k``). Moving with sign + along ``k`` the point is covered
    on both sides of it by a box reaching above ``v``; with sign - by a box reaching below;
    with sign 0 a box must reach to the side ``o_k`` of the orthant.
    """
    signs = sign_patterns(dim)
    orth = (np.arange(2 ** dim)[:, None] >> np.arange(dim)[None, :]) & 1     # (2**dim, dim)
    up = (signs[:, None, :] > 0) | ((signs[:, None, :] == 0) & (orth[None] == 1))
    bit = 2 * np.arange(dim) + up
    return (np.int64(1) << bit).sum(axis=2)


_ORTHANT_MASKS = {dim: orthant_masks(dim) for dim in (2, 3)}


# ---------------------------------------------------------------------------------------
# points against boxes


def containment_pairs(points: np.ndarray, mins: np.ndarray,
                      maxs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point index, box index) for every box whose closure contains the point, ordered by
    point then box."""
    pi, bi = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    step = max(1, (2 * BLOCK_ELEMENTS) // max(1, mins.shape[0]))
    for a in range(0, points.shape[0], step):
        p = points[a:a + step]
        inside = (p[:, 0, None] >= mins[None, :, 0]) & (p[:, 0, None] <= maxs[None, :, 0])
        for k in range(1, points.shape[1]):   # one axis at a time: no (P, n, dim) temporary
            inside &= (p[:, k, None] >= mins[None, :, k]) & (p[:, k, None] <= maxs[None, :, k])
        r, c = np.nonzero(inside)
        pi.append(r + a)
        bi.append(c)
    return np.concatenate(pi), np.concatenate(bi)


def direction_blocked(points: np.ndarray, mins: np.ndarray, maxs: np.ndarray) -> np.ndarray:
    """For each point and direction sign code, whether a segment leaving the point in such
    a direction runs into the interior of the union of boxes at once.

    Only boxes whose closure contains the point matter, and for them the answer depends on
    the signs of the direction's components only: ``v + t d`` for small ``t > 0`` lies in
    the union's interior iff every one of the ``2**dim`` orthants around it is covered by
    one of those boxes (the orthant test of
    :func:`~shovel.planning.coarse.field.points_in_obstacles`, taken to the limit). Seams
    through the point (boxes sharing an edge or a face, four round a common edge) come
    out of the same test. The exact ε → 0 form of the report's ε-extension test (§4.1,
    fig. 4.2).

    Returns
    -------
    (N, 3**dim) bool, indexed by :func:`direction_code`.
    """
    n_pts, dim = points.shape
    required = _ORTHANT_MASKS[dim]
    table = np.zeros((n_pts, n_codes(dim)), dtype=bool)
    pi, bi = containment_pairs(points, mins, maxs)
    if not pi.size:
        return table
    v, lo, hi = points[pi], mins[bi], maxs[bi]
    bits = ((v > lo).astype(np.int64) << (2 * np.arange(dim))).sum(axis=1) \
        + ((v < hi).astype(np.int64) << (2 * np.arange(dim) + 1)).sum(axis=1)
    first = np.concatenate([[0], np.nonzero(np.diff(pi))[0] + 1])
    # covered[pair, c, o] -> any over the pairs of a point -> all over the orthants
    for c in range(n_codes(dim)):
        req = required[c]
        cov = (bits[:, None] & req[None, :]) == req[None, :]          # (pairs, 2**dim)
        per_point = np.logical_or.reduceat(cov, first, axis=0)        # (points hit, 2**dim)
        table[pi[first], c] = per_point.all(axis=1)
    return table


# ---------------------------------------------------------------------------------------
# segments against boxes


def enters_open_boxes(p: np.ndarray, d: np.ndarray, length: np.ndarray, lo: np.ndarray,
                      hi: np.ndarray, tol: float) -> np.ndarray:
    """Liang-Barsky against open boxes: whether ``p + t d``, ``t in [0, 1]``, runs inside
    box ``[lo, hi]`` for a length above ``tol``. Arrays broadcast over all but the last
    (coordinate) axis; ``length`` is ``|d|`` without it.

    A zero direction component needs no special case: its slab parameters are -inf and
    +inf when the segment lies strictly inside the slab (no constraint), both +inf or
    both -inf when outside (empty), and NaN when it lies on the slab's boundary plane;
    ``maximum``/``minimum`` propagate the NaN and the final comparison is then False —
    a segment running along a box's face never enters it.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        t_in = t_out = None
        for k in range(p.shape[-1]):
            inv = 1.0 / d[..., k]
            a = (lo[..., k] - p[..., k]) * inv
            b = (hi[..., k] - p[..., k]) * inv
            near, far = np.minimum(a, b), np.maximum(a, b)
            t_in = near if t_in is None else np.maximum(t_in, near)
            t_out = far if t_out is None else np.minimum(t_out, far)
        return (np.minimum(t_out, 1.0) - np.maximum(t_in, 0.0)) * length > tol


def closed_clip(p: np.ndarray, d: np.ndarray, lo: np.ndarray,
                hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parameters ``[t0, t1]`` (within ``[0, 1]``) where ``p + t d`` lies in the closed box;
    ``t0 > t1`` when it does not meet it. Row-matched arrays ``(M, dim)``."""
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


def clear_by_rounds(p: np.ndarray, q: np.ndarray, ptr: np.ndarray, end: np.ndarray,
                    members: np.ndarray, member_dist: np.ndarray, mins: np.ndarray,
                    maxs: np.ndarray, tol: float) -> np.ndarray:
    """Whether each segment ``p -> q`` enters none of the open boxes
    ``members[ptr:end]`` (listed by increasing distance ``member_dist`` from ``p``).

    Two rounds on flat (segment, box) pairs: the first tests each segment's nearest
    :data:`FIRST_ROUND` boxes (most blocked segments stop there), the second all the rest
    that are not farther from ``p`` than the segment is long (no farther box can reach it).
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
    for take in (FIRST_ROUND, None):
        a_ptr, a_end = ptr[active], end[active]
        stop = a_end if take is None else np.minimum(a_end, a_ptr + take)
        hit = np.zeros(active.size, dtype=bool)
        chunk = max(1, BLOCK_ELEMENTS // max(1, FIRST_ROUND if take else 64))
        for c0 in range(0, active.size, chunk):
            sl = slice(c0, c0 + chunk)
            owner, pos = expand_ranges(a_ptr[sl], stop[sl])
            seg = active[sl][owner]
            near = member_dist[pos] <= length[seg] + tol
            owner, pos, seg = owner[near], pos[near], seg[near]
            box = members[pos]
            enters = enters_open_boxes(p[seg], d[seg], length[seg], mins[box], maxs[box],
                                       tol)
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


def clear_sorted(p: np.ndarray, q: np.ndarray, mins: np.ndarray, maxs: np.ndarray,
                 tol: float) -> np.ndarray:
    """Whether each segment enters none of the open boxes, testing every box in order of
    distance from the segment's start (:func:`clear_by_rounds`)."""
    ok = np.ones(p.shape[0], dtype=bool)
    n = mins.shape[0]
    rows = max(1, (2 * BLOCK_ELEMENTS) // max(1, n))
    for a in range(0, p.shape[0], rows):
        sl = slice(a, a + rows)
        pa, qa = p[sl], q[sl]
        dist = box_distances(pa, mins, maxs)
        order = np.argsort(dist, axis=1)
        dist_sorted = np.take_along_axis(dist, order, axis=1)
        ptr = np.arange(pa.shape[0]) * n
        ok[sl] = clear_by_rounds(pa, qa, ptr, ptr + n, order.ravel(), dist_sorted.ravel(),
                                 mins, maxs, tol)
    return ok


@dataclass(frozen=True)
class SourceIndex:
    """Boxes around a block of source nodes, bucketed by the directions they cover.

    Group ``g = s * n_bins + bin`` lists, by increasing distance from source ``s``, the
    boxes that a segment leaving ``s`` in direction bin ``bin`` may enter:
    ``members[start[g]:end[g]]``, ``member_dist`` their distances, ``near_first[g]`` the
    nearest. ``far_spanning[g]`` is the smallest farthest-corner distance of a box that
    covers the whole bin, beyond which every segment in it is blocked (``inf`` where no
    box is known to). Boxes touching a source are left out (:func:`direction_blocked`
    decides them). ``bin_of`` maps directions ``(M, dim)`` to their bins: the binning is
    the per-dimension part (angles round a point in the plane, the faces of a cube in
    space).
    """

    start: np.ndarray
    end: np.ndarray
    members: np.ndarray
    member_dist: np.ndarray
    near_first: np.ndarray
    far_spanning: np.ndarray
    n_bins: int
    bin_of: Callable[[np.ndarray], np.ndarray]


def source_index(key: np.ndarray, box: np.ndarray, dist: np.ndarray, n_groups: int,
                 n_bins: int, bin_of: Callable[[np.ndarray], np.ndarray],
                 far_spanning: np.ndarray | None = None) -> SourceIndex:
    """The :class:`SourceIndex` of (group ``key``, ``box``, distance ``dist``) memberships
    sorted by key and, within a group, by distance."""
    counts = np.bincount(key, minlength=n_groups)
    end = np.cumsum(counts)
    start = end - counts
    near_first = np.full(n_groups, np.inf)
    full = counts > 0
    near_first[full] = dist[start[full]]
    if far_spanning is None:
        far_spanning = np.full(n_groups, np.inf)
    return SourceIndex(start, end, box, dist, near_first, far_spanning, n_bins, bin_of)


def clear_from_sources(p: np.ndarray, q: np.ndarray, src_local: np.ndarray,
                       index: SourceIndex, mins: np.ndarray, maxs: np.ndarray,
                       tol: float) -> np.ndarray:
    """Whether segments from the indexed sources enter none of the open boxes not touching
    their source: decided in one comparison when the segment ends before the nearest box
    of its direction bin, or reaches beyond a box that spans the bin; else tested in
    distance-ordered rounds against that bin's boxes (:func:`clear_by_rounds`)."""
    d = q - p
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    g = src_local * index.n_bins + index.bin_of(d)
    clear = (length == 0) | (index.near_first[g] > length + tol)
    blocked = ~clear & (length > index.far_spanning[g] + tol)
    rest = np.nonzero(~clear & ~blocked)[0]
    clear[rest] = clear_by_rounds(p[rest], q[rest], index.start[g[rest]],
                                  index.end[g[rest]], index.members, index.member_dist,
                                  mins, maxs, tol)
    return clear


def keep_by_extension(points: np.ndarray, edges: np.ndarray, terminal: np.ndarray,
                      eps: float,
                      clear: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """The report's literal pruning (§4.1, fig. 4.2): extend each edge by ``eps`` past each
    non-terminal end and keep it when neither extension enters an obstacle, as decided by
    ``clear(p, q)`` (the field's segment test, bounds not checked)."""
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
        keep[e[nz]] &= clear(v[nz], v[nz] + eps * u)
    return keep
