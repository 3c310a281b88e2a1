"""The typed rig configuration: every table read strictly, one set of value checks."""

import math
import tomllib
from dataclasses import fields

import pytest

from shovel.config.errors import InvalidConfig, InvalidField, InvalidGoal
from shovel.config.rig import TABLES, default_config_path, load_config, parse_config
from shovel.config.settings import DEFAULT_CHANNELS, DaemonConfig, MPCConfig
from shovel.config.validate import (
    as_table,
    integer,
    number,
    numbers,
    positive,
    read_table,
    strings,
)

PATH = default_config_path()
SHIPPED = tomllib.loads(PATH.read_text())


def rig(**tables):
    """The shipped rig file with ``tables`` (dotted names) merged over its tables."""
    data = tomllib.loads(PATH.read_text())
    for name, over in tables.items():
        node = data
        for part in name.split("."):
            node = node.setdefault(part, {})
        node.update(over)
    return data


#: every table of the rig file (the axes' and the ident gains' by one of their names)
EVERY_TABLE = ["rig", "plane", "axes.z", "models", "field", "limits", "driver",
               "driver.loopback", "driver.serial", "driver.can", "driver.can.channels.z",
               "daemon", "log", "bus", "viz", "mpc", "ident", "ident.shoulder"]


def test_every_table_is_in_the_list():
    tops = {t.split(".")[0] for t in EVERY_TABLE}
    assert tops == set(TABLES)


@pytest.mark.parametrize("table", EVERY_TABLE)
def test_a_misspelt_key_is_refused_in_every_table(table):
    data = rig(**{table: {"bogus_key": 1}})
    with pytest.raises(InvalidConfig, match=r"unknown .*'bogus_key'; allowed: \w") as e:
        parse_config(data, PATH)
    where = "[" + table + "]" if table != "driver.can.channels.z" else "channels.z"
    assert where in e.value.message


def test_the_misspelling_that_was_ignored_is_refused():
    data = rig(daemon={"realtime_priorty": 50})
    with pytest.raises(InvalidConfig, match=r"\[daemon\]: unknown setting\(s\) "
                                            r"'realtime_priorty'; allowed: .*realtime_priority"):
        parse_config(data, PATH)


def test_an_unknown_table_and_an_unknown_channel_axis_are_refused():
    data = rig()
    data["deamon"] = {"margin": 0.1}
    with pytest.raises(InvalidConfig, match=r"unknown table\(s\) 'deamon'; allowed: rig, "):
        parse_config(data, PATH)
    with pytest.raises(InvalidConfig, match=r"\[driver.can.channels\]: unknown axis name\(s\) "
                                            r"'shouldr'"):
        parse_config(rig(**{"driver.can.channels.shouldr": {"encoder": 5}}), PATH)
    with pytest.raises(InvalidConfig, match=r"\[ident.wrist\]: no such axis"):
        parse_config(rig(**{"ident.wrist": {"kp": 1.0}}), PATH)


@pytest.mark.parametrize("table, key", [("daemon", "settle_time"), ("daemon", "margin"),
                                        ("daemon", "planning_timeout"), ("log", "rotate_mb"),
                                        ("mpc", "input_weight"), ("driver", "max_age_s"),
                                        ("ident", "duration")])
def test_inf_is_refused_where_a_number_is_meant(table, key):
    """``[daemon]`` took inf for any number (``num`` in DaemonSettings.from_config)."""
    with pytest.raises(InvalidConfig, match=rf"\[{table}\] {key} is not finite \(inf\)"):
        parse_config(rig(**{table: {key: math.inf}}), PATH)


