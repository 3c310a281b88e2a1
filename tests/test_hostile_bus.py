"""Hostile requests over the bus to a running daemon (loopback rig, real Zenoh, real MCAP).

Property: every goal, field and command request, however malformed (random bytes, non-UTF-8,
random JSON, NaN and infinities, enormous numbers, wrong types, unknown keys, huge or deep
payloads, fields over the obstacle limit), gets a reply that says whether it was accepted
and why not; the daemon never crashes nor stalls a cycle; the ``/goal`` log records every
goal and field request with its verdict, or (a refusal over ``[log] refused_per_s``) counts it.
"""

from __future__ import annotations

import json
import os
import time

import pytest
from hostile import fields_like, hostile_numbers, json_values, vec
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rig_watch import FIELD, UNRELATED_MISSES, log_records, running_rig

from shovel.config.rig import load_config

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

CFG = load_config()
LIMITS = CFG.limits
SENT = {"goal": 0, "field": 0, "cmd": 0}
WINDOW: dict[str, int] = {}
FUZZ = settings(max_examples=int(os.environ.get("SHOVEL_FUZZ_EXAMPLES", "60")), deadline=None,
                derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with running_rig(tmp_path_factory.mktemp("hostile")) as (d, c, rec):
        rec.during(1.5)  # past the start-up (first late cycles, lazy imports)
        WINDOW.setdefault("start_ns", time.time_ns())
        yield d, c, rec


def encode(obj) -> bytes:
    try:
        return json.dumps(obj, allow_nan=True).encode()  # NaN/Infinity tokens included
    except (ValueError, RecursionError):  # an int too long to print
        return b'{"target": [1' + b"0" * 5000 + b", 0]}"


def ask(c, kind: str, payload: bytes) -> dict:
    """Send; there must be a reply (``query`` raises if none comes) that says why."""
    SENT[kind] += 1
    r = c.query(kind, payload, timeout=30)
    assert isinstance(r.get("accepted"), bool), r
    assert isinstance(r.get("reason"), str) and r["reason"], r
    assert r.get("error") not in ("internal", "busy"), r     # no bug, no lost request
    if r["accepted"]:
        # something valid got through (e.g. an empty field, a stop): put the rig back
        c.query("cmd", {"cmd": "arm"}, timeout=10)      # refused unless a stop latched
        c.query("cmd", {"cmd": "hold"}, timeout=10)
        if kind == "field":
            SENT["field"] += 1
            assert c.query("field", FIELD, timeout=10)["accepted"]
    return r


goals_like = st.fixed_dictionaries(
    {"target": vec(2)},
    optional={"field": st.one_of(fields_like, st.text(max_size=30), json_values),
              "radius": st.one_of(hostile_numbers, json_values), "turn": json_values,
              "extra": json_values})
commands_like = st.fixed_dictionaries(
    {}, optional={"cmd": st.one_of(st.sampled_from(["stop", "hold", "launch", ""]),
                                   json_values), "force": json_values})
payloads = {
    "goal": st.one_of(st.binary(max_size=120), json_values.map(encode),
                      goals_like.map(encode)),
    "field": st.one_of(st.binary(max_size=120), json_values.map(encode),
                       fields_like.map(encode)),
    "cmd": st.one_of(st.binary(max_size=60), json_values.map(encode),
                     commands_like.map(encode)),
}


@FUZZ
@given(st.data())
def test_random_goal_requests(rig, data):
    ask(rig[1], "goal", data.draw(payloads["goal"]))


@FUZZ
@given(st.data())
def test_random_field_requests(rig, data):
    ask(rig[1], "field", data.draw(payloads["field"]))


@FUZZ
@given(st.data())
def test_random_commands(rig, data):
    ask(rig[1], "cmd", data.draw(payloads["cmd"]))


def test_limits_are_refused_with_their_reason(rig):
    _, c, _ = rig
    big = b'{"target": [1, 2], "pad": "' + b"x" * LIMITS.max_request_bytes + b'"}'
    deep = b"[" * (LIMITS.max_json_depth + 1) + b"]" * (LIMITS.max_json_depth + 1)
    many = {"obstacles": [{"min": [i, 100], "max": [i + 0.5, 110]}
                          for i in range(LIMITS.max_obstacles + 1)]}
    cases = [
        ("goal", big, f"exceeds {LIMITS.max_request_bytes}"),
        ("field", big, f"exceeds {LIMITS.max_request_bytes}"),
        ("cmd", big, f"exceeds {LIMITS.max_request_bytes}"),
        ("goal", deep, f"deeper than {LIMITS.max_json_depth}"),
        ("field", json.dumps(many).encode(), f"limit of {LIMITS.max_obstacles}"),
        ("goal", json.dumps({"target": [1, 420], "field": many}).encode(),
         f"limit of {LIMITS.max_obstacles}"),
        ("goal", b'{"target": [NaN, 420]}', "NaN"),
        ("goal", b'{"target": [1e999, 420]}', "finite"),
        ("goal", b"\xff\xfe\x00{", "UTF-8"),
        ("goal", b'{"target": [12, 420], "field": "../../etc/passwd"}', "plain name"),
        ("cmd", b'{"cmd": "launch"}', "launch"),
    ]
    for kind, payload, why in cases:
        r = ask(c, kind, payload)
        assert r["accepted"] is False and why in r["reason"], (kind, why, r)


def test_daemon_kept_its_rate_and_logged_every_request(rig):
    """Runs last: the loop never stalled while all that went on, and the log says so."""
    d, c, rec = rig
    end_ns = time.time_ns()
    assert d.running()
    s = rec.last()
    assert s["mode"] in ("idle", "stopped", "arrived", "moving")
    assert d.terminate() == 0
    msgs, finalized = log_records(d.log_dir, {"/goal", "/timing", "/log"})
    assert all(finalized)
    goal_log = [m.data for m in msgs if m.topic == "/goal"]
    # every goal and field request is in the log, or counted: refusals are logged as
    # digests at most [log] refused_per_s a second and the rest counted in the closing
    # record (docs/reliability.md)
    closed = [m.data for m in msgs if m.topic == "/log" and m.data["event"] == "closed"][-1]
    logged = sum(g["event"] in ("accepted", "rejected") for g in goal_log) + \
        sum(g["event"] == "field" for g in goal_log)
    assert logged + closed["refused"]["suppressed"] == SENT["goal"] + SENT["field"]
    assert closed["refused"]["logged"] == sum(g.get("accepted") is False for g in goal_log)
    assert all(g.get("reason") for g in goal_log if g["event"] in ("rejected", "field"))
    assert all(set(g["request"]) == {"bytes", "sha256", "head"}
               for g in goal_log if g.get("accepted") is False and "request" in g)
    timing = [m.data for m in msgs if m.topic == "/timing"
              and WINDOW["start_ns"] <= m.log_time <= end_ns]
    assert len(timing) > 30
    missed = timing[-1]["missed"] - timing[0]["missed"]
    assert missed <= UNRELATED_MISSES, f"{missed} slots were lost under the requests"
    assert sum(t["lateness_ms"] >= 1e3 * CFG.step for t in timing) <= UNRELATED_MISSES
