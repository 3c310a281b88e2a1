"""The Zenoh side of the daemon and of its clients (keys of docs/reference.md, rig ``R``).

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

The loop never waits on the network, and its cost does not grow with the watchers: the
loop hands each state to a publisher thread (the newest wins; one the thread had no time
to put is counted as skipped), which puts it with ``CongestionControl.DROP`` (a congested
link loses a state sample, never a cycle). A put costs ~2-7 µs per subscribed session,
outside the interpreter lock (``bench/soak.py --scenario fanout``). Requests are taken off
Zenoh's threads at once: the callback refuses a payload over ``max_request_bytes`` by its
length, before it is copied, and otherwise only puts the query in a bounded per-key queue
(a full queue is answered "busy" on the spot); a worker thread per key decodes, validates
and answers it, so a slow goal (it is planned before it is accepted) never delays a
``stop``. Fault records go out at once, at high priority, put by the loop before the state
of the same cycle.

Transport limits (:class:`TransportLimits`, docs/security.md): every session the daemon
or a client opens without a Zenoh file gets a message size, accept and session limits
that fit a rig (Zenoh's own defaults are 1 GiB messages, 100 pending handshakes for 10 s
and 1000 sessions); the shipped files of ``config/zenoh/`` set the same keys. Zenoh has no
limit per user: :class:`SessionCap` is the daemon's, on top.
"""

from __future__ import annotations

import ipaddress
import json
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

from shovel.config.errors import BusError, ListenFailed, NameTaken, NoDaemon

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: the queryables of the daemon, one worker each
REQUEST_KINDS = ("goal", "field", "cmd", "sim")
#: how long a rig waits for a token under its own name to go before it refuses to start
#: (:meth:`DaemonBus.check_name`): past Zenoh's link lease (``transport/link/tx/lease``,
#: 10 s), after which a session cut off without closing is gone
NAME_WAIT = 11.0
#: largest request payload decoded (a hostile request is refused before parsing); the
#: default of ``[limits] max_request_bytes``
MAX_REQUEST_BYTES = 256 * 1024


@dataclass(frozen=True)
class Keys:
    """The key expressions of rig ``rig``."""

    rig: str

    def __getattr__(self, name: str) -> str:  # state, goal, field, cmd, fault, alive, sim
        if name.startswith("_"):
            raise AttributeError(name)
        return f"shovel/{self.rig}/{name}"


#: what a request's fragments carry on top of its payload (key, headers), in the check of
#: ``max_message_bytes`` against ``[limits] max_request_bytes``
MESSAGE_HEADROOM = 64 * 1024


@dataclass(frozen=True)
class TransportLimits:
    """Zenoh's transport limits, by their keys in Zenoh's ``DEFAULT_CONFIG.json5`` (1.x):
    the defaults here fit a rig (a handful of operators and watchers on a LAN)."""

    max_message_bytes: int = 1024 * 1024
    """``transport/link/rx/max_message_size``: a larger (fragmented) message is dropped
    by Zenoh before it is reassembled (Zenoh's default: 1 GiB)"""
    accept_timeout_ms: int = 2000
    """``transport/unicast/accept_timeout``: a connection that has not finished its
    handshake (and login) in this time is closed (Zenoh's default: 10 s)"""
    accept_pending: int = 256
    """``transport/unicast/accept_pending``: connections in their handshake at once; more
    are closed at once (Zenoh's default: 100). Many and short (``accept_timeout``): a
    flood of handshakes that keeps new sessions out must open ``accept_pending /
    accept_timeout`` = 128 a second"""
    max_sessions: int = 32
    """``transport/unicast/max_sessions``: sessions at once (Zenoh's default: 1000)"""
    max_links: int = 1
    """``transport/unicast/max_links``: links per session (Zenoh's default: 1)"""
    shared_memory: bool = False
    """``transport/shared_memory/enabled``: off, or a client on the same machine hands
    over a payload of any size in shared memory, past ``max_message_size`` (Zenoh's
    default: on)"""

    KEYS = {"max_message_bytes": "transport/link/rx/max_message_size",
            "accept_timeout_ms": "transport/unicast/accept_timeout",
            "accept_pending": "transport/unicast/accept_pending",
            "max_sessions": "transport/unicast/max_sessions",
            "max_links": "transport/unicast/max_links",
            "shared_memory": "transport/shared_memory/enabled"}

    def apply(self, cfg) -> None:
        """Set every limit in the Zenoh config ``cfg``."""
        for f in fields(self):
            cfg.insert_json5(self.KEYS[f.name], json.dumps(getattr(self, f.name)))

    @classmethod
    def of(cls, cfg) -> TransportLimits:
        """The limits in force in the Zenoh config ``cfg``."""
        return cls(**{f.name: json.loads(cfg.get_json(cls.KEYS[f.name])) for f in fields(cls)})

    def line(self) -> str:
        return (f"messages <= {self.max_message_bytes / 1024:g} KiB, handshakes <= "
                f"{self.accept_pending} for {self.accept_timeout_ms / 1000:g} s, sessions <= "
                f"{self.max_sessions}, shared memory {'on' if self.shared_memory else 'off'}")


