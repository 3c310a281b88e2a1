"""``shovel ident``: identify one axis by the closed-loop 3-point measurement (report §3).

Runs the experiment on the rig (or the loopback plant, stepped as fast as it goes),
estimates S, PS and H, fits a continuous model with an integrator, discretizes it at the
MPC's step and writes it into a model file the MPC loads (``--out``). ``--record`` keeps
the raw signals; ``--from-record`` redoes the analysis from them without the rig.
"""

from __future__ import annotations

import argparse
import sys
import time


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "ident", help="identify an axis: closed-loop frequency response and model fit",
        description="Closed-loop 3-point frequency-response measurement of one axis "
                    "(report §3), model fit, model file for the MPC.")
    p.add_argument("--axis", help="the axis to identify (shoulder, z, elbow)")
    p.add_argument("--config", help="rig configuration (default: the shipped rig.toml)")
    p.add_argument("--driver", help="back end: loopback (default), can, serial")
    p.add_argument("--rate", type=float, help="experiment rate, Hz (default 1000)")
    p.add_argument("--duration", type=float, help="seconds measured (default 60)")
    p.add_argument("--order", type=int, help="poles of the model, integrator included "
                                             "(default 4)")
    p.add_argument("--zeros", type=int, help="zeros of the model (default order - 2)")
    p.add_argument("--keep-order", action="store_true",
                   help="keep the order even where a pole-zero pair nearly cancels")
    p.add_argument("--out", metavar="MODEL.toml",
                   help="write the fitted model (discrete at the MPC step) into this model "
                        "file; other axes are kept from it or from the rig's model file")
    p.add_argument("--accept-poor-fit", action="store_true",
                   help="write --out even when the fit is judged poor (docs/ident.md, "
                        "'Judging the fit'); without it a poor model is refused, exit 2")
    p.add_argument("--continuous", action="store_true",
                   help="write the continuous model instead (discretized when loaded)")
    p.add_argument("--plot", metavar="BODE.png", help="Bode plot with coherences")
    p.add_argument("--record", metavar="FILE.npz", help="save the raw signals")
    p.add_argument("--from-record", metavar="FILE.npz",
                   help="analyse a saved record instead of running the experiment")
    p.add_argument("--check-sines", action="store_true",
                   help="after the noise run, the sine-only check (sines instead of noise); "
                        "with --from-record FILE.npz, read FILE-sines.npz")
    p.add_argument("--noise-rms", type=float, help="RMS of the noise w (normalized input)")
    p.add_argument("--amplitude", type=float, help="reference sine amplitude, counts")
    p.add_argument("--sine-frequency", type=float, help="reference sine frequency, Hz")
    p.add_argument("--center", type=float, help="counts to centre the experiment on "
                                                "(default: nearest safe to the start)")
    p.add_argument("--resolution", type=float, help="Welch resolution, Hz (default 0.25)")
    p.add_argument("--band", type=float, nargs=2, metavar=("FMIN", "FMAX"),
                   help="band the fit may use, Hz")
    p.add_argument("--min-coherence", type=float, help="fit only bins above this")
    p.add_argument("--seed", type=int, help="seed of the noise (default 0)")
    p.add_argument("--noise-counts", type=float,
                   help="loopback only: encoder noise of the simulated plant (counts)")
    p.add_argument("--progress", action="store_true",
                   help="show the progress bar even when stderr is not a terminal")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


