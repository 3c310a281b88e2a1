"""The closed loop on the loopback plant with hand-made routes (report §6, §7)."""

import numpy as np
import pytest

from shovel.planning.coarse.field import parse_field
from shovel.planning.control.controller import PlaneController
from shovel.planning.control.plant import LoopbackPlant
from shovel.planning.study.sim import SimOptions, simulate

# a small field in the plane's units (shoulder deg, z mm): around a box's corner and
# between two boxes
FIELD = parse_field({
    "name": "two-boxes", "bounds": [-10, 30, 10, 130],
    "obstacles": [{"min": [-2, 70], "max": [2, 90]}, {"min": [3, 50], "max": [5, 65]}]})
ROUTE = np.array([[-6.0, 80.0], [-2, 70], [2, 70], [6.0, 80.0]])


@pytest.mark.parametrize("weights", [f"W{i}" for i in range(1, 9)])
def test_every_weight_preset_runs_to_the_goal(cfg, models, weights):
    r = simulate(FIELD, options=SimOptions(weights=weights, max_steps=400), cfg=cfg,
                 plan=ROUTE, models=models)
    assert r.reached and not r.collided and r.fallbacks == 0, r.to_json()["steps"]


@pytest.mark.parametrize("dt", [0.01, 0.05])
def test_step_sizes_of_the_report_work(cfg, models, dt):
    r = simulate(FIELD, options=SimOptions(dt=dt, max_steps=int(12 / dt)), cfg=cfg,
                 plan=ROUTE, models=models)
    assert r.reached and not r.collided and r.fallbacks == 0
    assert r.sim_time_s < 8.0


def test_start_against_an_obstacle_infeasible_hard_problem_is_safe(cfg, models):
    """Start on a box's face: the tightened corridor excludes the start by more than one
    step can move, so the hard-constrained QP has no solution; the soft one does."""
    fld = parse_field({"bounds": [-10, 30, 10, 130],
                       "obstacles": [{"min": [0, 90], "max": [2, 100]}]})
    route = np.array([[0.0, 92.0], [0.0, 102.0], [-3.0, 110.0]])   # along the face
    ctl = PlaneController(cfg, models)
    ctl.reset({"shoulder": 0.0, "z": cfg.axes["z"].to_counts(92.0), "elbow": 0.0})
    ctl.set_route(route, fld)
    a, b = ctl.corridors.normals[0, 0], ctl.corridors.offsets[0, 0]
    np.testing.assert_allclose(a, [1.0, 0.0], atol=1e-12)    # x <= -backoff ...
    violation = float(a @ route[0] - b)                       # ... violated at the start
    one_step = abs(ctl.mpc.Gam[0][0, 0]) * ctl.rate_max["shoulder"]
    assert violation > one_step > 0                           # y_1 cannot get inside
    st = ctl.step({"shoulder": 0.0, "z": cfg.axes["z"].to_counts(92.0), "elbow": 0.0})
    assert st.status == "solved" and not st.fallback and st.slack_active
    assert st.inputs["shoulder"] < 0                          # moving away from the box
    r = simulate(fld, options=SimOptions(max_steps=600), cfg=cfg, plan=route, models=models)
    assert r.reached and not r.collided and r.fallbacks == 0 and r.slack_steps > 0
    assert r.min_clearance >= 0.0


def test_goal_reached_without_offset_despite_model_mismatch(cfg, models):
    """Controller on reduced models, plant = full models plus constant input offsets
    (an amplifier offset): the disturbance state removes any steady-state error."""
    bias = {"shoulder": 0.06, "z": -0.05, "elbow": 0.0}
    ctl = PlaneController(cfg, models)
    assert all(ctl.models[a].order < models[a].order for a in ctl.plane)
    start, goal = np.array([-3.0, 80.0]), np.array([2.0, 95.0])
    init = {"shoulder": start[0] / ctl.upc["shoulder"], "z": cfg.axes["z"].to_counts(start[1]),
            "elbow": 0.0}
    plant = LoopbackPlant(models, 0.001, init)
    ctl.reset(plant.counts())
    ctl.set_route(np.stack([start, goal]))
    arrived_at, errs, dist = None, [], []
    for k in range(700):
        st = ctl.step(plant.counts(), 0.03)
        plant.step({a: st.inputs[a] + bias[a] for a in st.inputs}, 0.03)
        if st.arrived and arrived_at is None:
            arrived_at = k
        if arrived_at is not None and k > arrived_at + 50:     # settled: look at 100 steps
            y = plant.output()
            errs.append([y["shoulder"] - goal[0] / ctl.upc["shoulder"],
                         y["z"] - cfg.axes["z"].to_counts(goal[1])])
            dist.append([st.disturbance["shoulder"], st.disturbance["z"]])
            if len(errs) == 100:
                break
    assert arrived_at is not None and len(errs) == 100
    # the goal lies between two counts: a quantization limit cycle well inside one count
    assert np.max(np.abs(errs)) <= 1.0 and np.all(np.abs(np.mean(errs, axis=0)) < 0.5)
    np.testing.assert_allclose(np.mean(dist, axis=0), [bias["shoulder"], bias["z"]], atol=0.01)
    assert abs(y["elbow"]) <= 1.0                             # the third axis held


def test_late_cycle_uses_the_elapsed_step(cfg, models):
    """Every seventh cycle is late (0.06 s instead of 0.03 s): predicting over the step
    that really elapsed keeps the estimate on the plant; assuming the nominal step not."""

    def run(tell_truth: bool) -> float:
        ctl = PlaneController(cfg, models)
        plant = LoopbackPlant(models, 0.001, {"shoulder": 0.0, "z": cfg.axes["z"].to_counts(100.0)})
        ctl.reset(plant.counts())
        ctl.set_route([[0.0, 100.0], [3.0, 100.0]])
        inputs, worst = {}, 0.0
        for k in range(60):
            dt = 0.06 if k % 7 == 3 else 0.03
            plant.step(inputs, dt)
            inputs = ctl.step(plant.counts(), dt if tell_truth else 0.03).inputs
            err = abs(ctl.position()[0] / ctl.upc["shoulder"] - plant.output()["shoulder"])
            worst = max(worst, err if k > 5 else 0.0)
        return worst

    good, bad = run(True), run(False)
    assert good < 1.5 and bad > 2 * good, (good, bad)
