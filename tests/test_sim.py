"""``shovel sim`` on the report's fields: plan (issue 2) + MPC + loopback plant (§6, §7).

The rig is the default one (field y = z height above its bottom end-stop), with the
model path made absolute so the copy can live in a temporary folder.
"""

import json

import numpy as np
import pytest

from shovel.config import CONFIG_DIR
from shovel.config.rig import load_config
from shovel.daemon.cli import main
from shovel.planning.coarse.field import load_field
from shovel.planning.study.sim import SimOptions, simulate


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    text = (CONFIG_DIR / "rig.toml").read_text()
    text = text.replace('path = "models/rt100.toml"',
                        f'path = "{(CONFIG_DIR / "models" / "rt100.toml").as_posix()}"')
    p = tmp_path_factory.mktemp("rig") / "rig.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def cfg(rig):
    """The shipped rig read from the copy ``rig`` (conftest's ``models`` follows it)."""
    return load_config(rig)


@pytest.mark.parametrize("name", ["constrained", "unconstrained"])
@pytest.mark.parametrize("plant", ["model", "real"])
@pytest.mark.parametrize("cost", ["l2", "l1"])
def test_reaches_goal_without_collision(cfg, models, name, plant, cost):
    fld = load_field(name)
    r = simulate(fld, options=SimOptions(plant=plant, cost=cost, max_steps=600), cfg=cfg,
                 models=models)
    j = r.to_json()
    assert j["reached"] and not j["collided"] and j["fallbacks"] == 0, \
        {k: j[k] for k in ("steps", "min_clearance", "slack_steps")}
    assert j["min_clearance"] > 0
    # the trajectory ends at the goal and starts at the start
    np.testing.assert_allclose(r.trajectory[0, 1:], fld.start, atol=0.05)
    assert np.all(np.abs(r.trajectory[-1, 1:] - fld.goal) <= 3.5 * np.array(
        [cfg.axes[a].units_per_count for a in cfg.plane]))


def test_collision_measured_between_samples_on_original_obstacles(cfg, models):
    """With a margin the route keeps off the original boxes: clearance grows by about it."""
    fld = load_field("constrained")
    r0 = simulate(fld, options=SimOptions(max_steps=600), cfg=cfg, models=models)
    r1 = simulate(fld, options=SimOptions(max_steps=600, margin=0.2), cfg=cfg, models=models)
    assert r1.reached and not r1.collided
    assert r1.min_clearance > r0.min_clearance + 0.1
    assert r1.samples.shape[0] == 30 * r1.steps + 1     # 1 ms samples between 30 ms steps


