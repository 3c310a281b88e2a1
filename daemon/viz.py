"""The Foxglove live view: a WebSocket server (``foxglove-sdk``) fed off the loop thread.

The Foxglove app connects to ``ws://HOST:PORT`` (``[viz] listen``, ``shovel run
--foxglove``; default ``127.0.0.1:8765``, the app's own default) and finds, with no set-up:

* the JSON topics of the log, with the same JSON Schemas and bytes (daemon/logger.py):
  ``/state``, ``/command``, ``/timing``, ``/fault``, ``/goal``, ``/plan``, ``/log``;
* the scene (daemon/scene.py) in Foxglove's own ``foxglove.SceneUpdate`` schema: ``/scene``
  (field, bounds, route, turning arcs, goal; sent again on a new field or plan and to each
  client that subscribes) and ``/scene/live`` (bucket, MPC prediction, reference points;
  ``[viz] scene_rate`` a second).

The scene is also written to the MCAP log with the schema and bytes the server sends (one
writer: the daemon's logger, given :func:`scene_schemas`), with or without the server, so
a recorded run opens in Foxglove as the same scene.

It must not disturb the loop. The loop thread's part is what the logger already asked of
it plus one append to a bounded queue per record (:meth:`Viz.tap`, called by the logger's
``log``): the hand-off of the bus's state publisher (daemon/bus.py), without even its
event — the viz thread takes the cycle's records in a batch every :data:`DRAIN` s, and
only an event record (a fault, a goal, a plan) wakes it at once. Everything else
(decoding the state, building and encoding the scene, the sockets) runs on the ``viz``
thread and the SDK's own threads. A client that reads too slowly loses its oldest
messages (``[viz] backlog``), never the daemon's time; a full hand-off queue drops its
oldest record and counts it (:attr:`Viz.dropped`). The server
only publishes: no capability that lets a client send anything is advertised.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from shovel.config.errors import ListenFailed
from shovel.daemon.logger import SCHEMAS, ForeignSchema

#: the log's JSON topics served live, as the log has them
JSON_TOPICS = ("/state", "/command", "/timing", "/fault", "/goal", "/plan", "/log")
_SERVED = frozenset(JSON_TOPICS)
_CYCLE = frozenset({"/state", "/command", "/timing"})
#: what the hand-off queue holds before its oldest record is dropped
QUEUE = 4096
#: seconds between the viz thread's passes over the cycle records (they are sent in a
#: batch: fewer wake-ups, fewer hand-overs of the interpreter lock the loop needs)
DRAIN = 0.05


def scene_schemas() -> dict[str, ForeignSchema]:
    """The scene's topics for the logger: ``foxglove.SceneUpdate`` as the SDK encodes it
    (protobuf, its FileDescriptorSet), the schema its live channel advertises."""
    from foxglove.messages import SceneUpdate

    from shovel.daemon.scene import LIVE_TOPIC, STATIC_TOPIC

    s = SceneUpdate.get_schema()
    fs = ForeignSchema(name=s.name, encoding=s.encoding, data=bytes(s.data),
                       message_encoding=s.encoding)
    return {STATIC_TOPIC: fs, LIVE_TOPIC: fs}


def _listen_failed(host: str, port: int, e: Exception) -> ListenFailed:
    text = str(e)
    m = re.search(r"os error (\d+)", text)
    errno = int(m.group(1)) if m else None
    import os

    why = os.strerror(errno) if errno else text.removeprefix("FoxgloveError: ")[:200]
    hint = {98: "; another process holds it (another `shovel run`, a Foxglove bridge?)",
            99: "; it is not an address of this machine",
            13: "; a port below 1024 needs CAP_NET_BIND_SERVICE"}.get(errno or 0, "")
    return ListenFailed(f"cannot serve Foxglove on {host}:{port}: {why}"
                        + (f" (errno {errno}{hint})" if errno else "")
                        + "; set [viz] listen or `shovel run --foxglove HOST:PORT` "
                          "(0: no server)", errno)


class Viz:
    """The scene producer and, with ``listen``, the Foxglove WebSocket server.

    Parameters
    ----------
    listen
        ``(host, port)`` of the server, or None for none (the scene is still logged).
    log
        ``(topic, bytes, log_time_ns) -> bool``: the MCAP logger's ``log`` (registered
        with :func:`scene_schemas`); None not to log the scene.
    scene_rate
        Live scene updates a second (``[viz] scene_rate``).
    backlog
        Messages queued per client before its oldest is dropped (``[viz] backlog``).
    name
        The server's name, shown by Foxglove.
    """

    def __init__(self, listen: tuple[str, int] | None, *,
                 log: Callable[[str, bytes, int], bool] | None = None,
                 scene_rate: float = 10.0, backlog: int = 256,
                 name: str = "shovel") -> None:
        self.listen = listen
        self.log = log
        self.period = 1.0 / float(scene_rate)
        self.backlog = int(backlog)
        self.name = name
        self.dropped = 0            # records the full hand-off queue lost
        self.sent = 0               # records and scene updates handed to the server
        self.scenes = 0             # static scenes built (a new field or plan)
        self.resent = 0             # ... sent again to a client that subscribed
        self.errors = 0
        self.port: int | None = None
        self._q: deque = deque(maxlen=QUEUE)
        self._wake = threading.Event()
        self._running = False
        self._thread: threading.Thread | None = None
        self._server = None
        self._ctx = None
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()     # the static scene's inputs (request threads)
        self._static: dict = {"field": None, "plan": None, "target": None, "dirty": False}
        self._resend: set[int] = set()    # clients to send the static scene to
        self._state: bytes | None = None  # the newest /state, for the live scene
        self._last_live = -1e9
        self._size = 1.0

    # -- the loop's side (and the logger's) --------------------------------------------
    def tap(self, topic: str, data: bytes, t_ns: int) -> None:
        """A record the logger was given: kept for the server (the newest ``QUEUE``);
        never blocks. The cycle's records wait for the thread's next pass (every
        :data:`DRAIN` s); an event (a fault, a goal, a plan) wakes it at once."""
        if topic == "/state":
            self._state = data
            if self._server is None:
                return
        elif self._server is None or topic not in _SERVED:
            return
        q = self._q
        if len(q) == QUEUE:
            self.dropped += 1
        q.append((topic, data, t_ns))
        if topic not in _CYCLE:
            self._wake.set()

    # -- the request threads' side -----------------------------------------------------
    def set_field(self, field: Any) -> None:
        """A new active field: the static scene is re-drawn without a route."""
        with self._lock:
            self._static.update(field=field, plan=None, target=None, dirty=True)
        self._wake.set()

    def set_plan(self, plan: dict, field: Any, target: Any = None) -> None:
        """An accepted plan (its JSON) in ``field``: the static scene with its route."""
        with self._lock:
            self._static.update(field=field, plan=plan,
                                target=None if target is None else list(target), dirty=True)
        self._wake.set()

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        """Start the server (if any; :class:`ListenFailed` when it cannot listen) and the
        thread."""
        if self.listen is not None:
            self._open_server(*self.listen)
        self._running = True
        self._thread = threading.Thread(target=self._run, name="viz", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running = False
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._server is not None:
            try:
                self._server.stop()
            except Exception:
                pass
            self._server = None

    def line(self) -> str:
        if self._server is None:
            return "no Foxglove server (the scene is logged)"
        import ipaddress

        host = self.listen[0]
        shown = f"[{host}]" if ":" in host else host
        beyond = "" if ipaddress.ip_address(host).is_loopback else \
            " (WARNING: beyond loopback, no authentication: whoever reaches it sees the rig)"
        return f"Foxglove on ws://{shown}:{self.port}{beyond}"

    def _open_server(self, host: str, port: int) -> None:
        import foxglove
        from foxglove.websocket import ServerListener

        from shovel.daemon.scene import STATIC_TOPIC

        viz = self

        class Listener(ServerListener):
            def on_subscribe(self, client, channel) -> None:  # an SDK thread
                if channel.topic == STATIC_TOPIC:
                    with viz._lock:
                        viz._resend.add(int(client.id))
                    viz._wake.set()

        ctx = foxglove.Context()
        for topic in JSON_TOPICS:
            schema = SCHEMAS[topic]
            self._channels[topic] = foxglove.Channel(
                topic, message_encoding="json", context=ctx,
                schema=foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                       data=json.dumps(schema).encode()))
        # the scene's channels with the schema the logger has (scene_schemas), so that
        # the bytes sent are the bytes logged (a typed SceneUpdateChannel would encode
        # each message a second time)
        for topic, fs in scene_schemas().items():
            self._channels[topic] = foxglove.Channel(
                topic, message_encoding=fs.message_encoding, context=ctx,
                schema=foxglove.Schema(name=fs.name, encoding=fs.encoding, data=fs.data))
        try:
            self._server = foxglove.start_server(
                name=self.name, host=host, port=port, context=ctx,
                server_listener=Listener(), message_backlog_size=self.backlog,
                capabilities=[])
        except RuntimeError as e:
            raise _listen_failed(host, port, e) from None
        self._ctx = ctx
        self.port = self._server.port

    # -- the viz thread ----------------------------------------------------------------
    def _run(self) -> None:
        while self._running:
            self._wake.wait(DRAIN)
            self._wake.clear()
            try:
                self._drain()
                self._static_scene()
                self._live_scene()
            except Exception as e:  # a bug here must not end the view, nor touch the loop
                self.errors += 1
                if self.log is not None and self.errors in (1, 10, 100, 1000):
                    self.log("/log", json.dumps(
                        {"event": "viz_error", "errors": self.errors,
                         "error": f"{type(e).__name__}: {e}"[:400]}).encode(),
                        time.time_ns())

    def _drain(self) -> None:
        q = self._q
        while q:
            topic, data, t_ns = q.popleft()
            ch = self._channels.get(topic)
            if ch is not None:
                ch.log(data, log_time=t_ns)
                self.sent += 1

    def _static_scene(self) -> None:
        from shovel.daemon.scene import STATIC_TOPIC, extent, static_scene

        with self._lock:
            st = dict(self._static)
            self._static["dirty"] = False
            resend, self._resend = self._resend, set()
        if not st["dirty"] and not resend:
            return
        t_ns = time.time_ns()
        data = static_scene(st["field"], st["plan"], t_ns, st["target"]).encode()
        ch = self._channels.get(STATIC_TOPIC)
        if st["dirty"]:
            self.scenes += 1
            self._size = extent(st["field"])
            if self.log is not None:
                self.log(STATIC_TOPIC, data, t_ns)
            if ch is not None:
                ch.log(data, log_time=t_ns)
                self.sent += 1
        elif ch is not None:
            for client in resend:      # only to the client(s) that just subscribed
                ch.log(data, log_time=t_ns, sink_id=client)
                self.resent += 1

    def _live_scene(self) -> None:
        from shovel.daemon.scene import LIVE_TOPIC, live_scene

        now = time.monotonic()
        payload = self._state
        if payload is None or now - self._last_live < self.period:
            return
        self._last_live = now
        s = json.loads(payload)
        plane = s.get("plane")
        if not plane:
            return
        t_ns = time.time_ns()
        data = live_scene(plane, s.get("predicted") or None, s.get("reference"), self._size,
                          t_ns).encode()
        if self.log is not None:
            self.log(LIVE_TOPIC, data, t_ns)
        ch = self._channels.get(LIVE_TOPIC)
        if ch is not None:
            ch.log(data, log_time=t_ns)
            self.sent += 1
