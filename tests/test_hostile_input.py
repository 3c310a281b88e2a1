"""Hostile input to the pure validators: fields and the rig configuration.

Property: whatever the input (random JSON, wrong types, huge arrays, NaN and infinities,
deep nesting, enormous numbers, unknown keys, non-UTF-8 bytes), the validator either
returns a well-formed value or raises a typed :class:`ShovelError` with a short reason —
never another exception.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tomllib
from pathlib import Path

import numpy as np
from hostile import fields_like, hostile_numbers, json_values
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shovel.config.errors import ShovelError
from shovel.config.rig import load_config, parse_config
from shovel.planning.coarse.field import MAX_COORDINATE, Field, load_field, parse_field

#: a reason must stay readable however big the input was
MAX_REASON = 1000

FAST = settings(max_examples=int(os.environ.get("SHOVEL_FUZZ_EXAMPLES", "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

def load_bytes(tmp_path_factory, name: str, data: bytes, load) -> ShovelError | None:
    """Write ``data`` to a file ``name`` in a fresh folder and ``load`` it: None if it
    loads, the :class:`ShovelError` if it is refused (any other exception propagates)."""
    p = tmp_path_factory.mktemp(name.split(".")[0]) / name
    p.write_bytes(data)
    try:
        load(p)
    except ShovelError as e:
        return e
    return None


def check_field_or_typed_error(obj) -> None:
    try:
        f = parse_field(obj, source="hostile", max_obstacles=50)
    except ShovelError as e:
        assert e.code in {"invalid_field", "out_of_bounds"}
        assert isinstance(e.message, str) and 0 < len(e.message) <= MAX_REASON
        return
    assert isinstance(f, Field) and f.dim in (2, 3)
    assert f.mins.shape == f.maxs.shape == (f.n, f.dim) and f.n <= 50
    arrays = [f.mins, f.maxs] + [a for a in (f.bounds, f.start, f.goal) if a is not None]
    for a in arrays:
        assert a.dtype == float and np.all(np.abs(a) <= MAX_COORDINATE)
    assert np.all(f.mins <= f.maxs)
    json.dumps(f.to_json(), allow_nan=False)  # round-trips as strict JSON


@FAST
@given(json_values)
def test_parse_field_random_json(obj):
    check_field_or_typed_error(obj)


@FAST
@given(fields_like)
def test_parse_field_field_like(obj):
    check_field_or_typed_error(obj)


def test_parse_field_named_cases():
    deep: object = [1.0, 2.0]
    for _ in range(5000):
        deep = [deep]
    huge_list = list(range(10**6))
    cases = [
        {"obstacles": [{"min": [0, 0], "max": [1, 1]}] * 51},          # over the limit
        {"obstacles": [{"min": huge_list, "max": [1, 1]}]},               # huge array
        {"obstacles": [{"min": [0, huge_list], "max": [1, 1]}]},          # huge element
        {"obstacles": [{"min": [0, deep], "max": [1, 1]}]},               # deep nesting
        {"obstacles": [{"min": [0, 10**400], "max": [1, 1]}]},            # enormous int
        {"obstacles": [{"min": [-1e308, -1e308], "max": [1e308, 1e308]}]},  # overflows later
        {"obstacles": [], "bounds": [0, 0, 1e300, 1]},
        {"obstacles": [], "start": [math.nan, 0]},
        {"obstacles": [], "goal": [0, math.inf]},
        {"obstacles": [], "name": "x" * 10**6},
        {"obstacles": [{"min": [0, 0], "max": [1, 1], "name": "n" * 10**6, "bad": 1}]},
        {"obstacles": [], "k" * 10**5: 1},
        {"obstacles": [{"min": [True, False], "max": [1, 1]}]},
        {"obstacles": [{"min": ["0", "0"], "max": [1, 1]}]},
        {"obstacles": [{"min": [0, 0], "max": [1, 1]}], "start": [0, 10**5000]},
        {"obstacles": [{"min": [0, 0], "max": [1, 1]}], "goal": [0, "9" * 10**6]},
    ]
    for obj in cases:
        check_field_or_typed_error(obj)
        try:
            parse_field(obj, max_obstacles=50)
        except ShovelError:
            continue
        raise AssertionError(f"accepted hostile field {str(obj)[:80]}")


@FAST
@given(st.binary(max_size=300))
def test_load_field_random_bytes(tmp_path_factory, data):
    e = load_bytes(tmp_path_factory, "hostile.json", data,
                   lambda p: load_field(p, max_obstacles=50))
    if e is not None:
        assert e.code in {"invalid_field", "out_of_bounds"} and len(e.message) <= MAX_REASON


def test_load_field_hostile_files(tmp_path):
    texts = [b"\xff\xfe{}", b'{"obstacles": [], "start": [NaN, 0]}',
             b'{"obstacles": [], "start": [1e999, 0]}', b"[" * 100_000 + b"]" * 100_000,
             b'{"obstacles": [], "start": [1' + b"0" * 5000 + b', 0]}',
             b'{"obstacles": [], "start": [Infinity, 0]}', b"", b"null"]
    for i, t in enumerate(texts):
        p = tmp_path / f"h{i}.json"
        p.write_bytes(t)
        try:
            load_field(p)
        except ShovelError as e:
            assert e.code == "invalid_field" and len(e.message) <= MAX_REASON
        else:
            raise AssertionError(f"accepted {t[:40]!r}")


# -- the rig configuration ---------------------------------------------------------------

SHIPPED = tomllib.loads((Path(__file__).parents[1] / "config" / "rig.toml").read_text())

toml_scalars = st.one_of(st.booleans(), hostile_numbers, st.text(max_size=12))
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=20)


@st.composite
def perturbed_configs(draw):
    """The shipped rig file with a few keys replaced by hostile values."""
    data = json.loads(json.dumps(SHIPPED))
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from([
            ("rig",), ("rig", "name"), ("rig", "step"), ("plane",), ("plane", "axes"),
            ("axes",), ("axes", "z"), ("axes", "z", "counts_min"), ("axes", "z", "counts_max"),
            ("axes", "shoulder", "units_per_count"), ("axes", "shoulder", "max_velocity"),
            ("axes", "elbow", "units"), ("models",), ("models", "path"), ("field",),
            ("field", "path"), ("driver",), ("limits",), ("limits", "max_obstacles"),
            ("limits", "max_request_bytes"), ("limits", "max_json_depth")]))
        node = data
        for k in path[:-1]:
            if not isinstance(node.get(k), dict):
                node[k] = {}
            node = node[k]
        node[path[-1]] = draw(st.one_of(toml_values, st.text(alphabet="\x00/.a", max_size=5)))
    return data


def check_config_or_typed_error(data) -> None:
    try:
        cfg = parse_config(data, Path("/nonexistent/config/rig.toml"))
    except ShovelError as e:
        assert e.code == "invalid_config" and 0 < len(e.message) <= MAX_REASON
        return
    assert cfg.step > 0 and len(cfg.plane) in (2, 3)
    assert all(isinstance(a, str) and a in cfg.axes for a in cfg.plane)
    for ax in cfg.axes.values():
        assert ax.counts_min < ax.counts_max
        assert math.isfinite(ax.units_per_count) and ax.units_per_count > 0
    lim = cfg.limits
    assert lim.max_request_bytes >= 1 and lim.max_obstacles >= 1 and lim.max_json_depth >= 2


@FAST
@given(perturbed_configs())
def test_parse_config_perturbed(data):
    check_config_or_typed_error(data)


@FAST
@given(st.dictionaries(st.text(max_size=8), toml_values, max_size=6))
def test_parse_config_random(data):
    check_config_or_typed_error(data)


@FAST
@given(st.binary(max_size=400))
def test_load_config_random_bytes(tmp_path_factory, data):
    e = load_bytes(tmp_path_factory, "rig.toml", data, load_config)
    if e is not None:
        assert e.code == "invalid_config" and len(e.message) <= MAX_REASON


def test_load_config_hostile_files(tmp_path):
    base = (Path(__file__).parents[1] / "config" / "rig.toml").read_text()
    texts = [
        base.replace("counts_min = -3554", "counts_min = -" + "9" * 400),
        base.replace("step = 0.03", "step = nan"),
        base.replace("step = 0.03", "step = inf"),
        base.replace('axes = ["shoulder", "z"]', 'axes = "shoulder"'),
        base.replace('axes = ["shoulder", "z"]', 'axes = [["shoulder"], "z"]'),
        base.replace('path = "models/rt100.toml"', 'path = "models/\\u0000.toml"'),
        base.replace('path = "config/fields/narrow-passage.json"',
                     'path = "config/\\u0000fields"'),
        base + "\n[limits]\nmax_obstacles = -1\n",
        base + "\n[limits]\nmax_request_bytes = 1e400\n",
        base + "\n[limits]\nmax_json_depth = true\n",
        base + "\n[limits]\nmax_obstacles = " + "9" * 5000 + "\n",
        base + "\n[limits]\nmax_obstacles = 10\nmax_payload = 1\n",
        "\xff\xfe",
        "[rig]\n" + "a = [" * 2000 + "]" * 2000,
    ]
    for i, t in enumerate(texts):
        p = tmp_path / f"rig{i}.toml"
        p.write_bytes(t.encode("utf-8", "surrogateescape") if isinstance(t, str) else t)
        try:
            load_config(p)
        except ShovelError as e:
            assert e.code == "invalid_config" and len(e.message) <= MAX_REASON, e.message
        else:
            raise AssertionError(f"accepted hostile config {i}")


def test_parse_config_enormous_ints():
    data = json.loads(json.dumps(SHIPPED))
    for section, key in (("limits", "max_obstacles"), ("rig", "step"), ("rig", "name")):
        d = json.loads(json.dumps(data))
        d[section][key] = 10**5000
        check_config_or_typed_error(d)


def test_limits_from_config(tmp_path):
    cfg = load_config()
    assert cfg.limits.max_obstacles == SHIPPED["limits"]["max_obstacles"]
    base = (Path(__file__).parents[1] / "config" / "rig.toml").read_text()
    text = base.replace("max_obstacles = " + str(SHIPPED["limits"]["max_obstacles"]),
                        "max_obstacles = 3")
    p = tmp_path / "config" / "rig.toml"
    p.parent.mkdir()
    p.write_text(text)
    assert load_config(p).limits.max_obstacles == 3
    assert sys.getrecursionlimit() > cfg.limits.max_json_depth
