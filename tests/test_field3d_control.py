"""Control in a 3D field (docs/field3d.md): the MPC over the three axes of
config/rig3d.toml (shoulder, z, elbow: swing, hoist, crowd) with 3D corridor boxes, the
closed loop on the full App. D models, and the daemon taking 3D goals."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from shovel.config import CONFIG_DIR
from shovel.config.rig import load_config
from shovel.daemon.cli import main
from shovel.planning.coarse.field import load_field, points_in_obstacles
from shovel.planning.study.sim import SimOptions, simulate

RIG3D = CONFIG_DIR / "rig3d.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_config(RIG3D)


def test_truck_loading_reaches_the_goal_on_the_full_models(cfg):
    f = load_field("truck-3d")
    r = simulate(f, options=SimOptions(plant="real", max_steps=900), cfg=cfg)
    assert r.reached and not r.collided and r.fallbacks == 0, r.to_json()["final_error"]
    assert r.min_clearance > 0
    assert r.trajectory.shape[1] == 4                      # t and three plane axes
    # it really used the third axis: the crowd (elbow) went in to 10 deg and out to 15
    assert r.samples[:, 2].min() < 10.5 and abs(r.samples[-1, 2] - 15) < 0.2
    # and rose over the truck's side (75 mm) while between its walls' swing range
    over = (r.samples[:, 0] > 13) & (r.samples[:, 0] < 15)
    assert r.samples[over, 1].min() >= 75
    assert not points_in_obstacles(f.mins, f.maxs, r.samples).any()


def test_turning_sphere_route_is_followed_in_3d(cfg):
    f = load_field("over-the-wall-3d")
    r = simulate(f, options=SimOptions(plant="real", radius=0.5, max_steps=600), cfg=cfg)
    assert r.reached and not r.collided and r.min_clearance > 0
    assert any(s["type"] == "arc" for s in r.plan.segments)


def test_sim_command_takes_the_three_axis_rig_for_a_3d_field(capsys, tmp_path):
    png = tmp_path / "sim.png"
    code = main(["sim", "over-the-wall-3d", "--json", "--plot", str(png)])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["reached"] and not out["collided"]
    assert len(out["trajectory"][0]) == 4 and len(out["route"][0]) == 3
    assert png.read_bytes()[:4] == b"\x89PNG"
    code = main(["sim", "over-the-wall-3d", "--json", "--start", "0", "0"])
    out = json.loads(capsys.readouterr().out)
    assert code == 2 and "3 numbers" in out["message"]


@pytest.mark.slow
@pytest.mark.e2e
def test_daemon_accepts_3d_goals(tmp_path):
    from shovel.daemon.spawn import DaemonProcess

    f = load_field("truck-3d")
    d = DaemonProcess(tmp_path, config=RIG3D,
                      args=["--sim-start", *map(str, f.start.tolist())])
    d.start(timeout=90)
    try:
        shovel = [sys.executable, "-m", "shovel.daemon", "goal", "--json", "--connect",
                  d.endpoint]
        flat = subprocess.run(shovel + ["17", "55"], capture_output=True, text=True,
                              timeout=60)
        assert flat.returncode == 2 and "3 numbers" in json.loads(flat.stdout)["reason"]
        out = subprocess.run(shovel + [*map(str, f.goal.tolist()), "--wait", "--timeout",
                                       "90"], capture_output=True, text=True, timeout=150)
        assert out.returncode == 0, out.stdout + out.stderr
        result = json.loads(out.stdout)
        assert result["accepted"] and result["arrived"]
        assert result["plan"]["dim"] == 3 and len(result["plan"]["waypoints"][0]) == 3
        assert np.allclose(result["final"], f.goal, atol=1.0)
    finally:
        d.terminate()
