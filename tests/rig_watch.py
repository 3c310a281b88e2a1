"""Watching a running daemon from a test: its state and fault streams, and its MCAP log."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from shovel.daemon.logger import read_log

#: a field that fits the loopback rig's travel (shoulder deg x z mm) around (0, 420.65),
#: the middle of the encoder ranges (:data:`MID_TRAVEL`): a block to go around, room on
#: every side
FIELD = {"name": "fault-test", "bounds": [-30, 95, 30, 745],
         "obstacles": [{"name": "block", "min": [4, 335], "max": [8, 515]}]}
#: a goal across the block from the start
ACROSS = [12.0, 420.65]
#: ``shovel run`` options that start the simulated arm there, mid-travel (the shipped rig
#: powers it on at its own field's start: [driver.loopback] start)
MID_TRAVEL = ["--sim-start", "0", "420.65166010129434"]
#: slots a window of a few seconds may miss for reasons unrelated to what is tested: on a
#: loaded 2-CPU machine the loop misses a slot about once a minute (docs/reliability.md,
#: "Long runs"); a loop that waited on the network or the disk would miss dozens
UNRELATED_MISSES = 2


class Recorder:
    """Subscribes to ``state`` and ``fault`` and keeps what arrives."""

    def __init__(self, client) -> None:
        self.client = client
        self.lock = threading.Condition()
        self.states: deque[dict] = deque(maxlen=20_000)
        self.faults: list[dict] = []
        self.seen = 0
        self._subs = [client.subscribe("state", self._on_state),
                      client.subscribe("fault", self._on_fault)]

    def _on_state(self, s: dict) -> None:
        with self.lock:
            s["_rx"] = time.monotonic()
            self.states.append(s)
            self.seen += 1
            self.lock.notify_all()

    def _on_fault(self, f: dict) -> None:
        with self.lock:
            self.faults.append(f)
            self.lock.notify_all()

    def last(self, timeout: float = 5.0) -> dict:
        return self.wait(lambda s: True, timeout)

    def wait(self, pred, timeout: float = 10.0, what: str = "a state") -> dict:
        """The first state from now on for which ``pred(state)`` holds."""
        deadline = time.monotonic() + timeout
        with self.lock:
            i = self.seen  # absolute index of the next state to look at
            while True:
                while i < self.seen:
                    s = self._at(i)
                    i += 1
                    if s is not None and pred(s):
                        return s
                left = deadline - time.monotonic()
                if left <= 0:
                    last = self.states[-1] if self.states else None
                    raise AssertionError(f"no {what} within {timeout:g} s; last state: "
                                         f"{_brief(last)}")
                self.lock.wait(left)

    def wait_fault(self, kind: str, timeout: float = 5.0) -> dict:
        """The fault record of ``kind`` published on the fault key (seen or to come)."""
        deadline = time.monotonic() + timeout
        with self.lock:
            while True:
                for f in self.faults:
                    if f.get("kind") == kind:
                        return f
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {kind} fault published within {timeout:g} s; "
                                         f"got {[f.get('kind') for f in self.faults]}")
                self.lock.wait(left)

    def _at(self, i: int) -> dict | None:
        k = i - (self.seen - len(self.states))
        return self.states[k] if 0 <= k < len(self.states) else None

    def during(self, seconds: float) -> list[dict]:
        """The states that arrive in the next ``seconds``."""
        with self.lock:
            start = self.seen
        time.sleep(seconds)
        with self.lock:
            return [s for s in (self._at(i) for i in range(start, self.seen)) if s is not None]


@contextmanager
def running_rig(log_dir: Path, fault_injection: bool = False) -> Iterator[tuple]:
    """The daemon on the default (loopback) rig logging to ``log_dir`` (with
    ``--allow-fault-injection`` if asked), a bus client and a :class:`Recorder` on it, as
    ``(daemon, client, recorder)``; afterwards the client is closed and the daemon killed
    if it still runs (a test may have stopped it itself)."""
    from shovel.daemon.spawn import DaemonProcess

    d = DaemonProcess(log_dir, fault_injection=fault_injection, args=MID_TRAVEL).start()
    c = d.client()
    try:
        yield d, c, Recorder(c)
    finally:
        c.close()
        if d.running():
            d.kill()


def _brief(s: dict | None) -> str:
    if s is None:
        return "none"
    return str({k: s.get(k) for k in ("cycle", "mode", "plane", "inputs", "fault", "goal")})


def moving(s: dict, min_input: float = 0.15) -> bool:
    return s.get("mode") == "moving" and \
        max((abs(u) for u in (s.get("inputs") or {}).values()), default=0.0) >= min_input


def zero_outputs(s: dict) -> bool:
    return all(u == 0.0 for u in (s.get("inputs") or {}).values())


def far_target(s: dict) -> list[float]:
    """A goal across the block from where the rig is."""
    x, z = s["plane"]
    return [-12.0 if x > 0 else 12.0, 420.65]


def start_move(client, rec: Recorder) -> dict:
    """Send a goal across the field and return the first state where the rig is moving."""
    here = rec.last()
    r = client.query("goal", {"target": far_target(here), "field": FIELD,
                              "replace_field": True}, timeout=30)
    assert r.get("accepted"), r
    return rec.wait(moving, 10, "moving state")


def log_parts(log_dir: Path) -> list[Path]:
    """The MCAP files of a run in order (``X.mcap``, ``X-001.mcap``, ``X-002.mcap``...)."""
    return sorted(Path(log_dir).glob("*.mcap"), key=lambda p: (len(p.name), p.name))


def log_records(log_dir: Path, topics: set[str]) -> tuple[list, list]:
    """(messages of ``topics`` over every part in order, [finalized per part])."""
    msgs, finalized = [], []
    for p in log_parts(log_dir):
        log = read_log(p, topics)
        msgs += log.messages
        finalized.append(log.finalized)
    return msgs, finalized


def assert_every_cycle(cycles: list[int], first: int = 0) -> None:
    """The logged cycles are ``first, first + 1, ...`` with no gap and no repeat."""
    assert cycles, "no cycle logged"
    expected = list(range(first, first + len(cycles)))
    if cycles != expected:
        gaps = [(a, b) for a, b in zip(cycles, cycles[1:], strict=False) if b != a + 1]
        raise AssertionError(f"logged cycles are not contiguous: {gaps[:5]}")


def rig_file(out: Path, **replace: str) -> Path:
    """The default rig file with its paths made absolute and ``key = value`` lines
    replaced (``rig_file(tmp, compression='"none"')``), written to ``out``."""
    from shovel.config.rig import default_config_path, load_config

    src = default_config_path()
    cfg = load_config(src)
    text = src.read_text()
    text = text.replace('path = "models/rt100.toml"', f'path = "{cfg.models_path}"')
    if cfg.field_path is not None:
        rel = text.split("[field]", 1)[1].split("path = ", 1)[1].split("\n", 1)[0]
        text = text.replace(f"path = {rel}", f'path = "{cfg.field_path}"', 1)
    for key, value in replace.items():
        lines = text.splitlines()
        hits = [i for i, line in enumerate(lines) if line.split("=")[0].strip() == key]
        assert len(hits) == 1, f"{key}: {len(hits)} lines in the rig file"
        lines[hits[0]] = f"{key} = {value}"
        text = "\n".join(lines) + "\n"
    p = out / "rig.toml"
    p.write_text(text)
    return p
