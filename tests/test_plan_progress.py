"""A long plan shows its progress (issue 18 part 5): phase and fraction on stderr, lines
off a terminal, one redrawn bar on a terminal (daemon/cli/progress.py)."""

import io
import json
import re
import time

from shovel.daemon.cli import main
from shovel.daemon.cli import plan as plan_cli
from shovel.daemon.cli.progress import Progress, saying


def test_a_slow_3d_plan_prints_its_phases_and_fractions_off_a_terminal(capsys, monkeypatch):
    # truck-3d at spacing 2 (about a second) with the threshold at 0, so that the test does
    # not depend on the machine's speed (the threshold itself: the last test)
    monkeypatch.setattr(plan_cli, "PROGRESS_AFTER", 0.0)
    assert main(["plan", "truck-3d", "--edge-spacing", "2", "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["ok"] is True                  # stdout stays the JSON alone
    lines = err.splitlines()
    assert lines[0] == "shovel plan: planning truck-3d (9 obstacles) ..."
    graph = [float(m.group(1)) for m in
             (re.match(r"shovel plan: visibility graph: (\d+) % \(", x) for x in lines) if m]
    assert graph[0] == 0 and graph[-1] == 100 and graph == sorted(graph)
    assert len(graph) >= 5                                          # a line per tenth
    assert len(graph) == len(set(int(g // 10) for g in graph))
    assert "shovel plan: search: 100 %" in err
    assert "\r" not in err                                          # no bar in a log
    assert re.match(r"shovel plan: planning truck-3d \(9 obstacles\): done in \d+\.\d s",
                    lines[-1])


def test_a_quick_plan_says_nothing(capsys):
    assert main(["plan", "over-the-wall-3d", "--json"]) == 0
    assert capsys.readouterr().err == ""


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_on_a_terminal_the_progress_is_one_bar_redrawn():
    term = _Terminal()
    with saying("shovel plan", "planning x", after=0.0, stream=term) as progress:
        time.sleep(0.01)
        for k in range(5):
            progress("visibility graph", k / 4)
        progress("search", 1.0)
    text = term.getvalue()
    assert text.startswith("shovel plan: planning x ...\n")
    bars = text.split("\n")[1].split("\r")[1:]
    assert len(bars) == 6 and "[" + "#" * 30 + "] 100 %" in bars[4]
    assert bars[0].startswith("shovel plan: visibility graph [" + "." * 30 + "]   0 %")
    assert bars[5].startswith("shovel plan: search [")
    assert text.endswith("s\n") and "done in" in text.split("\n")[2]


def test_nothing_is_shown_before_the_threshold_and_a_failure_says_no_done():
    log = io.StringIO()
    p = Progress("shovel plan", "planning x", after=60.0, stream=log)
    p("visibility graph", 0.5)
    p.finish(True)
    assert log.getvalue() == ""
    log = io.StringIO()
    try:
        with saying("shovel plan", "planning x", after=0.0, stream=log) as progress:
            time.sleep(0.01)
            progress("visibility graph", 0.3)
            raise KeyError("x")
    except KeyError:
        pass
    assert log.getvalue() == ("shovel plan: planning x ...\n"
                              + log.getvalue().splitlines()[1] + "\n")
    assert "done" not in log.getvalue()
