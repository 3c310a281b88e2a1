"""Pictures of a plan: the field, the visibility graph before and after pruning, the route.

Like the report's figures: fig. 4.1a (the visibility graph), fig. 4.1b (obsolete
connections discarded) and figs. 4.6-4.10 (the route; the start as a small circle, the
goal as a star); and a closed-loop simulation in the plane (:func:`plot_sim`). The
helpers :func:`pyplot`, :func:`save` and :func:`padded_extent` serve the pictures in
space too (:mod:`.plot3d`). matplotlib is imported inside the functions that draw.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from shovel.planning.coarse.planner import Plan

AXIS_LABELS = ("x", "y")


def pyplot() -> Any:
    """matplotlib's ``pyplot`` on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, out: str | Path, dpi: float | None = None) -> Path:
    """Write ``fig`` to ``out`` (PNG unless its ending says otherwise, as matplotlib
    does: the returned path is the file written) and close it. The folder must exist
    (the command line checks it first, :func:`shovel.config.output.picture_file`)."""
    out = Path(out)
    if not out.suffix:
        out = out.with_name(out.name + ".png")
    if dpi is None:
        fig.savefig(out)
    else:
        fig.savefig(out, dpi=dpi)
    pyplot().close(fig)
    return out


def padded_extent(points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The corners ``lo``, ``hi`` of the box holding ``points`` (arrays of rows), padded by
    4 % of its size on every axis."""
    allp = np.concatenate([np.atleast_2d(p) for p in points if np.size(p)])
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.04 * np.maximum(hi - lo, 1e-9)
    return lo - pad, hi + pad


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
    ax.plot(w[:, 0], w[:, 1], color="tab:red", lw=2.2, zorder=4,
            label=f"route, length {plan.length:.6g}")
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
    lo, hi = padded_extent(pts)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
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
    plt = pyplot()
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
    # turning circles are circles in field units: drawn as such on equal axes scales when
    # the field's shape allows a readable picture, else the title says they are scaled
    scale_note = ""
    if plan.turning is not None and not equal_aspect:
        lo, hi = padded_extent([g.points] + ([plan.field.bounds]
                                             if plan.field.bounds is not None else []))
        w, h = hi - lo
        if w > 0 and h > 0 and 1 / 2.5 <= h / w <= 2.5:
            equal_aspect = True
        else:
            scale_note = "; axes not to scale: turning circles look like ellipses"
    if equal_aspect:
        for ax in axes:
            ax.set_aspect("equal", adjustable="datalim")
    _draw_route(axes[1], plan)
    for ax in axes:
        _draw_ends(ax, g.points[g.start], g.points[g.goal])
    axes[1].legend(loc="best", fontsize=8)
    grown = f" (obstacles grown by {plan.field.margin:g})" if plan.field.margin else ""
    fig.suptitle((title or plan.field.name + grown) + _units_note(units) + scale_note)
    return save(fig, out, dpi=110)


def _units_note(units: tuple[str, ...] | None) -> str:
    """``" — x: shoulder [deg], y: z [mm]"`` for a title (the field's units)."""
    if not units or not any(units):
        return ""
    return " — " + ", ".join(f"{n}: {u}" for n, u in zip("xyz", units, strict=False) if u)


def plot_field(field: Any, out: str | Path, start: Any = None, goal: Any = None,
               title: str | None = None, units: tuple[str, str] | None = None) -> Path:
    """Draw a field without a route (e.g. when planning failed, fig. 4.7)."""
    from matplotlib.patches import Rectangle

    fig, ax = pyplot().subplots(figsize=(7, 6), layout="constrained")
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
    lo, hi = padded_extent(pts)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    if units:
        ax.set_xlabel(units[0])
        ax.set_ylabel(units[1])
    ax.set_title(title or field.name)
    return save(fig, out, dpi=110)


def plot_sim(result: Any, out: str | Path) -> Path:
    """Draw a closed-loop simulation in the plane
    (:func:`~shovel.planning.study.sim.simulate`) to a PNG: the field (original boxes
    filled, grown outlines dashed), the coarse route, the references and the
    trajectory."""
    from matplotlib.patches import Rectangle

    f = result.field
    fig, ax = pyplot().subplots(figsize=(8, 6), dpi=120)
    grown = getattr(result.plan, "field", None)
    for lo, hi in zip(f.mins, f.maxs, strict=True):
        ax.add_patch(Rectangle(lo, *(hi - lo), facecolor="0.55", edgecolor="0.3", lw=0.8))
    if grown is not None and getattr(grown, "margin", 0.0):
        for lo, hi in zip(grown.mins, grown.maxs, strict=True):
            ax.add_patch(Rectangle(lo, *(hi - lo), fill=False, edgecolor="0.4", lw=0.6,
                                   ls="--"))
    wp = np.asarray(result.plan.waypoints)
    ax.plot(wp[:, 0], wp[:, 1], "o--", color="tab:blue", ms=4, lw=1, label="coarse route")
    if result.references:
        r = np.concatenate(result.references)
        ax.plot(r[:, 0], r[:, 1], ".", color="tab:orange", ms=2, alpha=0.4,
                label="references")
    ax.plot(result.samples[:, 0], result.samples[:, 1], "-", color="tab:red", lw=1.2,
            label="trajectory (plant)")
    ax.plot(*wp[0], "o", color="k", ms=6, mfc="none")
    ax.plot(*wp[-1], "*", color="k", ms=10)
    if f.bounds is not None:
        ax.set_xlim(f.bounds[0][0], f.bounds[1][0])
        ax.set_ylim(f.bounds[0][1], f.bounds[1][1])
    ax.set_aspect("auto")
    ax.set_xlabel(result.axis_labels[0])
    ax.set_ylabel(result.axis_labels[1])
    j = result.to_json()
    ax.set_title(f"{f.name}: {'reached' if result.reached else 'not reached'} in "
                 f"{result.steps} steps ({result.sim_time_s:.2f} s), "
                 f"{'COLLIDED' if result.collided else 'no collision'}, "
                 f"p99 solve {j['p99_solve_ms']:.2f} ms", fontsize=9)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return save(fig, out)