class _Bar:
    """A one-line progress bar on stderr."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label, self.enabled = label, enabled
        self.t0 = time.perf_counter()
        self.last = -1

    def __call__(self, k: int, n: int) -> None:
        if not self.enabled:
            return
        pct = int(100 * k / max(n, 1))
        if pct == self.last:
            return
        self.last = pct
        filled = pct * 30 // 100
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (30 - filled)}] {pct:3d}% "
                         f"{time.perf_counter() - self.t0:5.1f} s")
        if k >= n:
            sys.stderr.write("\n")
        sys.stderr.flush()


#: ``[ident]`` setting -> the option that sets it (an option's error names the option)
FLAGS = {"rate": "--rate", "duration": "--duration", "noise_rms": "--noise-rms",
         "sine_amplitude": "--amplitude", "sine_frequency": "--sine-frequency",
         "center": "--center", "seed": "--seed", "order": "--order", "zeros": "--zeros",
         "resolution": "--resolution", "band": "--band", "min_coherence": "--min-coherence"}


def _check_options(base, given: dict) -> None:
    """Each option given checked alone against ``base`` settings, so that its error names
    the option (``--duration must be ...``), not the rig file's ``[ident]`` table."""
    import re

    from shovel.config.errors import InvalidConfig
    from shovel.config.settings import with_overrides

    for key, value in given.items():
        if value is None or key not in FLAGS:
            continue
        try:
            with_overrides(base, where="\0", **{key: value})
        except InvalidConfig as e:
            msg = re.sub(r"\0:? (" + re.escape(key) + r" )?", "", e.message)
            raise InvalidConfig(f"{FLAGS[key]}: {msg}") from None


def run(args: argparse.Namespace) -> int:
    from shovel.config.errors import IdentRefused
    from shovel.config.output import output_file, picture_file
    from shovel.config.rig import load_config
    from shovel.config.settings import ident_settings, with_overrides
    from shovel.daemon.jsonio import dumps
    from shovel.ident.pipeline import identify, write_model_file
    from shovel.ident.record import Record

    # outputs checked before the experiment: output_error at once, with the real names
    if args.out:
        args.out = str(output_file(args.out, "--out", (".toml",), ".toml"))
    if args.plot:
        args.plot = str(picture_file(args.plot))
    if args.record:
        args.record = str(output_file(args.record, "--record", (".npz",), ".npz"))
    cfg = load_config(args.config)
    analysis = {"order": args.order, "zeros": args.zeros, "resolution": args.resolution,
                "band": tuple(args.band) if args.band else None,
                "min_coherence": args.min_coherence,
                "prune": False if args.keep_order else None}
    sines = None
    if args.from_record:
        rec = Record.load(args.from_record)
        if args.axis and args.axis != rec.axis:
            raise IdentRefused(f"{args.from_record} is a record of {rec.axis}, not "
                               f"{args.axis}")
        _check_options(rec.settings, analysis)
        settings = with_overrides(rec.settings, **analysis)
        kind = str(rec.meta.get("driver", "record"))
        if args.check_sines:
            from pathlib import Path

            p = Path(args.from_record)
            sines = Record.load(p.with_name(p.stem + "-sines.npz"))
    else:
        if not args.axis:
            raise IdentRefused("--axis is required (or --from-record FILE.npz)")
        if args.axis not in cfg.axes:
            raise IdentRefused(f"unknown axis {args.axis!r} (axes: {', '.join(cfg.axes)})")
        options = dict(rate=args.rate, duration=args.duration, noise_rms=args.noise_rms,
                       sine_amplitude=args.amplitude, sine_frequency=args.sine_frequency,
                       center=args.center, seed=args.seed, **analysis)
        _check_options(cfg.ident, options)
        settings = ident_settings(
            cfg, rate=args.rate, duration=args.duration, noise_rms=args.noise_rms,
            sine_amplitude=args.amplitude, sine_frequency=args.sine_frequency,
            center=args.center, seed=args.seed, **analysis)
        rec, sines, kind = _measure(cfg, args, settings)
    from shovel.config.errors import FitFailed
    from shovel.ident.quality import judge

    ident = identify(rec, cfg.step, settings, sines)
    result = ident.to_json(cfg.step)
    prior = _prior(cfg, rec.axis)
    if kind == "loopback" and prior is not None:
        result["loopback_check"] = ident.compare(prior)
    quality = judge(ident, prior, "the true plant" if kind == "loopback" else
                    "the rig's model file")
    result["quality"] = quality.to_json()
    refuse = quality.problems and args.out and not args.accept_poor_fit
    if args.out and not refuse:
        model = ident.continuous if args.continuous else ident.discrete
        p = write_model_file(args.out, cfg, model,
                             header=f"{rec.axis} identified by shovel ident ({kind}, "
                                    f"{rec.rate:g} Hz, {rec.measured()['t'].size / rec.rate:g} "
                                    f"s measured, order {ident.fit.order}); other axes kept")
        result["out"] = str(p)
    if args.plot:
        from shovel.ident.plot import plot_bode

        plot_bode(args.plot, ident.frf, ident.fit, prior,
                  "true plant (loopback)" if kind == "loopback" else "rig model file",
                  ident.sines, title=f"{rec.axis}: measured H, fitted model, coherence")
        result["plot"] = str(args.plot)
    refused = None
    if refuse:  # one JSON object with --json: the result, marked as the error it is
        refused = FitFailed(f"the fit is poor ({len(quality.problems)} problem(s)): not "
                            f"written to {args.out} (measure longer, e.g. --duration 60, or "
                            f"--accept-poor-fit)")
        result.update(refused.to_json())
    if args.json:
        print(dumps(result))
    else:
        _print_summary(result)
    _say_quality(quality)
    if refused is not None:
        if not args.json:
            print(f"shovel ident: {refused.code}: {refused.message}", file=sys.stderr)
        return 2
    return 0


