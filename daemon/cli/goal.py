"""``shovel goal X Y [Z]``: send a goal to the daemon; with ``--wait``, follow it to arrival."""

from __future__ import annotations

import argparse
import sys
import threading
import time

from shovel.daemon.cli.clientargs import add_client_options, client


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "goal", help="send the bucket to X Y (field units: shoulder deg, z height mm)",
        description="Send a goal to a running `shovel run` (start it in another terminal "
                    "first). X and Y are in the field's units, the axes of the rig's plane: "
                    "on the default rig X is the shoulder angle in degrees and Y the z "
                    "height in mm above the work origin (docs/reference.md). The daemon "
                    "validates the goal (bounds, obstacles, a route with the turning limits) "
                    "and replies why not if it refuses. With --wait, follow the state until "
                    "the goal is reached (exit 0), or a fault, a stop or the timeout (exit "
                    "2; after a timeout the rig keeps going: `shovel cmd hold` stops it).")
    p.add_argument("x", type=float, help="first plane axis (default rig: shoulder, deg)")
    p.add_argument("y", type=float, help="second plane axis (default rig: z height, mm)")
    p.add_argument("z", type=float, nargs="?",
                   help="third coordinate, for a rig planning in 3D (config/rig3d.toml)")
    p.add_argument("--field", metavar="F",
                   help="a field JSON file (sent inline) or the name of one in config/fields/; "
                        "refused (field_mismatch) unless it is the daemon's active field or "
                        "--replace-field is given")
    p.add_argument("--replace-field", action="store_true",
                   help="make --field the daemon's active field for this and every later "
                        "goal (the checks and reply of shovel/R/field, before planning)")
    p.add_argument("--radius", type=float, metavar="R",
                   help="turning radius in field units (default: [daemon] radius); the "
                        "plane mixes deg and mm, so R is both 1 deg across and 1 mm up "
                        "(docs/reference.md § Units)")
    p.add_argument("--wait", action="store_true", help="follow the goal until it arrives")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S",
                   help="with --wait: give up after S seconds (default 120)")
    add_client_options(p)
    p.set_defaults(func=run)


def _field_arg(value: str):
    """A path to a JSON file is sent inline; anything else as a name for the daemon."""
    import json
    from pathlib import Path

    from shovel.config.errors import InvalidField

    p = Path(value)
    if p.suffix == ".json" or p.parent != Path("."):
        if p.is_file():
            try:
                return json.loads(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, ValueError) as e:
                raise InvalidField(f"{value}: cannot read a field from it: {e}") from None
        if p.parent != Path("."):
            raise InvalidField(f"{value}: no such file")
        return p.stem
    return value


class GoalWatch:
    """Follows the state stream for one goal id (the subscription starts before the goal
    is sent, so no state is missed)."""

    def __init__(self) -> None:
        self.goal_id: int | None = None
        self.last: dict | None = None
        self.outcome: tuple[str, dict] | None = None
        self.last_seen = time.monotonic()
        self.done = threading.Event()

    def on_state(self, s: dict) -> None:
        self.last_seen = time.monotonic()
        self.last = s
        g = s.get("goal") or {}
        if self.goal_id is None or g.get("id") != self.goal_id:
            if self.goal_id is not None and s.get("mode") == "fault":
                self._finish("fault", s)
            return
        status = g.get("status")
        if status in ("arrived", "fault", "abandoned"):
            self._finish(status, s)

    def _finish(self, what: str, s: dict) -> None:
        if self.outcome is None:
            self.outcome = (what, s)
            self.done.set()


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ")"


def run(args: argparse.Namespace) -> int:
    import math

    from shovel.config.errors import InvalidGoal, NoDaemon, Rejected, WaitFailed
    from shovel.daemon.jsonio import dumps

    target = [args.x, args.y] + ([] if args.z is None else [args.z])
    if not all(math.isfinite(v) for v in target):
        raise InvalidGoal("X and Y (and Z) must be finite numbers")
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise InvalidGoal(f"--timeout must be a finite number of seconds > 0, got "
                          f"{args.timeout:g}")
    if args.radius is not None and not (math.isfinite(args.radius) and args.radius >= 0):
        raise InvalidGoal(f"--radius must be a finite number >= 0, got {args.radius:g}")
    request: dict = {"target": target}
    if args.field is not None:
        request["field"] = _field_arg(args.field)
        if args.replace_field:
            request["replace_field"] = True
    elif args.replace_field:
        raise InvalidGoal("--replace-field needs --field")
    if args.radius is not None:
        request["radius"] = args.radius
    watch = GoalWatch()
    with client(args) as c:
        if args.wait:
            c.subscribe("state", watch.on_state)
        t0 = time.monotonic()
        reply = c.query("goal", request, timeout=30.0)
        if not reply.get("accepted"):
            raise Rejected(str(reply.get("reason", "rejected")), reply.get("error"), reply)
        if not args.wait:
            print(dumps({"ok": True, **reply}) if args.json else
                  f"goal {reply.get('id')} accepted: {reply.get('reason')}")
            return 0
        watch.goal_id = reply.get("id")
        if not args.json:
            print(f"goal {watch.goal_id} accepted: {reply.get('reason')}", file=sys.stderr)
        tty = sys.stderr.isatty()
        deadline = t0 + args.timeout
        while not watch.done.wait(0.5):
            now = time.monotonic()
            if now > deadline:
                where = f" at {_fmt(watch.last.get('plane', []))}" if watch.last else ""
                raise WaitFailed(f"goal {watch.goal_id} not reached within {args.timeout:g} s"
                                 f"{where}: gave up waiting, the rig keeps moving toward it "
                                 f"(`shovel cmd hold` or `stop` to stop it)")
            if now - watch.last_seen > 5.0:
                raise NoDaemon(f"the state stream stopped for {now - watch.last_seen:.0f} s "
                               f"(daemon gone?)")
            s = watch.last
            if s is not None and not args.json:
                dist = _distance(s, request["target"])
                line = f"{s.get('mode', '?'):8s} {_fmt(s.get('plane', []))}  " \
                       f"{dist:8.2f} from goal  {now - t0:6.1f} s"
                print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr,
                      flush=True)
        if tty and not args.json:
            print(file=sys.stderr)
    what, s = watch.outcome
    elapsed = time.monotonic() - t0
    final = s.get("plane", [])
    if what != "arrived":
        why = s.get("fault") or what
        raise WaitFailed(f"goal {watch.goal_id}: {what} at {_fmt(final)} after {elapsed:.1f} s"
                         f" ({why})", code="fault" if what == "fault" else "not_arrived")
    if args.json:
        print(dumps({"ok": True, **reply, "arrived": True, "elapsed": elapsed,
                     "final": final}))
    else:
        print(f"goal {watch.goal_id} arrived at {_fmt(final)} after {elapsed:.1f} s")
    return 0


def _distance(s: dict, target) -> float:
    p = s.get("plane") or []
    if len(p) != len(target):
        return float("nan")
    return sum((a - b) ** 2 for a, b in zip(p, target, strict=True)) ** 0.5
