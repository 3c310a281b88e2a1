"""The figures of the report's ch. 7, drawn from a study's result rows.

Each function draws one figure with the report's axes and series (figs. 7.1-7.9) and
writes it as PNG. Calculation times are our controller's QP solve per step in
milliseconds (the report's were seconds of Matlab + lpsolve). Runs that did not finish
cleanly (collided, cut off, failed) are drawn with a red cross over their point, or a
hatched cell in the heat maps. The horizon studies (figs. 7.6-7.9) are heat maps over
Np × Nc rather than the report's 3-D surfaces: every value is printed in its cell, and
the cells with Nc > Np, which do not exist, are left blank. Legends name the series as the
report's do ("con. 2": constrained environment, reference method 2).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from shovel.planning.study.study import (
    ENV_LABEL,
    ENVIRONMENTS,
    PLANT_LABEL,
    PLANTS,
    outcome,
    series_label,
)

#: colour per environment, line style and marker per plant (the four series of 7.3-7.5)
_ENV_COLOR = {"constrained": "tab:blue", "unconstrained": "tab:orange"}
_PLANT_STYLE = {"model": ("-", "o"), "real": ("--", "s")}
_METHOD_COLOR = {1: "tab:green", 2: "tab:blue", 3: "tab:red"}
_ENV_STYLE = {"constrained": ("-", "o"), "unconstrained": (":", "^")}
CALC_LABEL = "max. calc. time per step [ms]"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _series(rows: Sequence[dict], x: str, **match: Any) -> list[dict]:
    sel = [r for r in rows if all(r[k] == v for k, v in match.items())]
    return sorted(sel, key=lambda r: r[x])


def _plot_series(ax, rows: Sequence[dict], x: str, y: Callable[[dict], float | None],
                 label: str, color: str, style: tuple[str, str]) -> None:
    xs = [r[x] for r in rows]
    ys = [y(r) for r in rows]
    ys = [float("nan") if v is None else v for v in ys]
    ax.plot(xs, ys, style[0], marker=style[1], color=color, label=label, ms=5)
    bad = [(a, b) for a, b, r in zip(xs, ys, rows, strict=True) if outcome(r) != "ok"]
    if bad:
        ax.plot(*zip(*bad, strict=True), "x", color="red", ms=9, mew=2)


def _bad_legend(ax, rows: Sequence[dict]) -> None:
    if any(outcome(r) != "ok" for r in rows):
        ax.plot([], [], "x", color="red", ms=9, mew=2, label="collided / not finished")


def _four_series(ax, rows: Sequence[dict], x: str, y: Callable[[dict], float | None]) -> None:
    """The report's four series: con./unc. × model only/model-real (figs. 7.3-7.4)."""
    for env in ENVIRONMENTS:
        for plant in PLANTS:
            s = _series(rows, x, env=env, plant=plant)
            if s:
                _plot_series(ax, s, x, y, f"{ENV_LABEL[env]} {PLANT_LABEL[plant]}",
                             _ENV_COLOR[env], _PLANT_STYLE[plant])


def _scaled(rows: Sequence[dict], metric: str) -> Callable[[dict], float | None]:
    """``metric`` divided by its largest value within the row's series (the report's
    "(scaled)" axes of figs. 7.3a and 7.4a end at 1)."""
    top: dict[str, float] = {}
    for r in rows:
        if r.get(metric) is not None:
            top[series_label(r)] = max(top.get(series_label(r), 0.0), float(r[metric]))

    def y(r: dict) -> float | None:
        v, t = r.get(metric), top.get(series_label(r))
        return None if v is None or not t else float(v) / t

    return y


