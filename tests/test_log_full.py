"""The flight recorder when the disk is full: nothing readable is lost, nothing is silent.

The writer runs in a child process under a file-size limit (``RLIMIT_FSIZE``: a write past
it fails with EFBIG, as a full disk fails with ENOSPC), so the test needs no privileges.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from shovel.daemon.logger import read_log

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
