"""Convex free regions around the route's legs, so the MPC needs no integer variables.

Avoiding a set of boxes is a non-convex (disjunctive) constraint. Along one leg of the
coarse route (a segment that is clear of the grown obstacles, §4.1) it is replaced by a
polytope that contains the leg and excludes every nearby obstacle: for each obstacle one
half-plane ``a . y <= b`` that separates it from the leg. By the separating axis theorem a
segment and an axis-aligned box that do not overlap are separated along one of the box's
face normals or a normal of the segment (in 3D: ``dir x e_i``), so the candidates are few
and all obstacles are handled in one array expression. Of the separating candidates the
one with the largest gap is taken (ties go to the box's face normals, which leave the
larger region); the half-plane is placed on the obstacle's face, so the region is as large
as that direction allows.

Each corridor has a fixed number of rows (``rows`` obstacles nearest the leg within
``reach``, padded with inactive rows ``0 . y <= inf``) plus ``2 d`` rows for the walls
(the field's bounds intersected with the axis end-stops; the MPC keeps them hard), so the
QP's shape never changes; a padding row is the first wall moved out by the travel's
width, a row no motion reaches (an empty row with an infinite bound is not harmless to
PIQP, and a copy of the wall itself would spend the obstacles' shared slack wherever the
MPC has to widen that wall).

``backoff`` tightens every row by the support of a box of half-widths ``backoff``
(``sum_i |a_i| backoff_i``): the controller sizes it to half the distance covered in one
step (a straight chord between two predicted points that each keep that clearance cannot
reach the obstacle: §6, fig. 6.1, corner cutting between samples) plus the encoder
quantization. On the leg ending at the goal the tightening is relaxed where it would
exclude the goal itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shovel.config.errors import InvalidConfig


@dataclass(frozen=True)
class Corridors:
    """Half-plane sets for every leg of a route: ``normals[l] @ y <= offsets[l]``.

    ``normals`` is ``(L, R, d)``, ``offsets`` ``(L, R)``; padded rows are the first wall
    moved out by the travel's width (``+inf`` offsets only where there are no walls);
    ``obstacle`` ``(L, R)`` holds the obstacle index of each row (-1 for walls and padding).
    """

    normals: np.ndarray
    offsets: np.ndarray
    obstacle: np.ndarray

    @property
    def rows(self) -> int:
        return int(self.normals.shape[1])

    def contains(self, leg: int, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Whether each point satisfies every row of the leg's corridor."""
        pts = np.atleast_2d(points)
        lhs = pts @ self.normals[leg].T
        return np.all(lhs <= self.offsets[leg][None, :] + tol, axis=1)