def _metric(name: str) -> Callable[[dict], float | None]:
    return lambda r: r.get(name)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def _reference_figure(rows: Sequence[dict], metric: str, ylabel: str, title: str,
                      path: Path, log: bool) -> Path:
    plt = _pyplot()
    weights = sorted({r["weights"] for r in rows})
    fig, axes = plt.subplots(len(weights), 2, figsize=(10, 3.6 * len(weights)),
                             squeeze=False, sharex=True)
    for i, w in enumerate(weights):
        for j, plant in enumerate(PLANTS):
            ax = axes[i][j]
            sub = [r for r in rows if r["weights"] == w and r["plant"] == plant]
            for env in ENVIRONMENTS:
                for m in sorted({r["reference"] for r in sub}):
                    s = _series(sub, "horizon", env=env, reference=m)
                    _plot_series(ax, s, "horizon", _metric(metric), f"{ENV_LABEL[env]} {m}",
                                 _METHOD_COLOR.get(m, "k"), _ENV_STYLE[env])
            _bad_legend(ax, sub)
            if log:
                ax.set_yscale("log")
            ax.set_title(f"{title}, W = {w}, {PLANT_LABEL[plant]}")
            ax.set_xlabel("prediction horizon [#]")
            ax.tick_params(labelbottom=True)
            ax.set_ylabel(ylabel)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8, ncol=2)
    return _save(fig, path)


def plot_reference(rows: Sequence[dict], out_dir: Path) -> list[Path]:
    """Figs. 7.1 (steps) and 7.2 (max calc time per step) over the prediction horizon,
    one line per environment and reference method, per weight function and plant."""
    return [
        _reference_figure(rows, "steps", "# of steps", "steps",
                          out_dir / "fig7_1_reference_steps.png", log=False),
        _reference_figure(rows, "max_solve_ms", CALC_LABEL, "max. calc. time",
                          out_dir / "fig7_2_reference_calc_time.png", log=True),
    ]


def plot_step_size(rows: Sequence[dict], out_dir: Path) -> list[Path]:
    """Fig. 7.3: (a) total time (scaled) and (b) max calc time per step over the step."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    _four_series(a, rows, "dt", _scaled(rows, "sim_time_s"))
    a.set_title("(a) total time")
    a.set_ylabel("total time (scaled)")
    _four_series(b, rows, "dt", _metric("max_solve_ms"))
    b.set_title("(b) max. calc. time per step")
    b.set_ylabel(CALC_LABEL)
    for ax in (a, b):
        _bad_legend(ax, rows)
        ax.set_xlabel("stepsize [s]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return [_save(fig, out_dir / "fig7_3_step_size.png")]


def plot_constant_horizon(rows: Sequence[dict], out_dir: Path) -> list[Path]:
    """Fig. 7.4: (a) steps (scaled) with the 1/stepsize line, (b) max calc time per step
    (log), for horizons held at about 0.15 s."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    _four_series(a, rows, "dt", _scaled(rows, "steps"))
    dts = sorted({r["dt"] for r in rows})
    if dts:
        a.plot(dts, [dts[0] / d for d in dts], "k-.", label="1/stepsize")
    a.set_title("(a) # of steps")
    a.set_ylabel("steps (scaled)")
    _four_series(b, rows, "dt", _metric("max_solve_ms"))
    b.set_yscale("log")
    b.set_title("(b) max. calc. time per step")
    b.set_ylabel(CALC_LABEL)
    labels = {r["dt"]: f"{r['dt']:g}\nNp={r['horizon']}" for r in rows}
    for ax in (a, b):
        _bad_legend(ax, rows)
        ax.set_xlabel("stepsize [s] (Np = Nc)")
        ax.set_xticks(dts, [labels[d] for d in dts])
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    return [_save(fig, out_dir / "fig7_4_constant_horizon.png")]


