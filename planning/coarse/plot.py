"""Pictures of a plan: the field, the visibility graph before and after pruning, the route.

Like the report's figures: fig. 4.1a (the visibility graph), fig. 4.1b (obsolete
connections discarded) and figs. 4.6-4.10 (the route; the start as a small circle, the
goal as a star).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from shovel.planning.coarse.planner import Plan

AXIS_LABELS = ("x", "y")


def _draw_field(ax: Any, plan: Plan, original: Any = None) -> None:
    from matplotlib.patches import Rectangle

    f = plan.field
    if f.bounds is not None:
        (x0, y0), (x1, y1) = f.bounds
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.2,
                               ec="0.3", ls="--"))
    for lo, hi in zip(f.mins, f.maxs, strict=True):
        ax.add_patch(Rectangle(lo, *(hi - lo), fc="0.55", ec="0.25", lw=0.8, zorder=1))
    if original is not None and f.margin:
        for lo, hi in zip(original.mins, original.maxs, strict=True):
            ax.add_patch(Rectangle(lo, *(hi - lo), fc="0.35", ec="none", zorder=1.1))


def _draw_edges(ax: Any, points: np.ndarray, edges: np.ndarray, color: str,
                lw: float) -> None:
    from matplotlib.collections import LineCollection

    if edges is None or not len(edges):
        return
    ax.add_collection(LineCollection(points[edges], colors=color, linewidths=lw,
                                     alpha=0.6, zorder=2))


def _draw_route(ax: Any, plan: Plan) -> None:
    w = plan.waypoints
    ax.plot(w[:, 0], w[:, 1], color="tab:red", lw=2.2, zorder=4)
    ax.plot(w[1:-1, 0], w[1:-1, 1], "o", color="tab:red", ms=3.5, zorder=5)
    if plan.turning is not None:   # the smooth route and its turning circles (§4.3-4.5)
        from shovel.planning.coarse.turning import draw_smooth_route

        draw_smooth_route(ax, plan.segments, color="tab:purple")


def _draw_ends(ax: Any, start: np.ndarray, goal: np.ndarray) -> None:
    ax.plot(*start, "o", ms=9, mfc="white", mec="black", mew=1.5, zorder=6, label="start")
    ax.plot(*goal, "*", ms=15, mfc="gold", mec="black", mew=1.0, zorder=6, label="goal")


def _frame(ax: Any, plan: Plan, units: tuple[str, str] | None) -> None:
    f = plan.field
    pts = [plan.graph.points]
    if f.bounds is not None:
        pts.append(f.bounds)
    if f.n:
        pts += [f.mins, f.maxs]
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.04 * np.maximum(hi - lo, 1e-9)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    names = units or ("", "")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.grid(True, lw=0.3, alpha=0.5)


def plot_plan(plan: Plan, out: str | Path, title: str | None = None,
              units: tuple[str, str] | None = None, original: Any = None,
              equal_aspect: bool = False) -> Path:
    """Draw ``plan`` to ``out`` (PNG): left the visibility graph before pruning
    (fig. 4.1a), right the pruned graph and the route (figs. 4.1b, 4.6).

    ``plan.graph.unpruned`` must hold the edges before pruning (plan with
    ``keep_unpruned=True``); ``original`` is the field before the margin, drawn darker.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = plan.graph
    fig, axes = plt.subplots(1, 2, figsize=(13, 6), sharex=True, sharey=True,
                             layout="constrained")
    panels = (
        (axes[0], g.unpruned, f"visibility graph: {plan.edges} edges", "tab:blue"),
        (axes[1], g.edges, f"after pruning: {len(g.edges)} edges "
                           f"({plan.edges_pruned} pruned); route {plan.length:.6g}",
         "tab:green"),
    )
    for ax, edges, label, color in panels:
        _draw_field(ax, plan, original)
        _draw_edges(ax, g.points, edges, color, 0.6)
        ax.plot(g.points[2:, 0], g.points[2:, 1], ".", color="0.1", ms=3, zorder=3)
        ax.set_title(label, fontsize=10)
        _frame(ax, plan, units)
        if equal_aspect:
            ax.set_aspect("equal")
    _draw_route(axes[1], plan)
    for ax in axes:
        _draw_ends(ax, g.points[g.start], g.points[g.goal])
    axes[1].legend(loc="best", fontsize=8)
    grown = f" (obstacles grown by {plan.field.margin:g})" if plan.field.margin else ""
    fig.suptitle(title or plan.field.name + grown)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_field(field: Any, out: str | Path, start: Any = None, goal: Any = None,
               title: str | None = None, units: tuple[str, str] | None = None) -> Path:
    """Draw a field without a route (e.g. when planning failed, fig. 4.7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(7, 6), layout="constrained")
    pts = [field.mins, field.maxs]
    if field.bounds is not None:
        (x0, y0), (x1, y1) = field.bounds
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", ec="0.3"))
        pts.append(field.bounds)
    for lo, hi in zip(field.mins, field.maxs, strict=True):
        ax.add_patch(Rectangle(lo, *(hi - lo), fc="0.55", ec="0.25", lw=0.8))
    s = field.start if start is None else np.asarray(start, float)
    g = field.goal if goal is None else np.asarray(goal, float)
    for p in (s, g):
        if p is not None:
            pts.append(p[None])
    if s is not None and g is not None:
        _draw_ends(ax, s, g)
    allp = np.concatenate([np.atleast_2d(p) for p in pts if np.size(p)])
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.04 * np.maximum(hi - lo, 1e-9)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    if units:
        ax.set_xlabel(units[0])
        ax.set_ylabel(units[1])
    ax.set_title(title or field.name)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
