"""The flight recorder when the disk is full, slow or failing: nothing readable is lost,
nothing is silent, the writer keeps up.

The full disk: the writer runs in a child process under a file-size limit
(``RLIMIT_FSIZE``: a write past it fails with EFBIG, as a full disk fails with ENOSPC), so
the test needs no privileges. The slow and the failing disk: the real logger on a real
file, with ``os.fsync`` made to take 0.4 s (what it took beside a busy writer) or to fail
with EIO.
"""

from __future__ import annotations

import errno
import json
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from shovel.daemon.logger import McapLogger, read_log

WRITER = textwrap.dedent("""
    import json, resource, sys, time
    limit = int(sys.argv[2])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    from shovel.daemon.logger import McapLogger
    lg = McapLogger(sys.argv[1], compression="none", flush_interval=0.02, chunk_size=4096)
    lg.start()
    failed_at = reopened = None
    for i in range(2400):
        lg.log("/state", {"cycle": i, "pad": "x" * 100})
        time.sleep(0.0005)
        if failed_at is None and lg.failure:
            failed_at = i
        if failed_at is not None and reopened is None and i >= failed_at + 100:
            reopened = (i, lg.reopen())
    lg.close()
    print(json.dumps({"failed_at": failed_at, "reopened": reopened, "failure": lg.failure,
                      "lost": lg.stats.lost, "dropped": lg.stats.dropped,
                      "alive_error": repr(lg.error), "paths": [str(p) for p in lg.paths]}))
""")


@pytest.mark.slow   # a writer process under a file-size limit
def test_full_disk_abandons_the_file_counts_the_loss_and_reopens(tmp_path):
    out = subprocess.run([sys.executable, "-c", WRITER, str(tmp_path), str(64 * 1024)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    assert r["alive_error"] == "None"               # the writer thread survived the failure
    assert r["failed_at"] is not None and "File too large" in r["failure"]
    assert r["reopened"][1] is True                 # reset's reopen started a new part
    cycles = []
    for p in r["paths"]:
        log = read_log(p, {"/state"})
        assert not log.finalized and log.truncated  # cut off where the write failed ...
        c = [m.data["cycle"] for m in log.messages]
        assert c == list(range(c[0], c[0] + len(c)))  # ... readable, no hole, up to there
        cycles.append(c)
    assert cycles[0][0] == 0 and len(r["paths"]) == 2
    assert cycles[1][0] == r["reopened"][0] + 1     # the new part starts at the reopen
    # every record is in a readable chunk or counted as lost (never neither). "Lost" counts
    # what was not confirmed on disk: the chunk being written when the write failed may
    # still have reached the file whole, so it over-counts by at most one chunk of records.
    overcount = sum(map(len, cycles)) + r["lost"] + r["dropped"] - 2400
    assert 0 <= overcount <= 4096 // 120


# -- a slow or failing disk sync ---------------------------------------------------------

def _steady_records(lg, seconds: float, period: float = 0.005) -> tuple[int, float]:
    """Log a /state record every ``period`` for ``seconds``; (records, the largest lag)."""
    n, worst = 0, 0.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        lg.log("/state", {"cycle": n, "pad": "x" * 200})
        n += 1
        worst = max(worst, lg.lag)
        time.sleep(period)
    return n, worst


def test_a_slow_disk_sync_does_not_hold_up_the_writer(tmp_path, monkeypatch):
    """A busy disk took 0.2-0.4 s an fsync (docs/reliability.md): the periodic sync runs
    beside the writer, which keeps draining the queue meanwhile; every record is written."""
    import shovel.daemon.logger as logger_module

    real, syncs = logger_module.os.fsync, []

    def slow_fsync(fd):
        syncs.append((threading.current_thread().name, time.monotonic()))
        time.sleep(0.4)
        real(fd)

    monkeypatch.setattr(logger_module.os, "fsync", slow_fsync)
    lg = McapLogger(tmp_path, compression="none", flush_interval=0.02, fsync_interval=0.1)
    lg.start()
    n, worst = _steady_records(lg, 2.0)
    lg.close()
    assert worst < 0.15, f"the writer fell {worst:.3f} s behind while a sync took 0.4 s"
    periodic = [t for name, t in syncs if name == "mcap-fsync"]
    assert len(periodic) >= 3                    # the periodic syncs did run, one at a time
    assert all(b - a >= 0.39 for a, b in zip(periodic, periodic[1:], strict=False))
    assert [name for name, _ in syncs if name != "mcap-fsync"] == ["mcap-writer"]  # close
    log = read_log(lg.paths[0], {"/state"})
    assert log.finalized and [m.data["cycle"] for m in log.messages] == list(range(n))


def test_a_failing_disk_sync_abandons_the_file_like_a_failed_write(tmp_path, monkeypatch):
    import shovel.daemon.logger as logger_module

    def failing_fsync(fd):
        raise OSError(errno.EIO, "Input/output error")

    lg = McapLogger(tmp_path, compression="none", flush_interval=0.02, fsync_interval=0.1)
    lg.start()
    monkeypatch.setattr(logger_module.os, "fsync", failing_fsync)
    _steady_records(lg, 0.6)
    assert lg.failure is not None and "Input/output error" in lg.failure
    assert lg.stats.lost > 0 and lg.error is None   # counted, and the writer thread lives
    monkeypatch.undo()
    assert lg.reopen()                              # a new part, written again
    lg.close()
    assert len(lg.paths) == 2 and read_log(lg.paths[1], {"/state"}).finalized
