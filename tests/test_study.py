"""`shovel study`: the grids of the report's ch. 7, and a reduced run of every study."""

import json
import subprocess
import sys

import pytest

from shovel.daemon.cli import main
from shovel.planning.study import study


def _pairs(cases, *attrs):
    return sorted({tuple(getattr(c, a) for a in attrs) for c in cases})


def _every_env_and_plant(cases):
    points = {}
    for c in cases:
        key = (c.dt, c.horizon, c.control_horizon, c.weights, c.reference)
        points.setdefault(key, set()).add((c.env, c.plant))
    full = {(e, p) for e in study.ENVIRONMENTS for p in study.PLANTS}
    return all(v == full for v in points.values()) and len(cases) == 4 * len(points)


def test_reference_grid_is_methods_by_horizons_by_w1_w3():
    cases = study.reference_cases()
    assert _every_env_and_plant(cases)
    assert _pairs(cases, "reference", "horizon", "weights") == sorted(
        (m, n, w) for m in (1, 2, 3) for n in range(1, 9) for w in ("W1", "W3"))
    assert all(c.control_horizon == c.horizon and c.dt == 0.03 for c in cases)


def test_step_size_grid_spans_001_to_005():
    cases = study.step_size_cases()
    assert _every_env_and_plant(cases)
    assert _pairs(cases, "dt") == [(round(0.01 + 0.005 * i, 3),) for i in range(9)]
    assert _pairs(cases, "horizon", "control_horizon", "weights", "reference") == \
        [(5, 5, "W1", 2)]


def test_constant_horizon_grid_is_the_reports_four_pairs():
    cases = study.constant_horizon_cases()
    assert _every_env_and_plant(cases)
    assert _pairs(cases, "dt", "horizon", "control_horizon") == [
        (0.02, 8, 8), (0.03, 5, 5), (0.04, 4, 4), (0.05, 3, 3)]


def test_weights_grid_is_w1_to_w8_at_horizon_5():
    cases = study.weights_cases()
    assert _every_env_and_plant(cases)
    assert _pairs(cases, "weights") == [(f"W{i}",) for i in range(1, 9)]
    assert _pairs(cases, "horizon", "control_horizon", "dt") == [(5, 5, 0.03)]


def test_horizons_grid_is_the_lower_triangle_1_to_8():
    cases = study.horizons_cases()
    assert _every_env_and_plant(cases)
    assert _pairs(cases, "horizon", "control_horizon") == [
        (n, c) for n in range(1, 9) for c in range(1, n + 1)]


def test_quick_grids_are_subsets_with_both_environments_and_plants():
    for s in study.STUDIES.values():
        quick, full = s.cases(True), s.cases(False)
        assert _every_env_and_plant(quick)
        assert set(quick) < set(full)


