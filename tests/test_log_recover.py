"""``shovel log recover IN OUT``: a killed daemon's file made a valid, indexed MCAP.

A file cut off by a kill has no summary nor footer; the mcap library's indexed readers
(``make_reader``, ``NonSeekingReader``; Foxglove likewise) then read nothing from it. The
recovered file must open in both with CRCs checked and hold every message the tolerant
reader (:func:`~shovel.daemon.logger.read_log`) finds in the input. The SIGKILLed daemon's
file is recovered in ``test_log_pressure.py``.
"""

from __future__ import annotations

import json

from mcap.reader import NonSeekingReader, make_reader

from shovel.daemon.cli import main
from shovel.daemon.logger import McapLogger, read_log


def standard_readers(path) -> list[list[int]]:
    """The ``/state`` cycles each standard reader finds (raises if one cannot read it)."""
    got = []
    for reader in (lambda f: make_reader(f, validate_crcs=True),
                   lambda f: NonSeekingReader(f, validate_crcs=True)):
        with open(path, "rb") as fh:
            got.append([json.loads(m.data)["cycle"]
                        for _, ch, m in reader(fh).iter_messages() if ch.topic == "/state"])
    return got


def cut_log(tmp_path, n: int = 3000):
    """A log with ``n`` states in small chunks, cut off in the middle of its data."""
    with McapLogger(tmp_path / "run", chunk_size=2048, compression="zstd") as log:
        for i in range(n):
            log.log("/state", {"cycle": i, "mode": "moving", "plane": [0.01 * i, 2.0]})
    data = log.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2 + 37])    # inside a chunk: a partial record
    return cut


def test_recover_makes_a_cut_file_readable_by_the_standard_readers(tmp_path, capsys):
    cut = cut_log(tmp_path)
    for reader in (make_reader, NonSeekingReader):   # the problem: they read nothing
        with open(cut, "rb") as fh:
            try:
                n = sum(1 for _ in reader(fh, validate_crcs=True).iter_messages())
            except Exception:  # mcap 1.6 raises at the missing footer
                n = 0
        assert n == 0
    readable = [m.data["cycle"] for m in read_log(cut).messages if m.topic == "/state"]
    assert 100 < len(readable) < 3000 and readable == list(range(len(readable)))
    out = tmp_path / "recovered.mcap"
    assert main(["log", "recover", str(cut), str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["ok"] and r["truncated"] and not r["finalized"]
    assert r["topics"]["/state"] == len(readable)
    assert standard_readers(out) == [readable, readable]      # every readable cycle
    with open(out, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == r["messages"]
        assert summary.chunk_indexes and {c.topic for c in summary.channels.values()} >= \
            {"/state", "/log", "/goal"}                          # the schemas and channels
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["shovel"]["rig"] == "rt100"                    # the run's own metadata
    assert meta["shovel.recovered"]["truncated"] == "true"
    contents = read_log(out)
    assert contents.finalized and not contents.truncated


def test_recover_refuses_what_it_cannot_do(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an MCAP file")
    assert main(["log", "recover", str(bad), str(tmp_path / "out.mcap")]) == 2
    assert "log_unreadable" in capsys.readouterr().err
    assert not (tmp_path / "out.mcap").exists()                  # nothing half-written
    cut = cut_log(tmp_path, 200)
    assert main(["log", "recover", str(cut), str(cut)]) == 2     # never over its input
    assert "another file" in capsys.readouterr().err
    assert main(["log", "recover", str(cut), str(tmp_path / "no" / "dir" / "x.mcap")]) == 2