@pytest.mark.parametrize("table, key, value, words", [
    ("rig", "step", 2.0, "[rig] step must be a number in 0.001 .. 1 s, got 2"),
    ("rig", "name", "a b", "[rig] name must be a non-empty string without"),
    ("plane", "axes", ["z"], "[plane] axes must name 2 (or 3) distinct axes"),
    ("axes.z", "max_velocity", 0, "[axes.z] max_velocity must be a number > 0, got 0"),
    ("limits", "max_obstacles", 0, "[limits] max_obstacles must be an integer in 1 .. "),
    ("driver", "max_command", 1.5, "[driver] max_command must be a number in (0, 1], got 1.5"),
    ("driver.loopback", "clock", "sun", "[driver.loopback] clock must be one of wall, stepped"),
    ("driver.can", "mode", "poll", "[driver.can] mode must be one of sync, stream"),
    ("daemon", "max_fallback_cycles", 0, "[daemon] max_fallback_cycles must be an integer >= 1"),
    ("daemon", "mlockall", 1, "[daemon] mlockall must be true or false, got 1"),
    ("daemon", "cpus", [1, "a"], "[daemon] cpus: element 1 must be an integer >= 0"),
    ("log", "compression", "gzip", "[log] compression must be one of zstd, lz4, none"),
    ("bus", "listen", [3], "[bus] listen: element 0 must be a string"),
    ("mpc", "horizon", 0, "[mpc] horizon must be an integer in 1 .. 500, got 0"),
    ("mpc", "reduction", "two", "[mpc] reduction must be an order, a table of orders"),
    ("mpc", "rate_limit", -1, "[mpc] rate_limit must be a number > 0, got -1"),
    ("ident", "approach_speed", 0, "[ident] approach_speed must be a number in (0, 1]"),
    ("ident.z", "kp", "0.1", "[ident.z] kp is not a number ('0.1')"),
])
def test_a_bad_value_is_refused_naming_table_key_and_rule(table, key, value, words):
    with pytest.raises(InvalidConfig) as e:
        parse_config(rig(**{table: {key: value}}), PATH)
    assert words in e.value.message and str(PATH) in e.value.message


def test_required_keys_and_the_rules_between_keys():
    data = rig()
    del data["axes"]["z"]["max_velocity"]
    with pytest.raises(InvalidConfig, match=r"\[axes.z\]: missing max_velocity"):
        parse_config(data, PATH)
    with pytest.raises(InvalidConfig, match="counts_min must be below counts_max"):
        parse_config(rig(**{"axes.z": {"counts_min": 5, "counts_max": 5}}), PATH)
    with pytest.raises(InvalidConfig, match=r"fade \(3.0 s\) must not exceed settle"):
        parse_config(rig(ident={"fade": 3.0}), PATH)


def test_defaults_apply_and_the_shipped_file_reads_as_written():
    cfg = load_config()
    assert cfg.daemon.realtime_priority == SHIPPED["daemon"]["realtime_priority"]
    assert cfg.daemon.cpus == () and cfg.bus.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.mpc == MPCConfig()                 # the shipped [mpc] is App. C's defaults
    empty = parse_config({"axes": SHIPPED["axes"]}, PATH)
    assert empty.daemon == DaemonConfig() and empty.daemon.realtime_priority == 0
    assert empty.driver.can.channels == DEFAULT_CHANNELS and empty.bus.listen is None
    for table in ("limits", "driver", "daemon", "log", "bus", "mpc"):
        settings = getattr(cfg, table)
        assert read_table(type(settings), as_table(settings), table) == settings, table


def test_a_back_end_table_overrides_the_shared_safety_settings():
    cfg = parse_config(rig(driver={"max_age_s": 0.2}, **{"driver.serial": {"max_age_s": 0.5}}),
                       PATH)
    assert cfg.driver.safety.max_age_s == 0.2
    assert cfg.driver.loopback.safety.max_age_s == 0.2 and cfg.driver.can.safety.max_age_s == 0.2
    assert cfg.driver.serial.safety.max_age_s == 0.5


def test_a_partial_channel_table_keeps_the_default_wiring():
    cfg = parse_config(rig(**{"driver.can.channels.z": {"sign": -1.0}}), PATH)
    z = cfg.driver.can.channels["z"]
    assert z.sign == -1.0 and z.output == "pwm" and z.encoder == 2


def test_keyword_overrides_go_through_the_same_checks():
    from shovel.drivers.registry import make_driver
    from shovel.planning.control.controller import PlaneController, mpc_settings

    cfg = load_config()
    s = mpc_settings(cfg, horizon=3, cost=None)
    assert (s.horizon, s.control_horizon, s.cost) == (3, 3, "l2")   # Nc <= Np unless asked
    assert cfg.mpc.horizon == 5                                      # the rig's unchanged
    with pytest.raises(InvalidConfig, match=r"\[mpc\]: unknown setting\(s\) 'horizn'"):
        PlaneController(cfg, horizn=3)
    with pytest.raises(InvalidConfig, match=r"\[mpc\] max_iter must be an integer >= 1, got 0.5"):
        PlaneController(cfg, max_iter=0.5)
    with pytest.raises(InvalidConfig,
                       match=r"\[driver.loopback\] noise_counts is not finite \(nan\)"):
        make_driver(cfg, noise_counts=math.nan)


