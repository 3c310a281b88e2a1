"""The Foxglove live view (daemon/viz.py, daemon/scene.py) and the scene in the log.

The client of the end-to-end tests is nobody's here: ``@foxglove/ws-protocol``'s
``FoxgloveClient`` from the npm registry (tests/foxglove_client/, installed by ``make``),
which decodes each message with the schema its channel advertised (JSON Schema or the
protobuf FileDescriptorSet). The log is read back with the mcap library and
``mcap-protobuf-support``, which decode the scene with the schema stored in the file.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shovel.config.errors import InvalidConfig
from shovel.config.rig import load_config
from shovel.config.settings import VizConfig
from shovel.config.validate import read_table
from shovel.daemon import scene
from shovel.daemon.cli.watch import render
from shovel.daemon.viz import QUEUE, Viz, scene_schemas
from shovel.planning.coarse.field import load_field

CLIENT = Path(__file__).parent / "foxglove_client"
LAYOUT = Path(__file__).parent.parent / "config" / "foxglove" / "shovel-layout.json"
SHOVEL = [sys.executable, "-m", "shovel.daemon"]
FIELD = load_field("narrow-passage")


def decode_scene(data: bytes):
    """A ``foxglove.SceneUpdate`` decoded with the FileDescriptorSet the SDK advertises."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fs = scene_schemas()[scene.STATIC_TOPIC]
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(fs.data).file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(fs.name))
    return cls.FromString(data)


def _entities(update) -> dict:
    return {e.id: e for e in update.entities}


# -- settings ------------------------------------------------------------------------------

def test_viz_defaults_to_loopback_on_the_apps_port_and_0_turns_it_off():
    assert load_config(None).viz.listen == ("127.0.0.1", 8765)
    assert load_config("config/rig3d.toml").viz.listen == ("127.0.0.1", 8765)
    base = VizConfig()
    for off in ("0", 0, "off"):
        assert read_table(VizConfig, {"listen": off}, "--foxglove", base=base).listen is None
    assert read_table(VizConfig, {"listen": "[::1]:9000"}, "x").listen == ("::1", 9000)


@pytest.mark.parametrize("bad", ["localhost:8765", "127.0.0.1", "127.0.0.1:0",
                                 "127.0.0.1:70000", "", True, 8765])
def test_a_bad_listen_address_is_refused_with_the_form(bad):
    with pytest.raises(InvalidConfig, match=r"\[viz\] listen must be .*HOST:PORT|"
                                            r"\[viz\] listen must be a non-empty string"):
        read_table(VizConfig, {"listen": bad}, "rig.toml: [viz]")
    with pytest.raises(InvalidConfig, match="unknown setting"):
        read_table(VizConfig, {"port": 1}, "rig.toml: [viz]")


# -- the scene (pure) ---------------------------------------------------------------------

def test_the_static_scene_draws_a_2d_field_as_flat_boxes_with_its_route():
    plan = {"waypoints": [[1, 16], [5, 24], [5.25, 36], [2, 44]], "length": 40.0,
            "segments": []}
    u = decode_scene(scene.static_scene(FIELD, plan, 123_000_000_456).encode())
    assert [d.type for d in u.deletions] == [1]          # ALL first: nothing stale stays
    ents = _entities(u)
    assert set(ents) == {"bounds", "obstacles", "route", "goal"}
    assert all(e.frame_id == scene.FRAME for e in u.entities)
    assert ents["route"].timestamp.seconds == 123 and ents["route"].timestamp.nanos == 456
    cubes = ents["obstacles"].cubes
    centers = np.array([[c.pose.position.x, c.pose.position.y] for c in cubes])
    sizes = np.array([[c.size.x, c.size.y] for c in cubes])
    np.testing.assert_allclose(centers, (FIELD.mins + FIELD.maxs) / 2)
    np.testing.assert_allclose(sizes, FIELD.maxs - FIELD.mins)
    assert all(c.pose.position.z == 0 for c in cubes)
    assert all(c.size.z == pytest.approx(scene.FLAT * 48) for c in cubes)   # flat in the plane
    edges = np.array([[p.x, p.y] for p in ents["bounds"].lines[0].points])
    assert len(edges) == 8 and {tuple(p) for p in edges} == {(0, 0), (12, 0), (12, 48), (0, 48)}
    route = [[p.x, p.y, p.z] for p in ents["route"].lines[0].points]
    assert route == [[*w, 0.0] for w in plan["waypoints"]]
    g = ents["goal"].spheres[0].pose.position
    assert (g.x, g.y) == (2, 44)


