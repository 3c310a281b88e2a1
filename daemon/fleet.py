"""The fleet table of ``shovel watch --all``: every rig alive, one line each (pure: no
socket, no clock of its own, no print; the CLI feeds it and prints it).

A rig is in the table while its liveliness token ``shovel/NAME/alive`` is (Zenoh
undeclares it when the rig's session ends: at once for a process that exits or is
killed, after the link's lease — 10 s by default — for a rig cut off the network). Its
line shows the newest state from ``shovel/NAME/state``: mode, position (the plane
coordinates), goal (id, status, target) and faults (the count since start, and the
fault in force). A rig alive whose state has stopped coming says how old its state is.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

#: a state older than this (s) is shown as stale
STALE_AFTER = 2.0


def rig_of(key: str) -> str | None:
    """``shovel/NAME/...`` → ``NAME`` (None for any other key)."""
    parts = str(key).split("/")
    if len(parts) >= 3 and parts[0] == "shovel" and parts[1]:
        return parts[1]
    return None


@dataclass
class RigRow:
    """What the table knows of one rig."""

    name: str
    state: dict | None = None
    seen: float | None = None      # when the newest state came (the caller's clock)


class FleetView:
    """Rigs alive and their newest states; the callbacks may come from Zenoh's threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rigs: dict[str, RigRow] = {}
        self._last: dict[str, tuple[dict, float]] = {}   # a state of a rig not (yet) alive
        self.changed = threading.Event()

    def alive(self, rig: str, now: float) -> None:
        """``rig``'s liveliness token appeared (or was there when the watch started)."""
        with self._lock:
            if rig not in self._rigs:
                row = RigRow(rig)
                if rig in self._last:
                    row.state, row.seen = self._last.pop(rig)
                self._rigs[rig] = row
        self.changed.set()

    def gone(self, rig: str) -> None:
        """``rig``'s token was undeclared: its session ended (stopped, killed, cut off)."""
        with self._lock:
            self._rigs.pop(rig, None)
            self._last.pop(rig, None)
        self.changed.set()

    def state(self, rig: str, s: dict, now: float) -> None:
        """A state sample of ``rig`` (kept for its line once its token is seen)."""
        with self._lock:
            row = self._rigs.get(rig)
            if row is None:
                self._last[rig] = (s, now)
            else:
                row.state, row.seen = s, now
        self.changed.set()

    def rigs(self) -> list[str]:
        with self._lock:
            return sorted(self._rigs)

    def rows(self) -> list[RigRow]:
        with self._lock:
            return [RigRow(r.name, r.state, r.seen) for _, r in sorted(self._rigs.items())]

    def to_json(self, now: float) -> dict:
        """``{"rigs": {NAME: {"age": s, "mode", "plane", "goal", "faults", "fault"}}}``."""
        out = {}
        for r in self.rows():
            s = r.state or {}
            out[r.name] = {"age": None if r.seen is None else round(now - r.seen, 3),
                           "mode": s.get("mode"), "plane": s.get("plane"),
                           "goal": s.get("goal"), "faults": s.get("faults"),
                           "fault": s.get("fault")}
        return {"rigs": out}

    def render(self, now: float) -> str:
        """The table: a header, then one line per rig alive (sorted by name)."""
        rows = self.rows()
        width = max([len(r.name) for r in rows] + [3])
        lines = [f"{'rig':{width}s}  {'mode':8s}  {'position':24s}  {'goal':34s}  faults",
                 ]
        for r in rows:
            lines.append(line(r, now, width))
        if not rows:
            lines.append("(no rig alive)")
        return "\n".join(lines)


def _goal(g: dict | None) -> str:
    if not g:
        return "none"
    tgt = ", ".join(f"{v:.2f}" for v in g.get("target") or [])
    return f"{g.get('id', '?')} {g.get('status', '?')} ({tgt})"


def line(r: RigRow, now: float, width: int = 0) -> str:
    """One rig's line: name, mode, position, goal, faults (and a stale state's age)."""
    if r.state is None:
        return f"{r.name:{width}s}  {'-':8s}  {'no state yet':24s}"
    s = r.state
    pos = "(" + ", ".join(f"{v:.2f}" for v in s.get("plane") or []) + ")"
    faults = f"{s.get('faults', 0)}" + (f" FAULT {s['fault']}" if s.get("fault") else "")
    text = (f"{r.name:{width}s}  {str(s.get('mode', '?')):8s}  {pos:24s}  "
            f"{_goal(s.get('goal')):34s}  {faults}")
    age = None if r.seen is None else now - r.seen
    if age is not None and age > STALE_AFTER:
        text += f"  (state {age:.0f} s old)"
    return text
