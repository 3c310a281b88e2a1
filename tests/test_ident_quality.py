"""The identification judges its own fit (issue 19): a model from too short a record is
refused (not written, exit 2, the reasons on stderr and in the JSON), a good one written.

Real runs of ``shovel ident`` on the loopback plant (App. D models), stepped clock."""

from __future__ import annotations

import json

import pytest

from shovel.daemon import cli


def _ident(capsys, *argv: str) -> tuple[int, dict, str]:
    code = cli.main(["ident", *argv, "--json"])
    cap = capsys.readouterr()
    return code, json.loads(cap.out), cap.err


@pytest.mark.parametrize("axis, reason", [
    ("z", "right-half-plane zero"),          # and a 30 Hz resonance the data never saw
    ("shoulder", "the fit misses the measurement"),
])
def test_a_10_s_record_gives_a_poor_model_that_is_refused(capsys, tmp_path, axis, reason):
    out = tmp_path / "m.toml"
    code, js, err = _ident(capsys, "--axis", axis, "--duration", "10", "--out", str(out))
    assert code == 2 and js["ok"] is False and js["error"] == "fit_failed"
    assert js["quality"]["verdict"] == "poor"
    assert any(reason in p for p in js["quality"]["problems"])
    assert "POOR FIT" in err and reason in err and "Traceback" not in err
    assert not out.exists()
    # the user may insist, and is still told
    code, js, err = _ident(capsys, "--axis", axis, "--duration", "10", "--out", str(out),
                           "--accept-poor-fit")
    assert code == 0 and js["ok"] is True and out.is_file() and "POOR FIT" in err


def test_z_resonance_outside_the_coherent_band_is_named(capsys):
    code, js, _ = _ident(capsys, "--axis", "z", "--duration", "10")
    assert code == 0     # nothing written, nothing refused: the verdict is in the output
    assert any("resonance at 30" in p and "not coherent" in p
               for p in js["quality"]["problems"])


@pytest.mark.slow
def test_the_default_record_is_judged_good_and_written(capsys, tmp_path):
    out = tmp_path / "z.toml"
    code, js, err = _ident(capsys, "--axis", "z", "--out", str(out))
    assert code == 0 and js["quality"]["verdict"] == "good" and out.is_file()
    assert "POOR FIT" not in err


@pytest.mark.parametrize("flag, value", [("--duration", "-1"), ("--rate", "0"),
                                         ("--min-coherence", "2")])
def test_an_option_error_names_the_option(capsys, flag, value):
    code = cli.main(["ident", "--axis", "z", flag, value])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith(f"shovel ident: invalid_config: {flag}:")
    assert "[ident]" not in err and "\n" not in err