def _say_quality(q) -> None:  # noqa: ANN001 - an ident.quality.Quality
    """The judgement, loudly, on stderr (also with --json: the JSON has it as well)."""
    if q.problems:
        print("shovel ident: POOR FIT, do not drive the rig with this model:", file=sys.stderr)
        for p in q.problems:
            print(f"  - {p}", file=sys.stderr)
    for w in q.warnings:
        print(f"shovel ident: WARNING: {w}", file=sys.stderr)


def _prior(cfg, axis: str):
    """The rig's model of ``axis`` as the continuous plant it stands for (what the
    loopback simulates; a discrete model's own response would add its hold's delay), or
    None."""
    from shovel.config.errors import ShovelError
    from shovel.planning.control.models import load_models

    try:
        m = load_models(cfg.models_path).get(axis)
        return None if m is None else m.to_continuous()
    except ShovelError:
        return None


def _measure(cfg, args, settings):
    """Run the experiment (and the optional sine check) on the chosen driver."""
    from dataclasses import replace

    from shovel.config.errors import IdentAborted
    from shovel.drivers.registry import make_driver
    from shovel.ident.experiment import run_experiment

    kind = args.driver or cfg.driver.kind
    options = {}
    if kind == "loopback":
        # stepped: the simulation runs as fast as it goes, timed by its own clock
        options = {"clock": "stepped", "axes": (args.axis,)}
        if args.noise_counts is not None:
            options["noise_counts"] = args.noise_counts
    elif args.noise_counts is not None:
        from shovel.config.errors import IdentRefused

        raise IdentRefused("--noise-counts is for the loopback driver only")
    driver = make_driver(cfg, kind, **options)
    show = args.progress or sys.stderr.isatty()
    sines = None
    wall = not driver.stepped
    if wall:
        _realtime(cfg)
    driver.open()
    try:
        try:
            rec = run_experiment(driver, cfg, args.axis, settings,
                                 progress=_Bar(f"ident {args.axis}", show))
        except IdentAborted as e:
            if args.record and e.record is not None:
                e.record.save(args.record)
                e.message += f" (partial record saved to {args.record})"
            raise
        if args.record:
            rec.save(args.record)
        if args.check_sines:
            s2 = replace(settings, excitation="sines", center=rec.meta["plan"]["center"])
            sines = run_experiment(driver, cfg, args.axis, s2,
                                   progress=_Bar(f"sines {args.axis}", show))
            if args.record:
                from pathlib import Path

                p = Path(args.record)
                sines.save(p.with_name(p.stem + "-sines.npz"))
    finally:
        # best effort: after a lost link the stop itself fails; the fault is what matters
        for step in (driver.stop, driver.close):
            try:
                step()
            except Exception:  # noqa: BLE001
                pass
        if wall:
            _normal_scheduling()
    return rec, sines, kind