def test_all_is_every_study_and_unknown_names_fail_cleanly(capsys):
    assert study.study_names("all") == list(study.STUDIES)
    assert main(["study", "nonsense", "--json"]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and out["error"] == "unknown_study"
    assert main(["study", "nonsense"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "reference" in err and "Traceback" not in err


def test_bad_field_fails_before_any_run(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main(["study", "weights", "--quick", "--constrained", str(bad),
                 "--out", str(tmp_path / "o")]) == 2
    assert "invalid_field" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# --- a reduced run of every study, through the command line ------------------------------

@pytest.fixture(scope="module")
def quick_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    proc = subprocess.run(
        [sys.executable, "-m", "shovel.daemon", "study", "all", "--quick", "--jobs", "2",
         "--out", str(out), "--json", "--progress"],
        capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout), proc.stderr


@pytest.mark.slow   # the quick study runs once for these (quick_all, ~30 s)
def test_quick_all_writes_every_table_and_figure(quick_all):
    import matplotlib.image

    out, summary, stderr = quick_all
    assert summary["ok"] and summary["studies"] == list(study.STUDIES)
    assert "runs" in stderr and "Traceback" not in stderr  # the progress bar
    figures = sorted(p.name for p in out.glob("fig*.png"))
    assert figures == sorted([
        "fig7_1_reference_steps.png", "fig7_2_reference_calc_time.png",
        "fig7_3_step_size.png", "fig7_4_constant_horizon.png", "fig7_5_weights.png",
        "fig7_6_horizons_unconstrained_steps.png",
        "fig7_7_horizons_unconstrained_calc_time.png",
        "fig7_8_horizons_constrained_steps.png", "fig7_9_horizons_constrained_calc_time.png"])
    for f in out.glob("fig*.png"):
        h, w, _ = matplotlib.image.imread(f).shape
        assert h > 300 and w > 600
    for name in study.STUDIES:
        rows = study.read_csv(out / f"{name}.csv")
        assert len(rows) == summary["runs"][name] == len(study.STUDIES[name].cases(True))
        md = (out / f"{name}.md").read_text()
        assert md.startswith(f"# Study `{name}`") and "| --- |" in md
        for f in out.glob("fig*.png"):
            if f.name in md:
                assert f"]({f.name})" in md


@pytest.mark.slow   # the quick study runs once for these (quick_all, ~30 s)
def test_quick_all_numbers_are_sane(quick_all):
    out, _, _ = quick_all
    rows = [r for name in study.STUDIES for r in study.read_csv(out / f"{name}.csv")]
    for r in rows:
        assert r["error"] == "", r
        assert 0 < r["steps"] <= r["max_steps"]
        assert r["sim_time_s"] == pytest.approx(r["steps"] * r["dt"])
        assert 0 < r["p50_solve_ms"] <= r["p99_solve_ms"] <= r["max_solve_ms"] < 1000
    defaults = [r for r in rows if (r["dt"], r["horizon"], r["control_horizon"], r["weights"],
                                     r["reference"]) == (0.03, 5, 5, "W1", 2)]
    assert {(r["env"], r["plant"]) for r in defaults} == {
        (e, p) for e in study.ENVIRONMENTS for p in study.PLANTS}
    for r in defaults:  # App. C's settings: every run reaches the goal, none collides
        assert r["reached"] and not r["collided"] and r["min_clearance"] >= 0, r
    # the unconstrained route is the longer one (§6)
    for plant in study.PLANTS:
        con = next(r for r in defaults if r["env"] == "constrained" and r["plant"] == plant)
        unc = next(r for r in defaults if r["env"] == "unconstrained" and r["plant"] == plant)
        assert unc["steps"] > con["steps"]


@pytest.mark.slow   # the quick study runs once for these (quick_all, ~30 s)
def test_constant_horizon_steps_fall_about_as_one_over_step(quick_all):
    out, _, _ = quick_all
    rows = study.read_csv(out / "constant-horizon.csv")
    for env in study.ENVIRONMENTS:
        for plant in study.PLANTS:
            s = sorted((r for r in rows if r["env"] == env and r["plant"] == plant),
                       key=lambda r: r["dt"])
            assert len(s) >= 2 and all(r["reached"] and not r["collided"] for r in s)
            steps = [r["steps"] for r in s]
            assert steps == sorted(steps, reverse=True) and steps[0] > steps[-1]
            # fig. 7.4a: steps ~ 1/stepsize, i.e. about the same total time
            ratio = (s[0]["steps"] / s[-1]["steps"]) / (s[-1]["dt"] / s[0]["dt"])
            assert 0.6 < ratio < 1.6, (env, plant, steps)


@pytest.mark.slow   # the quick study runs once for these (quick_all, ~30 s)
def test_csv_round_trips(quick_all, tmp_path):
    out, _, _ = quick_all
    rows = study.read_csv(out / "weights.csv")
    again = study.read_csv(study.write_csv(rows, tmp_path / "w.csv"))
    assert again == rows


@pytest.mark.slow   # the quick study runs once for these (quick_all, ~30 s)
def test_replot_redraws_from_the_csvs_alone(quick_all, tmp_path, capsys):
    import shutil

    out, _, _ = quick_all
    shutil.copy(out / "weights.csv", tmp_path / "weights.csv")
    assert main(["study", "weights", "--replot", "--out", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (tmp_path / "fig7_5_weights.png").stat().st_size > 10_000
    assert (tmp_path / "weights.md").read_text() == (out / "weights.md").read_text()
    assert summary["runs"] == {"weights": len(study.read_csv(out / "weights.csv"))}
    assert main(["study", "horizons", "--replot", "--out", str(tmp_path)]) == 2
    assert "missing_results" in capsys.readouterr().err


def test_fields_are_moved_into_the_rigs_travel_only_when_outside():
    from dataclasses import replace

    import numpy as np

    from shovel.config.rig import load_config
    from shovel.planning.coarse.field import load_field

    cfg = load_config()
    con = load_field("constrained")
    assert study.fit_to_travel(con, cfg) == (con, [0.0, 0.0])  # the shipped pair fits
    z = cfg.plane.index("z")
    up = np.zeros(2)
    up[z] = 2000.0  # mm: above the top end-stop
    high = replace(con, mins=con.mins + up, maxs=con.maxs + up, bounds=con.bounds + up,
                   start=con.start + up, goal=con.goal + up)
    moved, offset = study.fit_to_travel(high, cfg)
    assert offset[1 - z] == 0.0 and offset[z] < -1000
    ax = cfg.axes["z"]
    lo, hi = sorted((ax.to_units(ax.counts_min), ax.to_units(ax.counts_max)))
    assert lo < moved.bounds[0][z] and moved.bounds[1][z] < hi
    assert np.array_equal(moved.maxs - moved.mins, con.maxs - con.mins)
    assert np.allclose(moved.goal - moved.start, con.goal - con.start)


@pytest.mark.slow   # closed-loop study runs
def test_repeated_runs_give_the_same_motion():
    env = study.default_environment()
    case = study.Case("constrained", "real", dt=0.05, horizon=3, control_horizon=3)
    once = study.run_case(case, env)
    thrice = study.run_case(case, study.Environment(env.fields, repeat=3))
    assert thrice["repeat"] == 3 and once["repeat"] == 1
    for k in ("reached", "steps", "collided", "min_clearance", "fallbacks"):
        assert thrice[k] == once[k], k
    assert 0 < thrice["p50_solve_ms"] <= thrice["max_solve_ms"]


@pytest.mark.slow   # closed-loop study runs
def test_a_field_outside_the_travel_is_moved_the_user_told_and_cutoffs_recorded(
        tmp_path, capsys):
    from shovel.config import FIELDS_DIR

    field = json.loads((FIELDS_DIR / "constrained.json").read_text())
    for p in [*(o["min"] for o in field["obstacles"]), *(o["max"] for o in field["obstacles"]),
              field["start"], field["goal"]]:
        p[1] += 2000.0
    field["bounds"][1] += 2000.0
    field["bounds"][3] += 2000.0
    high = tmp_path / "high.json"
    high.write_text(json.dumps(field))
    env = study.Environment({"constrained": str(high), "unconstrained": "unconstrained"})
    assert study.travel_offset(env, "constrained")[1] < -1000
    assert study.travel_offset(env, "unconstrained") == [0.0, 0.0]
    # a cut-off of 0.01 x the route's time + 1 s: no run can finish, each is cut off
    assert main(["study", "constant-horizon", "--quick", "--constrained", str(high),
                 "--cutoff", "0.01", "--jobs", "1", "--no-plots", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "constrained field" in err and "moved by" in err and "unconstrained field" not in err
    rows = study.read_csv(tmp_path / "constant-horizon.csv")
    assert rows and all(r["cut_off"] and not r["reached"] and r["steps"] == r["max_steps"]
                        for r in rows)
    assert "(cut off)" in (tmp_path / "constant-horizon.md").read_text()
    assert not list(tmp_path.glob("*.png"))