def test_a_3d_field_is_drawn_as_whole_boxes_in_its_bounds():
    f = load_field("truck-3d")
    ents = _entities(decode_scene(scene.static_scene(f, None, 0).encode()))
    assert set(ents) == {"bounds", "obstacles"}           # no plan: no route
    cubes = ents["obstacles"].cubes
    got = np.array([[c.pose.position.x, c.pose.position.y, c.pose.position.z,
                     c.size.x, c.size.y, c.size.z] for c in cubes])
    np.testing.assert_allclose(got[:, :3], (f.mins + f.maxs) / 2)
    np.testing.assert_allclose(got[:, 3:], f.maxs - f.mins)
    pts = np.array([[p.x, p.y, p.z] for p in ents["bounds"].lines[0].points])
    assert pts.shape == (24, 3)                           # 12 edges
    lo, hi = f.bounds
    # every point is a corner of the bounds, and every edge runs along one axis
    assert np.all((pts == lo) | (pts == hi))
    d = np.abs(pts[1::2] - pts[::2])
    assert np.all(np.count_nonzero(d > 0, axis=1) == 1)


def test_turning_arcs_are_drawn_along_the_route():
    from shovel.planning.coarse.planner import plan as plan_route

    p = plan_route(FIELD, radius=0.2)
    pj = p.to_json()
    assert any(s["type"] != "line" for s in pj["segments"])
    ents = _entities(decode_scene(scene.static_scene(FIELD, pj, 0).encode()))
    smooth = np.array([[q.x, q.y] for q in ents["route/smooth"].lines[0].points])
    assert len(smooth) > len(pj["waypoints"]) * 5
    np.testing.assert_allclose(smooth[0], pj["waypoints"][0], atol=1e-9)
    np.testing.assert_allclose(smooth[-1], pj["waypoints"][-1], atol=1e-9)
    length = np.sum(np.linalg.norm(np.diff(smooth, axis=0), axis=1))
    assert length == pytest.approx(pj["smooth_length"], rel=1e-3)


def test_the_live_scene_has_the_bucket_the_prediction_and_the_references():
    pred = np.array([[1.0, 17.0], [1.1, 18.0], [1.2, 19.0]])
    ref = np.array([[1.0, 17.5], [1.0, 18.5], [1.0, 19.5]])
    ents = _entities(decode_scene(scene.live_scene([1.0, 16.0], pred, ref, 48.0, 5).encode()))
    b = ents["bucket"].spheres[0]
    assert (b.pose.position.x, b.pose.position.y, b.size.x) == (1.0, 16.0, scene.BUCKET * 48)
    line = [[p.x, p.y] for p in ents["prediction"].lines[0].points]
    assert line == [[1.0, 16.0], *pred.tolist()]          # from the bucket over the horizon
    assert [[s.pose.position.x, s.pose.position.y] for s in ents["reference"].spheres] == \
        ref.tolist()
    # no prediction (the solver failed): the old line is deleted, not left standing
    u = decode_scene(scene.live_scene([1.0, 16.0], None, ref, 48.0, 5).encode())
    assert "prediction" not in _entities(u)
    assert [(d.type, d.id) for d in u.deletions] == [(0, "prediction")]


def test_the_hand_off_never_blocks_and_counts_what_it_drops():
    v = Viz(None)
    v._server = object()                  # as if serving, with no thread draining
    for k in range(QUEUE + 7):
        v.tap("/timing", b"{}", k)
    assert v.dropped == 7 and len(v._q) == QUEUE
    assert v._q[0][2] == 7                # the oldest went
    assert not v._wake.is_set()           # cycle records wait for the next pass
    v.tap("/scene", b"x", 0)              # the scene's own records are not served twice
    v.tap("/state", b"{}", 0)
    assert v._state == b"{}" and not v._wake.is_set() and len(v._q) == QUEUE
    v.tap("/fault", b"{}", 0)             # an event wakes the thread at once
    assert v._wake.is_set() and v._q[-1][0] == "/fault" and v.dropped == 9


