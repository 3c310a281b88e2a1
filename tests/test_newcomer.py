"""A newcomer's mistakes, every subcommand (issue 19): the real ``shovel`` command line in a
subprocess, in an empty folder, with the inputs a user types wrong. None may print a
traceback; each exits 2 (argparse's usage errors too) with one line on stderr naming the
error's code (docs/reference.md § Exit codes), or one JSON object with ``--json``.

The cheap cases (no daemon start, no experiment) run in ``make test-fast``; the rest, and
the failed daemon starts (port taken, bad endpoint, missing serial and CAN devices: one
line, exit 2, no log file left), are ``slow``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from shovel.config import CONFIG_DIR

SHOVEL = [sys.executable, "-m", "shovel.daemon"]
#: nothing listens here: the client commands' "no daemon" path, without a real rig's port
NOBODY = "tcp/127.0.0.1:9"
slow = pytest.mark.slow


def shovel(cwd: Path, *argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(SHOVEL + list(argv), cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, env=env)


@pytest.fixture
def desk(tmp_path: Path) -> Path:
    """An empty working folder with a few broken files a user might have."""
    (tmp_path / "bad.json").write_text("{")
    (tmp_path / "notlog.mcap").write_text("hello")
    (tmp_path / "bad.npz").write_text("x")
    (tmp_path / "empty").mkdir()
    return tmp_path


# (argv, the error code in the message (None: an argparse usage error), fast?)
CASES = [
    # plan
    (["plan"], None, True),
    (["plan", "nope"], "invalid_field", True),
    (["plan", "bad.json"], "invalid_field", True),
    (["plan", "narrow-passage", "--start", "1"], "invalid_field", True),
    (["plan", "narrow-passage", "--start", "nan", "3"], "invalid_field", False),
    (["plan", "narrow-passage", "--radius", "-1"], "invalid_field", False),
    (["plan", "narrow-passage", "--margin", "inf"], "invalid_field", False),
    (["plan", "narrow-passage", "--sample", "0"], "invalid_config", False),
    (["plan", "narrow-passage", "--edge-spacing", "1"], "invalid_config", False),
    (["plan", "truck-3d", "--edge-spacing", "-1"], "invalid_field", False),
    (["plan", "start-in-block"], "start_in_obstacle", False),
    (["plan", "narrow-passage", "--goal", "100", "100"], "out_of_bounds", False),
    (["plan", "narrow-passage", "--radius", "1e300"], "invalid_field", False),  # beyond 1e12
    (["plan", "narrow-passage", "--radius", "1e6"], "no_path", False),
    (["plan", "narrow-passage", "--turn", "ellipse", "--axis-limits", "1", "2"],
     "invalid_config", True),
    (["plan", "narrow-passage", "--turn", "ellipse", "--radius", "2"], "invalid_config", False),
    (["plan", "narrow-passage", "--turn", "ellipse", "--config", "nope.toml"],
     "invalid_config", False),
    (["plan", "narrow-passage", "--plot", "missing/route.png"], "output_error", True),
    (["plan", "narrow-passage", "--plot", "route.bogus"], "output_error", False),
    (["plan", "narrow-passage", "--plot", "empty"], "output_error", False),
    # sim
    (["sim", "nope"], "invalid_field", False),
    (["sim", "narrow-passage", "--dt", "0"], "invalid_config", True),
    (["sim", "narrow-passage", "--horizon", "0"], "invalid_config", False),
    (["sim", "narrow-passage", "--control-horizon", "9"], "invalid_config", False),
    (["sim", "narrow-passage", "--weights", "W9"], "invalid_config", False),
    (["sim", "narrow-passage", "--max-steps", "0"], "invalid_config", False),
    (["sim", "narrow-passage", "--config", "nope.toml"], "invalid_config", False),
    (["sim", "narrow-passage", "--start", "1", "2", "3"], "invalid_field", False),
    (["sim", "narrow-passage", "--plot", "missing/sim.png"], "output_error", True),
    # goal, watch, cmd, jog (no daemon anywhere)
    (["goal"], None, False),
    (["goal", "nan", "3"], "invalid_goal", True),
    (["goal", "1", "2", "--timeout", "0"], "invalid_goal", False),
    (["goal", "1", "2", "--radius", "-1"], "invalid_goal", False),
    (["goal", "1", "2", "--connect", NOBODY], "no_daemon", True),
    (["goal", "1", "2", "--connect", "bogus"], "bus_error", False),
    (["goal", "1", "2", "--rig", "a/b"], "invalid_config", False),
    (["goal", "1", "2", "--field", "bad.json"], "invalid_field", False),
    (["goal", "1", "2", "--zenoh-config", "nope.json5"], "bus_error", False),
    (["watch", "--connect", "bogus"], "bus_error", False),
    (["watch", "--rig", "a b"], "invalid_config", False),
    (["cmd", "bogus"], None, False),
    (["cmd", "stop", "--connect", NOBODY], "no_daemon", True),
    (["jog"], None, False),
    (["jog", "shoulder", "nan"], "invalid_config", False),
    (["jog", "shoulder", "1", "--connect", NOBODY], "no_daemon", False),
    # log
    (["log"], None, False),
    (["log", "summary", "nope.mcap"], "log_unreadable", True),
    (["log", "summary", "notlog.mcap"], "log_unreadable", False),
    (["log", "summary", "empty"], "log_unreadable", False),
    (["log", "summary", "notlog.mcap", "nope.mcap"], "log_unreadable", False),
    (["log", "plot", "nope.mcap", "out.png"], "log_unreadable", False),
    (["log", "plot", "notlog.mcap", "missing/x.png"], "output_error", True),
    (["log", "recover", "notlog.mcap", "out.mcap"], "log_unreadable", False),
    # ident
    (["ident"], "ident_refused", True),
    (["ident", "--axis", "nope"], "ident_refused", False),
    (["ident", "--axis", "z", "--duration", "-1"], "invalid_config", True),
    (["ident", "--axis", "z", "--rate", "nan"], "invalid_config", False),
    (["ident", "--axis", "z", "--band", "5", "1"], "invalid_config", False),
    (["ident", "--axis", "z", "--order", "0"], "invalid_config", False),
    (["ident", "--axis", "z", "--driver", "bogus"], "invalid_config", False),
    (["ident", "--axis", "z", "--out", "missing/z.toml"], "output_error", True),
    (["ident", "--axis", "z", "--plot", "missing/bode.png"], "output_error", False),
    (["ident", "--from-record", "nope.npz"], "invalid_record", False),
    (["ident", "--from-record", "bad.npz"], "invalid_record", False),
    (["ident", "--axis", "z", "--duration", "10", "--out", "z.toml"], "fit_failed", False),
    # study
    (["study", "nope"], "unknown_study", True),
    (["study", "weights", "--jobs", "0"], None, False),
    (["study", "weights", "--constrained", "bad.json"], "invalid_field", False),
    (["study", "weights", "--config", "nope.toml"], "invalid_config", False),
    (["study", "all", "--replot", "--out", "empty"], "missing_results", False),
    (["study", "all", "--out", "bad.json"], "output_error", True),
    # router (a fleet's), watch --all
    (["router", "--zenoh-config", "nope.json5"], "bus_error", False),
    (["router", "--listen", "bogus"], "bus_error", True),
    (["router", "--max-sessions", "x"], None, False),
    (["watch", "--all", "--connect", NOBODY], "no_daemon", False),
    # run (cheap ones: refused before anything starts)
    (["run", "--config", "nope.toml"], "invalid_config", False),
    (["run", "--rig", "a b"], "invalid_config", False),
    (["run", "--sim-start", "1"], "invalid_config", False),
    (["run", "--driver", "serial", "--sim-start", "1", "16"], "invalid_config", False),
]


def _id(case) -> str:
    return " ".join(case[0])[:60] or "(none)"


def check(r: subprocess.CompletedProcess, code: str | None, argv: list[str]) -> None:
    both = r.stdout + r.stderr
    assert "Traceback" not in both, both
    assert r.returncode == 2, (r.returncode, both)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    if code is None:  # argparse: its usage, then one "error:" line
        assert lines and "error:" in lines[-1], both
        return
    if code == "fit_failed":  # the verdict's lines, then the error line
        assert any("POOR FIT" in ln for ln in lines) and code in lines[-1], both
        return
    assert len(lines) == 1, both
    assert lines[0].startswith(f"shovel {argv[0]}: {code}: "), both


@pytest.mark.parametrize("argv, code", [
    pytest.param(a, c, marks=() if fast else slow, id=_id((a, c, fast)))
    for a, c, fast in CASES])
def test_a_mistake_is_one_line_and_exit_2(desk, argv, code):
    r = shovel(desk, *argv)
    check(r, code, argv)
    assert not (desk / "missing").exists()   # no folder made behind the user's back


@pytest.mark.parametrize("argv, code", [
    pytest.param(a, c, marks=() if fast else slow, id=_id((a, c, fast)))
    for a, c, fast in CASES if c is not None and c != "fit_failed"
    and a[0] not in ("run", "watch", "router") and a[:2] != ["log", "recover"]])
def test_with_json_a_mistake_is_one_json_object(desk, argv, code):
    r = shovel(desk, *argv, "--json")
    assert "Traceback" not in r.stdout + r.stderr
    assert r.returncode == 2, r.stdout + r.stderr
    js = json.loads(r.stdout)     # exactly one object on stdout
    assert js["ok"] is False and js["error"] == code and js["message"]


def test_sim_that_does_not_arrive_exits_3_and_says_so(desk):
    r = shovel(desk, "sim", "narrow-passage", "--max-steps", "3", "--json")
    assert r.returncode == 3 and "Traceback" not in r.stderr
    js = json.loads(r.stdout)
    assert js["ok"] is True and js["reached"] is False and js["steps"] == 3


# -- failed daemon starts: one line, exit 2, no traceback (planner child), no log ----------

def _rig_with(tmp: Path, **driver: str) -> Path:
    """The default rig file with its [driver.KIND] device pointed at one that is missing."""
    text = (CONFIG_DIR / "rig.toml").read_text()
    text = text.replace('path = "models/rt100.toml"',
                        f'path = "{(CONFIG_DIR / "models" / "rt100.toml").as_posix()}"')
    text = text.replace('path = "config/fields/narrow-passage.json"',
                        f'path = "{(CONFIG_DIR / "fields" / "narrow-passage.json").as_posix()}"')
    for old, new in driver.items():
        assert old in text
        text = text.replace(old, new)
    p = tmp / "rig.toml"
    p.write_text(text)
    return p


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _failed_start(desk: Path, code: str, *argv: str) -> str:
    logs = desk / "logs"
    r = shovel(desk, "run", "--log-dir", str(logs), *argv, timeout=120)
    both = r.stdout + r.stderr
    assert "Traceback" not in both and "BrokenPipe" not in both, both
    assert r.returncode == 2, both
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"shovel run: {code}: "), both
    assert not list(logs.glob("*.mcap")) if logs.exists() else True, both
    return lines[0]


@slow
def test_run_on_a_port_in_use(desk):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = _failed_start(desk, "listen_failed", "--listen", f"tcp/127.0.0.1:{port}")
    assert "in use" in line


@slow
@pytest.mark.parametrize("endpoint", ["bogus", "tcp/127.0.0.1:99999"])
def test_run_with_a_bad_listen_endpoint(desk, endpoint):
    line = _failed_start(desk, "bus_error", "--listen", endpoint)
    assert endpoint in line and ".rs:" not in line   # no Rust source locations


@slow
def test_run_with_the_serial_device_missing(desk):
    rig = _rig_with(desk, **{'port = "/dev/ttyUSB0"': 'port = "/dev/shovel-test-missing"'})
    line = _failed_start(desk, "startup_failed", "--config", str(rig), "--driver", "serial",
                         "--listen", f"tcp/127.0.0.1:{_free_port()}")
    assert "/dev/shovel-test-missing" in line


@slow
def test_run_with_the_can_device_missing(desk):
    rig = _rig_with(desk, **{'channel = "can0"': 'channel = "shovelmissing0"'})
    _failed_start(desk, "startup_failed", "--config", str(rig), "--driver", "can",
                  "--listen", f"tcp/127.0.0.1:{_free_port()}")


# -- several logs, progress, the real names of outputs ------------------------------------

def _two_logs(folder: Path) -> list[Path]:
    import time

    from shovel.daemon.logger import McapLogger

    paths = []
    for rig in ("rt100", "rt100b"):
        log = McapLogger(folder, rig)
        log.start()
        log.log("/state", {"t": 0.0, "cycle": 0, "mode": "idle", "plane": [1.0, 16.0]})
        log.close()
        paths.append(log.path)
        time.sleep(0.05)          # distinct modification times: the second is the newest
    return paths


def test_log_summary_takes_several_files_and_a_folder(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    a, b = _two_logs(logs)
    r = shovel(tmp_path, "log", "summary", str(a), str(b), "--json")
    assert r.returncode == 0, r.stderr
    js = json.loads(r.stdout)
    assert [s["file"] for s in js] == [str(a), str(b)]
    r = shovel(tmp_path, "log", "summary", "logs", "--json")      # a folder: its newest
    assert r.returncode == 0 and json.loads(r.stdout)["file"] == f"logs/{b.name}", r.stderr
    r = shovel(tmp_path, "log", "summary", *(str(p) for p in sorted(logs.glob("*.mcap"))))
    assert r.returncode == 0 and r.stdout.count("finalized") == 2


def test_progress_is_said_only_past_a_moment(capsys):
    import time

    from shovel.daemon.cli.progress import saying

    with saying("shovel x", "quick work", after=0.5):
        pass
    assert capsys.readouterr().err == ""
    with saying("shovel x", "slow work", after=0.05):
        time.sleep(0.3)
    err = capsys.readouterr().err
    assert "shovel x: slow work ..." in err and "slow work: done in" in err


def test_study_progress_off_a_terminal_is_a_line_now_and_then():
    import io

    from shovel.daemon.cli.study import _ProgressLines

    out = io.StringIO()
    p = _ProgressLines(out, every=3600.0)
    for k in range(1, 11):
        p(k, 10, {})
    lines = out.getvalue().splitlines()
    assert lines == [lines[0]] and lines[0].startswith("shovel study: 10/10 runs")
    out = io.StringIO()
    p = _ProgressLines(out, every=0.0)
    p(1, 3, {})
    p(2, 3, {})
    assert len(out.getvalue().splitlines()) == 2


@slow
@pytest.mark.parametrize("command", [["sim", "narrow-passage", "--max-steps", "3"],
                                     ["ident", "--axis", "z"]])
def test_plot_without_an_ending_is_named_as_written(desk, command):
    r = shovel(desk, *command, "--plot", "noext", "--json")
    assert r.returncode in (0, 3) and "Traceback" not in r.stderr, r.stderr
    assert (desk / "noext.png").is_file() and not (desk / "noext").exists()
    js = json.loads(r.stdout)
    if "plot" in js:
        assert js["plot"] == "noext.png"


@slow
def test_goal_mistakes_against_a_running_daemon(tmp_path):
    """A wrong --rig is said at once, naming the rig there; a --wait that times out says
    the rig keeps going (and it does)."""
    import time

    from shovel.daemon.spawn import DaemonProcess

    with DaemonProcess(tmp_path / "logs", args=["--sim-start", "1", "16"]) as d:
        ep = d.endpoint
        r = shovel(tmp_path, "goal", "2", "44", "--connect", ep, "--rig", "wrong")
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert "no rig named 'wrong'" in r.stderr and "rt100" in r.stderr
        assert "within" not in r.stderr           # it did not wait for a timeout
        r = shovel(tmp_path, "goal", "2", "44", "--connect", ep, "--wait", "--timeout", "0.5")
        assert r.returncode == 2 and "Traceback" not in r.stderr
        last = r.stderr.strip().splitlines()[-1]
        assert "not_arrived" in last and "keeps moving" in last and "cmd hold" in last
        with d.client() as c:   # and it does keep going: arrives with nobody waiting
            deadline = time.monotonic() + 60
            seen = []
            c.subscribe("state", lambda s: seen.append(s))
            while time.monotonic() < deadline and not any(
                    (s.get("goal") or {}).get("status") == "arrived" for s in seen[-5:]):
                time.sleep(0.2)
            assert any((s.get("goal") or {}).get("status") == "arrived" for s in seen)
