"""Slide a 3D route's bends along their box edges to the shortest route of its edge sequence.

Beyond the report (§8; its routes bend at corners, §4.1). The 3D graph (:mod:`.visibility3d`)
puts nodes only at points cut along the box edges, so its route bends near, not at, the
points where the angle of arrival equals the angle of departure. With the sequence of
edges fixed, the route's length

    L(t) = sum_i |x_{i+1}(t_{i+1}) - x_i(t_i)|,   x_i(t) = a_i + t (b_i - a_i),  t_i in [0, 1],

is a sum of norms of affine maps of ``t``, so it is **convex** in ``t``: every local
minimum is the shortest route along that edge sequence. The minimum is found by
block coordinate sweeps and Newton steps. With its two neighbours fixed, a bend's best
place on its edge is closed-form (unfold the two legs into one plane round the edge line:
the point that divides the neighbours' positions along the line in the ratio of their
distances from it), clamped to the edge; the odd bends are independent given the even
ones, so each sweep moves all odd bends, then all even bends, in one vectorized step.
Sweeps alone converge only linearly on a strongly coupled chain, so projected Newton
steps move the whole chain first (the Hessian in the positions along the edges is
tridiagonal; bends held at an edge's end by the gradient stay; a step is halved until the
route is shorter); the sweeps stand in where Newton cannot step (a leg of zero length,
where the length is not smooth).

The slid route is then tested with the exact segment test
(:func:`~shovel.planning.coarse.visibility.segments_clear`): a leg that grazes a box it
does not bend at may enter it when its ends move (the case the edge-subdivision bound does
not cover, docs/field3d.md). The bends at the ends of such a leg are put back to their
graph positions and held there, the others slid again, until every leg is free (at worst
the graph's own route, which is free).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from shovel.planning.coarse.boxes import solid_boxes
from shovel.planning.coarse.field import Field
from shovel.planning.coarse.planner import polyline_length

if TYPE_CHECKING:
    from shovel.planning.coarse.visibility import SegmentTest

#: Sweeps at most, and the stop: no bend moved more than this fraction of the route length.
MAX_SWEEPS = 400
STEP_TOL = 1e-8


def bend_edges(points: np.ndarray, field: Field) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The box edge each point lies inside: ``(a, b, ok)`` with ``a, b`` (P, 3) the edge's
    ends (clipped to the bounds) and ``ok`` whether the point lies inside an edge of a
    solid box (not at its ends). Of several such edges the first box's is taken."""
    lo, hi = solid_boxes(field.mins, field.maxs)
    p = points[:, None, :]
    on_face = (p == lo[None]) | (p == hi[None])                      # (P, n, 3)
    strictly = (p > lo[None]) & (p < hi[None])
    a, b = points.copy(), points.copy()
    ok = np.zeros(points.shape[0], dtype=bool)
    for k in range(3):
        others = [o for o in range(3) if o != k]
        hit = strictly[..., k] & on_face[..., others[0]] & on_face[..., others[1]]
        rows = np.nonzero(hit.any(axis=1) & ~ok)[0]
        if not rows.size:
            continue
        box = np.argmax(hit[rows], axis=1)
        e0, e1 = lo[box, k], hi[box, k]
        if field.bounds is not None:
            e0 = np.maximum(e0, field.bounds[0][k])
            e1 = np.minimum(e1, field.bounds[1][k])
        a[rows, k], b[rows, k] = e0, e1
        ok[rows] = True
    return a, b, ok


def shortest_along_edges(w: np.ndarray, a: np.ndarray, b: np.ndarray,
                         free: np.ndarray) -> np.ndarray:
    """The route ``w`` (K, 3) with its ``free`` waypoints moved along their edges
    ``a -> b`` (axis-parallel) to the shortest route of the fixed edge sequence (module
    docstring); the ends and the other waypoints stay. A few sweeps, then projected
    Newton steps on the whole chain, then sweeps until no bend moves."""
    w = np.array(w, dtype=float)
    idx = np.nonzero(free)[0]
    if not idx.size:
        return w
    d = b[idx] - a[idx]
    length = np.linalg.norm(d, axis=1)
    usable = length > 0
    idx, d, length = idx[usable], d[usable], length[usable]
    if not idx.size:
        return w
    chain = _Chain(w, idx, a[idx], d / length[:, None], length)
    tol = STEP_TOL * max(_length(w), 1e-300)
    chain.sweeps(1, tol)                   # near the minimum at once (closed form)
    before = None
    for _ in range(NEWTON_STEPS):
        moved = chain.newton()
        if 0 <= moved <= tol:
            return chain.w                 # converged (quadratically)
        if moved < 0:
            break                          # no Newton step shortens the route
        # converging quadratically (e_k+1 = C e_k^2, C from the last two steps): the step
        # that would follow is below the tolerance, so this one needs no confirming step
        if before is not None and moved < before and moved * (moved / before) ** 2 <= tol:
            return chain.w
        before = moved
    chain.sweeps(MAX_SWEEPS, tol)
    return chain.w


