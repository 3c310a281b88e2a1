"""The MCAP flight recorder: every cycle of the loop, on a writer thread.

The loop hands each record to :meth:`McapLogger.log`, which never waits: the record goes
into a bounded queue, and if that queue is ever full the record is dropped and counted
(the writer thread then writes a ``/log`` message with the count, so a drop is never
silent). The writer thread owns the file:

* JSON messages with JSON Schemas (``jsonschema`` / ``json`` encodings), so Foxglove
  opens the file directly, on the topics of DESIGN.md (``/state``, ``/command``,
  ``/goal``, ``/plan``, ``/fault``, ``/timing``) plus ``/log`` for the logger's own events;
* small chunks, closed and flushed to the operating system at least every
  ``flush_interval`` seconds, so a killed process loses at most that fraction of a second
  (and :func:`read_messages` reads a truncated file up to its last whole chunk);
* rotation by size: a new file (``...-001.mcap``, ``-002``, ...) once one passes
  ``rotate_bytes``;
* :meth:`McapLogger.close` writes the summary and footer (the daemon calls it on SIGTERM
  and SIGINT);
* a write that fails (disk full, file-size limit, I/O error) never kills the thread: the
  file is abandoned as it is (readable up to its last whole chunk), :attr:`~McapLogger.failure`
  says why, and records from then on are counted as ``lost`` (the daemon faults on it:
  the rig does not move unrecorded) until :meth:`~McapLogger.reopen` starts a new part
  (``reset`` does that).
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
        "description": "A goal request and the daemon's answer; later its progress.",
        "type": "object",
        "properties": {
            "id": {"type": ["integer", "null"]}, "event": {"type": "string"},
            "request": {}, "accepted": {"type": "boolean"}, "reason": {"type": "string"},
            "target": _VEC, "start": _VEC,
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
        "description": "The logger's own events: start, rotation, dropped records.",
        "type": "object",
        "properties": {"event": {"type": "string"}, "dropped": {"type": "integer"},
                       "total_dropped": {"type": "integer"}},
    },
}
TOPICS = tuple(SCHEMAS)

_STOP = object()
_FLUSH = object()
_REOPEN = object()


@dataclass
class LoggerStats:
    queued: int = 0
    written: int = 0
    dropped: int = 0
    files: int = 0
    chunks_flushed: int = 0
    lost: int = 0          # records that are not readable in the file after a write
    #                        failure (counted by reading the abandoned file back)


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
    queue_size
        Records the queue holds before :meth:`log` starts dropping.
    chunk_size
        Uncompressed bytes after which a chunk is closed (the mcap Writer's ``chunk_size``).
    flush_interval
        Longest time a record waits in an open chunk before the chunk is written out and
        the file flushed to the OS: what a killed process can lose, in seconds.
    fsync_interval
        How often the file is also ``fsync``-ed to the disk (power loss), seconds; 0 = never.
    rotate_bytes
        Size after which the next record starts a new file.
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``, per chunk.
    metadata
        Written once at the start of each file (e.g. the rig configuration).
    """

    def __init__(self, log_dir: str | Path, rig: str = "rt100", *, queue_size: int = 8192,
                 chunk_size: int = 64 * 1024, flush_interval: float = 0.25,
                 fsync_interval: float = 2.0, rotate_bytes: int = 512 * 1024 * 1024,
                 compression: str = "zstd", metadata: dict[str, str] | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.rig = rig
        self.chunk_size = int(chunk_size)
        self.flush_interval = float(flush_interval)
        self.fsync_interval = float(fsync_interval)
        self.rotate_bytes = int(rotate_bytes)
        self.compression = compression
        self.metadata = dict(metadata or {})
        self.stats = LoggerStats()
        self.paths: list[Path] = []
        self.error: BaseException | None = None
        self._write_error: OSError | None = None
        self._pending = 0      # records written since the last successful flush
        self._in_file = 0      # records written to the current file
        self._queue: queue.Queue = queue.Queue(maxsize=int(queue_size))
        self._thread: threading.Thread | None = None
        self._started = time.time()
        self._drops_reported = 0
        self._writer = None
        self._stream = None
        self._channels: dict[str, int] = {}
        self._closed = False

    # -- the loop's side -------------------------------------------------------------
    def log(self, topic: str, message: dict | bytes | str, log_time_ns: int | None = None) -> bool:
        """Queue one record; never blocks. Returns False (and counts it) if dropped.

        ``message`` is a JSON-able dict or already-encoded JSON; a dict is encoded on
        the writer thread, so the caller must not mutate it afterwards.
        """
        if topic not in SCHEMAS:
            raise KeyError(f"unknown log topic {topic!r}")
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        try:
            self._queue.put_nowait((topic, t, message))
        except queue.Full:
            self.stats.dropped += 1
            return False
        self.stats.queued += 1
        return True

    @property
    def alive(self) -> bool:
        """The writer thread runs (it keeps draining the queue even after a failure)."""
        return self._thread is not None and self._thread.is_alive() and self.error is None

    @property
    def failure(self) -> str | None:
        """Why the log is not being written (None while it is)."""
        e = self._write_error
        if e is None:
            return None
        what = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        return f"cannot write the log {self.path}: {what}; {self.stats.lost} records lost"

    def reopen(self, timeout: float = 5.0) -> bool:
        """After a failure: start a new part file; True if the log is written again."""
        if self._write_error is None:
            return True
        done = threading.Event()
        self._queue.put((_REOPEN, 0, done))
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
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        return self.paths[-1]

    def flush(self, timeout: float = 5.0) -> None:
        """Write out everything queued so far (for tests and readers); waits for it."""
        done = threading.Event()
        self._queue.put((_FLUSH, 0, done))
        done.wait(timeout)

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued, the summary and the footer; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None and self._thread.is_alive():
            self._queue.put((_STOP, 0, None))
            self._thread.join(timeout)
        if self._writer is not None:  # thread never started, or died: finish here
            self._finish_file()

    def __enter__(self) -> McapLogger:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread -------------------------------------------------------------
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
        meta = {"rig": self.rig, "pid": str(os.getpid()), "part": str(len(self.paths)),
                **{k: str(v) for k, v in self.metadata.items()}}
        self._writer.add_metadata("shovel", meta)
        self._writer.flush()
        self.paths.append(path)
        self.stats.files += 1
        self._in_file = 0
        self._last_flush = time.monotonic()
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
            self._stream.close()
            self._writer = None
            self._stream = None

    def _write(self, topic: str, t: int, message: Any) -> None:
        if isinstance(message, dict):
            from shovel.daemon.jsonio import dumps

            data = dumps(message).encode()
        elif isinstance(message, str):
            data = message.encode()
        else:
            data = bytes(message)
        self._writer.add_message(channel_id=self._channels[topic], log_time=t, data=data,
                                 publish_time=t)
        self.stats.written += 1
        self._pending += 1
        self._in_file += 1
        self._dirty = True

    def _report_drops(self) -> None:
        total = self.stats.dropped
        if total > self._drops_reported:
            self._write("/log", time.time_ns(),
                        {"event": "dropped", "dropped": total - self._drops_reported,
                         "total_dropped": total})
            self._drops_reported = total

    def _flush_file(self, fsync: bool = False) -> None:
        self._writer.flush()  # closes the open chunk, writes it and its message index
        self.stats.chunks_flushed += 1
        self._pending = 0
        now = time.monotonic()
        self._last_flush = now
        self._dirty = False
        if fsync or (self.fsync_interval > 0 and now - self._last_fsync >= self.fsync_interval):
            os.fsync(self._stream.fileno())
            self._last_fsync = now

    def _run(self) -> None:
        try:
            while True:
                wait = max(0.0, self._last_flush + self.flush_interval - time.monotonic())
                try:
                    topic, t, message = self._queue.get(
                        timeout=wait if self._dirty and self._writer is not None else None)
                except queue.Empty:
                    self._guarded(self._idle_flush)
                    continue
                if topic is _STOP:
                    self._guarded(self._report_drops)
                    break
                if topic is _FLUSH:
                    self._guarded(self._flush_all)
                    message.set()
                    continue
                if topic is _REOPEN:
                    self._reopen()
                    message.set()
                    continue
                if self._writer is None:  # the file failed: count, do not write
                    self.stats.lost += 1
                    continue
                self._guarded(self._record, topic, t, message)
        except BaseException as e:  # the loop watches .alive; the error is kept for it
            self.error = e
        finally:
            self._guarded(self._finish_file)

    def _guarded(self, fn, *args: Any) -> None:
        """Run a writing step; an OSError abandons the file instead of ending the thread."""
        if self._writer is None:
            return
        try:
            fn(*args)
        except OSError as e:
            self._abandon(e)

    def _record(self, topic: str, t: int, message: Any) -> None:
        try:
            self._write(topic, t, message)
        except OSError:
            self.stats.lost += 1  # not among the pending ones
            raise
        self._report_drops()
        if time.monotonic() - self._last_flush >= self.flush_interval:
            self._flush_file()
        if self._stream.tell() >= self.rotate_bytes:
            self._finish_file()
            self._open_file()
            self._write("/log", time.time_ns(),
                        {"event": "rotated", "part": len(self.paths) - 1})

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
            self._write("/log", time.time_ns(),
                        {"event": "reopened", "part": len(self.paths) - 1,
                         "lost": self.stats.lost, "error": str(self._write_error)})
            self._flush_file(fsync=True)
        except OSError as e:
            if self._writer is not None:
                self._abandon(e)
            else:
                self._write_error = e
            return
        self._write_error = None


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
            elif isinstance(rec, Message):
                topic = channels.get(rec.channel_id, "?")
                if topics is None or topic in topics:
                    try:
                        data = json.loads(rec.data)
                    except ValueError:
                        data = {"_undecodable": len(rec.data)}
                    yield LogMessage(topic, rec.log_time, data)
            elif isinstance(rec, Footer) and status is not None:
                status["finalized"] = True
    finally:
        fh.close()
