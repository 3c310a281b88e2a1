"""The MCAP flight recorder: every cycle of the loop, on a writer thread (docs/reliability.md).

The loop hands each record to :meth:`McapLogger.log`, which never waits: the record is
encoded to JSON bytes at once (the C encoder, a few microseconds for a cycle's record) and
put in a queue bounded in **bytes** (``[log] queue_mb``), so what the queue holds is what it
counts, whatever a request's record decoded to. A request's topics (``/goal``, ``/plan``,
anything not in :data:`LOOP_TOPICS`) may fill at most :data:`REQUEST_SHARE` of it: a flood of
requests never crowds out a cycle. A record that does not fit is dropped and counted (the
writer then writes a ``/log`` message with the count, by topic, so a drop is never silent).
The writer thread owns the file:

* JSON messages with JSON Schemas (``jsonschema`` / ``json`` encodings), so Foxglove
  opens the file directly, on the topics ``/state``, ``/command``, ``/goal``, ``/plan``,
  ``/fault``, ``/timing`` (docs/daemon.md) plus ``/log`` for the logger's own events;
  and topics of other schemas handed in already encoded (``schemas=``: the scene's
  ``foxglove.SceneUpdate`` in protobuf, daemon/viz.py), the same schema and bytes the
  live Foxglove server sends, so a recorded run opens as the same scene;
* small chunks, closed and flushed to the operating system at least every
  ``flush_interval`` seconds, so a killed process loses at most that, plus the writer's
  lag (:attr:`McapLogger.lag`: how long the oldest queued record has waited; the daemon
  publishes it in the state and faults past ``[log] max_lag``); ``fsync``-ed to the disk
  every ``fsync_interval`` by a thread of its own (:class:`_Fsyncer`: a busy disk's sync
  took 0.2-0.4 s, which on the writer thread was lag);
* a refused request is logged as a digest of what came in (size, SHA-256, the first
  bytes), at most ``refused_per_s`` a second (:meth:`McapLogger.log_request`); the ones
  over the rate are counted, and the next logged refusal and the closing record say how
  many and how many bytes;
* rotation by size: a new file (``...-001.mcap``, ``-002``, ...) once one passes
  ``rotate_bytes``;
* :meth:`McapLogger.close` drains the queue (for at most ``drain_timeout`` seconds; what
  it could not write is counted by topic), writes a ``/log`` ``closed`` record with every
  count (written, dropped, dropped at close, refusals suppressed, the writer's time per
  phase) and then the summary and footer (the daemon calls it on SIGTERM and SIGINT);
* a write that fails (disk full, file-size limit, I/O error) never kills the thread: the
  file is abandoned as it is (readable up to its last whole chunk), :attr:`~McapLogger.failure`
  says why, and records from then on are counted as ``lost`` (the daemon faults on it:
  the rig does not move unrecorded) until :meth:`~McapLogger.reopen` starts a new part
  (``reset`` does that).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shovel.daemon.jsonio import encode

#: JSON Schemas of the topics (draft 2020-12; Foxglove uses them to type the fields)
_NUM = {"type": ["number", "null"]}
_VEC = {"type": "array", "items": _NUM}
_AXES = {"type": "object", "additionalProperties": _NUM}
SCHEMAS: dict[str, dict] = {
    "/state": {
        "title": "shovel.State",
        "description": "The loop's state, published on shovel/R/state every cycle.",
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "monotonic time of the reading, s"},
            "cycle": {"type": "integer"},
            "mode": {"type": "string"},
            "plane": {**_VEC, "description": "estimated position, field units"},
            "axes": {**_AXES, "description": "encoder counts per axis"},
            "reference": {"type": "array", "items": _VEC},
            "inputs": {**_AXES, "description": "normalized command per axis in [-1, 1]"},
            "timing": {**_AXES, "description": "phase durations, ms"},
            "overruns": {"type": "integer"},
            "goal": {"type": ["object", "null"]},
            "log_lag_ms": {**_NUM, "description": "how far the log writer is behind, ms"},
        },
    },
    "/command": {
        "title": "shovel.Command",
        "description": "The input written to the driver this cycle.",
        "type": "object",
        "properties": {
            "t": {"type": "number"}, "cycle": {"type": "integer"},
            "inputs": _AXES, "status": {"type": "string"},
            "fallback": {"type": "boolean"}, "slack_active": {"type": "boolean"},
            "written": {"type": "boolean"},
        },
    },
    "/goal": {
        "title": "shovel.Goal",
        "description": "A goal or field request and the daemon's answer; later its progress. "
                       "A refused request is a digest of what came in (request: bytes, "
                       "sha256, head), at most [log] refused_per_s a second.",
        "type": "object",
        "properties": {
            "id": {"type": ["integer", "null"]}, "event": {"type": "string"},
            "request": {}, "accepted": {"type": "boolean"}, "reason": {"type": "string"},
            "target": _VEC, "start": _VEC,
            "suppressed": {"type": "object", "description": "refusals not logged since "
                           "the last one logged (over the rate): requests, bytes"},
        },
    },
    "/plan": {
        "title": "shovel.Plan",
        "description": "An accepted coarse plan (the JSON of `shovel plan`) and its field.",
        "type": "object",
        "properties": {
            "id": {"type": "integer"}, "length": {"type": "number"},
            "waypoints": {"type": "array", "items": _VEC},
            "field": {"type": "object"},
        },
    },
    "/field": {
        "title": "shovel.Field",
        "description": "The active field, whole, at start-up and at each change: its name, "
                       "digest (sha256 of its canonical JSON) and version (+1 a change).",
        "type": "object",
        "properties": {
            "name": {"type": ["string", "null"]}, "digest": {"type": ["string", "null"]},
            "version": {"type": "integer"}, "field": {"type": "object"},
        },
    },
    "/fault": {
        "title": "shovel.Fault",
        "description": "A fault record (also published on shovel/R/fault).",
        "type": "object",
        "properties": {
            "t": {"type": "number"}, "cycle": {"type": "integer"},
            "kind": {"type": "string"}, "message": {"type": "string"},
            "mode": {"type": "string"},
        },
    },
    "/timing": {
        "title": "shovel.Timing",
        "description": "Per-cycle scheduling: lateness, phase times, overruns.",
        "type": "object",
        "properties": {
            "t": {"type": "number"}, "cycle": {"type": "integer"},
            "dt": {"type": "number", "description": "true elapsed time since the last cycle, s"},
            "lateness_ms": {"type": "number"}, "compute_ms": {"type": "number"},
            "phases": _AXES, "overruns": {"type": "integer"}, "missed": {"type": "integer"},
            "log_dropped": {"type": "integer"},
        },
    },
    "/log": {
        "title": "shovel.LogEvent",
        "description": "The daemon's and the logger's own events: start, rotation, dropped "
                       "records (by topic), and at the end 'closed' with every count.",
        "type": "object",
        "properties": {"event": {"type": "string"}, "dropped": {"type": "integer"},
                       "total_dropped": {"type": "integer"}, "topics": _AXES,
                       "written": {"type": "integer"}, "dropped_at_close": {"type": "integer"},
                       "refused": {"type": "object"}, "writer_s": _AXES,
                       "max_lag_s": {"type": "number"}},
    },
}
TOPICS = tuple(SCHEMAS)
#: the loop's and the logger's own topics (and the active field's: rare, never crowded out);
#: any other (a request's: ``/goal``, ``/plan``, ...)
#: may fill at most :data:`REQUEST_SHARE` of the queue, so requests never crowd out a cycle
LOOP_TOPICS = frozenset({"/state", "/command", "/timing", "/fault", "/log", "/field",
                         "/scene", "/scene/live"})
REQUEST_SHARE = 0.5
#: bytes of a refused request quoted in its digest
HEAD_BYTES = 64
#: longest reason kept in a refusal's record (the validators' reasons are far shorter)
MAX_REASON = 400



@dataclass(frozen=True)
class ForeignSchema:
    """A topic's schema that is not one of :data:`SCHEMAS` (its messages come encoded):
    the MCAP schema record's ``name``, ``encoding`` and ``data``, and the channel's
    ``message_encoding`` (e.g. ``foxglove.SceneUpdate``, ``protobuf``, a
    FileDescriptorSet, ``protobuf``)."""

    name: str
    encoding: str
    data: bytes
    message_encoding: str


_STOP = object()
_FLUSH = object()
_REOPEN = object()


class _Fsyncer:
    """The periodic ``fsync`` on a thread of its own, off the writer's path.

    On a busy disk one ``fsync`` took 0.2-0.4 s (measured beside a process writing
    256 MB files with ``conv=fsync``): on the writer thread that was the writer's lag,
    and past ``[log] max_lag`` a ``log_failed`` fault that stops the rig. The writer
    asks (:meth:`request`, never waits; at most one sync outstanding) and closes or
    replaces its file only inside :meth:`closing`, so a sync never meets a closed (or
    reused) descriptor. A failed sync is kept and raised on the writer's next
    :meth:`check`, which abandons the file like a failed write.
    """

    def __init__(self, stats: LoggerStats) -> None:
        self._stats = stats
        # held by a sync, while the file changes, and by the writer's own syncs (so the
        # time spent syncing adds up exactly)
        self.lock = threading.Lock()
        self._wanted = threading.Event()
        self._fd: int | None = None
        self._error: OSError | None = None
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="mcap-fsync", daemon=True)
        self._thread.start()

    def request(self, fd: int) -> None:
        self._fd = fd
        self._wanted.set()

    def check(self) -> None:
        """Raise the error of a sync that failed since the last check."""
        e, self._error = self._error, None
        if e is not None:
            raise e

    def closing(self) -> threading.Lock:
        """Hold while the file is closed or replaced (``with fsyncer.closing(): ...``)."""
        self._fd = None
        return self.lock

    def stop(self, timeout: float = 5.0) -> None:
        self._stopping = True
        self._wanted.set()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            self._wanted.wait()
            self._wanted.clear()
            if self._stopping:
                return
            with self.lock:
                fd = self._fd
                if fd is None:
                    continue
                t0 = time.perf_counter()
                try:
                    os.fsync(fd)
                except OSError as e:
                    self._error = e
                self._stats.writer_s["fsync"] += time.perf_counter() - t0


def request_digest(payload: bytes | int, head: int = HEAD_BYTES) -> dict:
    """What a refused request is logged as: its size, SHA-256 and first ``head`` bytes (as
    text; bytes that are not UTF-8 as ``\\xNN``). Hashing 256 kB takes ~0.2 ms, outside
    the interpreter lock. A size alone (an oversized payload that was never copied) gives
    just the size."""
    if isinstance(payload, int):
        return {"bytes": payload, "sha256": None, "head": None}
    return {"bytes": len(payload), "sha256": hashlib.sha256(payload).hexdigest(),
            "head": payload[:head].decode("utf-8", "backslashreplace")}


class RateLimit:
    """A token bucket: at most ``burst`` events at once, ``rate`` a second on average."""

    def __init__(self, rate: float, burst: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = float(rate), float(burst), clock
        self._tokens = self.burst
        self._t = clock()

    def allow(self) -> bool:
        now = self.clock()
        self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
        self._t = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


@dataclass
class LoggerStats:
    queued: int = 0
    written: int = 0
    dropped: int = 0               # refused by the full queue (reported on /log)
    dropped_topics: dict[str, int] = field(default_factory=dict)
    dropped_at_close: int = 0      # still queued when the drain at close ran out of time
    dropped_at_close_topics: dict[str, int] = field(default_factory=dict)
    files: int = 0
    chunks_flushed: int = 0
    lost: int = 0          # records that are not readable in the file after a write
    #                        failure (counted by reading the abandoned file back)
    refused_logged: int = 0        # refused requests logged as digests
    refused_suppressed: int = 0    # ... and not logged, over the rate
    refused_suppressed_bytes: int = 0
    max_lag: float = 0.0           # the longest a record waited in the queue, s
    writer_s: dict[str, float] = field(
        default_factory=lambda: {"add": 0.0, "chunk": 0.0, "fsync": 0.0})
    #                        the writer thread's time: adding records to the open chunk,
    #                        closing chunks (compression, write), fsync


def log_file_name(rig: str, started: float, part: int) -> str:
    """``shovel-<rig>-<UTC date-time>-<pid>[-NNN].mcap``; one run, parts by rotation."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(started))
    suffix = f"-{part:03d}" if part else ""
    return f"shovel-{rig}-{stamp}-{os.getpid()}{suffix}.mcap"