def _candidate_normals(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit candidate separating directions per leg: ``(L, C, d)`` and a box-normal mask.

    Box face normals ``+-e_i`` first, then the leg's normals (2D: the perpendicular;
    3D: ``dir x e_i``); a degenerate leg's own normals are zero (never chosen).
    """
    L, d = p.shape
    eye = np.eye(d)
    box = np.concatenate([eye, -eye])                        # (2d, d)
    direction = q - p
    length = np.linalg.norm(direction, axis=1, keepdims=True)
    u = np.divide(direction, length, out=np.zeros_like(direction), where=length > 0)
    if d == 2:
        seg = np.stack([np.stack([-u[:, 1], u[:, 0]], axis=1)], axis=1)    # (L, 1, 2)
    else:
        seg = np.cross(u[:, None, :], eye[None, :, :])                     # (L, 3, 3)
        n = np.linalg.norm(seg, axis=2, keepdims=True)
        seg = np.divide(seg, n, out=np.zeros_like(seg), where=n > 1e-12)
    seg = np.concatenate([seg, -seg], axis=1)
    cand = np.concatenate([np.broadcast_to(box, (L,) + box.shape), seg], axis=1)
    is_box = np.zeros(cand.shape[1], dtype=bool)
    is_box[: 2 * d] = True
    return cand, is_box


def route_corridors(waypoints: np.ndarray, mins: np.ndarray, maxs: np.ndarray,
                    walls: np.ndarray | None, rows: int = 8,
                    backoff: np.ndarray | float = 0.0, reach: float = np.inf,
                    goal_relax: bool = True) -> Corridors:
    """The corridor of every leg of the polyline ``waypoints`` (``(K, d)``, ``K >= 2``).

    Parameters
    ----------
    waypoints
        The coarse route (report §4): start, corners, goal.
    mins, maxs
        ``(n, d)`` obstacle boxes as planned (grown by the margin).
    walls
        ``(2, d)`` ``[lo, hi]`` box the position must stay in (bounds and end-stops), or
        ``None``.
    rows
        Obstacle rows per corridor (the nearest obstacles; more are dropped, fewer padded).
    backoff
        Per-axis tightening (module docstring).
    reach
        Obstacles whose separation gap from the leg exceeds this are ignored.
    goal_relax
        Relax the tightening on the last leg so the goal stays inside its corridor.

    Returns
    -------
    Corridors
        ``L = K - 1`` corridors of ``rows + 2 d`` rows each.
    """
    wp = np.atleast_2d(np.asarray(waypoints, dtype=float))
    if wp.shape[0] < 2:
        wp = np.vstack([wp, wp])
    if rows < 0:
        raise InvalidConfig(f"corridor rows must be >= 0, got {rows}")
    p, q = wp[:-1], wp[1:]
    L, d = p.shape
    beta = np.broadcast_to(np.asarray(backoff, dtype=float), (d,))
    n = mins.shape[0]

    normals = np.zeros((L, rows + 2 * d, d))
    offsets = np.full((L, rows + 2 * d), np.inf)
    obstacle = np.full((L, rows + 2 * d), -1, dtype=int)

    if n and rows:
        cand, is_box = _candidate_normals(p, q)                           # (L, C, d)
        centre, half = (mins + maxs) / 2, (maxs - mins) / 2               # (n, d)
        # lowest value of a . x over each box and highest over each leg: (L, n, C)
        box_lo = np.einsum("lcd,nd->lnc", cand, centre) - np.einsum("lcd,nd->lnc",
                                                                     np.abs(cand), half)
        seg_hi = np.maximum(np.einsum("lcd,ld->lc", cand, p), np.einsum("lcd,ld->lc", cand, q))
        gap = box_lo - seg_hi[:, None, :]
        scale = max(1.0, float(np.max(np.abs(wp))), float(np.max(np.abs(maxs))))
        valid = np.linalg.norm(cand, axis=2) > 0.5                         # (L, C)
        score = np.where(valid[:, None, :], gap, -np.inf) - np.where(is_box, 0.0,
                                                                     1e-9 * scale)
        best = np.argmax(score, axis=2)                                    # (L, n)
        best_gap = np.take_along_axis(gap, best[:, :, None], axis=2)[:, :, 0]
        best_gap = np.where(best_gap < reach, best_gap, np.inf)
        k = min(rows, n)
        order = np.argsort(best_gap, axis=1, kind="stable")[:, :k]         # nearest first
        li = np.arange(L)[:, None]
        chosen = best[li, order]
        a = cand[li, chosen]                                               # (L, k, d)
        b = box_lo[li, order, chosen]
        keep = np.isfinite(best_gap[li, order])
        normals[:, :k] = np.where(keep[:, :, None], a, 0.0)
        offsets[:, :k] = np.where(keep, b, np.inf)
        obstacle[:, :k] = np.where(keep, order, -1)

    if walls is not None:
        lo, hi = np.asarray(walls, dtype=float)
        eye = np.eye(d)
        normals[:, rows:rows + d] = eye
        normals[:, rows + d:] = -eye
        offsets[:, rows:rows + d] = hi
        offsets[:, rows + d:] = -lo

    tight = offsets - np.abs(normals) @ beta
    if goal_relax:
        goal_side = normals[-1] @ wp[-1]
        tight[-1] = np.minimum(offsets[-1], np.maximum(tight[-1], goal_side))
    tight = np.where(np.isfinite(offsets), tight, np.inf)
    if walls is not None and np.isfinite(tight[0, rows]):
        # pad with the first wall moved out by the travel's width: an all-zero row with an
        # infinite bound is dropped by PIQP with a warning and a huge finite bound stalls
        # interior-point solvers; a row of the travel's own scale that no motion reaches
        # is inert
        pad = ~np.isfinite(tight[:, :rows])
        span = max(float(hi[0] - lo[0]), 1.0)
        normals[:, :rows][pad] = normals[0, rows]
        tight[:, :rows][pad] = tight[:, rows][np.nonzero(pad)[0]] + span
    return Corridors(normals, tight, obstacle)
