"""The Zenoh side of the daemon and of its clients (keys of DESIGN.md, rig ``R``).

=====================  ================  ==============================================
key                    kind              payload
=====================  ================  ==============================================
``shovel/R/state``     publication       the loop's state, JSON, every cycle
``shovel/R/goal``      queryable         ``{"target": [x, y], "field"?, "radius"?}``
``shovel/R/field``     queryable         an inline field object
``shovel/R/cmd``       queryable         ``{"cmd": "stop" | "hold" | "reset"}``
``shovel/R/fault``     publication       JSON fault records
``shovel/R/alive``     liveliness token
``shovel/R/sim``       queryable         loopback rig only: fault injection for tests
=====================  ================  ==============================================

Every queryable reply is JSON ``{"accepted": bool, "reason": str, ...}``.

The loop never waits on the network. The state goes out with ``CongestionControl.DROP``
(a congested link loses a state sample, never a cycle; ``bench/loop.py`` measures the
call). Requests are taken off Zenoh's threads at once: the callback only puts the query
in a bounded per-key queue (a full queue is answered "busy" on the spot) and a worker
thread per key decodes, validates and answers it, so a slow goal (it is planned before
it is accepted) never delays a ``stop``. Fault records go out
at once, at high priority, put by the loop before the state of the same cycle.
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from shovel.config.errors import BusError, NoDaemon

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: the queryables of the daemon, one worker each
REQUEST_KINDS = ("goal", "field", "cmd", "sim")
#: largest request payload decoded (a hostile request is refused before parsing)
MAX_REQUEST_BYTES = 4 * 1024 * 1024


@dataclass(frozen=True)
class Keys:
    """The key expressions of rig ``rig``."""

    rig: str

    def __getattr__(self, name: str) -> str:  # state, goal, field, cmd, fault, alive, sim
        if name.startswith("_"):
            raise AttributeError(name)
        return f"shovel/{self.rig}/{name}"


def zenoh_config(listen: Sequence[str] | None = (), connect: Sequence[str] | None = (),
                 mode: str = "peer", file: str | None = None):
    """A Zenoh config with multicast and gossip scouting off.

    Without ``file``: the given endpoints only, in ``mode``. With ``file`` (a Zenoh
    JSON5 configuration, e.g. TLS and access control of ``config/zenoh/``): that file,
    its mode and endpoints, with ``listen``/``connect`` replacing its endpoints where
    given (not None or empty). Scouting stays off either way.
    """
    import zenoh

    try:
        if file is not None:
            cfg = zenoh.Config.from_file(str(file))
        else:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "false")
        if file is None or listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
        if file is None or connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    except Exception as e:  # zenoh raises ZError for a malformed file, endpoint or mode
        raise BusError(f"invalid Zenoh configuration{f' {file}' if file else ''}: {e}") \
            from None
    return cfg


def open_session(listen: Sequence[str] | None = (), connect: Sequence[str] | None = (),
                 mode: str = "peer", file: str | None = None):
    import zenoh

    cfg = zenoh_config(listen, connect, mode, file)
    try:
        return zenoh.open(cfg)
    except Exception as e:
        where = ", ".join(list(listen or []) + list(connect or [])) or (file or "no endpoint")
        raise BusError(f"cannot open a Zenoh session on {where}: {e}") from None


def json_depth(obj) -> int:
    """Nesting depth of decoded JSON (a scalar is 0), without recursion."""
    depth, stack = 0, [(obj, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            v = list(v.values())
        if isinstance(v, list):
            depth = max(depth, d)
            stack.extend((x, d + 1) for x in v if isinstance(x, (dict, list)))
    return depth


def decode_json(payload: bytes, limit: int = MAX_REQUEST_BYTES, max_depth: int = 16):
    """Decode a request; ValueError with a reason for anything that is not sane JSON
    (too large, not UTF-8, NaN/Infinity, nested deeper than ``max_depth``)."""
    if len(payload) > limit:
        raise ValueError(f"request of {len(payload)} bytes exceeds {limit}")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"request is not UTF-8 ({e.reason} at byte {e.start})") from None

    def reject(name: str):
        raise ValueError(f"{name} is not a valid JSON number")

    try:
        obj = json.loads(text, parse_constant=reject)
    except json.JSONDecodeError as e:
        raise ValueError(f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    if json_depth(obj) > max_depth:
        raise ValueError(f"JSON nested deeper than {max_depth} levels")
    return obj


RequestHandler = Callable[[str, bytes], dict]


class DaemonBus:
    """The daemon's Zenoh session: state and fault publishers, queryables, liveliness.

    ``handler(kind, payload) -> reply`` answers the queryable ``kind`` (one of
    :data:`REQUEST_KINDS` that the daemon serves); it runs on that kind's worker thread
    and any exception it raises becomes a rejected reply, never a dead worker. A payload
    over ``max_request_bytes`` is refused on Zenoh's thread before it is copied or queued,
    and ``on_oversized(kind, size, reply)`` is told.
    """

    def __init__(self, rig: str, handler: RequestHandler, *,
                 listen: Sequence[str] = (DEFAULT_ENDPOINT,), connect: Sequence[str] = (),
                 mode: str = "peer",
                 kinds: Sequence[str] = ("goal", "field", "cmd"), queue_size: int = 8,
                 max_request_bytes: int = MAX_REQUEST_BYTES,
                 zenoh_file: str | None = None,
                 on_oversized: Callable[[str, int, dict], None] | None = None) -> None:
        self.keys = Keys(rig)
        self.handler = handler
        self.on_oversized = on_oversized
        self.listen, self.connect, self.mode = list(listen), list(connect), mode
        self.kinds = tuple(kinds)
        self.queue_size = queue_size
        self.max_request_bytes = max_request_bytes
        self.zenoh_file = zenoh_file
        self.state_published = 0
        self.state_errors = 0
        self.requests = 0
        self.busy_rejections = 0
        self._session = None
        self._threads: list[threading.Thread] = []
        self._queues: dict[str, queue.Queue] = {}
        self._entities: list = []
        self._running = False
        self._served = threading.local()   # the payload a worker thread is answering
        self.oversized = 0

    def open(self) -> None:
        import zenoh

        self._session = open_session(self.listen, self.connect, self.mode, self.zenoh_file)
        s = self._session
        self._running = True
        self._state_pub = s.declare_publisher(
            self.keys.state, encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._fault_pub = s.declare_publisher(
            self.keys.fault, encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE, priority=zenoh.Priority.INTERACTIVE_HIGH,
            express=True)
        for kind in self.kinds:
            q: queue.Queue = queue.Queue(maxsize=self.queue_size)
            self._queues[kind] = q
            t = threading.Thread(target=self._serve, args=(kind, q), name=f"bus-{kind}",
                                 daemon=True)
            t.start()
            self._threads.append(t)
            self._entities.append(s.declare_queryable(getattr(self.keys, kind),
                                                      self._enqueue(kind, q)))
        self._token = s.liveliness().declare_token(self.keys.alive)

    # -- publications (called from the loop) -------------------------------------------
    def publish_state(self, payload: bytes) -> bool:
        """Put one state sample; never blocks (a congested link drops the sample)."""
        try:
            self._state_pub.put(payload)
        except Exception:
            self.state_errors += 1
            return False
        self.state_published += 1
        return True

    def publish_fault(self, payload: bytes) -> bool:
        """Put a fault record at once, at high priority, ahead of the cycle's state sample
        (the same cycle's state says ``fault`` too); never blocks."""
        try:
            self._fault_pub.put(payload)
        except Exception:
            return False
        return True

    # -- requests ----------------------------------------------------------------------
    def _enqueue(self, kind: str, q: queue.Queue) -> Callable:
        limit = self.max_request_bytes

        def on_query(query) -> None:
            # the size is known without copying the payload out of Zenoh's buffers: an
            # oversized one is refused here, on Zenoh's thread, never queued nor copied
            size = len(query.payload) if query.payload is not None else 0
            if size > limit:
                self.oversized += 1
                reply = {"accepted": False, "error": "invalid_request",
                         "reason": f"request of {size} bytes exceeds {limit}"}
                self._reply(query, reply)
                if self.on_oversized is not None:
                    try:
                        self.on_oversized(kind, size, reply)
                    except Exception:
                        pass  # the reply went out; the record is the logger's business
                return
            try:
                q.put_nowait(query)
            except queue.Full:
                self.busy_rejections += 1
                self._reply(query, {"accepted": False, "error": "busy",
                                    "reason": f"busy: {q.qsize()} {kind} requests waiting"})
        return on_query

    def current_payload(self) -> bytes | None:
        """The payload of the request this (worker) thread is answering, as it came in
        (the logger digests a refused one); None on any other thread."""
        return getattr(self._served, "payload", None)

    def _reply(self, query, reply: dict) -> None:
        from shovel.daemon.jsonio import dumps

        try:
            query.reply(query.key_expr, dumps(reply).encode())
        except Exception:
            pass  # the client went away; nothing to tell it
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _serve(self, kind: str, q: queue.Queue) -> None:
        while True:
            query = q.get()
            if query is None:
                return
            self.requests += 1
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                self._served.payload = payload
                reply = self.handler(kind, payload)
            except Exception as e:  # a bug or a hostile request: answer, keep serving
                reply = {"accepted": False, "error": "internal",
                         "reason": f"internal error: {type(e).__name__}: {e}"}
            finally:
                self._served.payload = None
            self._reply(query, reply)

    def close(self) -> None:
        self._running = False
        for q in self._queues.values():
            try:
                q.put_nowait(None)
            except queue.Full:
                pass
        for t in self._threads:
            t.join(timeout=1.0)
        if self._session is not None:
            try:
                self._session.close()
            except Exception:
                pass
            self._session = None


class BusClient:
    """A client session for the ``shovel`` commands (``--connect``, ``--rig``)."""

    def __init__(self, rig: str = "rt100", connect: Sequence[str] | None = (DEFAULT_ENDPOINT,),
                 zenoh_file: str | None = None) -> None:
        self.keys = Keys(rig)
        self.connect = list(connect or [])
        try:
            self.session = open_session(None, self.connect, "client", zenoh_file)
        except BusError as e:
            if "Unable to connect" not in e.message:
                raise
            where = ", ".join(self.connect) or f"the endpoints of {zenoh_file}"
            raise NoDaemon(f"no daemon reachable at {where} (is `shovel run` running "
                           f"there?): {e.message}") from None

    def query(self, kind: str, request: dict | bytes, timeout: float = 10.0) -> dict:
        """Ask the daemon's queryable ``kind``; its JSON reply (NoDaemon if none came)."""
        from shovel.daemon.jsonio import dumps

        payload = request if isinstance(request, bytes) else dumps(request).encode()
        key = getattr(self.keys, kind)
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    return {"accepted": False, "reason": "undecodable reply"}
        raise NoDaemon(f"no daemon answered on {key} at {', '.join(self.connect)} within "
                       f"{timeout:g} s (is `shovel run` running with this --rig and endpoint?)")

    def alive(self, timeout: float = 2.0) -> bool:
        replies = self.session.liveliness().get(self.keys.alive, timeout=timeout)
        return any(r.ok is not None for r in replies)

    def subscribe(self, kind: str, callback: Callable[[dict], None]):
        """Call ``callback(decoded JSON)`` for each sample on ``kind`` (state, fault)."""
        def on_sample(sample) -> None:
            try:
                callback(json.loads(sample.payload.to_bytes()))
            except ValueError:
                pass
        return self.session.declare_subscriber(getattr(self.keys, kind), on_sample)

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:
            pass

    def __enter__(self) -> BusClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