#: Newton steps at most (each converges quadratically near the minimum), and the step,
#: relative to the route's length, taken without testing that it shortens the route.
NEWTON_STEPS = 30
NEWTON_SMALL = 1e-6


class _Chain:
    """The bends ``w[idx]`` on the lines ``a0 + s u``, ``s`` in ``[0, length]``; what
    depends only on the lines is indexed once here."""

    def __init__(self, w: np.ndarray, idx: np.ndarray, a0: np.ndarray, u: np.ndarray,
                 length: np.ndarray) -> None:
        self.w, self.idx, self.a0, self.u, self.length = w, idx, a0, u, length
        # per sweep group: the bends, their neighbours' rows, their lines
        self.groups = [(idx[g], idx[g] - 1, idx[g] + 1, a0[g], u[g], length[g])
                       for g in (np.arange(0, idx.size, 2), np.arange(1, idx.size, 2))
                       if g.size]
        self.legs_in_out = np.stack([idx - 1, idx])       # each bend's incoming, outgoing leg
        self.joined = np.nonzero(idx[1:] == idx[:-1] + 1)[0]   # bends joined by a leg
        self.uu = np.einsum("ij,ij->i", u[self.joined], u[self.joined + 1])

    def sweeps(self, n: int, tol: float) -> None:
        """Closed-form moves of the odd, then the even bends (module docstring)."""
        w = self.w
        # (ufuncs and einsum only: this runs on every 3D plan, numpy's Python-level
        # wrappers such as norm, clip and np.max cost more than the arithmetic here)
        with np.errstate(divide="ignore", invalid="ignore"):
            for _ in range(n):
                moved = 0.0
                for k, before, after, ag, ug, lg in self.groups:
                    dp, dq = w[before] - ag, w[after] - ag
                    sp = np.einsum("ij,ij->i", dp, ug)                 # along the line
                    sq = np.einsum("ij,ij->i", dq, ug)
                    ep, eq = dp - sp[:, None] * ug, dq - sq[:, None] * ug
                    rp = np.sqrt(np.einsum("ij,ij->i", ep, ep))        # from it
                    rq = np.sqrt(np.einsum("ij,ij->i", eq, eq))
                    both = rp + rq
                    cur = np.einsum("ij,ij->i", w[k] - ag, ug)
                    s = np.where(both > 0, sp + (sq - sp) * rp / both, cur)
                    s = np.minimum(np.maximum(s, 0.0), lg)
                    moved = max(moved, float(np.maximum.reduce(np.abs(s - cur))))
                    w[k] = ag + s[:, None] * ug
                if moved <= tol:
                    return

    def newton(self) -> float:
        """One projected Newton step on all bends (the length's gradient and its
        tridiagonal Hessian in the positions ``s``), halved until the route is shorter;
        returns how far the bends moved (-1 when no step shortens it)."""
        w, idx, a0, u, length = self.w, self.idx, self.a0, self.u, self.length
        leg = w[1:] - w[:-1]                                       # (K-1, 3)
        ell = np.maximum(np.sqrt(np.einsum("ij,ij->i", leg, leg)), 1e-300)
        n = leg / ell[:, None]
        s = np.einsum("ij,ij->i", w[idx] - a0, u)
        un_in, un_out = np.einsum("ij,kij->ki", u, n[self.legs_in_out])
        grad = un_in - un_out                                      # u . (n_in - n_out)
        # P_j = (I - n n^T) / l_j: u^T P u' = (u.u' - (u.n)(u'.n)) / l
        ell_in, ell_out = ell[self.legs_in_out]
        diag = (1.0 - un_in * un_in) / ell_in + (1.0 - un_out * un_out) / ell_out
        m = idx.size
        hess = np.diag(diag)
        nb = self.joined
        if nb.size:           # the leg between bends nb and nb + 1: nb's out, nb + 1's in
            off = -(self.uu - un_out[nb] * un_in[nb + 1]) / ell_out[nb]
            hess[nb, nb + 1] = hess[nb + 1, nb] = off
        # variables held at a bound that the gradient pushes against stay
        held = ((s <= 0) & (grad > 0)) | ((s >= length) & (grad < 0))
        act = np.nonzero(~held)[0]
        if not act.size:
            return 0.0                     # every bend held by its bound: a minimum
        h = hess if act.size == m else hess[np.ix_(act, act)]
        h.flat[::act.size + 1] += 1e-12 * max(float(diag[act].sum()) / act.size, 1e-300)
        try:
            step = np.linalg.solve(h, -grad[act])
        except np.linalg.LinAlgError:
            return -1.0
        if not math.isfinite(float(step @ step)):
            return -1.0
        before = float(ell.sum())
        full = np.zeros(m)
        full[act] = step
        # a step too small to change the length measurably is taken (the quadratic
        # regime: it is the exact minimum to rounding)
        small = float(np.maximum.reduce(np.abs(step))) <= NEWTON_SMALL * before
        for _ in range(30):
            trial = np.minimum(np.maximum(s + full, 0.0), length)
            cand = w.copy()
            cand[idx] = a0 + trial[:, None] * u
            if small or _length(cand) < before:
                moved = float(np.maximum.reduce(np.abs(trial - s)))
                self.w[:] = cand
                return moved
            full *= 0.5
        return -1.0


