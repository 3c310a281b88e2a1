"""The coarse planner's one 2D/3D switch (planning/coarse/space.py) and the box geometry
written once for both dimensions (planning/coarse/boxes.py)."""

import subprocess
import sys

import numpy as np
import pytest

from shovel.config.errors import InvalidConfig, InvalidField
from shovel.planning.coarse.boxes import (
    bounds_as_boxes,
    direction_blocked,
    direction_code,
    pair_codes,
    reach_table,
    sign_patterns,
)
from shovel.planning.coarse.field import parse_field, points_in_obstacles
from shovel.planning.coarse.space import Space, space_of


@pytest.mark.parametrize("dim", [2, 3])
def test_every_part_of_a_space_resolves(dim):
    space = space_of(dim)
    assert space.dim == dim
    for name, part in vars(Space).items():
        if type(part).__name__ == "_Part":
            assert getattr(space, name) is not None, name
    assert space.rig_path().is_file()


def test_only_two_and_three_dimensions():
    with pytest.raises(InvalidField, match="2D or 3D"):
        space_of(4)


def test_axis_limits_need_enough_plane_axes():
    from shovel.config import CONFIG_DIR
    from shovel.config.rig import load_config

    three = load_config(CONFIG_DIR / "rig3d.toml")
    assert space_of(2).axis_limits(three) == space_of(3).axis_limits(three)[:4]
    with pytest.raises(InvalidConfig, match="three plane axes"):
        space_of(3).axis_limits(load_config())


def test_importing_the_planner_loads_neither_scipy_nor_matplotlib():
    code = ("import sys, shovel.planning.coarse; "
            "print(any(m.split('.')[0] in ('scipy', 'matplotlib') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize("dim", [2, 3])
def test_direction_codes_and_their_reverse(dim):
    signs = sign_patterns(dim)
    assert np.array_equal(direction_code(signs), np.arange(3 ** dim))
    assert np.array_equal(direction_code(-signs), 3 ** dim - 1 - np.arange(3 ** dim))
    zero = np.zeros(dim)
    assert np.array_equal(pair_codes(zero[None], signs.astype(float)), np.arange(3 ** dim))


def test_reach_table_in_the_plane():
    table = reach_table(2)
    code = {tuple(s): c for c, s in enumerate(sign_patterns(2).tolist())}
    # a box up and to the right of the viewpoint: only rays going up and right reach it
    assert table[code[(1, 1)]] == 1 << code[(1, 1)]
    # a box straddling the viewpoint's x, above it: any ray going up
    assert table[code[(0, 1)]] == sum(1 << code[(sx, 1)] for sx in (-1, 0, 1))


@pytest.mark.parametrize("dim", [2, 3])
def test_direction_table_matches_small_steps_with_seams(dim):
    rng = np.random.default_rng(dim)
    for _ in range(20):
        n = int(rng.integers(1, 7))
        lo = rng.integers(0, 4, (n, dim))
        f = parse_field({"obstacles": [{"min": a.tolist(), "max": (a + rng.integers(1, 3, dim))
                                        .tolist()} for a in lo]})
        pts = rng.integers(0, 11, (80, dim)) / 2
        table = direction_blocked(pts, f.mins, f.maxs)
        for c, s in enumerate(sign_patterns(dim)):
            if not s.any():
                continue
            stepped = pts + 1e-3 * s[None, :]
            assert np.array_equal(table[:, c], points_in_obstacles(f.mins, f.maxs, stepped))


@pytest.mark.parametrize("dim", [2, 3])
def test_bounds_as_slabs_cover_exactly_the_outside(dim):
    bounds = np.array([[0.0] * dim, [2.0] * dim])
    mins, maxs = bounds_as_boxes(bounds, 1.0, dim)
    assert mins.shape == (2 * dim, dim)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.9, 2.9, (500, dim))
    outside = np.any((pts < 0) | (pts > 2), axis=1)
    assert np.array_equal(points_in_obstacles(mins, maxs, pts), outside)
    assert bounds_as_boxes(None, 1.0, dim)[0].shape == (0, dim)
