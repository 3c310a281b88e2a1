"""The foundation: the field format's validation and the model loader (App. D)."""

import json

import numpy as np
import pytest

from shovel.config.errors import InvalidField, OutOfBounds, StartInObstacle
from shovel.config.rig import load_config
from shovel.planning.coarse.field import (
    check_endpoints,
    load_field,
    parse_field,
    points_in_obstacles,
)
from shovel.planning.control.models import default_models_path, load_models


def test_field_rejects_min_above_max_naming_obstacle():
    with pytest.raises(InvalidField, match=r"f.json: obstacle 1: min 3 > max 2 on axis y"):
        parse_field({"obstacles": [{"min": [0, 0], "max": [1, 1]},
                                   {"min": [0, 3], "max": [1, 2]}]}, source="f.json")


@pytest.mark.parametrize("text, msg", [
    ("{", "not valid JSON"),
    ('{"obstacles": [{"min": [0, NaN], "max": [1, 1]}]}', "NaN"),
    ('{"obstacles": [{"min": [0, 1e999], "max": [1, 1]}]}', "not finite"),
    ('{"obstacles": [{"min": [0, "a"], "max": [1, 1]}]}', "not a number"),
    ('{"obstacles": 3}', "must be a list"),
    ('[]', "JSON object"),
])
def test_malformed_field_files(tmp_path, text, msg):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(InvalidField, match=msg) as e:
        load_field(p)
    assert "bad.json" in str(e.value)


def test_start_outside_bounds():
    with pytest.raises(OutOfBounds, match="start"):
        parse_field({"bounds": [0, 0, 10, 10], "obstacles": [], "start": [11, 5]})


def test_seam_blocked_pinch_free():
    mins = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
    maxs = np.array([[1.0, 1.0], [2.0, 1.0 + 1.0], [3.0, 2.0]])
    pts = np.array([[1.0, 0.5],   # seam between boxes 0 and 1: not free
                    [2.0, 1.0],   # corner contact of boxes ... free on one side
                    [0.5, 0.5],   # interior
                    [0.0, 0.5],   # on an outer edge: free
                    [5.0, 5.0]])
    assert points_in_obstacles(mins, maxs, pts).tolist() == [True, False, True, False, False]


def test_start_in_obstacle_message():
    f = parse_field({"obstacles": [{"min": [0, 0], "max": [2, 2]}]}, source="x")
    with pytest.raises(StartInObstacle, match="start .* obstacle 0"):
        check_endpoints(f, np.array([1.0, 1.0]), np.array([5.0, 5.0]))


def test_app_d_models_one_integrator_and_velocity_gains():
    models = load_models(default_models_path())
    gains = {}
    for name, m in models.items():
        d = m.discretize(0.03)
        mag = np.sort(np.abs(np.linalg.eigvals(d.A)))
        assert abs(mag[-1] - 1.0) < 1e-6, name          # one integrator
        assert mag[-2] < 0.999, name                    # the rest stable
        gains[name] = d.velocity_gain()
    assert gains["shoulder"] == pytest.approx(77, abs=1.0)
    assert gains["z"] == pytest.approx(79, abs=1.0)


def test_default_config_loads():
    cfg = load_config()
    assert cfg.plane == ("shoulder", "z") and cfg.step == 0.03
    assert json.loads(json.dumps(cfg.name)) == "rt100"