DEFAULT_LIMITS = TransportLimits()


def zenoh_config(listen: Sequence[str] | None = (), connect: Sequence[str] | None = (),
                 mode: str = "peer", file: str | None = None,
                 limits: TransportLimits | None = DEFAULT_LIMITS):
    """A Zenoh config with multicast and gossip scouting off.

    Without ``file``: the given endpoints only, in ``mode``, with ``limits``. With ``file``
    (a Zenoh JSON5 configuration, e.g. TLS and access control of ``config/zenoh/``): that
    file, its mode, endpoints and limits, with ``listen``/``connect`` replacing its
    endpoints where given (not None or empty). Scouting stays off either way.
    """
    import zenoh

    for what, endpoints in (("listen", listen), ("connect", connect)):
        for ep in endpoints or ():
            if not isinstance(ep, str) or not _ENDPOINT.fullmatch(ep):
                raise BusError(f"{what} endpoint {ep!r} is not PROTOCOL/ADDRESS "
                               f"(e.g. tcp/127.0.0.1:7447)")
    try:
        if file is not None:
            cfg = zenoh.Config.from_file(str(file))
        else:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", json.dumps(mode))
            if limits is not None:
                limits.apply(cfg)
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "false")
        if file is None or listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
        if file is None or connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    except Exception as e:  # zenoh raises ZError for a malformed file, endpoint or mode
        raise BusError(f"invalid Zenoh configuration{f' {file}' if file else ''}: "
                       f"{_zenoh_reason(e)}") from None
    return cfg


#: a Zenoh endpoint's shape, ``PROTOCOL/ADDRESS[?metadata][#config]`` (its own check
#: follows; this one is for a one-line message naming the endpoint)
_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+")


def _zenoh_reason(e: Exception) -> str:
    """Zenoh's error text without its Rust source locations and debug wrapping."""
    text = str(e)
    m = re.search(r'msg: "(.*?)"', text)
    if m:
        text = m.group(1)
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text).strip()


