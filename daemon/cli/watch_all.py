"""``shovel watch --all``: every rig alive on the bus (a fleet behind ``shovel router``),
one line each: mode, position, goal, faults (the table: daemon/fleet.py)."""

from __future__ import annotations

import argparse
import sys
import time


def run_all(args: argparse.Namespace) -> int:
    """Follow ``shovel/*/alive`` and ``shovel/*/state`` until Ctrl-C (or ``--count``)."""
    from shovel.config.errors import NoDaemon
    from shovel.daemon.cli.clientargs import client
    from shovel.daemon.fleet import FleetView
    from shovel.daemon.jsonio import dumps

    count = 1 if args.once else args.count
    if count is not None and count < 1:
        count = 1
    live = count is None and sys.stdout.isatty() and not args.json
    period = 1.0 / max(0.1, args.rate)
    view = FleetView()
    now = time.monotonic
    with client(args) as c:
        subs = [c.watch_alive(lambda r: view.alive(r, now()), view.gone),
                c.subscribe_all("state", lambda r, s: view.state(r, s, now()))]
        t0 = now()
        # the first table once a rig is alive and every rig alive has a state (or 1 s on)
        while True:
            rows = view.rows()
            if rows and (all(r.state is not None for r in rows) or now() - t0 > 1.0):
                break
            if now() - t0 > args.timeout:
                where = ", ".join(c.connect) or f"the endpoints of {args.zenoh_config}"
                raise NoDaemon(f"no rig alive at {where} for {args.timeout:g} s (is "
                               f"`shovel router` running there, and the rigs connected?)")
            view.changed.wait(0.05)
            view.changed.clear()
        shown = 0
        try:
            while count is None or shown < count:
                t = now()
                if args.json:
                    print(dumps(view.to_json(t)), flush=True)
                elif live:
                    sys.stdout.write("\x1b[H\x1b[2J" + view.render(t) + "\n")
                    sys.stdout.flush()
                else:
                    print(view.render(t) + "\n", flush=True)
                shown += 1
                if count is None or shown < count:
                    time.sleep(max(0.0, period - (now() - t)))
        except KeyboardInterrupt:
            return 0
        finally:
            for s in subs:
                try:
                    s.undeclare()
                except Exception:
                    pass
    return 0
