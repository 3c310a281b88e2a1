"""Issue 14's property on the real daemon (loopback rig, real Zenoh, real MCAP): random
interleavings of goals (valid, hard, refused), fields, stop/hold/reset/arm and freezes of
the loop, sent as an operator and a fault injector would (a goal may still be planned
when the next request goes out). Afterwards the daemon's own log must show that

1. the rig never moved after a stop until re-armed (every state between a stop's reply and
   the next ``arm`` sent is ``stopped`` or ``fault``, outputs zero);
2. it never followed a plan made on an older field (every ``moving`` state's field version
   is the one its goal was planned on);
3. it never kept a command applied across a stall (from the cycle a freeze began until a
   reset every command written is zero, and the stall is a ``loop_stalled`` fault);
4. every reply told the truth (a refused goal's id is in no state; an accepted one's is).

Few examples (``SHOVEL_FUZZ_EXAMPLES``, default 6) of a few seconds each: bounded time.
"""

from __future__ import annotations

import os
import threading
import time

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from rig_watch import ACROSS, FIELD, log_records, running_rig
from test_command_path import BACK, maze

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

EXAMPLES = min(int(os.environ.get("SHOVEL_FUZZ_EXAMPLES", "6")), 6)
OTHER = {**FIELD, "name": "fault-test-b",
         "obstacles": FIELD["obstacles"] + [{"min": [-25, 650], "max": [-22, 700]}]}
ACTIONS = {
    "goal": lambda: ("goal", {"target": ACROSS}),
    "goal back": lambda: ("goal", {"target": BACK}),
    "goal hard": lambda: ("goal", {"target": [29.5, 420.65], "radius": 0.1}),  # on the maze
    "goal refused": lambda: ("goal", {"target": [6.0, 420.0]}),                # in the block
    "goal other field": lambda: ("goal", {"target": BACK, "field": OTHER}),
    "goal replaces field": lambda: ("goal", {"target": BACK, "field": OTHER,
                                             "replace_field": True}),
    "field": lambda: ("field", FIELD),
    "field maze": lambda: ("field", maze()),
    "stop": lambda: ("cmd", {"cmd": "stop"}),
    "arm": lambda: ("cmd", {"cmd": "arm"}),
    "hold": lambda: ("cmd", {"cmd": "hold"}),
    "reset": lambda: ("cmd", {"cmd": "reset"}),
    "freeze": lambda: ("sim", {"inject": "freeze", "ms": 600}),
}
steps = st.lists(st.tuples(st.sampled_from(sorted(ACTIONS)), st.booleans(),
                           st.sampled_from([0.0, 0.05, 0.2, 0.5])), min_size=3, max_size=7)
EVENTS: list[dict] = []


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with running_rig(tmp_path_factory.mktemp("command-property"), fault_injection=True) as r:
        assert r[1].query("field", FIELD)["accepted"]
        yield r


def send(c, kind: str, req: dict) -> None:
    ev = {"kind": kind, "req": req, "sent": time.time_ns()}
    ev["reply"] = c.query(kind, req, timeout=60)
    ev["replied"] = time.time_ns()
    EVENTS.append(ev)


def settle(c, rec) -> None:
    """Back to a known state between examples: armed, no fault, holding on FIELD."""
    for req in ({"cmd": "arm"}, {"cmd": "reset"}, {"cmd": "arm"}, {"cmd": "hold"}):
        send(c, "cmd", req)
    send(c, "field", FIELD)
    rec.wait(lambda s: s["mode"] == "idle", 10, "idle between examples")


