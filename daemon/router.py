"""``shovel router``: a Zenoh router in front of a fleet of rigs (docs/daemon.md, "A fleet").

Rigs (``shovel run`` with ``[bus] connect`` or ``--connect``) and their clients (``shovel
goal``/``cmd``/``watch --rig NAME --connect ROUTER``) connect to the router instead of to
each other; each rig keeps its own keys ``shovel/NAME/...`` and its liveliness token
``shovel/NAME/alive``, which is how ``shovel watch --all`` knows who is there.

The router is Zenoh's own: a session opened in ``router`` mode (the eclipse-zenoh Python
wheel carries the whole router; ``zenohd`` is not installable by pip), with the same
configuration style as a rig: the built-in configuration (endpoints, scouting off, the
transport limits of :class:`~shovel.daemon.bus.TransportLimits` with room for a fleet), or
a Zenoh JSON5 file (``config/zenoh/router-tls.json5``: TLS, user/password logins, an
access-control list saying which user may command which rig). Zenoh itself enforces the
file's ACL on every message the router forwards, per session, by the session's login.

What this module adds to Zenoh's router: one line on stderr per session that opens or
closes (who, from where), the cap per user of :class:`~shovel.daemon.bus.SessionCap`, a
clean stop on SIGTERM/SIGINT, and sd_notify for ``systemd/shovel-router.service``.
Nothing here touches a rig's loop: a rig whose router goes away keeps running, safe, and
reconnects when it returns (Zenoh retries the rig's ``connect`` endpoints;
``tests/test_fleet.py``).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import replace

from shovel.daemon.bus import (
    DEFAULT_LIMITS,
    SessionCap,
    TransportLimits,
    open_config,
    zenoh_config,
)

#: where the router listens without ``--listen`` or a file (Zenoh's own port: a rig on the
#: same machine then listens elsewhere, or not at all)
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
#: a router carries every rig's sessions and every operator's: more than one rig takes
ROUTER_LIMITS = replace(DEFAULT_LIMITS, max_sessions=256)
#: sessions one user (certificate CN, else client address) may hold at the router
ROUTER_SESSIONS_PER_USER = 16


def _say(msg: str) -> None:
    print(f"shovel router: {msg}", file=sys.stderr, flush=True)


class Router:
    """A Zenoh session in router mode on ``listen`` (and ``connect``, other routers).

    With ``file`` (a Zenoh JSON5 file whose ``mode`` must be ``router``) its endpoints,
    limits, TLS, logins and ACL; ``listen``/``connect`` replace its endpoints where given.
    Without: ``listen`` (default :data:`DEFAULT_ROUTER_ENDPOINT`) with ``limits``.
    ``max_sessions_per_user`` > 0 caps a user's sessions (0: no cap).
    """

    def __init__(self, listen: Sequence[str] | None = None, connect: Sequence[str] = (),
                 file: str | None = None, limits: TransportLimits = ROUTER_LIMITS,
                 max_sessions_per_user: int = ROUTER_SESSIONS_PER_USER,
                 say: Callable[[str], None] = _say) -> None:
        self.listen = list(listen) if listen else ([] if file else [DEFAULT_ROUTER_ENDPOINT])
        self.connect = list(connect)
        self.file = file
        self.say = say
        self.cfg = zenoh_config(self.listen, self.connect, "router", file, limits)
        self._check_mode()
        self.limits = TransportLimits.of(self.cfg)
        self.session_cap = SessionCap(max_sessions_per_user, self._refused) \
            if max_sessions_per_user > 0 else None
        self.session = None
        self._entities: list = []

    def _check_mode(self) -> None:
        import json

        from shovel.config.errors import BusError

        mode = json.loads(self.cfg.get_json("mode"))
        if mode != "router":
            raise BusError(f"{self.file}: mode is {mode!r}; `shovel router` needs "
                           f"mode: \"router\" (a rig's file is not a router's)")

    def endpoints(self) -> list[str]:
        import json

        eps = json.loads(self.cfg.get_json("listen/endpoints"))
        return list(eps.get("router", []) if isinstance(eps, dict) else eps)

    def _refused(self, user: str, remote: str) -> None:
        self.say(f"session of {user} from {remote} refused: over "
                 f"{self.session_cap.cap} sessions per user")

    def _on_link(self, event) -> None:
        import zenoh

        link = event.link
        what = "closed" if event.kind == zenoh.SampleKind.DELETE else "opened"
        self.say(f"session {what}: {SessionCap.user_of(link)} ({link.dst})")
        if self.session_cap is not None:
            self.session_cap.on_event(event)

    def open(self) -> None:
        """Open the router (a :class:`~shovel.config.errors.ListenFailed` in one line if
        its port is taken)."""
        self.session = open_config(self.cfg, self.listen, self.connect, self.file)
        self._entities.append(self.session.info.declare_link_events_listener(
            self._on_link, history=True))

    def close(self) -> None:
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None


def run_router(router: Router, notifier=None) -> int:
    """Open ``router`` and serve until SIGTERM or SIGINT; the exit code (0). systemd
    (``notifier``, default ``$NOTIFY_SOCKET``'s) is told READY=1 once it listens, why it
    could not (``STATUS=``, ``ERRNO=``), and STOPPING=1."""
    from shovel.config.errors import ShovelError
    from shovel.daemon.sdnotify import Notifier

    notifier = notifier if notifier is not None else Notifier()
    stop = threading.Event()
    got: dict[str, str] = {}

    def on_signal(signum, _frame) -> None:
        got["signal"] = signal.Signals(signum).name
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            router.open()
        except ShovelError as e:
            notifier.failed(f"{e.code}: {e.message}", getattr(e, "errno", None))
            raise
        where = ", ".join(router.endpoints()) or "(no listener)"
        router.say(f"listening on {where}"
                   + (f", connected to {', '.join(router.connect)}" if router.connect else ""))
        cap = router.session_cap.cap if router.session_cap else 0
        router.say(f"limits: {router.limits.line()}, "
                   + (f"{cap} per user" if cap else "no cap per user"))
        router.say(f"ready: zid {router.session.info.zid()}")
        notifier.ready(f"routing on {where}")
        while not stop.wait(0.5):
            pass
        router.say(f"stopping on {got.get('signal', 'request')}")
        notifier.stopping(f"stopping on {got.get('signal', 'request')}")
    finally:
        router.close()
        notifier.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0
