"""``shovel plan``: JSON on success, one error code per failure (exit 2), never a traceback."""

import json
import math
import subprocess
import sys

import pytest

from shovel.daemon.cli import main


def run_json(capsys, *argv):
    code = main(["plan", *argv, "--json"])
    out = capsys.readouterr().out
    return code, json.loads(out)


def test_success_json(capsys):
    code, out = run_json(capsys, "one-block")
    assert code == 0 and out["ok"] is True
    assert out["waypoints"] == [[1, 24], [3, 14], [5, 14], [7, 24]]
    assert out["length"] == 2 * math.sqrt(104) + 2     # printed at full precision
    assert (out["nodes"], out["edges"], out["edges_pruned"]) == (6, 8, 0)
    assert out["segments"][0] == {"type": "line", "from": [1, 24], "to": [3, 14]}


def test_start_goal_and_margin_options(capsys, tmp_path):
    code, out = run_json(capsys, "one-block", "--start", "1", "30", "--goal", "7", "30",
                         "--margin", "0.5")
    assert code == 0
    assert out["waypoints"] == [[1, 30], [2.5, 40.5], [5.5, 40.5], [7, 30]]
    assert out["margin"] == 0.5
    p = tmp_path / "f.json"
    p.write_text(json.dumps({"obstacles": [], "start": [0, 0], "goal": [3, 4]}))
    code, out = run_json(capsys, str(p))
    assert (code, out["length"]) == (0, 5.0)


@pytest.mark.parametrize("argv, error", [
    (["start-in-block"], "start_in_obstacle"),
    (["one-block", "--goal", "4", "20"], "goal_in_obstacle"),
    (["one-block", "--start", "-1", "20"], "out_of_bounds"),
    (["narrow-passage", "--margin", "5"], "no_path"),
    (["no-such-field"], "invalid_field"),
    (["one-block", "--margin", "-1"], "invalid_field"),
    (["one-block", "--start", "nan", "1"], "invalid_field"),
])
def test_failure_codes(capsys, argv, error):
    code, out = run_json(capsys, *argv)
    assert code == 2
    assert out["ok"] is False and out["error"] == error and out["message"]


@pytest.mark.parametrize("text", [
    "", "{", "[]", "null", '{"obstacles": 1}', '{"obstacles": [{"min": [0, 0]}]}',
    '{"obstacles": [{"min": [0, 0], "max": [1]}]}',
    '{"obstacles": [{"min": [2, 0], "max": [1, 1]}]}',
    '{"obstacles": [{"min": [0, NaN], "max": [1, 1]}]}',
    '{"obstacles": [{"min": [0, 0], "max": [1, Infinity]}]}',
    '{"obstacles": [], "start": [0, 0, 0], "goal": [1, 1]}',
    '{"obstacles": [], "start": [0, 0]}', '{"obstacles": [], "bounds": [0, 0, 1]}',
    '{"obstacles": [], "start": ["a", 0], "goal": [1, 1]}',
    '{"obstacles": [], "start": [true, 0], "goal": [1, 1]}',
    '{"obstacles": [], "start": [1e400, 0], "goal": [1, 1]}',
    '{"obstacles": [], "bounds": [1, 0, 0, 1], "start": [0, 0], "goal": [1, 1]}',
    '{"obstacles": [], "extra": 1}', '\xff\xfe',
])
def test_malformed_fields_give_invalid_field(capsys, tmp_path, text):
    p = tmp_path / "bad.json"
    p.write_bytes(text.encode("latin-1"))
    code, out = run_json(capsys, str(p))
    assert code == 2 and out["error"] == "invalid_field"
    assert "bad.json" in out["message"]


def test_human_summary_and_error_line(capsys):
    assert main(["plan", "narrow-passage"]) == 0
    out = capsys.readouterr().out
    assert "narrow-passage: route of length 29.4883" in out and "(5, 24) -> (5, 36)" in out
    assert main(["plan", "start-in-block"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("shovel plan: start_in_obstacle: start-in-block: start")
    assert len(captured.err.strip().splitlines()) == 1


def test_plot_writes_a_png(capsys, tmp_path):
    out = tmp_path / "route.png"
    code, js = run_json(capsys, "narrow-passage", "--plot", str(out))
    assert code == 0 and js["plot"] == str(out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    # a failure still draws the field (fig. 4.7) and reports the error
    fail = tmp_path / "fail.png"
    code, js = run_json(capsys, "start-in-block", "--plot", str(fail))
    assert code == 2 and js["error"] == "start_in_obstacle"
    assert fail.read_bytes()[:4] == b"\x89PNG"
    # an unwritable picture is an error of its own, not a traceback
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, js = run_json(capsys, "one-block", "--plot", str(blocker / "x.png"))
    assert code == 2 and js["error"] == "output_error"


def test_plot_names_the_file_it_writes_and_makes_no_folder(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, js = run_json(capsys, "narrow-passage", "--plot", "noext")
    assert code == 0 and js["plot"] == "noext.png"
    assert (tmp_path / "noext.png").read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "noext").exists()
    # a missing folder is refused before the work, not made behind the user's back
    code, js = run_json(capsys, "narrow-passage", "--plot", "sub/route.png")
    assert code == 2 and js["error"] == "output_error" and "mkdir -p sub" in js["message"]
    assert not (tmp_path / "sub").exists()
    code, js = run_json(capsys, "narrow-passage", "--plot", "route.bogus")
    assert code == 2 and js["error"] == "output_error" and "'.bogus'" in js["message"]


def test_entry_point_never_prints_a_traceback(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"obstacles": [{"min": [0, 0], "max": [1, "x"]}]}')
    r = subprocess.run([sys.executable, "-m", "shovel.daemon", "plan", str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "obstacle 0" in r.stderr