def _realtime(cfg) -> None:
    """On the wall clock, the daemon's real-time settings (``[daemon]``) for the run: a
    1 kHz loop in Python needs them on a busy machine (docs/ident.md)."""
    from shovel.daemon.realtime import apply_realtime

    d = cfg.daemon
    print("shovel ident: " + apply_realtime(d.realtime_priority, list(d.cpus), d.mlockall).line(),
          file=sys.stderr)


def _normal_scheduling() -> None:
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def _print_summary(r: dict) -> None:
    m = r["model"]
    fit = m["fit"]
    print(f"{r['axis']}: {r['experiment'].get('samples')} samples at {r['rate']:g} Hz "
          f"({r['frf']['averages']} Welch averages, {r['frf']['resolution']:g} Hz)")
    band = r["frf"]["coherence_above_0.9"]
    print("  coherence > 0.9: " + (f"{band[0]:g} .. {band[1]:g} Hz" if band else "nowhere"))
    print(f"  model: order {m['order']}, velocity gain {m['gain']:.4g} counts/s per unit input")
    print("  poles [rad/s]: " + ", ".join(_c(p) for p in m["poles"]))
    print("  zeros [rad/s]: " + (", ".join(_c(z) for z in m["zeros"]) or "none"))
    print(f"  fit over {fit['bins']} bins {fit['f_min']:g} .. {fit['f_max']:g} Hz: "
          f"magnitude rms {fit['mag_db_rms']:.2f} dB (max {fit['mag_db_max']:.2f}), "
          f"phase rms {fit['phase_deg_rms']:.2f} deg (max {fit['phase_deg_max']:.2f})")
    for c in fit.get("pruned", []):
        print(f"  pruned: pole {_c(c['pole'])} with zero {_c(c['zero'])} "
              f"({100 * c['distance']:.2f} % apart; cost x{c['cost_ratio']:.3f} without): "
              f"order {fit['requested_order']} -> {m['order']}")
    for c in fit.get("kept", []):
        print(f"  note: pole {_c(c['pole'])} is {100 * c['distance']:.1f} % from zero "
              f"{_c(c['zero'])}; kept, the data support it (the fit without it costs "
              f"x{c['cost_ratio']:.2f})")
    if not fit.get("kept"):
        for c in m.get("near_cancellations", []):
            print(f"  note: pole {_c(c['pole'])} is {100 * c['distance']:.1f} % from zero "
                  f"{_c(c['zero'])}: a mode the data hardly see (a lower --order may do)")
    lc = r.get("loopback_check")
    if lc and lc.get("bins"):
        print(f"  measured vs true plant ({lc['bins']} bins up to {lc['f_max']:g} Hz with "
              f"coherence > 0.9): max {lc['mag_db_max']:.2f} dB, {lc['phase_deg_max']:.2f} deg")
    for s in r.get("sine_check", []):
        print(f"  sine {s['f']:g} Hz: {s['mag_db']:.2f} dB, {s['phase_deg']:.1f} deg "
              f"(coherence S {s['coh_S']:.3f}, PS {s['coh_PS']:.3f})")
    if "out" in r:
        print(f"  model written to {r['out']}")
    if "plot" in r:
        print(f"  plot written to {r['plot']}")


def _c(p: list[float]) -> str:
    re_, im = p
    return f"{re_:.4g}" if im == 0 else f"{re_:.4g}{im:+.4g}j"