# -- the value checks at their edges -----------------------------------------------------

@pytest.mark.parametrize("v, words", [
    (math.inf, "is not finite (inf)"), (-math.inf, "is not finite (-inf)"),
    (math.nan, "is not finite (nan)"), (True, "is not a number (True)"),
    (False, "is not a number (False)"), (10 ** 400, "is too large"), ("1", "is not a number"),
    (None, "is not a number (None)"), ([1.0], "is not a number (<list of 1>)"),
])
def test_number_refuses_what_is_not_a_finite_number(v, words):
    with pytest.raises(InvalidConfig) as e:
        number(v, "x", lo=0.0)
    assert e.value.message.startswith(f"x {words}") and "it must be a number >= 0" in \
        e.value.message


def test_number_bounds_closed_and_open_and_the_cap():
    assert number(0.0, "x", lo=0.0) == 0.0 and number(1, "x", hi=1) == 1.0
    assert isinstance(number(3, "x"), float) and number(10 ** 15, "x", cap=1e15) == 1e15
    with pytest.raises(InvalidConfig, match=r"x must be a number > 0, got 0"):
        number(0.0, "x", lo=0.0, lo_open=True)
    with pytest.raises(InvalidConfig, match=r"x must be a number in \(0, 1\), got 1"):
        number(1.0, "x", lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    with pytest.raises(InvalidConfig, match=r"x must be a number in 0.001 .. 1 s, got 1.5"):
        number(1.5, "x", lo=0.001, hi=1.0, unit="s")
    with pytest.raises(InvalidConfig, match=r"x must be a number <= 2 Hz, got 3"):
        number(3, "x", hi=2, unit="Hz")
    with pytest.raises(InvalidConfig, match=r"x \(1e\+16\) exceeds the largest magnitude, 1e\+15"):
        number(-1e16 * -1, "x", cap=1e15)
    assert number(-math.pi, "x") == -math.pi


def test_positive_and_integer_at_their_edges():
    assert positive(0, "x", allow_zero=True) == 0.0
    with pytest.raises(InvalidConfig, match="x must be a number > 0"):
        positive(0, "x")
    assert integer(0, "n", lo=0) == 0 and integer(500, "n", lo=1, hi=500) == 500
    assert integer(10 ** 400, "n") == 10 ** 400
    for bad in (1.0, True, "1", None, 10 ** 400):
        with pytest.raises(InvalidConfig, match="n must be an integer in 1 .. 500"):
            integer(bad, "n", lo=1, hi=500)
    with pytest.raises(InvalidConfig, match="n must be an integer >= 1, got 0"):
        integer(0, "n", lo=1)


def test_sequences_and_the_error_class():
    assert numbers([1, 2.5], "v", n=2) == (1.0, 2.5) and strings("a", "s", one=True) == ("a",)
    with pytest.raises(InvalidConfig, match="v must be a list of 2 values"):
        numbers([1], "v", n=2)
    with pytest.raises(InvalidConfig, match=r"v: element 1 is not finite"):
        numbers([1, math.inf], "v")
    with pytest.raises(InvalidField, match="element 0 is not a number"):
        number("a", "element 0", error=InvalidField)
    with pytest.raises(InvalidGoal, match="radius must be a number >= 0, got -1"):
        positive(-1, "radius", allow_zero=True, error=InvalidGoal)


def test_every_settings_field_is_documented():
    """Each field of every settings class has its docstring line (the do-mpc style)."""
    import ast
    import inspect

    from shovel.config import rig, settings

    classes = [c for m in (rig, settings) for c in vars(m).values()
               if isinstance(c, type) and c.__module__ == m.__name__
               and hasattr(c, "__dataclass_fields__") and c.__name__ != "RigConfig"]
    assert len(classes) >= 17
    for cls in classes:
        body = ast.parse(inspect.getsource(cls)).body[0].body
        documented = {a.target.id for a, doc in zip(body, body[1:], strict=False)
                      if isinstance(a, ast.AnnAssign) and isinstance(doc, ast.Expr)
                      and isinstance(doc.value, ast.Constant)}
        missing = [f.name for f in fields(cls) if f.name not in documented]
        assert not missing, (cls.__name__, missing)
