"""Draw the figures of docs/turning.md: the three circles at a corner, the narrow passage
with three turning radii (report figs. 4.8-4.10) and a turning ellipse.

    .venv/bin/python docs/turning_figures.py          # writes docs/turning-*.png
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from shovel.config.errors import NoPath  # noqa: E402
from shovel.planning.coarse.field import load_field, parse_field  # noqa: E402
from shovel.planning.coarse.planner import plan  # noqa: E402
from shovel.planning.coarse.turning import draw_smooth_route  # noqa: E402

OUT = Path(__file__).resolve().parent


def _boxes(ax, field):
    for lo, hi in zip(field.mins, field.maxs, strict=True):
        ax.add_patch(Rectangle(lo, *(hi - lo), fc="0.8", ec="0.3", lw=0.8, zorder=1))
    if field.bounds is not None:
        (x0, y0), (x1, y1) = field.bounds
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)


def corner_figure() -> None:
    f = parse_field({"bounds": [0, 0, 10, 7], "obstacles": [{"min": [2.5, 0], "max": [7.5, 3]}],
                     "start": [0.5, 1.0], "goal": [9.5, 1.0]})
    r = 0.9
    p = plan(f, radius=r)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    _boxes(ax, f)
    ax.plot(*p.waypoints.T, ":", color="tab:blue", lw=1.2, label="straight-line route")
    draw_smooth_route(ax, p.segments)
    arcs = [s for s in p.segments if s["type"] == "arc"]
    # label the first corner's points: L, T, R (on the bisector), T', E
    leave, corner, comeback = arcs[0], arcs[1], arcs[2]
    node = corner["center"]
    ref = (node[0] - r * math.sqrt(0.5), node[1] + r * math.sqrt(0.5))
    for xy, text in ((leave["from"], "L  leave point"), (leave["to"], "T"),
                     (ref, "R"), (comeback["from"], "T'"),
                     (comeback["to"], "E  comeback point"), (node, "node i")):
        ax.plot(*xy, "k.", ms=5, zorder=5)
        ax.annotate(text, xy, xytext=(5, 5), textcoords="offset points", fontsize=8)
    for s, text in ((leave, "leave circle"), (corner, "corner circle"),
                    (comeback, "comeback circle")):
        ax.annotate(text, s["center"], xytext=(-20, -14), textcoords="offset points",
                    fontsize=8, color="0.35")
    ax.set_aspect("equal")
    ax.set_title(f"three circles per corner, turning radius {r:g} (smooth length "
                 f"{p.smooth_length:.3f}, straight {p.length:.3f})", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "turning-circles.png", dpi=110)
    plt.close(fig)


def narrow_passage_figure() -> None:
    f = load_field("narrow-passage")
    fig, axes = plt.subplots(1, 4, figsize=(11, 5.2), sharey=True)
    cases = [("radius", 0.3), ("radius", 2.0), ("radius", 4.0),
             ("ellipse", (2.5, 10.0, 20.0, 60.0))]
    for ax, (kind, value) in zip(axes, cases, strict=True):
        _boxes(ax, f)
        ax.plot(*f.start, "o", color="k", ms=5)
        ax.plot(*f.goal, "*", color="k", ms=9)
        try:
            if kind == "radius":
                p = plan(f, radius=value)
                title = f"radius {value:g}"
            else:
                p = plan(f, turn="ellipse", axis_limits=value)
                title = "rig ellipse {:.3g} x {:.3g}".format(*p.turning.shape.semi_axes)
            ax.plot(*p.waypoints.T, ":", color="tab:blue", lw=1.0)
            draw_smooth_route(ax, p.segments)
            ax.set_title(f"{title}\nsmooth length {p.smooth_length:.2f}", fontsize=9)
        except NoPath:
            ax.set_title(f"radius {value:g}\nno_path (turning radius)", fontsize=9)
        ax.set_xlabel("shoulder [deg]")
    axes[0].set_ylabel("z [mm]")
    fig.tight_layout()
    fig.savefig(OUT / "turning-narrow-passage.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    corner_figure()
    narrow_passage_figure()
    print("wrote", OUT / "turning-circles.png", OUT / "turning-narrow-passage.png")
