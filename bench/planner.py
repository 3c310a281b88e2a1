"""Time to plan on random fields, against extremitypathfinder in the same run.

    .venv/bin/python bench/planner.py [--runs N] [--sizes 10 100 300 1000] [--json]

Fields: ``n`` axis-aligned rectangles, seeded (seed = n), placed uniformly in a square of
side ``10 sqrt(n)`` with sides uniform in [1, 6], rejected when they come closer than
0.5 to one already placed (so every rectangle is a valid, disjoint polygon hole for the
peer), bounds 5 beyond the square; start and goal near opposite corners, outside every
rectangle. Each case is timed ``--runs`` times (median and p99 of wall-clock time per
whole plan: graph + search; the peer's ``store`` (which builds its graph) + one
``find_shortest_path``, fewer runs once a case has taken a minute); both lengths must
agree to 1e-9. The peer is fastest with numba installed (``pip install numba``); the
machine line says whether it was.

The table is a list of cases (:data:`CASES`): a case names the field size and the
keyword arguments for ``plan()``, so rows for ``--radius`` or ``--turn ellipse`` are one
line each (the peer is only timed where it solves the same problem: ``peer=True``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field

import _machine  # bench/_machine.py, beside this file: before numpy (one BLAS thread)
import numpy as np

from shovel.planning.coarse.field import Field
from shovel.planning.coarse.planner import plan


@dataclass
class Case:
    """One row: a random field of ``n`` rectangles planned with ``plan(**kwargs)``."""

    n: int
    kwargs: dict = field(default_factory=dict)
    peer: bool = True
    label: str = ""

    @property
    def name(self) -> str:
        extra = ", ".join(f"{k}={v}" for k, v in self.kwargs.items())
        return self.label or (f"{self.n} rects" + (f" ({extra})" if extra else ""))


CASES: list[Case] = [
    Case(10), Case(100), Case(300), Case(1000),
    Case(300, {"count_unpruned": False}, peer=False, label="300 rects, pruned graph only"),
    Case(1000, {"count_unpruned": False}, peer=False, label="1000 rects, pruned graph only"),
    # turning limits (docs/turning.md): the peer is the straight-line plan() on the same
    # field in the same run (both on the pruned graph only); target: within 3x of it
    *[Case(n, {"count_unpruned": False, **kw}, peer=False) for n in (100, 300)
      for kw in ({"radius": 0.25}, {"radius": 1.0},
                 {"turn": "ellipse", "axis_limits": (1.0, 1.0, 0.5, 1.0)})],
]

#: plan() arguments that ask for turning limits (their rows are timed against plan()
#: without them)
TURNING_KEYS = ("radius", "turn", "axis_limits")


def random_field(n: int, seed: int | None = None, gap: float = 0.5) -> Field:
    """``n`` disjoint random rectangles (module docstring), seeded by ``seed`` (default n)."""
    rng = np.random.default_rng(n if seed is None else seed)
    side = 10.0 * np.sqrt(n)
    mins = np.zeros((n, 2))
    maxs = np.zeros((n, 2))
    placed = 0
    while placed < n:
        size = rng.uniform(1.0, 6.0, (64, 2))
        lo = rng.uniform(0.0, side, (64, 2))
        lo = np.minimum(lo, side - size)
        for a, b in zip(lo, lo + size, strict=True):
            if placed == n:
                break
            near = np.all((a - gap < maxs[:placed]) & (b + gap > mins[:placed]), axis=1)
            if not near.any():
                mins[placed], maxs[placed] = a, b
                placed += 1
    bounds = np.array([[-5.0, -5.0], [side + 5.0, side + 5.0]])
    return Field(name=f"random-{n}", mins=mins, maxs=maxs, bounds=bounds,
                 start=np.array([-4.0, -4.0]), goal=np.array([side + 4.0, side + 4.0]),
                 source=f"random-{n}")


def peer_environment(f: Field):
    """extremitypathfinder's environment for ``f``: the bounds (counterclockwise) as the
    boundary polygon, each rectangle (clockwise) as a hole."""
    from extremitypathfinder import PolygonEnvironment

    (x0, y0), (x1, y1) = f.bounds
    boundary = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    holes = [[(a[0], a[1]), (a[0], b[1]), (b[0], b[1]), (b[0], a[1])]
             for a, b in zip(f.mins.tolist(), f.maxs.tolist(), strict=True)]
    env = PolygonEnvironment()
    env.store(boundary, holes, validate=False)
    return env


def peer_plan(f: Field) -> float:
    env = peer_environment(f)
    path, length = env.find_shortest_path(tuple(f.start), tuple(f.goal))
    return float("inf") if length is None else float(length)


def timed(fn, runs: int, budget_s: float = float("inf")) -> tuple[dict, object]:
    """Wall-clock and CPU times of ``runs`` calls (fewer once ``budget_s`` of wall clock
    is spent; at least one). CPU time is the process's own, which other load on a shared
    machine disturbs less than the wall clock."""
    wall, cpu, result = [], [], None
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        result = fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - t)
        if sum(wall) > budget_s:
            break
    return {**summary(wall), "cpu_median_s": statistics.median(cpu)}, result


def summary(samples: list[float]) -> dict:
    s = sorted(samples)
    return {"runs": len(s), "median_s": statistics.median(s),
            "p99_s": s[min(len(s) - 1, int(0.99 * len(s)))]}


def machine() -> str:
    cpu = _machine.cpu_model()
    try:
        import numba

        jit = f"numba {numba.__version__}"
    except ImportError:
        jit = "no numba"
    try:
        from importlib.metadata import version

        peer = f"extremitypathfinder {version('extremitypathfinder')} ({jit})"
    except Exception:  # noqa: BLE001 - the peer is optional
        peer = "extremitypathfinder not installed"
    load = ", load average %.1f" % os.getloadavg()[0] if hasattr(os, "getloadavg") else ""
    return (f"{os.cpu_count()} CPUs, {cpu}{load}; Python {platform.python_version()}, "
            f"numpy {np.__version__}; {peer}")


def run_case(case: Case, runs: int, peer_runs: int) -> dict:
    f = random_field(case.n)
    if any(k in case.kwargs for k in TURNING_KEYS):
        plan(f, **case.kwargs)      # warm-up: scipy.spatial/special import once per process
    ours, p = timed(lambda: plan(f, **case.kwargs), runs)
    row = {"case": case.name, "n": case.n, "nodes": p.nodes, "edges": p.edges,
           "edges_searched": int(len(p.graph.edges)), "length": p.length, "ours": ours}
    if case.peer:
        try:
            import extremitypathfinder  # noqa: F401
        except ImportError:
            row["peer_error"] = "extremitypathfinder not installed (pip install '.[bench]')"
            return row
        theirs, length = timed(lambda: peer_plan(f), peer_runs, budget_s=60.0)
        row["peer"] = theirs
        row["peer_length"] = length
        row["lengths_agree"] = bool(abs(length - p.length) <= 1e-9 * max(1.0, p.length))
        row["ratio"] = row["peer"]["median_s"] / row["ours"]["median_s"]
        row["cpu_ratio"] = row["peer"]["cpu_median_s"] / row["ours"]["cpu_median_s"]
    if any(k in case.kwargs for k in TURNING_KEYS):
        plain = {k: v for k, v in case.kwargs.items() if k not in TURNING_KEYS}
        straight, q = timed(lambda: plan(f, **plain), runs)
        row["straight"] = straight
        row["straight_length"] = q.length
        row["smooth_length"] = p.smooth_length
        row["vs_straight"] = row["ours"]["median_s"] / straight["median_s"]
    return row


def _cell(t: dict) -> str:
    return (f"{t['median_s'] * 1e3:.1f} / {t['p99_s'] * 1e3:.1f} ms "
            f"({t['cpu_median_s'] * 1e3:.1f})")


def table(rows: list[dict]) -> str:
    head = ("| case | nodes | edges (pruned graph) | shovel median / p99 (CPU) | "
            "extremitypathfinder median / p99 (CPU) | ratio | same length |")
    lines = [head, "|" + "---|" * 7]
    runs = "runs: " + ", ".join(
        f"{r['case']} {r['ours']['runs']}/{r['peer']['runs'] if 'peer' in r else 0}"
        for r in rows)
    turning = [r for r in rows if "straight" in r]
    rows = [r for r in rows if "straight" not in r]
    for r in rows:
        o = r["ours"]
        ours = _cell(o)
        edges = f"{r['edges']} ({r['edges_searched']})" if r["edges"] >= 0 \
            else f"- ({r['edges_searched']})"
        if "peer" in r:
            t = r["peer"]
            peer = _cell(t)
            ratio = f"{r['ratio']:.1f}x ({r['cpu_ratio']:.1f}x)"
            same = "yes" if r["lengths_agree"] else "NO"
        else:
            peer, ratio, same = r.get("peer_error", "-"), "-", "-"
        lines.append(f"| {r['case']} | {r['nodes']} | {edges} | {ours} | {peer} | "
                     f"{ratio} | {same} |")
    out = "\n".join(lines) + (f"\n\n({runs}; ratio = peer median / shovel median; in "
                              f"brackets the same for CPU time, ms)")
    return out + (f"\n\n{turning_table(turning)}" if turning else "")


def turning_table(rows: list[dict]) -> str:
    """Turning limits against the straight-line planner on the same field (same run)."""
    lines = ["| case | straight-line plan() median / p99 (CPU) | with turning limits "
             "median / p99 (CPU) | x straight (target <= 3) | route length -> smooth |",
             "|" + "---|" * 5]
    for r in rows:
        lines.append(f"| {r['case']} | {_cell(r['straight'])} | {_cell(r['ours'])} | "
                     f"{r['vs_straight']:.2f}x | {r['straight_length']:.2f} -> "
                     f"{r['length']:.2f} -> {r['smooth_length']:.2f} |")
    return "\n".join(lines) + ("\n\n(route length: the straight-line planner's, the "
                               "turning route's corners, its smooth route)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="timed runs per case (ours)")
    ap.add_argument("--peer-runs", type=int, default=3, help="timed runs per case (peer)")
    ap.add_argument("--sizes", type=int, nargs="*", help="only cases of these sizes")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    cases = [c for c in CASES if not args.sizes or c.n in args.sizes]
    rows = []
    for case in cases:
        rows.append(run_case(case, args.runs, args.peer_runs))
        print(f"  {case.name}: done", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    else:
        print(f"machine: {machine()}")
        print(table(rows))
    if not args.sizes:  # the 3D fields' rows (bench/planner3d.py, docs/field3d.md)
        from planner3d import main as main_3d

        main_3d(["--json"] if args.json else [])
    return 0 if all(r.get("lengths_agree", True) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
