"""``shovel plan`` with turning limits: --radius, --turn ellipse, --axis-limits, --sample."""

import json
import math

import numpy as np
import pytest

from shovel.config.rig import default_config_path
from shovel.daemon.cli import main
from shovel.planning.coarse.field import load_field, points_in_obstacles
from shovel.planning.coarse.turning import segment_lengths


def run_json(capsys, *argv):
    rc = main(["plan", *argv, "--json"])
    return rc, json.loads(capsys.readouterr().out)


def test_radius_json_has_segments_smooth_length_and_samples(capsys):
    rc, j = run_json(capsys, "narrow-passage", "--radius", "0.3", "--sample", "0.25")
    assert rc == 0 and j["ok"]
    assert j["turn"] == {"turn": "circle", "radius": 0.3}
    assert j["waypoints"] == [[1.0, 16.0], [5.0, 24.0], [5.0, 36.0], [2.0, 44.0]]
    assert [s["type"] for s in j["segments"]] == \
        ["line", "arc", "arc", "arc", "line", "arc", "arc", "arc", "line"]
    arc = j["segments"][2]
    assert set(arc) == {"type", "center", "radius", "from", "to", "ccw"}
    assert arc["center"] == [5.0, 24.0] and arc["radius"] == 0.3
    assert math.isclose(j["smooth_length"], segment_lengths(j["segments"]).sum(),
                        rel_tol=1e-12)
    assert j["smooth_length"] > j["length"]
    pts = np.array(j["samples"])
    np.testing.assert_allclose(pts[0], [1, 16])
    np.testing.assert_allclose(pts[-1], [2, 44])
    assert len(pts) == math.ceil(j["smooth_length"] / 0.25) + 1
    steps = np.linalg.norm(np.diff(pts[:-1], axis=0), axis=1)
    assert steps.max() <= 0.25 + 1e-12 and steps.min() > 0.24
    f = load_field("narrow-passage")
    assert not points_in_obstacles(f.mins, f.maxs, pts).any()


def test_too_large_radius_is_no_path_naming_the_radius(capsys):
    rc, j = run_json(capsys, "narrow-passage", "--radius", "4")
    assert rc == 2 and j == {"ok": False, "error": "no_path", "message": j["message"]}
    assert "turning radius 4" in j["message"]
    rc = main(["plan", "narrow-passage", "--radius", "4"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "no_path" in err and "turning radius 4" in err


def test_turn_ellipse_takes_the_rigs_axis_limits(capsys, tmp_path):
    rc, j = run_json(capsys, "narrow-passage", "--turn", "ellipse")
    assert rc == 0
    assert j["turn"]["semi_axes"] == [2.5 ** 2 / 20.0, 20.0 ** 2 / 120.0]   # config/rig.toml
    assert {s["type"] for s in j["segments"]} == {"line", "ellipse_arc"}
    assert all(s["semi_axes"] == j["turn"]["semi_axes"] for s in j["segments"]
               if s["type"] == "ellipse_arc")
    # another rig: a slow shoulder (stopping distance 1.25 deg) cannot use the 0.5 slot
    rig = tmp_path / "rig.toml"
    rig.write_text(default_config_path().read_text().replace(
        "max_velocity = 2.5 ", "max_velocity = 5.0 "))
    rc, k = run_json(capsys, "narrow-passage", "--turn", "ellipse", "--config", str(rig))
    assert rc == 0 and k["turn"]["semi_axes"][0] == 1.25
    assert k["waypoints"] != j["waypoints"]
    # explicit limits win
    rc, m = run_json(capsys, "narrow-passage", "--turn", "ellipse",
                     "--axis-limits", "2", "1", "2", "1")
    assert rc == 0 and m["turn"]["semi_axes"] == [2.0, 2.0]


@pytest.mark.parametrize("argv, text", [
    (["--turn", "ellipse", "--radius", "1"], "not --radius"),
    (["--axis-limits", "1", "1", "1", "1"], "--turn ellipse"),
    (["--turn", "ellipse", "--axis-limits", "1", "0", "1", "1"], "AX"),
    (["--sample", "0"], "--sample"),
    (["--sample", "nan"], "--sample"),
    (["--radius", "-1"], "radius"),
])
def test_bad_turning_options_are_one_line_errors(capsys, argv, text):
    rc = main(["plan", "narrow-passage", *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and text in err


def test_plot_draws_the_smooth_route(tmp_path, capsys):
    out = tmp_path / "p.png"
    rc = main(["plan", "narrow-passage", "--radius", "2", "--plot", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "smooth route with the turning radius 2" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plane_axis_limits_of_the_default_rig():
    from shovel.config.rig import load_config
    from shovel.planning.coarse.space import space_of

    assert space_of(2).axis_limits(load_config()) == (2.5, 10.0, 20.0, 60.0)   # shoulder, z