def _length(w: np.ndarray) -> float:
    """The polyline's length (plain: the loop's comparisons need no rescaling)."""
    d = w[1:] - w[:-1]
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).sum())


def slide_bends(waypoints: np.ndarray, field: Field,
                test: SegmentTest | None = None) -> np.ndarray:
    """The route ``waypoints`` (K, 3) of a 3D plan with every bend that lies inside a box
    edge slid along it to the shortest route of its edge sequence, keeping every leg free
    (module docstring). Bends at corners, the start and the goal stay. ``test``: the
    segment test of ``field`` (the graph's, :attr:`VisibilityGraph.segment_test
    <shovel.planning.coarse.visibility.VisibilityGraph.segment_test>`), else made here."""
    from shovel.planning.coarse.visibility import SegmentTest

    w0 = np.asarray(waypoints, dtype=float)
    if w0.shape[0] < 3:
        return w0
    test = SegmentTest.of(field, w0) if test is None else test
    a, b, on_edge = bend_edges(w0, field)
    free = on_edge.copy()
    free[0] = free[-1] = False
    best, best_length = w0, polyline_length(w0)
    for _ in range(w0.shape[0]):
        if not free.any():
            break
        w = shortest_along_edges(w0, a, b, free)
        clear = test(w[:-1], w[1:])
        if clear.all():
            length = polyline_length(w)
            return w if length <= best_length else best
        # the longest free step towards it: the length is convex along w0 -> w, so
        # every step shortens the route (all steps tested in one call)
        blend = _longest_free_step(w0, w, test)
        if blend is not None and polyline_length(blend) < best_length:
            best, best_length = blend, polyline_length(blend)
        bad = np.nonzero(~clear)[0]
        free[bad] = False                 # hold both ends of a blocked leg where they were
        free[bad + 1] = False
    return best


#: Steps tried from the graph route towards a slid route that is not free.
_STEPS = np.arange(15, 0, -1) / 16.0


def _longest_free_step(w0: np.ndarray, w: np.ndarray,
                       test: SegmentTest) -> np.ndarray | None:
    """``w0 + s (w - w0)`` for the largest ``s`` of :data:`_STEPS` whose legs are all
    free (every leg tested exactly), or None."""
    routes = w0[None] + _STEPS[:, None, None] * (w - w0)[None]          # (S, K, 3)
    p = routes[:, :-1].reshape(-1, 3)
    q = routes[:, 1:].reshape(-1, 3)
    ok = test(p, q).reshape(len(_STEPS), -1).all(axis=1)
    first = np.nonzero(ok)[0]
    return routes[first[0]] if first.size else None
