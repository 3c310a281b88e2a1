"""Reading a run back from its MCAP log: the summary and the plot of ``shovel log``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from shovel.daemon.logger import LogContents, read_log

PHASES = ("lateness", "read", "requests", "estimate", "reference", "solve", "write",
          "publish", "log", "compute")


def _pct(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "mean": float(a.mean())}


def summarize(contents: LogContents, path: str = "") -> dict:
    """Duration, cycles, overruns, goals, faults and timing percentiles of one file."""
    by: dict[str, list[dict]] = {}
    for m in contents.messages:
        by.setdefault(m.topic, []).append(m.data)
    states = by.get("/state", [])
    timing = by.get("/timing", [])
    cycles = [s.get("cycle") for s in states if isinstance(s.get("cycle"), int)]
    gaps = int(sum(b - a - 1 for a, b in zip(cycles, cycles[1:], strict=False) if b > a + 1))
    ts = [s["t"] for s in states if isinstance(s.get("t"), (int, float))]
    phases: dict[str, list[float]] = {k: [] for k in PHASES}
    for t in timing:
        phases["lateness"].append(t.get("lateness_ms", np.nan))
        phases["compute"].append(t.get("compute_ms", np.nan))
        for k, v in (t.get("phases") or {}).items():
            if k in phases and isinstance(v, (int, float)):
                phases[k].append(v)
    goals = by.get("/goal", [])
    accepted = [g for g in goals if g.get("event") == "accepted"]
    rejected = [g for g in goals if g.get("event") == "rejected"]
    arrived = [g for g in goals if g.get("event") == "arrived"]
    faults = by.get("/fault", [])
    drops = [e for e in by.get("/log", []) if e.get("event") == "dropped"]
    last_t = timing[-1] if timing else {}
    modes: dict[str, int] = {}
    for s in states:
        modes[s.get("mode", "?")] = modes.get(s.get("mode", "?"), 0) + 1
    return {
        "ok": True, "file": path, "finalized": contents.finalized,
        "truncated": contents.truncated,
        "duration": (ts[-1] - ts[0]) if len(ts) > 1 else 0.0,
        "cycles": len(states), "first_cycle": cycles[0] if cycles else None,
        "last_cycle": cycles[-1] if cycles else None, "cycles_missing_in_log": gaps,
        "overruns": int(last_t.get("overruns", 0)), "missed_slots": int(last_t.get("missed", 0)),
        "modes": modes,
        "goals": {"accepted": len(accepted), "rejected": len(rejected), "arrived": len(arrived),
                  "rejections": [{"id": g.get("id"), "error": g.get("error"),
                                  "reason": g.get("reason")} for g in rejected]},
        "faults": [{"cycle": f.get("cycle"), "kind": f.get("kind"), "message": f.get("message")}
                   for f in faults],
        "log_dropped": int(drops[-1].get("total_dropped", 0)) if drops else 0,
        "timing_ms": {k: _pct([v for v in vals if np.isfinite(v)])
                      for k, vals in phases.items() if vals},
    }


def summary_text(s: dict) -> str:
    out = [f"{s['file']}: {'finalized' if s['finalized'] else 'NOT finalized'}"
           + (" (truncated tail)" if s["truncated"] else ""),
           f"  duration {s['duration']:.2f} s, {s['cycles']} cycles logged "
           f"({s['cycles_missing_in_log']} missing), overruns {s['overruns']}, "
           f"missed slots {s['missed_slots']}, log drops {s['log_dropped']}",
           "  modes: " + ", ".join(f"{k} {v}" for k, v in s["modes"].items()),
           f"  goals: {s['goals']['accepted']} accepted, {s['goals']['arrived']} arrived, "
           f"{s['goals']['rejected']} rejected"]
    for r in s["goals"]["rejections"][:10]:
        out.append(f"    rejected goal {r['id']}: {r['error']}: {r['reason']}")
    out.append(f"  faults: {len(s['faults'])}")
    for f in s["faults"][:10]:
        out.append(f"    cycle {f['cycle']}: {f['kind']}: {f['message']}")
    out.append("  timing (ms)        p50       p99       max")
    for k, v in s["timing_ms"].items():
        if v.get("n"):
            out.append(f"    {k:12s} {v['p50']:9.3f} {v['p99']:9.3f} {v['max']:9.3f}")
    return "\n".join(out)


def _field_of(by: dict[str, list[dict]]) -> dict | None:
    for p in reversed(by.get("/plan", [])):
        if isinstance(p.get("field"), dict):
            return p["field"]
    for e in by.get("/log", []):
        if e.get("event") == "started" and isinstance(e.get("field"), dict):
            return e["field"]
    return None


def plans_by_field(by: dict[str, list[dict]]) -> list[tuple[dict | None, str, list[dict]]]:
    """The logged plans grouped by the field each was planned on, in log order:
    ``[(field JSON, label, [plans])]``. A plan's field is its ``field_id`` (name, digest,
    version) and the field it carries; a log without plans gives its start-up field."""
    groups: dict[Any, tuple[dict | None, str, list[dict]]] = {}
    for p in by.get("/plan", []):
        fid = p.get("field_id") if isinstance(p.get("field_id"), dict) else {}
        f = p.get("field") if isinstance(p.get("field"), dict) else None
        key = (fid.get("digest"), fid.get("version")) if fid else \
            repr(sorted((f or {}).items()))
        if key not in groups:
            name = fid.get("name") or (f or {}).get("name") or "?"
            label = f"{name} v{fid['version']}" if fid.get("version") is not None else name
            groups[key] = (f, label, [])
        groups[key][2].append(p)
    if not groups:
        f = _field_of(by)
        return [(f, (f or {}).get("name", "field"), [])] if f else []
    return list(groups.values())


def _plane_labels(by: dict[str, list[dict]], dim: int) -> list[str]:
    for e in by.get("/log", []):
        if e.get("event") == "started" and isinstance(e.get("plane"), list):
            units = e.get("units") or [""] * len(e["plane"])
            return [f"{a} [{u}]" if u else str(a) for a, u in zip(e["plane"], units,
                                                                 strict=False)]
    return [f"plane axis {k + 1}" for k in range(dim)]


def plot_log(contents: LogContents, out: str | Path, title: str = "") -> Path:
    """Trajectory over the field; positions, references, inputs over time; solve times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    by: dict[str, list[dict]] = {}
    for m in contents.messages:
        by.setdefault(m.topic, []).append(m.data)
    states = [s for s in by.get("/state", []) if s.get("plane")]
    if not states:
        from shovel.config.errors import LogUnreadable

        raise LogUnreadable(f"{title or 'log'}: no /state messages to plot")
    t = np.array([s["t"] for s in states]) - states[0]["t"]
    plane = np.array([s["plane"] for s in states], dtype=float)
    ref0 = np.array([s["reference"][0] if s.get("reference") else [np.nan] * plane.shape[1]
                     for s in states], dtype=float)
    axes_names = list(states[0].get("inputs", {}))
    inputs = np.array([[s.get("inputs", {}).get(a, np.nan) for a in axes_names]
                       for s in states], dtype=float)
    modes = [s.get("mode", "?") for s in states]
    timing = by.get("/timing", [])
    tt = np.array([m.get("t", np.nan) for m in timing]) - states[0]["t"]
    labels = _plane_labels(by, plane.shape[1])

    fig = plt.figure(figsize=(13, 9), constrained_layout=True)
    gs = fig.add_gridspec(3, 2, width_ratios=[1.1, 1])
    ax_f = fig.add_subplot(gs[:, 0])
    # each move over the field it was planned on: one colour per field version
    groups = plans_by_field(by)
    colours = ["tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
    for k, (field, label, plans) in enumerate(groups):
        colour = colours[k % len(colours)] if len(groups) > 1 else "0.55"
        for j, ob in enumerate((field or {}).get("obstacles", [])):
            (x0, y0), (x1, y1) = ob["min"][:2], ob["max"][:2]
            ax_f.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=colour,
                                     alpha=0.7 if len(groups) == 1 else 0.35,
                                     label=f"field {label}" if j == 0 else None))
        if (field or {}).get("bounds"):
            b = field["bounds"]
            ax_f.add_patch(Rectangle((b[0], b[1]), b[2] - b[0], b[3] - b[1], fill=False,
                                     ls="--", color="0.3" if len(groups) == 1 else colour))
        for p in plans:
            wp = np.asarray(p.get("waypoints", []), dtype=float)
            if wp.size:
                ax_f.plot(wp[:, 0], wp[:, 1], "o--", ms=4, lw=1,
                          color="tab:orange" if len(groups) == 1 else colour,
                          label=f"plan {p.get('id')} (field {label})")
    moving = np.array([m in ("moving", "arrived") for m in modes])
    ax_f.plot(plane[:, 0], plane[:, 1], color="0.6", lw=0.8, label="position")
    if moving.any():
        ax_f.plot(np.where(moving, plane[:, 0], np.nan), np.where(moving, plane[:, 1], np.nan),
                  color="tab:blue", lw=1.6, label="position (moving)")
    for f in by.get("/fault", []):
        if f.get("plane"):
            ax_f.plot(*f["plane"][:2], "rx", ms=12, mew=2, label=f"fault {f.get('kind')}")
    ax_f.set_xlabel(labels[0])
    ax_f.set_ylabel(labels[1])
    ax_f.set_title(title or "trajectory over the field")
    ax_f.legend(loc="best", fontsize=8)
    ax_f.autoscale_view()

    ax_p = fig.add_subplot(gs[0, 1])
    for k in range(plane.shape[1]):
        line, = ax_p.plot(t, plane[:, k], label=labels[k])
        ax_p.plot(t, ref0[:, k], "--", color=line.get_color(), lw=1,
                  label=f"reference {labels[k].split(' ')[0]}")
    ax_p.set_ylabel("field units")
    ax_p.set_title("positions and references")
    ax_p.legend(fontsize=8, ncol=2)

    ax_u = fig.add_subplot(gs[1, 1], sharex=ax_p)
    for k, a in enumerate(axes_names):
        ax_u.plot(t, inputs[:, k], label=a, lw=1)
    ax_u.set_ylabel("u")
    ax_u.set_ylim(-1.1, 1.1)
    ax_u.set_title("inputs")
    ax_u.legend(fontsize=8)

    ax_s = fig.add_subplot(gs[2, 1], sharex=ax_p)
    if timing:
        solve = np.array([m.get("phases", {}).get("solve", np.nan) for m in timing])
        compute = np.array([m.get("compute_ms", np.nan) for m in timing])
        late = np.array([m.get("lateness_ms", np.nan) for m in timing])
        ax_s.plot(tt, compute, lw=0.8, label="cycle compute")
        ax_s.plot(tt, solve, lw=0.8, label="solve")
        ax_s.plot(tt, late, lw=0.8, label="wake-up lateness")
    ax_s.set_xlabel("time, s")
    ax_s.set_ylabel("ms")
    ax_s.set_title("solve and cycle times")
    ax_s.legend(fontsize=8)
    out = Path(out)
    if not out.suffix:   # matplotlib's own default, named as written
        out = out.with_name(out.name + ".png")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def load(path: str | Path) -> tuple[LogContents, dict[str, Any]]:
    c = read_log(path)
    return c, summarize(c, str(path))
