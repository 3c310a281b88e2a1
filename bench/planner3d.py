"""Time to plan in 3D fields of 10, 50 and 100 boxes (docs/field3d.md).

    .venv/bin/python bench/planner3d.py [--runs N] [--sizes 10 50 100] [--json]

(also run at the end of ``bench/planner.py``). Fields: ``n`` disjoint random boxes, seeded
(seed = n), sides uniform in [1, 6], placed in a cube of side ``5 n^(1/3) + 4`` (about a
fifth of it filled), no two closer than 0.5; bounds 5 beyond; start and goal near
opposite corners. Per size, in the same run:

* ``plan()`` with the default edge points (every edge in 4 pieces), pruned graph only;
* the peer: the corners-only graph (``edge_spacing=inf``, the 2D planner's node set):
  what the edge points cost, and how much shorter they make the route;
* the route length against a fine reference (``edge_spacing`` = the longest edge / 16,
  10 and 50 boxes): the approximation's error in practice, beside its bound ``k h``;
* the turning ellipsoid (semi-axes 0.3 x 0.3 x 0.3 of the field units) on the same graph.

Times are wall clock (median and p99 of ``--runs``) with the median CPU time, which other
load on a shared machine disturbs less.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from shovel.planning.coarse.field import Field
from shovel.planning.coarse.planner import plan

SIZES = (10, 50, 100)


def random_field_3d(n: int, seed: int | None = None, gap: float = 0.5) -> Field:
    """``n`` disjoint random boxes (module docstring), seeded by ``seed`` (default n)."""
    rng = np.random.default_rng(n if seed is None else seed)
    side = 5.0 * n ** (1.0 / 3.0) + 4.0
    mins, maxs = np.zeros((n, 3)), np.zeros((n, 3))
    placed = 0
    while placed < n:
        size = rng.uniform(1.0, 6.0, (64, 3))
        lo = np.minimum(rng.uniform(0.0, side, (64, 3)), side - size)
        for a, b in zip(lo, lo + size, strict=True):
            if placed == n:
                break
            if not np.all((a - gap < maxs[:placed]) & (b + gap > mins[:placed]), axis=1).any():
                mins[placed], maxs[placed] = a, b
                placed += 1
    bounds = np.array([[-5.0] * 3, [side + 5.0] * 3])
    return Field(name=f"random-3d-{n}", mins=mins, maxs=maxs, bounds=bounds,
                 start=np.full(3, -4.0), goal=np.full(3, side + 4.0),
                 source=f"random-3d-{n}")


def run_size(n: int, runs: int, timed) -> dict:  # noqa: ANN001 - bench/planner.py's timer
    f = random_field_3d(n)
    longest = float((f.maxs - f.mins).max())
    row: dict = {"case": f"{n} boxes", "n": n}
    ours, p = timed(lambda: plan(f, count_unpruned=False), runs)
    row.update(nodes=p.nodes, edges_searched=int(len(p.graph.edges)), length=p.length,
               bends_on_edges=p.bends_on_edges, h=p.edge_spacing,
               rule=p.edge_spacing_rule.split(",")[0], ours=ours)
    peer, q = timed(lambda: plan(f, count_unpruned=False, edge_spacing=math.inf), runs)
    row.update(corners=peer, corners_nodes=q.nodes, corners_length=q.length)
    if n <= 50:
        ref, r = timed(lambda: plan(f, count_unpruned=False, edge_spacing=longest / 16), 1)
        row.update(reference=ref, reference_length=r.length, reference_nodes=r.nodes,
                   reference_bends=r.bends_on_edges, reference_h=r.edge_spacing)
    plan(f, count_unpruned=False, radius=0.3)          # warm-up (scipy import)
    turn, t = timed(lambda: plan(f, count_unpruned=False, turn="ellipse",
                                 axis_limits=(0.3, 0.3, 0.3)), runs)
    row.update(turning=turn, smooth_length=t.smooth_length, turning_length=t.length)
    return row


def table(rows: list[dict], cell) -> str:  # noqa: ANN001
    lines = ["| 3D field | default | nodes (corners only) | edges searched | "
             "plan() median / p99 (CPU) "
             "| corners only median / p99 (CPU) | route: corners only -> default -> "
             "reference (h) | bound k h | ellipsoid median / p99 (CPU) |",
             "|" + "---|" * 9]
    for r in rows:
        ref = (f" -> {r['reference_length']:.4f} ({r['reference_h']:.3g})"
               if "reference" in r else "")
        bound = (f"{r['reference_bends']} x {r['h']:.3g}" if "reference" in r
                 else f"{r['bends_on_edges']} x {r['h']:.3g}")
        lines.append(f"| {r['case']} | {r['rule']} | {r['nodes']} ({r['corners_nodes']}) | "
                     f"{r['edges_searched']} | {cell(r['ours'])} | {cell(r['corners'])} | "
                     f"{r['corners_length']:.4f} -> {r['length']:.4f}{ref} | {bound} | "
                     f"{cell(r['turning'])} |")
    return "\n".join(lines) + (
        "\n\n(default: every edge in 4 pieces, halved while the edges would carry more "
        "than 4000 points; h: the longest piece; k: bends inside edges of the reference "
        "route (of the default route without one); ellipsoid: semi-axes 0.3, smooth route "
        "on the same graph)")


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from planner import _cell, machine, timed

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="timed runs per case")
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES))
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    rows = []
    for n in args.sizes:
        rows.append(run_size(n, args.runs, timed))
        print(f"  {n} boxes (3D): done", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    else:
        print(f"machine: {machine()}")
        print(table(rows, _cell))
    return 0


if __name__ == "__main__":
    sys.exit(main())
