"""A fleet's bus figures: what the router costs a client, next to today's direct connection.

A rig stand-in (a subprocess with a Zenoh peer session like the daemon's: it listens on
its own loopback port, connects to the router, declares ``shovel/R/alive``, answers on
``shovel/R/cmd`` and puts ``shovel/R/state`` every 0.03 s) and a watcher in this process
(a client session, as ``shovel watch``/``cmd`` open), either through a ``shovel router``
(:class:`shovel.daemon.router.Router`, in this process) or straight to the rig (the peer:
one rig, no router). Prints, for both:

- ``cmd`` round trip: a query on ``shovel/R/cmd`` to its reply (median, p99, N queries);
- rig gone: the rig stand-in SIGKILLed to the watcher's liveliness DELETE (what makes
  ``watch --all`` drop it), over N kills;
- back (router only): the router closed and opened again on its port to the watcher's next
  state sample from the rig (the rig's session reconnects by itself), over N restarts.

    python bench/fleet.py                # 300 queries, 10 kills, 5 restarts
    python bench/fleet.py --json
Not part of the test suite (tests/test_fleet.py runs the real daemons).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

import _machine  # noqa: F401  bench/_machine.py: before numpy (one BLAS thread)
import numpy as np

from shovel.daemon.bus import open_session
from shovel.daemon.router import Router
from shovel.daemon.spawn import free_endpoint

RIG = r"""
import sys, time, json
from shovel.daemon.bus import open_session
listen, connect = sys.argv[1], sys.argv[2:]
s = open_session([listen], connect, "peer")
s.declare_queryable("shovel/b/cmd", lambda q: q.reply(q.key_expr, b'{"accepted": true}'))
tok = s.liveliness().declare_token("shovel/b/alive")
pub = s.declare_publisher("shovel/b/state")
print("up", flush=True)
while True:
    pub.put(json.dumps({"t": time.monotonic(), "mode": "idle"}))
    time.sleep(0.03)
"""


def pct(x, q: float) -> float:
    return float(np.quantile(np.asarray(x), q)) if len(x) else float("nan")


def start_rig(listen: str, connect: list[str]) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", RIG, listen, *connect], stdout=subprocess.PIPE,
                         stdin=subprocess.DEVNULL, text=True)
    assert p.stdout.readline().strip() == "up"
    return p


class Watcher:
    """A client session: liveliness events and state arrivals of rig ``b``."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        self.s = open_session(None, [endpoint], "client")
        self.cond = threading.Condition()
        self.gone: list[float] = []
        self.alive: list[float] = []
        self.states: list[float] = []

        def on_token(sample) -> None:
            with self.cond:
                (self.gone if sample.kind == zenoh.SampleKind.DELETE else self.alive).append(
                    time.monotonic())
                self.cond.notify_all()

        def on_state(_sample) -> None:
            with self.cond:
                self.states.append(time.monotonic())
                self.cond.notify_all()
        self.subs = [self.s.liveliness().declare_subscriber("shovel/*/alive", on_token,
                                                            history=True),
                     self.s.declare_subscriber("shovel/*/state", on_state)]

    def wait(self, what: list, after: float, timeout: float = 20.0) -> float | None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                later = [t for t in what if t >= after]
                if later:
                    return later[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def round_trips(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            t = time.perf_counter()
            got = [r for r in self.s.get("shovel/b/cmd", payload=b"{}", timeout=5.0)
                   if r.ok is not None]
            if got:
                out.append(time.perf_counter() - t)
        return out

    def close(self) -> None:
        self.s.close()


def run(via_router: bool, queries: int, kills: int, restarts: int) -> dict:
    rig_ep = free_endpoint()
    router = None
    if via_router:
        router = Router([free_endpoint()], max_sessions_per_user=0, say=lambda m: None)
        router.open()
        entry = router.listen[0]
        connect = [entry]
    else:
        entry, connect = rig_ep, []
    rig = start_rig(rig_ep, connect)
    w = Watcher(entry)
    try:
        w.wait(w.states, 0.0)
        rtt = w.round_trips(queries)
        back = []
        for _ in range(restarts if router else 0):
            router.close()
            time.sleep(0.5)
            t0 = time.monotonic()
            router = Router([entry], max_sessions_per_user=0, say=lambda m: None)
            router.open()
            t = w.wait(w.states, t0, 30.0)
            back.append(float("nan") if t is None else t - t0)
            time.sleep(0.5)
        gone = []
        for _ in range(kills):
            w.wait(w.states, time.monotonic())
            t0 = time.monotonic()
            rig.send_signal(signal.SIGKILL)
            rig.wait(10)
            t = w.wait(w.gone, t0)
            gone.append(float("nan") if t is None else t - t0)
            rig = start_rig(rig_ep, connect)
    finally:
        w.close()
        if rig.poll() is None:
            rig.kill()
            rig.wait(10)
        if router is not None:
            router.close()
    return {"via": "router" if via_router else "direct (peer, no router)",
            "rtt_median_ms": pct(rtt, 0.5) * 1e3, "rtt_p99_ms": pct(rtt, 0.99) * 1e3,
            "queries": len(rtt),
            "gone_median_ms": pct(gone, 0.5) * 1e3, "gone_p99_ms": pct(gone, 0.99) * 1e3,
            "gone_max_ms": max(gone) * 1e3 if gone else float("nan"), "kills": len(gone),
            "back_median_s": pct(back, 0.5) if back else None,
            "back_max_s": max(back) if back else None, "restarts": len(back)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--restarts", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rows = [run(True, a.queries, a.kills, a.restarts), run(False, a.queries, a.kills, 0)]
    load = os.getloadavg()
    if a.json:
        print(json.dumps({"rows": rows, "load": load}))
        return 0
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} CPUs")
    print("| path | cmd round trip median / p99 (ms) | rig killed → token gone median / p99 / "
          "max (ms) | router restarted → state back median / max (s) |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        back = "—" if r["back_median_s"] is None else \
            f"{r['back_median_s']:.2f} / {r['back_max_s']:.2f} (n={r['restarts']})"
        print(f"| {r['via']} | {r['rtt_median_ms']:.2f} / {r['rtt_p99_ms']:.2f} "
              f"(n={r['queries']}) | {r['gone_median_ms']:.1f} / {r['gone_p99_ms']:.1f} / "
              f"{r['gone_max_ms']:.1f} (n={r['kills']}) | {back} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
