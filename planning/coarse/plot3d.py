"""Pictures of a 3D plan: a perspective view and the three projections.

The 3D counterpart of :mod:`.plot` (figs. 4.6-4.10 of the report drawn in space): the
boxes, the route (red, with its bends), the start (a small circle) and the goal (a
star); in each projection the boxes are drawn translucent, so where several overlap in
the projection the picture is darker, and the route's projection shows how it clears
them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from shovel.planning.coarse.plot import padded_extent, pyplot, save

#: The projections drawn: (horizontal axis, vertical axis) of the field's coordinates.
PROJECTIONS = ((0, 1), (0, 2), (1, 2))
AXIS_LABELS = ("x", "y", "z")


def box_faces(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """The six faces of the box ``[lo, hi]`` as (4, 3) corner arrays."""
    c = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]],
                  [lo[0], hi[1], lo[2]], [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]],
                  [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]])
    idx = ([0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 3, 7, 4])
    return [c[list(i)] for i in idx]


def _extent(field: Any, points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    if field.bounds is not None:
        return padded_extent([field.bounds])
    return padded_extent([p for p in points if p is not None] + [field.mins, field.maxs])


def _clip(field: Any) -> tuple[np.ndarray, np.ndarray]:
    """The boxes clipped to the bounds (a box reaching past them is drawn to them)."""
    if field.bounds is None or not field.n:
        return field.mins, field.maxs
    lo = np.maximum(field.mins, field.bounds[0])
    hi = np.minimum(field.maxs, field.bounds[1])
    keep = np.all(lo <= hi, axis=1)
    return lo[keep], hi[keep]


def _draw_3d(ax: Any, field: Any, route: np.ndarray | None, start: Any, goal: Any,
             lo: np.ndarray, hi: np.ndarray, labels: tuple[str, str, str],
             lines: list | None = None) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    mins, maxs = _clip(field)
    faces = [f for a, b in zip(mins, maxs, strict=True) for f in box_faces(a, b)]
    if faces:
        ax.add_collection3d(Poly3DCollection(faces, facecolor=(0.5, 0.5, 0.55, 0.22),
                                             edgecolor=(0.2, 0.2, 0.25, 0.6), lw=0.5))
    if route is not None:
        ax.plot(route[:, 0], route[:, 1], route[:, 2], color="tab:red", lw=2.2)
        ax.plot(route[1:-1, 0], route[1:-1, 1], route[1:-1, 2], "o", color="tab:red", ms=3)
    for pts, style in lines or []:
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], **style)
    if start is not None:
        ax.plot(*[[v] for v in start], "o", ms=8, mfc="white", mec="black", mew=1.5)
    if goal is not None:
        ax.plot(*[[v] for v in goal], "*", ms=13, mfc="gold", mec="black", mew=1.0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_xlabel(labels[0], fontsize=8)
    ax.set_ylabel(labels[1], fontsize=8)
    ax.set_zlabel(labels[2], fontsize=8)
    ax.tick_params(labelsize=7)
    ax.view_init(elev=24, azim=-58)


def _draw_projection(ax: Any, field: Any, route: np.ndarray | None, start: Any, goal: Any,
                     axes: tuple[int, int], lo: np.ndarray, hi: np.ndarray,
                     labels: tuple[str, str, str], original: Any = None,
                     lines: list | None = None) -> None:
    from matplotlib.patches import Rectangle

    a, b = axes
    if field.bounds is not None:
        (x0, y0), (x1, y1) = field.bounds[:, [a, b]]
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.0, ec="0.3",
                               ls="--"))
    mins, maxs = _clip(field)
    for p, q in zip(mins, maxs, strict=True):
        ax.add_patch(Rectangle((p[a], p[b]), q[a] - p[a], q[b] - p[b], fc="0.45", alpha=0.25,
                               ec="0.25", lw=0.6, zorder=1))
    if original is not None and field.margin:
        omins, omaxs = _clip(original)
        for p, q in zip(omins, omaxs, strict=True):
            ax.add_patch(Rectangle((p[a], p[b]), q[a] - p[a], q[b] - p[b], fc="0.2",
                                   alpha=0.25, ec="none", zorder=1.1))
    if route is not None:
        ax.plot(route[:, a], route[:, b], color="tab:red", lw=2.0, zorder=4, label="route")
        ax.plot(route[1:-1, a], route[1:-1, b], "o", color="tab:red", ms=3, zorder=5)
    for pts, style in lines or []:
        ax.plot(pts[:, a], pts[:, b], zorder=4, **style)
    if start is not None:
        ax.plot(start[a], start[b], "o", ms=8, mfc="white", mec="black", mew=1.5, zorder=6,
                label="start")
    if goal is not None:
        ax.plot(goal[a], goal[b], "*", ms=13, mfc="gold", mec="black", mew=1.0, zorder=6,
                label="goal")
    ax.set_xlim(lo[a], hi[a])
    ax.set_ylim(lo[b], hi[b])
    ax.set_xlabel(labels[a], fontsize=9)
    ax.set_ylabel(labels[b], fontsize=9)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_title(f"projection on {labels[a].split()[0]}-{labels[b].split()[0]}", fontsize=9)


def plot_field_3d(field: Any, out: str | Path, route: np.ndarray | None = None,
                  start: Any = None, goal: Any = None, title: str | None = None,
                  units: tuple[str, str, str] | None = None, original: Any = None,
                  lines: list | None = None) -> Path:
    """Draw a 3D field (and a route through it, if given) to ``out`` (PNG): a perspective
    view and the projections on the three coordinate planes. ``lines`` are more
    ``(points (K, 3), matplotlib style)`` to draw (e.g. a simulated trajectory)."""
    labels = tuple(units) if units else AXIS_LABELS
    s = field.start if start is None else np.asarray(start, dtype=float)
    g = field.goal if goal is None else np.asarray(goal, dtype=float)
    lo, hi = _extent(field, [route, s, g])
    fig = pyplot().figure(figsize=(12, 10), layout="constrained")
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    _draw_3d(ax3, field, route, s, g, lo, hi, labels, lines)
    for k, axes in enumerate(PROJECTIONS):
        ax = fig.add_subplot(2, 2, k + 2)
        _draw_projection(ax, field, route, s, g, axes, lo, hi, labels, original, lines)
        if k == 0:
            ax.legend(loc="best", fontsize=8)
    fig.suptitle(title or field.name)
    return save(fig, out, dpi=100)


def plot_plan_3d(plan: Any, out: str | Path, title: str | None = None,
                 units: tuple[str, str, str] | None = None, original: Any = None) -> Path:
    """Draw a 3D plan (:class:`~shovel.planning.coarse.planner3d.Plan3D`) to ``out`` (PNG)."""
    g = plan.graph
    route = _dense_route(plan)
    spacing = plan.edge_spacing_rule
    head = title or plan.field.name
    # the graph's counts as `shovel plan` prints them: all edges, and how many pruned
    edges = (f"{plan.edges} edges, {plan.edges_pruned} pruned" if plan.edges >= 0 else
             f"{len(g.edges)} edges after pruning")
    text = (f"{head}: route {plan.length:.6g} ({len(plan.waypoints) - 2} bends, "
            f"{plan.bends_on_edges} on edges); graph {plan.nodes} nodes, {edges}; {spacing}")
    if plan.smooth_length != plan.length:
        text += f"; smooth route {plan.smooth_length:.6g}"
    return plot_field_3d(plan.field, out, route=route, start=g.points[g.start],
                         goal=g.points[g.goal], title=text, units=units, original=original)


def _dense_route(plan: Any) -> np.ndarray:
    """The route to draw: the smooth route sampled when it has arcs, else the waypoints."""
    if any(s.get("type") != "line" for s in plan.segments):
        from shovel.planning.coarse.turning import sample_route

        total = max(plan.smooth_length, 1e-12)
        return sample_route(plan.segments, total / 1500, 3)
    return plan.waypoints


def plot_sim_3d(result: Any, out: str | Path) -> Path:
    """Draw a closed-loop simulation in a 3D field (:func:`~shovel.planning.study.sim.simulate`):
    the boxes, the coarse route (dashed), the references (dots) and the plant's path."""
    wp = np.asarray(result.plan.waypoints, dtype=float)
    refs = np.concatenate(result.references) if result.references else np.zeros((0, 3))
    lines = [(wp, {"color": "tab:blue", "ls": "--", "lw": 1.0, "marker": "o", "ms": 3,
                   "label": "coarse route"}),
             (refs[::3], {"color": "tab:orange", "ls": "none", "marker": ".", "ms": 2,
                          "alpha": 0.4, "label": "references"}),
             (result.samples, {"color": "tab:red", "lw": 1.3, "label": "plant"})]
    state = "reached the goal" if result.reached else "did NOT reach the goal"
    title = (f"{result.field.name}: {state} in {result.steps} steps "
             f"({result.sim_time_s:.2f} s); {'COLLIDED' if result.collided else 'no collision'}")
    return plot_field_3d(result.field, out, start=wp[0], goal=wp[-1], title=title,
                         units=getattr(result, "axis_labels", None), lines=lines)