@settings(max_examples=EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(steps)
# every kind of trouble at least once, whatever the draws: a field replaced while a hard
# goal is planned, a stop with a goal queued, goals refused while latched, a freeze mid-move
@example([("field maze", False, 0.0), ("goal hard", True, 0.3), ("field", False, 2.5),
          ("goal", True, 0.0), ("stop", False, 0.2), ("goal back", False, 0.0),
          ("hold", False, 0.0), ("arm", False, 0.0)])
@example([("goal", False, 0.5), ("freeze", False, 0.2), ("goal back", False, 0.0),
          ("reset", False, 0.0), ("goal replaces field", False, 0.3),
          ("goal other field", False, 0.0), ("goal refused", False, 0.0)])
def test_random_interleavings(rig, plan):
    d, c, rec = rig
    threads = []
    for name, background, pause in plan:
        kind, req = ACTIONS[name]()
        if background:
            t = threading.Thread(target=send, args=(c, kind, req), daemon=True)
            t.start()
            threads.append(t)
        else:
            send(c, kind, req)
        time.sleep(pause)
    for t in threads:
        t.join(90)
    assert not any(t.is_alive() for t in threads)
    time.sleep(0.5)
    settle(c, rec)


def test_the_log_shows_the_property_held(rig):
    """Runs last: stop the daemon and check 1-4 over its whole log."""
    d, c, rec = rig
    assert d.terminate() == 0
    msgs, finalized = log_records(d.log_dir, {"/state", "/command", "/log", "/fault",
                                              "/plan"})
    assert all(finalized) and EVENTS
    states = [(m.log_time, m.data) for m in msgs if m.topic == "/state"]
    commands = {m.data["cycle"]: m.data for m in msgs if m.topic == "/command"}
    faults = [m.data for m in msgs if m.topic == "/fault"]
    logs = [m.data for m in msgs if m.topic == "/log"]
    plans = {m.data["id"]: m.data for m in msgs if m.topic == "/plan"}
    events = sorted(EVENTS, key=lambda e: e["sent"])

    # 1. nothing moves between a stop's reply and the next arm sent
    for i, e in enumerate(events):
        if e["kind"] == "cmd" and e["req"] == {"cmd": "stop"} and e["reply"]["accepted"]:
            arm = next((x["sent"] for x in events[i:] if x["kind"] == "cmd"
                        and x["req"] == {"cmd": "arm"}), None)
            window = [s for t, s in states if e["replied"] < t < (arm or 1 << 62)]
            bad = [s for s in window if s["mode"] not in ("stopped", "fault")
                   or any(s["inputs"].values())]
            assert not bad, (e, bad[:1])

    # 2. every move follows a plan made on the field version in force
    for _, s in states:
        if s["mode"] == "moving":
            gid = s["goal"]["id"]
            assert gid in plans, s["goal"]
            assert plans[gid]["field_id"]["version"] == s["field"]["version"], (s, gid)

    # 3. no command across a stall: from a freeze's cycle until a reset, outputs zero
    freezes = [x["cycle"] for x in logs if x.get("event") == "inject"
               and x.get("fault") == "freeze"]
    stalled = {f["cycle"] for f in faults if f["kind"] == "loop_stalled"}
    cycles = sorted(commands)
    mode_at = {s["cycle"]: s["mode"] for _, s in states}
    for k in freezes:
        after = [commands[n] for n in cycles if n >= k]
        assert after, k
        if mode_at.get(k - 1) != "fault":                # not in fault before it
            assert any(abs(n - k) <= 1 for n in stalled), (k, sorted(stalled))
        for cmd in after[:5]:
            if cmd is not after[0] and mode_at.get(cmd["cycle"]) not in ("fault", "stopped"):
                break  # a reset after the stall: from here the commands are the operator's
            assert not any(cmd["inputs"].values()) or not cmd["written"], cmd

    # the run met what the property is about (the explicit examples make sure of it)
    replies = [(e["kind"], e["req"].get("cmd"), e["reply"].get("error")) for e in events]
    assert ("cmd", "stop", None) in replies and freezes and stalled
    assert ("goal", None, "stopped") in replies and ("goal", None, "field_changed") in replies

    # 4. refused goals never ran; accepted ones did
    seen = {s["goal"]["id"] for _, s in states if s.get("goal")}
    for e in events:
        if e["kind"] != "goal":
            continue
        gid = e["reply"].get("id")
        if e["reply"]["accepted"]:
            assert gid in seen, e
        else:
            assert gid not in seen, e