def _endpoints(cfg, which: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints of a Zenoh config (a list, or per mode)."""
    eps = json.loads(cfg.get_json(f"{which}/endpoints"))
    if isinstance(eps, dict):
        mode = json.loads(cfg.get_json("mode")) or "peer"
        eps = eps.get(mode, [])
    return list(eps or [])


_LISTEN_HINTS = {98: "another process holds it (another `shovel run`?)",
                 99: "it is not an address of this machine",
                 13: "a port below 1024 needs CAP_NET_BIND_SERVICE"}


def listen_failure(text: str, listen: Sequence[str] | None) -> ListenFailed | None:
    """Zenoh's error for a listener it could not open, as one line (None if it is not
    one): ``cannot listen on tcp/127.0.0.1:7447: Address already in use (errno 98; ...)``."""
    if "listener" not in text.lower():
        return None
    m = re.search(r"os error (\d+)", text)
    errno = int(m.group(1)) if m else None
    where = re.search(r"bound to (\S+?):? \[", text) or re.search(r"bound to (\S+)", text)
    endpoint = where.group(1).rstrip(":") if where else ", ".join(listen or []) or "?"
    why = os.strerror(errno) if errno else text.split("\n")[0][:200]
    hint = f"; {_LISTEN_HINTS[errno]}" if errno in _LISTEN_HINTS else ""
    return ListenFailed(f"cannot listen on {endpoint}: {why}"
                        + (f" (errno {errno}{hint})" if errno else ""), errno)


def open_session(listen: Sequence[str] | None = (), connect: Sequence[str] | None = (),
                 mode: str = "peer", file: str | None = None,
                 limits: TransportLimits | None = DEFAULT_LIMITS):
    return open_config(zenoh_config(listen, connect, mode, file, limits), listen, connect,
                       file)


def open_config(cfg, listen: Sequence[str] | None = (), connect: Sequence[str] | None = (),
                file: str | None = None):
    """``zenoh.open(cfg)``, its failure a :class:`~shovel.config.errors.BusError` (a
    :class:`~shovel.config.errors.ListenFailed` in one line for a listener)."""
    import zenoh

    try:
        return zenoh.open(cfg)
    except Exception as e:
        failed = listen_failure(str(e), listen)
        if failed is not None:
            raise failed from None
        where = ", ".join(list(listen or []) + list(connect or [])) or (file or "no endpoint")
        raise BusError(f"cannot open a Zenoh session on {where}: {_zenoh_reason(e)}") from None


# -- sessions per user ---------------------------------------------------------------------

def _locator_address(locator: str) -> tuple[ipaddress._BaseAddress, int] | None:
    """``tcp/127.0.0.1:7447`` (or ``tls/[::1]:7447#iface=lo``) as (address, port)."""
    addr = locator.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    host, _, port = addr.rpartition(":")
    try:
        ip = ipaddress.ip_address(host.strip("[]").split("%", 1)[0])
        return (getattr(ip, "ipv4_mapped", None) or ip, int(port))
    except ValueError:
        return None


def _sock_address(addr) -> tuple[ipaddress._BaseAddress, int] | None:
    try:
        ip = ipaddress.ip_address(addr[0].split("%", 1)[0])
        return (getattr(ip, "ipv4_mapped", None) or ip, int(addr[1]))
    except (ValueError, TypeError, IndexError):
        return None


def shutdown_socket(local: str, remote: str) -> bool:
    """Shut down (both ways) this process's TCP socket from ``local`` to ``remote``
    (Zenoh locators); Zenoh then closes the session that runs on it. True if found."""
    want = (_locator_address(local), _locator_address(remote))
    if None in want:
        return False
    for name in os.listdir("/proc/self/fd"):
        try:
            dup = os.dup(int(name))
        except (ValueError, OSError):
            continue
        try:
            s = socket.socket(fileno=dup)
        except OSError:  # not a socket
            os.close(dup)
            continue
        try:
            if s.type == socket.SOCK_STREAM and \
                    (_sock_address(s.getsockname()), _sock_address(s.getpeername())) == want:
                s.shutdown(socket.SHUT_RDWR)
                return True
        except OSError:
            pass
        finally:
            s.close()
    return False


class SessionCap:
    """At most ``cap`` sessions per user at once: the daemon's own limit, on top of Zenoh's
    global ``max_sessions`` (Zenoh has none per user).

    A session's user is its link's authentication identifier, or without one its remote
    address. Zenoh (1.10) gives a link one with mutual TLS: the client certificate's common
    name; a ``usrpwd`` login's user name is not exposed, so with ``rig-tls.json5`` (and
    plain TCP) the cap is per client address. A link over the cap has its socket shut down
    (:func:`shutdown_socket`): the session ends, the user's first ``cap`` sessions go on.
    ``on_refused(user, remote)`` is told (the daemon logs it).
    """

    def __init__(self, cap: int, on_refused: Callable[[str, str], None] | None = None) -> None:
        self.cap = int(cap)
        self.on_refused = on_refused
        self.refused = 0
        self._lock = threading.Lock()
        self._links: dict[str, set[tuple[str, str]]] = {}

    @staticmethod
    def user_of(link) -> str:
        who = link.auth_identifier
        if who:
            return str(who)
        addr = _locator_address(str(link.dst))
        return f"address {addr[0]}" if addr else f"address {link.dst}"

    def sessions(self) -> dict[str, int]:
        with self._lock:
            return {u: len(k) for u, k in self._links.items() if k}

    def on_event(self, event) -> None:
        """A Zenoh link event (``declare_link_events_listener``)."""
        import zenoh

        link = event.link
        key = (str(link.src), str(link.dst))
        user = self.user_of(link)
        with self._lock:
            links = self._links.setdefault(user, set())
            if event.kind == zenoh.SampleKind.DELETE:
                links.discard(key)
                return
            if len(links) < self.cap:
                links.add(key)
                return
            self.refused += 1
        shutdown_socket(*key)
        if self.on_refused is not None:
            self.on_refused(user, key[1])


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
                 on_oversized: Callable[[str, int, dict], None] | None = None,
                 limits: TransportLimits = DEFAULT_LIMITS,
                 max_sessions_per_user: int = 0,
                 on_session_refused: Callable[[str, str], None] | None = None) -> None:
        self.keys = Keys(rig)
        self.handler = handler
        self.on_oversized = on_oversized
        self.limits = limits   # without a Zenoh file; with one, the file's (after open())
        self.session_cap = SessionCap(max_sessions_per_user, on_session_refused) \
            if max_sessions_per_user > 0 else None
        self.listen, self.connect, self.mode = list(listen or []), list(connect or []), mode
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
        self.state_skipped = 0     # states replaced by a newer one before they went out
        self._state_next: bytes | None = None
        self._state_ready = threading.Event()
        self._state_lock = threading.Lock()

    def open(self) -> None:
        import zenoh

        cfg = zenoh_config(self.listen, self.connect, self.mode, self.zenoh_file, self.limits)
        self.limits = TransportLimits.of(cfg)
        need = self.max_request_bytes + MESSAGE_HEADROOM
        if self.limits.max_message_bytes < need:
            raise BusError(f"the Zenoh message size limit ({self.limits.max_message_bytes} "
                           f"bytes, transport/link/rx/max_message_size"
                           f"{f' of {self.zenoh_file}' if self.zenoh_file else ''}) is "
                           f"below [limits] max_request_bytes + {MESSAGE_HEADROOM} = {need}: "
                           f"requests that size would be dropped unanswered")
        self.check_name()   # NameTaken if another rig is alive under this name
        self._session = open_config(cfg, self.listen, self.connect, self.zenoh_file)
        s = self._session
        self._running = True
        if self.session_cap is not None:
            self._entities.append(s.info.declare_link_events_listener(
                self.session_cap.on_event, history=True))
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
        t = threading.Thread(target=self._publish_states, name="bus-state", daemon=True)
        t.start()
        self._threads.append(t)

    def check_name(self, timeout: float = 1.0, wait: float | None = None) -> bool:
        """Before the rig's own session opens: is another rig alive under this name where
        it connects (a fleet's router)? :class:`~shovel.config.errors.NameTaken` if it
        still is after ``wait`` seconds (default :data:`NAME_WAIT`: longer than Zenoh's
        link lease, so that this rig's own previous session, cut off without closing, has
        timed out by then). Asked by a short client session with the rig's own endpoints
        and credentials (a peer behind a router does not see the other peers' tokens; a
        client does). False if nothing could be asked (no connect endpoint, the router not
        up: the rig starts, and Zenoh connects it when the router is there)."""
        import time

        import zenoh

        cfg = zenoh_config(None, self.connect, "client", self.zenoh_file, self.limits)
        if not _endpoints(cfg, "connect"):
            return False
        cfg.insert_json5("mode", json.dumps("client"))
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("connect/timeout_ms", "0")
        try:
            s = zenoh.open(cfg)
        except Exception:
            return False
        deadline = time.monotonic() + (NAME_WAIT if wait is None else wait)
        try:
            while True:
                try:
                    taken = any(r.ok is not None for r in
                                s.liveliness().get(self.keys.alive, timeout=timeout))
                except Exception:
                    return False
                if not taken:
                    return True
                if time.monotonic() >= deadline:
                    break
                time.sleep(0.5)
        finally:
            try:
                s.close()
            except Exception:
                pass
        where = ", ".join(_endpoints(cfg, "connect"))
        raise NameTaken(f"another rig is alive as {self.keys.rig!r} at {where} "
                        f"({self.keys.alive}): give this one another --rig name")

    # -- publications (called from the loop) -------------------------------------------
    def publish_state(self, payload: bytes) -> bool:
        """Hand one state sample to the publisher thread; never blocks, costs the same
        whatever the number of watchers (the newest sample wins)."""
        with self._state_lock:
            if self._state_next is not None:
                self.state_skipped += 1
            self._state_next = payload
        self._state_ready.set()
        return True

    def _publish_states(self) -> None:
        """The publisher thread: puts the newest state (a congested link drops it)."""
        while self._running:
            self._state_ready.wait(0.5)
            self._state_ready.clear()
            with self._state_lock:
                payload, self._state_next = self._state_next, None
            if payload is None or not self._running:
                continue
            try:
                self._state_pub.put(payload)
            except Exception:
                self.state_errors += 1
                continue
            self.state_published += 1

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
                q.put_nowait((time.monotonic_ns(), query))
            except queue.Full:
                self.busy_rejections += 1
                self._reply(query, {"accepted": False, "error": "busy",
                                    "reason": f"busy: {q.qsize()} {kind} requests waiting"})
        return on_query

    def current_arrival(self) -> int | None:
        """When the request this (worker) thread is answering arrived (``time.monotonic_ns``
        on Zenoh's thread, before it waited in the queue); None on any other thread."""
        return getattr(self._served, "arrived", None)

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
            item = q.get()
            if item is None:
                return
            arrived, query = item
            self.requests += 1
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                self._served.payload, self._served.arrived = payload, arrived
                reply = self.handler(kind, payload)
            except Exception as e:  # a bug or a hostile request: answer, keep serving
                reply = {"accepted": False, "error": "internal",
                         "reason": f"internal error: {type(e).__name__}: {e}"}
            finally:
                self._served.payload = self._served.arrived = None
            self._reply(query, reply)

    def close(self) -> None:
        self._running = False
        self._state_ready.set()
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
        t0 = time.monotonic()
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    return {"accepted": False, "reason": "undecodable reply"}
        where = ", ".join(self.connect) or "the configured endpoints"
        if time.monotonic() - t0 < 0.9 * timeout:  # no queryable at all: a wrong --rig
            rigs = self.rigs()
            there = (f"the rig(s) there: {', '.join(rigs)}" if rigs else
                     "no rig announces itself there")
            raise NoDaemon(f"nothing serves {key} at {where}: no rig named "
                           f"{self.keys.rig!r} ({there}; choose one with --rig)")
        raise NoDaemon(f"no daemon answered on {key} at {where} within {timeout:g} s (is "
                       f"`shovel run` running with this --rig and endpoint?)")

    def rigs(self, timeout: float = 1.0) -> list[str]:
        """The names of the rigs whose liveliness token (``shovel/R/alive``) is visible."""
        try:
            replies = self.session.liveliness().get("shovel/*/alive", timeout=timeout)
            keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        except Exception:  # a hint for a message only
            return []
        return sorted({k.split("/")[1] for k in keys if k.count("/") == 2})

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

    # -- every rig (a fleet behind a router: shovel watch --all) ---------------------------
    def subscribe_all(self, kind: str, callback: Callable[[str, dict], None]):
        """Call ``callback(rig, decoded JSON)`` for each sample on ``shovel/*/kind``."""
        from shovel.daemon.fleet import rig_of

        def on_sample(sample) -> None:
            rig = rig_of(str(sample.key_expr))
            if rig is None:
                return
            try:
                callback(rig, json.loads(sample.payload.to_bytes()))
            except ValueError:
                pass
        return self.session.declare_subscriber(f"shovel/*/{kind}", on_sample)

    def watch_alive(self, on_alive: Callable[[str], None], on_gone: Callable[[str], None]):
        """Follow every rig's liveliness token ``shovel/*/alive``: ``on_alive(rig)`` for
        each one there now and each that appears, ``on_gone(rig)`` when one goes."""
        import zenoh

        from shovel.daemon.fleet import rig_of

        def on_token(sample) -> None:
            rig = rig_of(str(sample.key_expr))
            if rig is None:
                return
            (on_gone if sample.kind == zenoh.SampleKind.DELETE else on_alive)(rig)
        return self.session.liveliness().declare_subscriber("shovel/*/alive", on_token,
                                                            history=True)

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:
            pass

    def __enter__(self) -> BusClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
