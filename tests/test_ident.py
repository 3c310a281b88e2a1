"""System identification (report ch. 3) on the loopback plant, whose true models are the
App. D ones: the measured H, the fit, the model file, the refusals and the safe stops."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from shovel.config.errors import IdentAborted, IdentRefused, InvalidConfig, InvalidRecord
from shovel.config.rig import load_config
from shovel.config.settings import ident_settings, with_overrides
from shovel.daemon import cli
from shovel.drivers.registry import make_driver
from shovel.ident.excitation import band_limited_noise
from shovel.ident.experiment import run_experiment, run_plan
from shovel.ident.fit import fit_frf, step_response
from shovel.ident.frf import FrequencyResponse, record_frf
from shovel.ident.pid import PIDController
from shovel.ident.pipeline import identify, write_model_file
from shovel.ident.plan import MEASURE, closed_loop_responses, plan_experiment
from shovel.ident.record import Record
from shovel.planning.control.models import load_models

CFG = load_config()
TRUE = load_models(CFG.models_path)
NOISE_COUNTS = 0.5          # encoder noise (std, counts) on top of the whole-count quantization


def loopback(axis: str, seed: int = 0, noise: float = NOISE_COUNTS, **kw):
    return make_driver(CFG, "loopback", clock="stepped", axes=(axis,), noise_counts=noise,
                       seed=seed, **kw)


def measure(axis: str, seed: int = 0, noise: float = NOISE_COUNTS, **over) -> Record:
    s = with_overrides(ident_settings(CFG), seed=seed, **over)
    with loopback(axis, seed, noise) as d:
        return run_experiment(d, CFG, axis, s)


@pytest.fixture(scope="module")
def records():
    # 180 s measured: 89 Welch averages of 4 s, enough for 1 dB / 5 deg at coherence 0.9
    return {ax: measure(ax, seed=3, duration=180.0) for ax in ("shoulder", "z")}


def _matched_poles(fitted: np.ndarray, true: np.ndarray) -> list[tuple[complex, complex]]:
    left = list(fitted)
    pairs = []
    for p in sorted(true, key=abs):
        j = int(np.argmin([abs(q - p) for q in left]))
        pairs.append((p, left.pop(j)))
    return pairs


@pytest.mark.slow   # records: 180 s of each axis simulated once (~14 s)
@pytest.mark.parametrize("axis", ["shoulder", "z"])
def test_measured_H_matches_true_response(records, axis):
    frf = record_frf(records[axis])
    m = frf.mask((0.5, 15.0), 0.9) & (frf.coherence > 0.9)
    # not vacuous: the coherent band covers the low frequencies up to several Hz
    assert m.sum() >= 20 and frf.f[m].max() >= 5.0 and frf.f[m].min() <= 1.0
    ratio = frf.H[m] / TRUE[axis].frequency_response(frf.f[m])
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 1.0
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 5.0
    # S and PS themselves are those of the true loop under the experiment's controller
    s = records[axis].settings
    S, PS, _ = closed_loop_responses(TRUE[axis], PIDController(s.gains_for(axis), 1 / s.rate),
                                     frf.f[m])
    assert np.allclose(frf.S[m], S, rtol=0.15) and np.allclose(frf.PS[m], PS, rtol=0.15)


@pytest.mark.slow   # records: 180 s of each axis simulated once (~14 s)
@pytest.mark.parametrize("axis", ["shoulder", "z"])
def test_fit_poles_gain_and_step_response(records, axis):
    ident = identify(records[axis], CFG.step)
    fit, true = ident.fit, TRUE[axis]
    poles = fit.poles()
    assert fit.iterations["pruned"] == []
    assert poles.size == 4 and abs(poles[0]) < 1e-9          # the integrator, exactly
    assert np.all(poles[1:].real < 0)
    # z's poles are well determined (seeds 0-13: within 4.4 %); the shoulder's real pole
    # (-23.1) sits by its complex pair (|p| = 29.6) and its zeros (|z| = 22), so the data
    # pin it down less (seeds 0-13: within 16 %) while the response matches as closely
    tol = {"z": 0.05, "shoulder": 0.2}[axis]
    for p_true, p_fit in _matched_poles(poles, true.poles()):
        assert abs(p_fit - p_true) <= tol * max(abs(p_true), 1.0), (p_true, p_fit)
    # seeds 0-13: gain within 2.2 % (shoulder) and 1.1 % (z), step within 1.8 % and 1.0 %
    assert fit.velocity_gain() == pytest.approx(true.velocity_gain(), rel=0.03)
    t = np.arange(0.0, 1.0, 0.001)
    y_fit, y_true = step_response(fit, t), step_response(true, t)
    assert np.max(np.abs(y_fit - y_true)) <= 0.03 * np.max(np.abs(y_true))
    err = fit.errors()
    assert err["mag_db_rms"] < 1.0 and err["phase_deg_rms"] < 6.0


@pytest.mark.parametrize("axis", ["shoulder", "z"])
def test_fit_recovers_exact_response(axis):
    """Noiseless data of a known 4-pole model: SK + refinement find it to 1e-6."""
    f = np.arange(0.25, 30.0, 0.25)
    true = TRUE[axis]
    frf = FrequencyResponse(f, np.ones_like(f, complex), np.ones_like(f, complex),
                            true.frequency_response(f), np.full(f.size, 0.99),
                            np.full(f.size, 0.99), 10, 0.25)
    fit = fit_frf(frf, axis, order=4, zeros=2, band=(0.25, 30.0), min_coherence=0.5)
    for p_true, p_fit in _matched_poles(fit.poles(), true.poles()):
        assert abs(p_fit - p_true) < 1e-6 * max(abs(p_true), 1.0)
    assert fit.errors()["mag_db_max"] < 1e-6


@pytest.mark.slow   # a simulated experiment of 24 s or more
def test_quantization_only_spare_poles_are_pruned_or_damped():
    """Whole-count encoders without noise: the quantization error is not white and an
    order-4 fit spends its spare pair on a dipole the data do not need. It is pruned
    (order 2 is what the data support); kept on request, it stays damped (never
    marginally stable). Either way the response is right."""
    rec = measure("z", seed=2, noise=0.0, duration=60.0)
    ident = identify(rec, CFG.step)
    assert ident.fit.order == 2 and len(ident.fit.iterations["pruned"]) == 1
    assert ident.fit.iterations["pruned"][0]["distance"] < 0.01
    kept = identify(rec, CFG.step, replace(rec.settings, prune=False)).fit
    assert kept.order == 4 and kept.cancellations()
    poles = kept.poles()[1:]
    assert np.all(-poles.real >= 0.0199 * np.abs(poles))
    t = np.arange(0.0, 1.0, 0.001)
    y_true = step_response(TRUE["z"], t)
    for fit in (ident.fit, kept):
        assert np.max(np.abs(step_response(fit, t) - y_true)) <= 0.03 * np.max(np.abs(y_true))
        assert fit.velocity_gain() == pytest.approx(TRUE["z"].velocity_gain(), rel=0.02)
    # the genuine dipole of z (resonance 10.5 Hz, anti-resonance 10.2 Hz) is not pruned
    # when the encoder noise makes the data show it (test_fit_poles_gain_and_step_response)


@pytest.mark.slow   # records: 180 s of each axis simulated once (~14 s)
def test_written_model_loads_for_the_mpc(records, tmp_path):
    ident = identify(records["z"], CFG.step)
    out = write_model_file(tmp_path / "models.toml", CFG, ident.discrete, header="test")
    models = load_models(out, list(CFG.plane))          # what the MPC loads
    z = models["z"]
    assert z.dt == CFG.step and z.order == 4
    # the discrete model is the ZOH of the fit: same step response at the samples
    t = np.arange(0, 60) * CFG.step
    y_cont = step_response(ident.fit, np.arange(0.0, t[-1] + 1e-9, 0.001))[::30]
    assert np.allclose(step_response(z, t), y_cont, rtol=1e-3, atol=1e-3)
    assert z.velocity_gain() == pytest.approx(ident.fit.velocity_gain(), rel=1e-6)
    # the other axes are kept as they were
    assert np.allclose(models["shoulder"].A, TRUE["shoulder"].A)
    again = write_model_file(out, CFG, ident.continuous)      # update in place
    assert load_models(again)["z"].dt is None and "elbow" in load_models(again)


@pytest.mark.slow   # records: 180 s of each axis simulated once (~14 s)
def test_record_roundtrip_and_cli_from_record(records, tmp_path, capsys):
    rec = records["shoulder"]
    path = rec.save(tmp_path / "shoulder.npz")
    back = Record.load(path)
    assert back.axis == "shoulder" and np.array_equal(back.y, rec.y)
    assert back.settings == rec.settings
    png, toml = tmp_path / "bode.png", tmp_path / "m.toml"
    code = cli.main(["ident", "--from-record", str(path), "--json", "--plot", str(png),
                     "--out", str(toml)])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    direct = identify(rec, CFG.step).fit
    got = np.array([complex(*p) for p in out["model"]["poles"]])
    assert np.allclose(np.sort_complex(got), np.sort_complex(direct.poles()))
    assert set(out["model"]) >= {"poles", "zeros", "gain", "continuous", "discrete", "fit"}
    assert out["model"]["discrete"]["dt"] == CFG.step
    assert out["model"]["fit"]["bins"] > 20 and out["model"]["fit"]["mag_db_rms"] < 1.0
    assert png.stat().st_size > 20_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert "shoulder" in load_models(toml)
    # a different order redoes the fit from the same record
    assert cli.main(["ident", "--from-record", str(path), "--order", "2", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["model"]["poles"]) == 2


@pytest.mark.slow   # a simulated experiment of 24 s or more
def test_cli_runs_the_loopback_experiment(tmp_path, capsys):
    rec = tmp_path / "z.npz"
    code = cli.main(["ident", "--axis", "z", "--duration", "30", "--json", "--record",
                     str(rec), "--noise-counts", "0.5", "--progress"])
    captured = capsys.readouterr()
    assert code == 0
    out = json.loads(captured.out)
    assert out["experiment"]["ended"] == "completed" and out["axis"] == "z"
    assert out["loopback_check"]["bins"] > 10 and out["loopback_check"]["mag_db_max"] < 1.5
    assert "100%" in captured.err                       # the progress bar ran
    assert Record.load(rec).meta["ended"] == "completed"


def test_cli_refuses_unknown_axis_and_bad_record(tmp_path, capsys):
    assert cli.main(["ident", "--axis", "wrist", "--json"]) == 2
    err = json.loads(capsys.readouterr().out)
    assert err == {"ok": False, "error": "ident_refused", "message": err["message"]}
    assert "wrist" in err["message"]
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    assert cli.main(["ident", "--from-record", str(bad)]) == 2
    assert "invalid_record" in capsys.readouterr().err
    with pytest.raises(InvalidRecord):
        Record.load(tmp_path / "missing.npz")


def _untouched(driver, start: dict) -> bool:
    return driver.writes == 0 and all(
        abs(driver.plant.output()[a] - v) < 1e-9 for a, v in start.items())


@pytest.mark.parametrize("over, match", [
    ({"rate": 2000.0}, "faster than the driver sustains"),
    ({"sine_amplitude": 2000.0, "sine_frequency": 0.005}, "would|needs"),
    ({"center": -60.0}, "end-stop"),
    ({"sine_amplitude": 100.0, "sine_frequency": 2.0}, "counts/s"),
    ({"rate": 50.0}, "too slow"),
])
def test_refused_before_anything_moves(over, match):
    s = with_overrides(ident_settings(CFG), **over)
    with loopback("z") as d:
        start = d.plant.output()
        with pytest.raises(IdentRefused, match=match):
            run_experiment(d, CFG, "z", s)
        assert _untouched(d, start)


def test_unstable_gains_and_unknown_axis_refused():
    s = ident_settings(CFG)
    bad = replace(s, gains={**s.gains, "z": replace(s.gains["z"], kp=40.0)})
    with loopback("z") as d:
        start = d.plant.output()
        with pytest.raises(IdentRefused, match="do not stabilize"):
            run_experiment(d, CFG, "z", bad)
        with pytest.raises(IdentRefused, match="unknown axis"):
            run_experiment(d, CFG, "wrist", s)
        with pytest.raises(IdentRefused, match="driver has no axis"):
            run_experiment(d, CFG, "shoulder", s)
        assert _untouched(d, start)


def test_start_at_end_stop_moves_inside_first():
    """z parked at its top end-stop (0 counts): the run first ramps inside the guard."""
    s = with_overrides(ident_settings(CFG), duration=4.0, resolution=0.5)
    with loopback("z", initial_counts={"z": 0.0}) as d:
        rec = run_experiment(d, CFG, "z", s)
    plan = rec.meta["plan"]
    ax = CFG.axes["z"]
    assert plan["center"] <= ax.counts_max - s.guard_counts - plan["excursion"]
    # (readings carry 0.5 counts of noise: at rest on the stop they may read +1)
    assert rec.y.max() <= ax.counts_max + 3 and rec.y.min() >= ax.counts_min
    excited = rec.y[rec.phase > 0]
    assert excited.max() <= ax.counts_max - s.guard_counts
    assert np.all(np.diff(rec.r[rec.phase == 0]) <= 0)        # ramped straight inside
    assert rec.meta["ended"] == "completed" and np.any(rec.phase == 0)


def test_driver_fault_stops_with_outputs_zeroed():
    s = with_overrides(ident_settings(CFG), duration=10.0)
    with loopback("shoulder") as d:
        def progress(k, n):
            if k >= n // 2 and not d.injected():
                d.inject("disconnect")
        with pytest.raises(IdentAborted, match="link_lost") as e:
            run_experiment(d, CFG, "shoulder", s, progress=progress)
        assert d._plant_input()["shoulder"] == 0.0         # the amplifier is unpowered
        assert d.outputs == {"shoulder": 0.0} and not d.health().ok
        d.clear_faults()
    rec = e.value.record
    assert rec.meta["ended"] == "fault" and 0 < rec.t.size < 13_000
    assert np.all(np.isfinite(rec.u))


def test_guard_band_stops_the_run():
    s = with_overrides(ident_settings(CFG), duration=4.0, resolution=0.5)
    with loopback("shoulder") as d:
        plan = plan_experiment(CFG, "shoulder", float(d.read().counts["shoulder"]), s,
                               min_step=d.min_step())
        plan.guard = (plan.center - 3.0, plan.center + 3.0)   # far tighter than the noise
        with pytest.raises(IdentAborted, match="guard band") as e:
            run_plan(d, plan)
        assert d.health().detail["outputs"] == {"shoulder": 0.0}
        assert d._plant_input()["shoulder"] == 0.0
    assert e.value.record.meta["ended"] == "guard"


@pytest.mark.slow   # a simulated experiment of 24 s or more
def test_sine_only_check_reads_H_at_the_sines():
    s = with_overrides(ident_settings(CFG), duration=24.0, excitation="sines",
                       sine_check=(1.0, 3.0, 6.0, 9.0))
    with loopback("z", seed=1) as d:
        rec = run_experiment(d, CFG, "z", s)
    ident = identify(rec, CFG.step, replace(s, min_coherence=0.0, order=2, zeros=0,
                                            band=(0.25, 20.0)),
                     sines=rec)
    chk = ident.sines
    assert np.allclose(chk.f, [1.0, 3.0, 6.0, 9.0])
    assert np.all(chk.coh_PS > 0.9) and np.all(chk.coh_S > 0.99)
    ratio = chk.H / TRUE["z"].frequency_response(chk.f)
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 1.0
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 5.0
    # between the sines there is no information: coherence is low there
    frf = ident.frf
    between = (frf.f > 1.2) & (frf.f < 2.8)
    assert np.median(frf.coherence[between]) < 0.5


# 20 Hz: a 50 ms period and a 250 ms stall limit, to ride out a busy shared machine
WALL = {"rate": 20.0, "duration": 2.0, "settle": 0.5, "fade": 0.5, "resolution": 1.0,
        "band": (0.5, 5.0), "noise_corner": 5.0}


@pytest.mark.slow   # seconds of real time
def test_wall_clock_run_keeps_its_rate():
    s = with_overrides(ident_settings(CFG), **WALL)
    rec = None
    for _attempt in range(3):     # a loaded CI machine may starve any process: retry
        with make_driver(CFG, "loopback", clock="wall", axes=("shoulder",)) as d:
            try:
                rec = run_experiment(d, CFG, "shoulder", s)
                break
            except IdentAborted as e:
                assert e.record.meta["ended"] == "rate", e.message
    assert rec is not None, "20 Hz was not sustained in three attempts"
    assert rec.meta["stepped"] is False and rec.meta["ended"] == "completed"
    assert abs(np.median(np.diff(rec.t)) - 0.05) < 0.005
    # a fixed grid: late samples are caught up, the time base does not drift
    assert abs(rec.t[-1] - (rec.t.size - 1) * 0.05) < 0.1


@pytest.mark.slow   # seconds of real time
def test_wall_clock_stall_aborts_with_outputs_zeroed():
    s = with_overrides(ident_settings(CFG), **WALL)

    def progress(k, n):
        if k >= n // 2:
            time.sleep(0.6)           # the loop stalls (a swapped-out process)
    for _attempt in range(3):     # a loaded machine may starve the run before the stall: retry
        # no amplifier watchdog (command_timeout_s): it would zero the input in the stall
        # and the driver's stall check would end the run first; this tests the rate check
        with make_driver(CFG, "loopback", clock="wall", axes=("shoulder",),
                         command_timeout_s=0) as d:
            with pytest.raises(IdentAborted) as e:
                run_experiment(d, CFG, "shoulder", s, progress=progress)
            assert d.outputs == {"shoulder": 0.0} and d._plant_input()["shoulder"] == 0.0
        meta = e.value.record.meta
        if meta["samples"] >= meta["plan"]["steps"] // 2:    # it got as far as the stall
            break
    else:
        pytest.fail(f"every attempt aborted before the stall, the last: {e.value.message}")
    assert e.match("stalled")
    assert e.value.record.meta["ended"] == "rate"


def test_band_limited_noise_spectrum():
    w = band_limited_noise(200_000, 0.4, 20.0, 1000.0, seed=5)
    assert np.std(w) == pytest.approx(0.4, rel=1e-9)
    f, p = signal.welch(w, 1000.0, nperseg=4000)
    low = p[(f > 1) & (f < 5)].mean()
    at_corner = p[np.argmin(np.abs(f - 20.0))]
    assert at_corner / low == pytest.approx(0.5, rel=0.25)        # -3 dB at the corner
    assert p[np.argmin(np.abs(f - 80.0))] / low < 0.01            # 2nd order: -24 dB/2 oct
    # a different seed is a different, uncorrelated stream
    w2 = band_limited_noise(200_000, 0.4, 20.0, 1000.0, seed=6)
    assert abs(np.corrcoef(w, w2)[0, 1]) < 0.02


@pytest.mark.slow   # records: 180 s of each axis simulated once (~14 s)
def test_measurement_uses_only_the_measure_phase(records):
    rec = records["z"]
    m = rec.measured()
    assert m["w"].size == int(np.sum(rec.phase == MEASURE)) == 180_000
    assert np.allclose(rec.e, rec.r - rec.y)


@pytest.mark.parametrize("ident_tbl, match", [
    ({"wrist": {"kp": 1.0}}, "no such axis"),
    ({"z": {"kp": 0.1, "kq": 1}}, r"\[ident.z\]: unknown setting\(s\) 'kq'; allowed: kp"),
    ({"nois_rms": 0.3}, r"\[ident\]: unknown setting\(s\) 'nois_rms'; allowed: rate"),
    ({"noise_rms": 2.0}, "exceeds the input range"),
    ({"band": [5.0, 1.0]}, "band"),
    ({"order": 0}, "order"),
    ({"min_coherence": 1.5}, "min_coherence"),
])
def test_bad_ident_config(tmp_path, ident_tbl, match):
    import tomllib

    from shovel.config.rig import parse_config

    data = tomllib.loads(CFG.path.read_text())
    data["ident"] = ident_tbl
    with pytest.raises(InvalidConfig, match=match):   # refused as the file is read
        parse_config(data, tmp_path / "rig.toml")


@pytest.mark.slow   # records: 180 s of each axis simulated once (~14 s)
def test_shovel_sim_reaches_the_goal_with_identified_models(records, tmp_path, capsys):
    """The identified shoulder and z models, written where the rig's model file goes,
    drive ``shovel sim`` (MPC + loopback plant) to the goal without a collision."""

    models = tmp_path / "ident.toml"
    for axis in ("shoulder", "z"):
        write_model_file(models, CFG, identify(records[axis], CFG.step).discrete,
                         header=f"{axis} identified")
    assert models.read_text().startswith("# shoulder identified\n# z identified\n")
    got = load_models(models)
    assert got["shoulder"].source.startswith("shovel ident")
    assert got["z"].source.startswith("shovel ident") and got["elbow"].source == "report App. D"
    text = CFG.path.read_text()
    text = text.replace('path = "models/rt100.toml"', f'path = "{models.as_posix()}"')
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    assert load_config(rig).models_path == models
    code = cli.main(["sim", "constrained", "--config", str(rig), "--json",
                     "--max-steps", "600"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["reached"] and not out["collided"], \
        {k: out.get(k) for k in ("steps", "min_clearance", "fallbacks", "message")}