class McapLogger:
    """Writes JSON records to rotated MCAP files on its own thread.

    Parameters
    ----------
    log_dir
        Folder for the files (created if missing).
    rig
        The rig name, part of the file name and the file's metadata.
    queue_bytes
        Bytes of encoded records the queue holds before :meth:`log` starts dropping
        (requests' topics: :data:`REQUEST_SHARE` of it).
    chunk_size
        Uncompressed bytes after which a chunk is closed (the mcap Writer's ``chunk_size``).
    flush_interval
        Longest time a record waits in an open chunk before the chunk is written out and
        the file flushed to the OS: what a killed process can lose, in seconds (plus
        :attr:`lag`).
    fsync_interval
        How often the file is also ``fsync``-ed to the disk (power loss), seconds; 0 = never.
    rotate_bytes
        Size after which the next record starts a new file.
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``, per chunk.
    metadata
        Written once at the start of each file (e.g. the rig configuration).
    max_lag
        Seconds the writer may fall behind (:attr:`lag`) before :attr:`failure` says so
        (the daemon faults on it); 0 = no limit.
    refused_per_s
        Refused requests logged a second, on average (:meth:`log_request`); the burst is
        five times that (at least one).
    drain_timeout
        Seconds :meth:`close` spends writing what is still queued; the rest is counted.
    schemas
        Topics beyond :data:`SCHEMAS`, each with its :class:`ForeignSchema`; their
        messages are given to :meth:`log` as encoded bytes.
    tap
        ``(topic, bytes, log_time_ns) -> None``, told of every record :meth:`log` is
        given, on the caller's thread, before the queue (the Foxglove view,
        daemon/viz.py); it must not block.
    """

    def __init__(self, log_dir: str | Path, rig: str = "rt100", *,
                 queue_bytes: int = 8 * 1024 * 1024, chunk_size: int = 64 * 1024,
                 flush_interval: float = 0.25, fsync_interval: float = 2.0,
                 rotate_bytes: int = 512 * 1024 * 1024, compression: str = "zstd",
                 metadata: dict[str, str] | None = None, max_lag: float = 1.0,
                 refused_per_s: float = 2.0, drain_timeout: float = 5.0,
                 clock: Callable[[], float] = time.monotonic,
                 schemas: dict[str, ForeignSchema] | None = None,
                 tap: Callable[[str, bytes, int], None] | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.rig = rig
        self.queue_bytes = int(queue_bytes)
        self.chunk_size = int(chunk_size)
        self.flush_interval = float(flush_interval)
        self.fsync_interval = float(fsync_interval)
        self.rotate_bytes = int(rotate_bytes)
        self.compression = compression
        self.metadata = dict(metadata or {})
        self.max_lag = float(max_lag)
        self.drain_timeout = float(drain_timeout)
        self.clock = clock
        self.foreign = dict(schemas or {})
        self.tap = tap
        self.stats = LoggerStats()
        self.paths: list[Path] = []
        self.error: BaseException | None = None
        self._write_error: OSError | None = None
        self._pending = 0      # records written since the last successful flush
        self._in_file = 0      # records written to the current file
        self._cond = threading.Condition(threading.Lock())
        self._items: deque = deque()    # (topic, log time ns, data, enqueued at)
        self._bytes = 0                 # of the records in _items
        self._request_bytes = 0         # ... of requests' topics
        self._request_limit = int(self.queue_bytes * REQUEST_SHARE)
        self._refusals = RateLimit(refused_per_s, max(1.0, 5 * refused_per_s), clock)
        self._refusal_lock = threading.Lock()
        self._suppressed = [0, 0]       # refusals (and bytes) since the last one logged
        self._drain_deadline: float | None = None
        self._thread: threading.Thread | None = None
        self._started = time.time()
        self._drops_reported: dict[str, int] = {}
        self._writer = None
        self._stream = None
        self._channels: dict[str, int] = {}
        self._closed = False
        self._fsyncer: _Fsyncer | None = None

    # -- the loop's side -------------------------------------------------------------
    def log(self, topic: str, message: dict | bytes | str,
            log_time_ns: int | None = None) -> bool:
        """Queue one record; never blocks. Returns False (and counts it) if dropped.

        ``message`` is a JSON-able object (encoded here, on the caller's thread) or
        already-encoded JSON.
        """
        if topic not in SCHEMAS and topic not in self.foreign:
            raise KeyError(f"unknown log topic {topic!r}")
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        if isinstance(message, bytes):
            data = message
        elif isinstance(message, str):
            data = message.encode()
        elif isinstance(message, (bytearray, memoryview)):
            data = bytes(message)
        else:
            data = encode(message)
        return self._put(topic, t, data)

    def log_request(self, topic: str, record: dict, payload: bytes | int | None) -> bool:
        """A request's record (``/goal``): whole if it was accepted; if not, its
        ``request`` is the digest of ``payload`` (the request as it came in, or only its
        size; :func:`request_digest`), and at most ``refused_per_s`` refusals a second are
        logged. One over the rate is counted (requests and bytes); the next logged
        refusal carries the counts since the last (``suppressed``), and the closing
        ``/log`` record the totals."""
        if record.get("accepted") is True:
            return self.log(topic, record)
        size = payload if isinstance(payload, int) else len(payload) if payload else 0
        with self._refusal_lock:
            if not self._refusals.allow():
                self.stats.refused_suppressed += 1
                self.stats.refused_suppressed_bytes += size
                self._suppressed[0] += 1
                self._suppressed[1] += size
                return False
            (n, nbytes), self._suppressed = self._suppressed, [0, 0]
            self.stats.refused_logged += 1
        rec = dict(record)
        if payload is not None:
            rec["request"] = request_digest(payload)
        elif "request" in rec:
            rec["request"] = request_digest(encode(rec["request"]))
        reason = rec.get("reason")
        if isinstance(reason, str) and len(reason) > MAX_REASON:
            rec["reason"] = reason[:MAX_REASON] + f"... ({len(reason)} characters)"
        if n:
            rec["suppressed"] = {"requests": n, "bytes": nbytes}
        return self.log(topic, rec)

    def _put(self, topic: str, t: int, data: bytes) -> bool:
        if self.tap is not None:
            self.tap(topic, data, t)
        n = len(data)
        request = topic not in LOOP_TOPICS
        with self._cond:
            if self._closed:
                self.stats.dropped_at_close += 1
                _count(self.stats.dropped_at_close_topics, topic)
                return False
            if self._bytes + n > self.queue_bytes or \
                    (request and self._request_bytes + n > self._request_limit):
                self.stats.dropped += 1
                _count(self.stats.dropped_topics, topic)
                return False
            self._bytes += n
            if request:
                self._request_bytes += n
            self._items.append((topic, t, data, self.clock()))
            self.stats.queued += 1
            self._cond.notify()
        return True

    @property
    def lag(self) -> float:
        """Seconds the oldest queued record has waited (0 with the queue empty): how far
        the writer is behind. A killed daemon loses at most this plus ``flush_interval``."""
        try:
            t_enq = self._items[0][3]
        except IndexError:
            return 0.0
        return max(0.0, self.clock() - t_enq)

    @property
    def queued_bytes(self) -> int:
        return self._bytes

    @property
    def alive(self) -> bool:
        """The writer thread runs (it keeps draining the queue even after a failure)."""
        return self._thread is not None and self._thread.is_alive() and self.error is None

    @property
    def failure(self) -> str | None:
        """Why the log is not being written, or not in time (None while it is)."""
        e = self._write_error
        if e is None:
            lag = self.lag
            if 0 < self.max_lag < lag:
                return (f"the log writer is {lag:.2f} s behind (limit [log] max_lag "
                        f"{self.max_lag:g} s), {self._bytes} bytes queued")
            return None
        what = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        return f"cannot write the log {self.path}: {what}; {self.stats.lost} records lost"

    def reopen(self, timeout: float = 5.0) -> bool:
        """After a failure: start a new part file; True if the log is written again (in
        time: a writer that is only behind is not waited for)."""
        if self._write_error is None:
            return self.failure is None
        done = threading.Event()
        self._put_control(_REOPEN, done)
        done.wait(timeout)
        return self._write_error is None

    @property
    def path(self) -> Path | None:
        """The file being written (the last part)."""
        return self.paths[-1] if self.paths else None

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> Path:
        """Open the first file and start the writer thread; returns the file's path."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._open_file()
        if self.fsync_interval > 0:
            self._fsyncer = _Fsyncer(self.stats)
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        return self.paths[-1]

    def flush(self, timeout: float = 5.0) -> None:
        """Write out everything queued so far (for tests and readers); waits for it."""
        done = threading.Event()
        self._put_control(_FLUSH, done)
        done.wait(timeout)

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued (for at most ``drain_timeout`` s; the rest is counted),
        the closing ``/log`` record, the summary and the footer; idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
        if self._thread is not None and self._thread.is_alive():
            self._drain_deadline = self.clock() + min(self.drain_timeout, timeout)
            self._put_control(_STOP, None)
            self._thread.join(timeout)
            # a writer stuck in a write past the timeout keeps the file: finishing it
            # here as well would interleave two writers; the file stays readable (and
            # `shovel log recover` indexes it)
        elif self._thread is None and self._writer is not None:  # never started
            self._finish_file()

    def discard(self) -> None:
        """Close and delete the files written so far (a start that failed before the loop
        ran: they hold the header and the start-up records only)."""
        self.close()
        for path in self.paths:
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass

    def __enter__(self) -> McapLogger:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread -------------------------------------------------------------
    def _put_control(self, what: object, arg: Any) -> None:
        with self._cond:
            self._items.append((what, 0, arg, self.clock()))
            self._cond.notify()

    def _take(self, timeout: float | None) -> tuple | None:
        with self._cond:
            if not self._items and timeout != 0:
                self._cond.wait(timeout)
            if not self._items:
                return None
            item = self._items.popleft()
            topic = item[0]
            if isinstance(topic, str):
                n = len(item[2])
                self._bytes -= n
                if topic not in LOOP_TOPICS:
                    self._request_bytes -= n
            return item

    def _open_file(self) -> None:
        from mcap.writer import CompressionType, Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[self.compression]
        path = self.log_dir / log_file_name(self.rig, self._started, len(self.paths))
        self._stream = open(path, "wb")  # noqa: SIM115 - owned by the writer thread
        self._writer = Writer(self._stream, chunk_size=self.chunk_size, compression=comp)
        self._writer.start(profile="", library="shovel")
        self._channels = {}
        for topic, schema in SCHEMAS.items():
            sid = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema",
                data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid)
        for topic, fs in self.foreign.items():
            sid = self._writer.register_schema(name=fs.name, encoding=fs.encoding,
                                               data=fs.data)
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=fs.message_encoding, schema_id=sid)
        meta = {"rig": self.rig, "pid": str(os.getpid()), "part": str(len(self.paths)),
                **{k: str(v) for k, v in self.metadata.items()}}
        self._writer.add_metadata("shovel", meta)
        self._writer.flush()
        self.paths.append(path)
        self.stats.files += 1
        self._in_file = 0
        self._last_flush = self.clock()
        self._last_fsync = self._last_flush
        self._dirty = False

    def _finish_file(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        finally:
            with self._file_closing():
                self._stream.close()
            self._writer = None
            self._stream = None

    def _file_closing(self) -> Any:
        """A context to close or replace the file in (:meth:`_Fsyncer.closing`)."""
        return self._fsyncer.closing() if self._fsyncer is not None else nullcontext()

    def _write(self, topic: str, t: int, data: bytes) -> None:
        t0 = time.perf_counter()
        self._writer.add_message(channel_id=self._channels[topic], log_time=t, data=data,
                                 publish_time=t)
        self.stats.writer_s["add"] += time.perf_counter() - t0
        self.stats.written += 1
        self._pending += 1
        self._in_file += 1
        self._dirty = True

    def _event(self, record: dict) -> None:
        self._write("/log", time.time_ns(), encode(record))

    def _report_drops(self) -> None:
        with self._cond:
            total = self.stats.dropped
            if total == sum(self._drops_reported.values()):
                return
            topics = dict(self.stats.dropped_topics)
        since = {k: v - self._drops_reported.get(k, 0) for k, v in topics.items()
                 if v > self._drops_reported.get(k, 0)}
        self._event({"event": "dropped", "dropped": sum(since.values()),
                     "total_dropped": sum(topics.values()), "topics": since})
        self._drops_reported = topics

    def _close_record(self) -> None:
        """The last record of a run: what was written, and everything that was not."""
        self._report_drops()
        st = self.stats
        with self._cond:
            at_close = dict(st.dropped_at_close_topics)
        self._event({"event": "closed", "written": st.written, "dropped": st.dropped,
                     "topics": dict(st.dropped_topics),
                     "dropped_at_close": st.dropped_at_close,
                     "dropped_at_close_topics": at_close, "lost": st.lost,
                     "refused": {"logged": st.refused_logged,
                                 "suppressed": st.refused_suppressed,
                                 "suppressed_bytes": st.refused_suppressed_bytes},
                     "writer_s": dict(st.writer_s), "max_lag_s": st.max_lag})

    def _flush_file(self, fsync: bool = False) -> None:
        """Close the open chunk and hand the file to the OS; ``fsync``: also to the disk,
        now (a flush asked for, a reopen). The periodic fsync is the fsync thread's."""
        if self._fsyncer is not None:
            self._fsyncer.check()   # a periodic sync that failed fails the file here
        t0 = time.perf_counter()
        self._writer.flush()  # closes the open chunk, writes it and its message index
        t1 = time.perf_counter()
        self.stats.writer_s["chunk"] += t1 - t0
        self.stats.chunks_flushed += 1
        self._pending = 0
        now = self.clock()
        self._last_flush = now
        self._dirty = False
        if fsync:
            with self._fsyncer.lock if self._fsyncer is not None else nullcontext():
                t1 = time.perf_counter()
                os.fsync(self._stream.fileno())
                self.stats.writer_s["fsync"] += time.perf_counter() - t1
            self._last_fsync = now
        elif self._fsyncer is not None and now - self._last_fsync >= self.fsync_interval:
            self._stream.flush()
            self._fsyncer.request(self._stream.fileno())
            self._last_fsync = now

    def _run(self) -> None:
        try:
            while True:
                wait = None
                if self._dirty and self._writer is not None:
                    wait = max(0.0, self._last_flush + self.flush_interval - self.clock())
                item = self._take(wait)
                if item is None:
                    self._guarded(self._idle_flush)
                    continue
                topic, t, data, t_enq = item
                if topic is _STOP:
                    self._guarded(self._close_record)
                    break
                if topic is _FLUSH:
                    self._guarded(self._flush_all)
                    data.set()
                    continue
                if topic is _REOPEN:
                    self._reopen()
                    data.set()
                    continue
                now = self.clock()
                if now - t_enq > self.stats.max_lag:
                    self.stats.max_lag = now - t_enq
                if self._drain_deadline is not None and now > self._drain_deadline:
                    with self._cond:  # out of time at close: count what is left
                        self.stats.dropped_at_close += 1
                        _count(self.stats.dropped_at_close_topics, topic)
                    continue
                if self._writer is None:  # the file failed: count, do not write
                    self.stats.lost += 1
                    continue
                self._guarded(self._record, topic, t, data)
        except BaseException as e:  # the loop watches .alive; the error is kept for it
            self.error = e
        finally:
            self._guarded(self._finish_file)
            if self._fsyncer is not None:
                self._fsyncer.stop()

    def _guarded(self, fn, *args: Any) -> None:
        """Run a writing step; an OSError abandons the file instead of ending the thread."""
        if self._writer is None:
            return
        try:
            fn(*args)
        except OSError as e:
            self._abandon(e)

    def _record(self, topic: str, t: int, data: bytes) -> None:
        try:
            self._write(topic, t, data)
        except OSError:
            self.stats.lost += 1  # not among the pending ones
            raise
        self._report_drops()
        if self.clock() - self._last_flush >= self.flush_interval:
            self._flush_file()
        if self._stream.tell() >= self.rotate_bytes:
            self._finish_file()
            self._open_file()
            self._event({"event": "rotated", "part": len(self.paths) - 1})

    def _idle_flush(self) -> None:
        self._report_drops()
        self._flush_file()

    def _flush_all(self) -> None:
        self._report_drops()
        self._flush_file(fsync=True)

    def _abandon(self, e: OSError) -> None:
        """The file cannot be written: leave it as it is (readable to its last chunk)."""
        self._write_error = e
        stream, self._writer, self._stream = self._stream, None, None
        try:
            with self._file_closing():
                stream.close()
        except OSError:
            pass  # closing flushes the buffer, which fails the same way
        # which of the records since the last good flush reached the file whole is only
        # known by reading it back (a chunk closed before the failing write may have)
        unreadable = max(0, self._in_file - _count_messages(self.paths[-1]))
        self.stats.lost += unreadable
        self.stats.written -= unreadable
        self._pending = 0

    def _reopen(self) -> None:
        if self._writer is not None:
            return
        try:
            self._open_file()
            self._event({"event": "reopened", "part": len(self.paths) - 1,
                         "lost": self.stats.lost, "error": str(self._write_error)})
            self._flush_file(fsync=True)
        except OSError as e:
            if self._writer is not None:
                self._abandon(e)
            else:
                self._write_error = e
            return
        self._write_error = None


def _count(counts: dict[str, int], key: str) -> None:
    counts[key] = counts.get(key, 0) + 1


@dataclass
class LogMessage:
    topic: str
    log_time: int
    data: dict


def read_messages(path: str | Path, topics: set[str] | None = None,
                  ) -> Iterator[LogMessage]:
    """Every message of an MCAP file in file order, tolerating a truncated tail.

    A file whose writer was killed ends inside (or right after) a chunk, without summary
    or footer; this reads it up to its last whole record and stops there quietly.
    :func:`read_log` reports whether that happened.
    """
    yield from _read(Path(path), topics, None)


@dataclass
class LogContents:
    messages: list[LogMessage]
    finalized: bool          # the footer is there (the writer finished cleanly)
    truncated: bool          # reading stopped at a damaged or partial record


def read_log(path: str | Path, topics: set[str] | None = None) -> LogContents:
    """All messages of a file, and whether it was finalized or cut off (:func:`read_messages`)."""
    status: dict[str, bool] = {}
    msgs = list(_read(Path(path), topics, status))
    return LogContents(msgs, status.get("finalized", False), status.get("truncated", False))


def _count_messages(path: Path) -> int:
    """How many messages of ``path`` are readable (up to a truncated or damaged tail)."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    n = 0
    try:
        with open(path, "rb") as fh:
            records = StreamReader(fh, skip_magic=False).records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except Exception:  # the cut-off tail
                    break
                n += isinstance(rec, Message)
    except OSError:
        return 0
    return n


def _read(path: Path, topics: set[str] | None, status: dict | None) -> Iterator[LogMessage]:
    from mcap.records import Channel, Footer, Message
    from mcap.stream_reader import StreamReader

    from shovel.config.errors import LogUnreadable

    try:
        fh = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as e:
        raise LogUnreadable(f"{path}: cannot open ({e.strerror})") from None
    channels: dict[int, str] = {}
    binary: dict[int, str] = {}     # channel -> its message encoding, if not JSON
    try:
        reader = StreamReader(fh, skip_magic=False)
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception as e:  # a truncated or damaged tail: stop at the last whole record
                if not channels:
                    raise LogUnreadable(f"{path}: not an MCAP file ({type(e).__name__})") from None
                if status is not None:
                    status["truncated"] = True
                break
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
                if rec.message_encoding != "json":
                    binary[rec.id] = rec.message_encoding
            elif isinstance(rec, Message):
                topic = channels.get(rec.channel_id, "?")
                if topics is None or topic in topics:
                    if rec.channel_id in binary:  # the scene (protobuf): not JSON
                        data = {"_encoding": binary[rec.channel_id], "bytes": len(rec.data)}
                    else:
                        try:
                            data = json.loads(rec.data)
                        except ValueError:
                            data = {"_undecodable": len(rec.data)}
                    yield LogMessage(topic, rec.log_time, data)
            elif isinstance(rec, Footer) and status is not None:
                status["finalized"] = True
    finally:
        fh.close()


@dataclass
class Recovered:
    """What :func:`recover` wrote."""

    messages: int            # every message readable in the input, now in the output
    topics: dict[str, int]   # ... by topic
    truncated: bool          # the input stopped at a damaged or partial record
    finalized: bool          # the input had its footer already (nothing was lost anyway)
    input_bytes: int


def recover(src: str | Path, dst: str | Path,
            progress: Callable[[int, int], None] | None = None) -> Recovered:
    """Rewrite the MCAP file ``src`` (typically one a killed daemon left without summary
    or footer, which the mcap library's indexed readers see as empty) into ``dst``: a valid,
    finalized, indexed file with every record readable in ``src`` (schemas, channels,
    metadata, and every message up to the last whole one), which ``make_reader(...,
    validate_crcs=True)``, ``NonSeekingReader`` and Foxglove open. ``dst`` also holds a
    ``shovel.recovered`` metadata record: where it came from and what was lost.
    ``progress(bytes read, bytes total)`` is called as it goes.
    """
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    from shovel.config.errors import LogUnreadable, OutputError

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise OutputError(f"{dst}: the output must be another file than the input")
    try:
        fh = open(src, "rb")  # noqa: SIM115 - closed below
        total = os.fstat(fh.fileno()).st_size
    except OSError as e:
        raise LogUnreadable(f"{src}: cannot open ({e.strerror})") from None
    schemas: dict[int, int] = {}     # input schema id -> output schema id
    channels: dict[int, int] = {}
    topics: dict[str, int] = {}
    by_id: dict[int, str] = {}
    truncated = finalized = False
    n = 0
    try:
        out = open(dst, "wb")  # noqa: SIM115 - closed below
    except OSError as e:
        fh.close()
        raise OutputError(f"{dst}: cannot write ({e.strerror})") from None
    try:
        with out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile="", library="shovel log recover")
            records = StreamReader(fh, skip_magic=False).records
            last_report = 0
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except Exception as e:  # the cut-off tail
                    if not by_id and n == 0 and not schemas:
                        raise LogUnreadable(f"{src}: not an MCAP file "
                                            f"({type(e).__name__})") from None
                    truncated = True
                    break
                if isinstance(rec, Schema):
                    schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channels[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0),
                        dict(rec.metadata))
                    by_id[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    writer.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                                       rec.publish_time, rec.sequence)
                    n += 1
                    topic = by_id[rec.channel_id]
                    topics[topic] = topics.get(topic, 0) + 1
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Footer):
                    finalized = True
                if progress is not None and n - last_report >= 5000:
                    last_report = n
                    progress(fh.tell(), total)
            writer.add_metadata("shovel.recovered", {
                "from": str(src), "messages": str(n), "truncated": str(truncated).lower(),
                "input_bytes": str(total)})
            writer.finish()
    except BaseException:
        dst.unlink(missing_ok=True)   # no half-written output
        raise
    finally:
        fh.close()
    if progress is not None:
        progress(total, total)
    return Recovered(n, topics, truncated, finalized, total)