def test_cli_json_and_plot(rig, tmp_path, capsys):
    out = tmp_path / "sim.png"
    rc = main(["sim", "unconstrained", "--config", str(rig), "--json", "--plot", str(out),
               "--horizon", "8", "--weights", "W3", "--reference", "3", "--max-steps", "800"])
    j = json.loads(capsys.readouterr().out)
    assert rc == 0 and j["ok"] and j["reached"] and not j["collided"]
    for k in ("steps", "sim_time_s", "min_clearance", "p50_solve_ms", "p99_solve_ms",
              "max_solve_ms", "fallbacks"):
        assert k in j
    assert len(j["trajectory"]) == j["steps"] + 1 and len(j["trajectory"][0]) == 3
    assert j["sim_time_s"] == pytest.approx(j["steps"] * 0.03)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, code, msg", [
    (["--weights", "W9"], "invalid_config", "W9"),
    (["--horizon", "0"], "invalid_config", "horizon"),
    (["--radius", "5"], "no_path", "turning radius 5"),
    (["--start", "1", "9"], "start_in_obstacle", "start"),
])
def test_cli_errors_are_one_line(rig, capsys, argv, code, msg):
    rc = main(["sim", "constrained", "--config", str(rig), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and code in err and msg in err
    rc = main(["sim", "constrained", "--config", str(rig), "--json", *argv])
    j = json.loads(capsys.readouterr().out)
    assert rc == 2 and j["ok"] is False and j["error"] == code


def test_default_rig_refuses_a_field_outside_its_travel(tmp_path, capsys):
    below = tmp_path / "below.json"      # z under the bottom end-stop (-53 mm on this rig)
    below.write_text(json.dumps({"bounds": [0, -200, 10, -100], "obstacles": [],
                                 "start": [1, -190], "goal": [5, -110]}))
    rc = main(["sim", str(below)])
    err = capsys.readouterr().err
    assert rc == 2 and "travel of axis z" in err


def test_turning_route_is_followed_along_its_arcs(cfg, models):
    """With a turning radius the controller follows the smooth route (§4.3), not the
    corner polyline: its reference route is the sampled arcs, and the plant stays near
    them and out of the obstacles."""
    from shovel.planning.coarse.turning import sample_route
    from shovel.planning.control.controller import PlaneController
    from shovel.planning.study.sim import plan_for_control

    fld = load_field("narrow-passage")
    ctl = PlaneController(cfg, models)
    p = plan_for_control(fld, None, None, 0.0, 1.0, ctl.clearance)   # what sim plans
    ctl.set_plan(p)
    assert ctl.waypoints.shape[0] > 3 * p.waypoints.shape[0]
    r = simulate(fld, options=SimOptions(radius=1.0, max_steps=800), cfg=cfg, models=models)
    assert r.reached and not r.collided and r.min_clearance > 0
    def distance_to(route):
        return np.min(np.linalg.norm(r.trajectory[:, None, 1:] - route[None], axis=2), axis=1)

    to_arcs = distance_to(sample_route(p.segments, 0.01))
    corners = [{"type": "line", "from": a.tolist(), "to": b.tolist()}
               for a, b in zip(p.waypoints[:-1], p.waypoints[1:], strict=True)]
    to_polyline = distance_to(sample_route(corners, 0.01))
    # it tracks the arcs (within 0.4 of the radius 1), visibly off the corner polyline
    assert to_arcs.max() < 0.4 < to_polyline.max()


@pytest.mark.parametrize("env_name, opts", [
    ("constrained", {"weights": "W3"}),                  # fig. 7.5's collided W3 run
    ("unconstrained", {"horizon": 1, "control_horizon": 1}),
    ("constrained", {"dt": 0.05}),                       # the widest tightening
])
def test_study_runs_that_touched_now_keep_clear(env_name, opts):
    """Issue 18: with the real plant (App. D models, whole counts) these runs of
    ``shovel study`` touched an obstacle by a fraction of a count on main. Planned with
    the controller's clearance, the route lies inside every tightened corridor, so the
    corridors need no slack and the motion between samples stays outside every box."""
    from shovel.planning.control.controller import PlaneController
    from shovel.planning.study.sim import plan_for_control
    from shovel.planning.study.study import default_environment, load_environment

    field, cfg, _ = load_environment(default_environment(), env_name)
    for plant in ("real", "model"):
        o = SimOptions(plant=plant, **opts)
        r = simulate(field, options=o, cfg=cfg)
        assert r.reached and not r.collided and r.min_clearance > 0, (plant, r.min_clearance)
    # the structure behind it: every leg of the planned route inside its own corridor
    ctl = PlaneController(cfg, **{k: v for k, v in opts.items() if k != "dt"},
                          dt=opts.get("dt"))
    p = plan_for_control(field, None, None, 0.0, 0.0, ctl.clearance)
    ctl.set_plan(p)
    t = np.linspace(0.0, 1.0, 50)[:, None]
    for leg in range(ctl.waypoints.shape[0] - 1):
        a, b = ctl.waypoints[leg], ctl.waypoints[leg + 1]
        assert ctl.corridors.contains(leg, a + t * (b - a), tol=1e-9).all(), leg


def _slot_pairs(n: int, seed: int) -> list[tuple[list[float], list[float]]]:
    """Random start above and goal below the narrow-passage field's slot (seeded)."""
    rng = np.random.default_rng(seed)
    return [([float(rng.uniform(0.5, 9.5)), float(rng.uniform(38.0, 46.0))],
             [float(rng.uniform(0.5, 9.5)), float(rng.uniform(3.0, 20.0))])
            for _ in range(n)]


@pytest.mark.parametrize("start, goal", [([4.7968, 42.9046], [6.27, 5.058])]
                         + _slot_pairs(5, 18))
def test_narrow_slot_is_passed_not_livelocked(start, goal):
    """Issue 18: through the slot of ``narrow-passage`` the route planned at margin 0
    touches a corner on each side, so its leg's corridor is the leg's own line and,
    tightened, empty: every step paid slack and the rig stalled in the slot (the daemon
    ended it with ``no_progress``). Planned with the controller's clearance the leg has
    room and the run arrives (a bounded run: at most four times the route's steps)."""
    fld = load_field("narrow-passage")
    r = simulate(fld, start, goal, options=SimOptions())
    j = r.to_json()
    assert j["reached"] and not j["collided"] and j["min_clearance"] > 0 and \
        j["fallbacks"] == 0, \
        {k: j[k] for k in ("steps", "min_clearance", "slack_steps", "route")}