def plot_weights(rows: Sequence[dict], out_dir: Path) -> list[Path]:
    """Fig. 7.5: max calc time per step over the weight function, constrained and
    unconstrained (top), and the steps to complete (bottom; the report gives them in the
    text: 73 constrained, 169/170 unconstrained)."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)

    def number(r: dict) -> int:
        return int(str(r["weights"]).lstrip("W"))

    numbered = [{**r, "w": number(r)} for r in rows]
    for j, env in enumerate(ENVIRONMENTS):
        for i, (metric, ylabel) in enumerate((("max_solve_ms", CALC_LABEL),
                                              ("steps", "# of steps"))):
            ax = axes[i][j]
            for plant in PLANTS:
                s = _series(numbered, "w", env=env, plant=plant)
                _plot_series(ax, s, "w", _metric(metric), PLANT_LABEL[plant],
                             _ENV_COLOR[env], _PLANT_STYLE[plant])
            _bad_legend(ax, [r for r in rows if r["env"] == env])
            kind = "max. calc. time per step" if i == 0 else "# of steps"
            ax.set_title(f"{kind} ({env})")
            ax.set_xlabel("weight function")
            ax.set_ylabel(ylabel)
            ax.set_xticks(sorted({r["w"] for r in numbered}))
            ax.tick_params(labelbottom=True)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
    return [_save(fig, out_dir / "fig7_5_weights.png")]


def _heatmap(ax, rows: Sequence[dict], metric: str, title: str, fmt: str) -> Any:
    """Np across, Nc up; the colour scale spans the completed runs only, so a cut-off
    run (whose steps are the budget, not a result) does not wash out the others."""
    import numpy as np

    nps = sorted({r["horizon"] for r in rows})
    ncs = sorted({r["control_horizon"] for r in rows})
    grid = np.full((len(ncs), len(nps)), np.nan)
    for r in rows:
        if r.get(metric) is not None and outcome(r) == "ok":
            grid[ncs.index(r["control_horizon"]), nps.index(r["horizon"])] = r[metric]
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    middle = float(np.nanmean(grid)) if np.isfinite(grid).any() else 0.0
    for r in rows:
        x, y = nps.index(r["horizon"]), ncs.index(r["control_horizon"])
        v = r.get(metric)
        o = outcome(r)
        text = "–" if v is None else format(v, fmt)
        color = "black" if np.isfinite(grid[y, x]) and grid[y, x] > middle else "white"
        if o != "ok":
            ax.add_patch(_pyplot().Rectangle((x - 0.5, y - 0.5), 1, 1, facecolor="0.85",
                                             hatch="///", edgecolor="red", lw=0))
            text += "\n" + {"collided": "collided", "cut off": "cut off"}.get(o, o[:8])
            color = "black"
        ax.text(x, y, text, ha="center", va="center", fontsize=7, color=color)
    ax.set_xticks(range(len(nps)), [str(n) for n in nps])
    ax.set_yticks(range(len(ncs)), [str(n) for n in ncs])
    ax.set_xlabel("prediction horizon")
    ax.set_ylabel("control horizon")
    ax.set_title(title)
    return im


def _horizon_figure(rows: Sequence[dict], env: str, metric: str, label: str, fmt: str,
                    path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, plant in zip(axes, PLANTS, strict=True):
        sub = [r for r in rows if r["env"] == env and r["plant"] == plant]
        im = _heatmap(ax, sub, metric, f"{env} {PLANT_LABEL[plant]}", fmt)
        fig.colorbar(im, ax=ax, label=label)
    return _save(fig, path)


def plot_horizons(rows: Sequence[dict], out_dir: Path) -> list[Path]:
    """Figs. 7.6-7.9: steps and max calc time per step over Np × Nc (Nc <= Np), the
    unconstrained (7.6, 7.7) and constrained (7.8, 7.9) environment, model only beside
    model/real."""
    out = []
    for env, (fig_steps, fig_time) in (("unconstrained", ("7_6", "7_7")),
                                       ("constrained", ("7_8", "7_9"))):
        out.append(_horizon_figure(rows, env, "steps", "# of steps", "d",
                                   out_dir / f"fig{fig_steps}_horizons_{env}_steps.png"))
        out.append(_horizon_figure(rows, env, "max_solve_ms", CALC_LABEL, ".2g",
                                   out_dir / f"fig{fig_time}_horizons_{env}_calc_time.png"))
    return out


PLOTTERS: dict[str, Callable[[Sequence[dict], Path], list[Path]]] = {
    "reference": plot_reference,
    "step-size": plot_step_size,
    "constant-horizon": plot_constant_horizon,
    "weights": plot_weights,
    "horizons": plot_horizons,
}


def plot_study(name: str, rows: Sequence[dict], out_dir: Path) -> list[Path]:
    """Draw every figure of study ``name`` into ``out_dir``; returns the PNG paths."""
    return PLOTTERS[name](rows, Path(out_dir))
