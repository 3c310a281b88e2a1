"""Time to plan in 3D fields of 10, 50 and 100 boxes (docs/field3d.md).

    .venv/bin/python bench/planner3d.py [--runs N] [--sizes 10 50 100] [--json]

(also run at the end of ``bench/planner.py``). Fields: ``n`` disjoint random boxes, seeded
(seed = n), sides uniform in [1, 6], placed in a cube of side ``5 n^(1/3) + 4`` (about a
fifth of it filled), no two closer than 0.5; bounds 5 beyond; start and goal near
opposite corners. Per size, in the same run:

* ``plan()`` with the default edge points (every edge in 4 pieces), pruned graph only,
  the route's bends slid along their edges (``planning/coarse/slide3d.py``), beside the
  same plan without the slide (``slide=False``, the graph's own route): the two are called
  in turn (after a warm-up call of each, each first in every other round), so that the
  load of a shared machine falls on both alike;
* the peer: the corners-only graph (``edge_spacing=inf``, the 2D planner's node set):
  what the edge points cost, and how much shorter they make the route;
* the route length against a fine reference (``edge_spacing`` = the longest edge / 16,
  10 and 50 boxes): the approximation's error in practice, beside its bound ``k h``;
* the turning ellipsoid (semi-axes 0.3 x 0.3 x 0.3 of the field units) on the same graph.

A second table: the tall pillar of ``tests/test_slide3d.py``, whose exact length is known
(unfold the pillar's face), at the default spacing with and without the slide and at
spacing 0.1 without it, over at least 50 runs (a plan takes some 8 ms: five runs left
the ratio to the noise).

Times are wall clock (median and p99 of ``--runs``) with the median CPU time, which other
load on a shared machine disturbs less.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import _machine  # noqa: F401  bench/_machine.py: before numpy (one BLAS thread)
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
    (ours, p), (unslid, _) = alternating(lambda: plan(f, count_unpruned=False),
                                         lambda: plan(f, count_unpruned=False, slide=False),
                                         runs, timed)
    row.update(nodes=p.nodes, edges_searched=int(len(p.graph.edges)), length=p.length,
               graph_length=p.graph_length,
               bends_on_edges=p.bends_on_edges, h=p.edge_spacing,
               rule=p.edge_spacing_rule.split(",")[0], ours=ours, unslid=unslid)
    peer, q = timed(lambda: plan(f, count_unpruned=False, edge_spacing=math.inf), runs)
    row.update(corners=peer, corners_nodes=q.nodes, corners_length=q.length)
    if n <= 50:
        ref, r = timed(lambda: plan(f, count_unpruned=False, edge_spacing=longest / 16,
                                    slide=False), 1)
        row.update(reference=ref, reference_length=r.length, reference_nodes=r.nodes,
                   reference_bends=r.bends_on_edges, reference_h=r.edge_spacing)
    plan(f, count_unpruned=False, radius=0.3)          # warm-up (scipy import)
    turn, t = timed(lambda: plan(f, count_unpruned=False, turn="ellipse",
                                 axis_limits=(0.3, 0.3, 0.3)), runs)
    row.update(turning=turn, smooth_length=t.smooth_length, turning_length=t.length)
    return row


def alternating(fa, fb, runs: int, timed) -> tuple:  # noqa: ANN001
    """``timed`` of ``fa`` and of ``fb``, called in turn ``runs`` times each (after one
    untimed call of each, and each first in every other round)."""
    import statistics

    out = {"a": [], "b": []}
    results = {"a": fa(), "b": fb()}          # warm-up: the first call pays for both
    for k in range(runs):
        for key, fn in (("a", fa), ("b", fb))[::1 if k % 2 == 0 else -1]:
            t, results[key] = timed(fn, 1)
            out[key].append(t)

    def merged(ts: list[dict]) -> dict:
        wall = sorted(t["median_s"] for t in ts)
        p99 = wall[min(len(wall) - 1, math.ceil(0.99 * len(wall)) - 1)]
        return {"median_s": statistics.median(wall), "p99_s": p99, "runs": len(wall),
                "cpu_median_s": statistics.median(t["cpu_median_s"] for t in ts)}

    return (merged(out["a"]), results["a"]), (merged(out["b"]), results["b"])


def pillar_rows(runs: int, timed) -> list[dict]:  # noqa: ANN001
    """The tall pillar (module docstring): default with and without the slide, and 0.1."""
    from shovel.planning.coarse.field import parse_field

    f = parse_field({"obstacles": [{"min": [-0.5, -0.5, 0], "max": [0.5, 0.5, 6]}],
                     "start": [-3, 0, 0.5], "goal": [3, 0.2, 4.5],
                     "bounds": [-5, -5, -1, 5, 5, 7]}, source="tall pillar")
    exact = math.hypot(math.hypot(2.5, 0.5) + 1 + math.hypot(2.5, 0.3), 4)
    (slid, p), (unslid, q) = alternating(lambda: plan(f), lambda: plan(f, slide=False),
                                         runs, timed)
    fine, r = timed(lambda: plan(f, edge_spacing=0.1, slide=False), runs)
    return [{"case": c, "time": t, "length": x.length, "error": x.length / exact - 1}
            for c, t, x in (("default, slid", slid, p), ("default, graph only", unslid, q),
                            ("spacing 0.1, graph only", fine, r))] + [
        {"case": "exact (unfolded)", "length": exact}]


def pillar_table(rows: list[dict], cell) -> str:  # noqa: ANN001
    lines = ["| tall pillar | plan() median / p99 (CPU) | length | error |", "|---|---|---|---|"]
    for r in rows:
        t = cell(r["time"]) if "time" in r else ""
        e = f"{100 * r['error']:.4f} %" if "error" in r else ""
        lines.append(f"| {r['case']} | {t} | {r['length']:.4f} | {e} |")
    return "\n".join(lines)


def table(rows: list[dict], cell) -> str:  # noqa: ANN001
    lines = ["| 3D field | default | nodes (corners only) | edges searched | "
             "plan() median / p99 (CPU) | without the slide median / p99 (CPU) | ratio "
             "| corners only median / p99 (CPU) | route: corners only -> graph -> slid -> "
             "reference (h) | bound k h | ellipsoid median / p99 (CPU) |",
             "|" + "---|" * 11]
    for r in rows:
        ref = (f" -> {r['reference_length']:.4f} ({r['reference_h']:.3g})"
               if "reference" in r else "")
        bound = (f"{r['reference_bends']} x {r['h']:.3g}" if "reference" in r
                 else f"{r['bends_on_edges']} x {r['h']:.3g}")
        lines.append(f"| {r['case']} | {r['rule']} | {r['nodes']} ({r['corners_nodes']}) | "
                     f"{r['edges_searched']} | {cell(r['ours'])} | {cell(r['unslid'])} | "
                     f"{r['ours']['median_s'] / r['unslid']['median_s']:.2f} | "
                     f"{cell(r['corners'])} | "
                     f"{r['corners_length']:.4f} -> {r['graph_length']:.4f} -> "
                     f"{r['length']:.4f}{ref} | {bound} | "
                     f"{cell(r['turning'])} |")
    return "\n".join(lines) + (
        "\n\n(default: every edge in 4 pieces, halved while the edges would carry more "
        "than 4000 points; h: the longest piece; k: bends inside edges of the reference "
        "route (of the default route without one); ratio: the medians, with / without the "
        "slide; reference: the graph's route at h, without the slide; ellipsoid: "
        "semi-axes 0.3, smooth route on the same graph)")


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
    pillar = pillar_rows(max(args.runs, 50), timed)   # 8 ms a plan: 50 cost little
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows, "pillar": pillar}, indent=1))
    else:
        print(f"machine: {machine()}")
        print(table(rows, _cell))
        print()
        print(pillar_table(pillar, _cell))
    return 0


if __name__ == "__main__":
    sys.exit(main())