# -- the layout ---------------------------------------------------------------------------

def _leaves(node) -> list[str]:
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def _plot_paths() -> list[str]:
    cfg = json.loads(LAYOUT.read_text())["configById"]
    return [p["value"] for k, c in cfg.items() if k.startswith(("Plot!", "StateTransitions!"))
            for p in c["paths"]]


def resolve(path: str, messages: dict[str, list[dict]]):
    """A Foxglove message path (``/topic.field[0][1].sub``) in the newest message of its
    topic that has it: the value, or None."""
    import re

    topic, _, rest = path.partition(".")
    steps = re.findall(r"([A-Za-z_]\w*)|\[(-?\d+)\]", rest)
    for m in reversed(messages.get(topic, [])):
        v = m
        for name, index in steps:
            try:
                v = v[name] if name else v[int(index)]
            except (KeyError, IndexError, TypeError):
                v = None
                break
        if v is not None:
            return v
    return None


def test_the_layout_opens_the_scene_and_the_plots_on_topics_the_daemon_serves():
    from shovel.daemon.viz import JSON_TOPICS

    layout = json.loads(LAYOUT.read_text())
    cfg = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(cfg)
    three = [c for k, c in cfg.items() if k.startswith("3D!")]
    assert len(three) == 1 and three[0]["followTf"] == scene.FRAME
    assert {t for t, v in three[0]["topics"].items() if v["visible"]} == \
        {scene.STATIC_TOPIC, scene.LIVE_TOPIC}
    paths = _plot_paths()
    assert {p.split(".")[0] for p in paths} <= set(JSON_TOPICS)
    for want in ("/state.plane[0]", "/state.reference[0][0]", "/timing.phases.solve"):
        assert want in paths


# -- shovel watch ---------------------------------------------------------------------------

def test_watch_shows_the_field_the_distance_to_go_and_the_time_since_the_goal():
    s = {"mode": "moving", "cycle": 900, "since_start": 3725.0, "status": "solved",
         "field": {"name": "narrow-passage", "version": 3, "digest": "ab12cd34ef56aa77"},
         "goal": {"id": 4, "status": "moving", "target": [2, 44], "length": 36.2,
                  "remaining": 12.345, "elapsed": 4.25},
         "faults": 1, "fault": None, "plane": [1.0, 20.0], "reference": [[1.5, 20.5]],
         "axes": {"z": -100}, "inputs": {"z": 0.5}, "timing": {"solve": 1.0}}
    text = render(s, "rt100")
    assert "up 1:02:05" in text
    assert "field      narrow-passage v3 ab12cd34ef56" in text
    assert "goal 4 moving  target (2.00, 44.00)  to go 12.35 of 36.20  since 4.2 s" in text
    assert "faults 1" in text
    assert "error" not in text                            # not the distance to a corner
    s2 = dict(s, field={"name": "one-block"}, fault="encoder_jump", goal=None)
    text2 = render(s2, "rt100")
    assert "field      one-block\n" in text2 and "FAULT: encoder_jump" in text2
    assert "goal       none" in text2


# -- the real daemon and a Foxglove client -------------------------------------------------

def _node() -> str:
    node = shutil.which("node")
    assert node, "node (20+) is needed for the Foxglove client (tests/foxglove_client)"
    assert (CLIENT / "node_modules" / "@foxglove" / "ws-protocol").is_dir(), \
        "the Foxglove client is not installed: `make venv` runs npm ci in tests/foxglove_client"
    return node


class FoxgloveClient:
    """tests/foxglove_client/client.js in a subprocess: its JSON lines as events."""

    def __init__(self, url: str, subscribe: dict[str, int], timeout: float = 30.0) -> None:
        self.proc = subprocess.Popen(
            [_node(), str(CLIENT / "client.js"), url, json.dumps({"subscribe": subscribe}),
             str(timeout)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def result(self, timeout: float = 60.0) -> tuple[int, list[dict]]:
        out, err = self.proc.communicate(timeout=timeout)
        events = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        assert not [e for e in events if e["event"] == "error"], (events, err)
        return self.proc.returncode, events


def _messages(events: list[dict], topic: str) -> list[dict]:
    return [e["message"] for e in events if e["event"] == "message" and e["topic"] == topic]


def _read_scene(path: Path) -> dict[str, list]:
    """The log's scene topics decoded with the schema stored in the file."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out: dict[str, list] = {scene.STATIC_TOPIC: [], scene.LIVE_TOPIC: []}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for sch, ch, _msg, decoded in reader.iter_decoded_messages(topics=list(out)):
            assert (sch.name, sch.encoding, ch.message_encoding) == \
                ("foxglove.SceneUpdate", "protobuf", "protobuf")
            out[ch.topic].append(decoded)
    return out


def plan_length(reply: dict) -> float:
    return float(reply["plan"]["length"])


def _wait_until(pred, timeout: float = 20.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow
@pytest.mark.e2e
def test_a_foxglove_client_sees_the_rig_live_and_the_log_replays_the_same_scene(tmp_path):
    from shovel.daemon.logger import read_log
    from shovel.daemon.spawn import DaemonProcess

    d = DaemonProcess(tmp_path, args=["--sim-start", *map(str, FIELD.start.tolist())])
    with d:
        url = f"ws://{d.foxglove}"
        assert f"Foxglove on {url}" in d.stderr()
        # a first client, there before the goal: the field now, the route once planned
        first = FoxgloveClient(url, {"/scene": 2, "/state": 5, "/scene/live": 3, "/goal": 1,
                                     "/plan": 1})
        time.sleep(1.5)         # subscribed (it stops on its own once it has all it asked)
        with d.client() as c:
            reply = c.query("goal", {"target": FIELD.goal.tolist()}, timeout=30)
        assert reply["accepted"], reply
        code, events = first.result()
        assert code == 0, events[-3:]
        # a client that comes later gets the scene as it is, route included, at once
        code2, late = FoxgloveClient(url, {"/scene": 1}, timeout=15).result()
        assert code2 == 0, late[-3:]
        with d.client() as c:
            states: list[dict] = []
            c.subscribe("state", states.append)
            _wait_until(lambda: any(s.get("mode") == "arrived" for s in states), 60,
                        "arrival")
            watch = subprocess.run(SHOVEL + ["watch", "--once", "--connect", d.endpoint],
                                   capture_output=True, text=True, timeout=30)
            # a new field: the scene is drawn again, the old field and route gone
            other = json.loads((Path(__file__).parent.parent / "config" / "fields" /
                                "one-block.json").read_text())
            assert c.query("field", other, timeout=20)["accepted"]
            time.sleep(0.5)
    assert d.proc.returncode == 0, d.stderr()[-2000:]
    # the state says how far the route still goes and since when the goal runs; watch shows it
    goal_states = [s for s in states if s["goal"] and s["goal"]["id"] == reply["id"]]
    moving = [s["goal"] for s in goal_states if s["goal"]["status"] == "moving"]
    assert len(moving) > 10
    left = np.array([g["remaining"] for g in moving])
    assert left[0] > left[-1] > 0 and np.all(np.diff(left) < 0.5)
    assert left[0] <= plan_length(reply) + 1e-6
    assert np.all(np.diff([g["elapsed"] for g in moving]) > 0)
    assert [s["goal"]["remaining"] for s in goal_states if s["goal"]["status"] == "arrived"][0] == 0
    ups = [s["since_start"] for s in goal_states]
    assert 0 < ups[0] < ups[-1] < 120                      # the daemon's, not the machine's
    assert watch.returncode == 0, watch.stderr
    assert "field      narrow-passage" in watch.stdout and "to go 0.00 of" in watch.stdout
    assert "error" not in watch.stdout

    # the advertisements: the log's JSON topics with their schemas, the scene in Foxglove's
    ads = {e["topic"]: e for e in events if e["event"] == "advertise"}
    for topic, title in [("/state", "shovel.State"), ("/timing", "shovel.Timing"),
                         ("/fault", "shovel.Fault"), ("/goal", "shovel.Goal"),
                         ("/plan", "shovel.Plan"), ("/command", "shovel.Command")]:
        assert (ads[topic]["encoding"], ads[topic]["schemaName"],
                ads[topic]["schemaEncoding"]) == ("json", title, "jsonschema")
    for topic in (scene.STATIC_TOPIC, scene.LIVE_TOPIC):
        assert (ads[topic]["encoding"], ads[topic]["schemaName"],
                ads[topic]["schemaEncoding"]) == ("protobuf", "foxglove.SceneUpdate",
                                                  "protobuf")
    # the state, decoded with its advertised JSON Schema
    st = _messages(events, "/state")
    assert len(st) == 5 and all(s["mode"] in ("idle", "moving") for s in st)
    assert all(len(s["plane"]) == 2 and "predicted" in s for s in st)
    # the scene, decoded with its advertised FileDescriptorSet: the field, then its route
    scenes = _messages(events, scene.STATIC_TOPIC)
    by_id = [{e["id"]: e for e in u["entities"]} for u in scenes]
    cubes = by_id[0]["obstacles"]["cubes"]
    centers = [[c["pose"]["position"]["x"], c["pose"]["position"]["y"]] for c in cubes]
    np.testing.assert_allclose(centers, (FIELD.mins + FIELD.maxs) / 2)
    plan = _messages(events, "/plan")[0]
    route = [[p["x"], p["y"]] for p in by_id[-1]["route"]["lines"][0]["points"]]
    np.testing.assert_allclose(route, plan["waypoints"])
    late_ids = {e["id"]: e for e in _messages(late, scene.STATIC_TOPIC)[0]["entities"]}
    assert "route" in late_ids and late_ids["route"]["lines"][0]["points"] == \
        by_id[-1]["route"]["lines"][0]["points"]
    live = _messages(events, scene.LIVE_TOPIC)
    assert all(u["entities"][0]["id"] == "bucket" for u in live)

    # the log: the same scene topics, decoded with the schema the file holds, drawing
    # the field that was planned in (the /plan record's) and the planned route
    path = d.log_paths()[0]
    logged = _read_scene(path)
    static = logged[scene.STATIC_TOPIC]
    assert len(static) == 3                # the start, the plan, the new field
    log = read_log(path, {"/plan", "/state"})
    plans = [m.data for m in log.messages if m.topic == "/plan"]
    assert len(plans) == 1
    planned_in = plans[0]["field"]
    last = {e.id: e for e in static[-1].entities}       # the field request's
    assert set(last) == {"bounds", "obstacles"}          # no route on the new field
    box = last["obstacles"].cubes
    assert len(box) == 1 and (box[0].pose.position.x, box[0].pose.position.y) == (4, 27)
    final = {e.id: e for e in static[-2].entities}       # the plan's
    got = sorted([c.pose.position.x - c.size.x / 2, c.pose.position.y - c.size.y / 2,
                  c.pose.position.x + c.size.x / 2, c.pose.position.y + c.size.y / 2]
                 for c in final["obstacles"].cubes)
    want = sorted([*o["min"], *o["max"]] for o in planned_in["obstacles"])
    np.testing.assert_allclose(got, want)
    np.testing.assert_allclose([[p.x, p.y] for p in final["route"].lines[0].points],
                               plans[0]["waypoints"])
    b = planned_in["bounds"]
    assert {(p.x, p.y) for p in final["bounds"].lines[0].points} == \
        {(b[0], b[1]), (b[2], b[1]), (b[2], b[3]), (b[0], b[3])}
    # every plot of the shipped layout finds a number in the recorded run
    full = read_log(path)
    by: dict[str, list[dict]] = {}
    for m in full.messages:
        by.setdefault(m.topic, []).append(m.data)
    for p in _plot_paths():
        v = resolve(p, by)
        if p == "/state.plane[2]":          # 3D fields only
            assert v is None
        elif p == "/state.mode":
            assert v in ("idle", "moving", "arrived")
        else:
            assert isinstance(v, (int, float)), (p, v)
    # the live scene follows the logged positions: the bucket is where a state put it
    lives = logged[scene.LIVE_TOPIC]
    assert len(lives) > 10
    planes = np.array([m.data["plane"] for m in log.messages if m.topic == "/state"])
    buckets = np.array([[e.spheres[0].pose.position.x, e.spheres[0].pose.position.y]
                        for u in lives for e in u.entities if e.id == "bucket"])
    dist = np.min(np.linalg.norm(buckets[:, None, :] - planes[None, :, :], axis=2), axis=1)
    assert np.all(dist < 1e-9)


@pytest.mark.slow
@pytest.mark.e2e
def test_without_a_server_the_scene_is_still_logged(tmp_path):
    from shovel.daemon.spawn import DaemonProcess

    d = DaemonProcess(tmp_path, foxglove="0")
    with d:
        _wait_until(lambda: len(d.log_paths()) == 1, 10, "the log")
        time.sleep(1.0)
    assert "no Foxglove server (the scene is logged)" in d.stderr()
    logged = _read_scene(d.log_paths()[0])
    assert len(logged[scene.STATIC_TOPIC]) == 1 and len(logged[scene.LIVE_TOPIC]) >= 3


@pytest.mark.slow
@pytest.mark.e2e
def test_a_taken_foxglove_port_is_one_line_and_exit_2(tmp_path):
    from shovel.daemon.spawn import free_endpoint

    squatter = socket.socket()
    squatter.bind(("127.0.0.1", 0))
    squatter.listen()
    port = squatter.getsockname()[1]
    try:
        out = subprocess.run(SHOVEL + ["run", "--listen", free_endpoint(), "--log-dir",
                                       str(tmp_path), "--foxglove", f"127.0.0.1:{port}"],
                             capture_output=True, text=True, timeout=60)
    finally:
        squatter.close()
    assert out.returncode == 2, out
    lines = [line for line in out.stderr.splitlines() if "listen_failed" in line]
    assert lines == [f"shovel run: listen_failed: cannot serve Foxglove on 127.0.0.1:{port}: "
                     f"Address already in use (errno 98; another process holds it (another "
                     f"`shovel run`, a Foxglove bridge?)); set [viz] listen or `shovel run "
                     f"--foxglove HOST:PORT` (0: no server)"], out.stderr
    assert "Traceback" not in out.stderr
    bad = subprocess.run(SHOVEL + ["run", "--foxglove", "example.com:80", "--log-dir",
                                   str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--foxglove listen must be HOST:PORT" in bad.stderr


def test_an_error_on_the_viz_thread_is_logged_and_the_thread_goes_on():
    logged: list[tuple[str, bytes]] = []
    v = Viz(None, log=lambda topic, data, t: logged.append((topic, data)) or True,
            scene_rate=100.0)
    v.start()
    try:
        v.tap("/state", b"not json", 0)
        _wait_until(lambda: v.errors >= 1, 5, "the error")
        v.tap("/state", json.dumps({"plane": [1.0, 2.0], "reference": [],
                                    "predicted": []}).encode(), 0)
        _wait_until(lambda: any(t == scene.LIVE_TOPIC for t, _ in logged), 5,
                    "a live scene after the error")
    finally:
        v.close()
    events = [json.loads(d) for t, d in logged if t == "/log"]
    assert events[0]["event"] == "viz_error" and events[0]["errors"] == 1
    assert "JSONDecodeError" in events[0]["error"]


def test_the_scene_is_logged_again_on_each_new_field_and_plan():
    logged: list[tuple[str, bytes]] = []
    v = Viz(None, log=lambda topic, data, t: logged.append((topic, data)) or True)
    v.start()
    try:
        v.set_field(FIELD)
        _wait_until(lambda: len(logged) == 1, 5, "the first scene")
        plan = {"waypoints": [[1, 16], [5, 24], [2, 44]], "length": 30.0, "segments": []}
        v.set_plan(plan, FIELD, [2, 44])
        _wait_until(lambda: len(logged) == 2, 5, "the plan's scene")
        v.set_field(load_field("one-block"))
        _wait_until(lambda: len(logged) == 3, 5, "the new field's scene")
        time.sleep(0.2)
    finally:
        v.close()
    assert [t for t, _ in logged] == [scene.STATIC_TOPIC] * 3   # nothing re-sent unasked
    first, planned, other = (_entities(decode_scene(d)) for _, d in logged)
    assert "route" not in first and len(first["obstacles"].cubes) == FIELD.n
    assert [[p.x, p.y] for p in planned["route"].lines[0].points] == plan["waypoints"]
    assert "route" not in other and len(other["obstacles"].cubes) == 1
