"""``shovel study NAME [--out DIR] [--jobs N]``: the report's simulation study (ch. 7).

Runs a study's grid of closed-loop simulations (:mod:`shovel.planning.study.study`) over the
cores, with a progress bar on stderr, and writes per study a CSV, a markdown table and
the figures drawn like the report's.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

STUDY_NAMES = ("reference", "step-size", "constant-horizon", "weights", "horizons", "all")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {v}")
    return v


def _number(text: str, allow_zero: bool) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (v >= 0 if allow_zero else v > 0) or v == float("inf"):
        kind = "a finite number >= 0" if allow_zero else "a finite positive number"
        raise argparse.ArgumentTypeError(f"must be {kind}, not {text}")
    return v


def _positive_float(text: str) -> float:
    return _number(text, allow_zero=False)


def _non_negative_float(text: str) -> float:
    return _number(text, allow_zero=True)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "study", help="run the report's simulation study (ch. 7): tables and figures",
        description="Run one of the report's studies (ch. 7) -- reference (7.1), step-size "
                    "(7.2), constant-horizon (7.3), weights (7.4), horizons (7.5) -- or all, "
                    "in the constrained and unconstrained fields with the plant equal to "
                    "the controller's model and with the full identified model; write a "
                    "CSV, a markdown table and the figures per study.")
    p.add_argument("name", metavar="NAME", help="|".join(STUDY_NAMES))
    p.add_argument("--out", type=Path, default=Path("out/study"), metavar="DIR",
                   help="output folder, created if missing (default: out/study)")
    p.add_argument("--jobs", type=_positive_int, default=None, metavar="N",
                   help="worker processes (default: the number of cores)")
    p.add_argument("--quick", action="store_true",
                   help="a reduced grid of each study (a few points per axis): minutes "
                        "instead of the full grid's tens of minutes (docs/results.md)")
    p.add_argument("--cutoff", type=_positive_float, default=None, metavar="K",
                   help="cut a run off after K times the route's time at full speed, "
                        "plus 1 s, simulated (default: 4)")
    p.add_argument("--cost", choices=("l2", "l1"), default="l2",
                   help="the MPC's cost: l2 quadratic tracking (default) or l1, the "
                        "report's min W|R - Y| (§7.1)")
    p.add_argument("--margin", type=_non_negative_float, default=0.0, metavar="M",
                   help="grow the obstacles by M for planning and the corridors (§6, "
                        "fig. 6.1; default 0, as shovel sim)")
    p.add_argument("--repeat", type=_positive_int, default=1, metavar="R",
                   help="run each case R times and time each step's solve as the least "
                        "of its repetitions (steady timings on a busy machine; default 1)")
    p.add_argument("--config", default=None, metavar="RIG.toml",
                   help="rig configuration (default: config/rig.toml)")
    p.add_argument("--constrained", default="constrained", metavar="FIELD",
                   help="the constrained environment (default: config/fields/constrained)")
    p.add_argument("--unconstrained", default="unconstrained", metavar="FIELD",
                   help="the unconstrained environment (default: config/fields/unconstrained)")
    p.add_argument("--no-plots", action="store_true", help="write the tables only")
    p.add_argument("--replot", action="store_true",
                   help="run nothing: redraw the figures and tables from the CSVs in --out")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress on stderr: a bar on a terminal, else a line every "
                        "15 s (default); --no-progress: none")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)


class _ProgressBar:
    """``[#####.....] 12/420 runs  0:42 elapsed, ~2:10 left`` redrawn on one stderr line."""

    def __init__(self, stream, width: int = 30) -> None:
        self.stream = stream
        self.width = width
        self.t0 = time.monotonic()

    def __call__(self, done: int, total: int, row: dict) -> None:
        elapsed = time.monotonic() - self.t0
        filled = int(self.width * done / max(total, 1))
        left = elapsed / done * (total - done) if done else 0.0
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} "
                          f"runs  {_clock(elapsed)} elapsed, ~{_clock(left)} left ")
        if done == total:
            self.stream.write("\n")
        self.stream.flush()


class _ProgressLines:
    """Off a terminal (a log, a pipe): ``shovel study: 12/420 runs, 0:42 elapsed, ~2:10
    left`` every ``every`` seconds and at the end, one line each."""

    def __init__(self, stream, every: float = 15.0) -> None:
        self.stream = stream
        self.every = every
        self.t0 = time.monotonic()
        self.last = self.t0

    def __call__(self, done: int, total: int, row: dict) -> None:
        now = time.monotonic()
        if done < total and now - self.last < self.every:
            return
        self.last = now
        elapsed = now - self.t0
        left = elapsed / done * (total - done) if done else 0.0
        self.stream.write(f"shovel study: {done}/{total} runs, {_clock(elapsed)} elapsed, "
                          f"~{_clock(left)} left\n")
        self.stream.flush()


def _clock(s: float) -> str:
    m, s = divmod(int(round(s)), 60)
    return f"{m}:{s:02d}"


def run(args: argparse.Namespace) -> int:
    from shovel.planning.study import study

    names = study.study_names(args.name)  # UnknownStudy before any work
    if args.replot:
        outputs = study.replot_studies(args.name, args.out)
        return _report(args, names, outputs, wall=0.0, jobs=0)
    env = study.Environment(
        fields={"constrained": args.constrained, "unconstrained": args.unconstrained},
        config=args.config, repeat=args.repeat)
    for name in study.ENVIRONMENTS:  # a bad field or config fails here, once, clearly
        study.load_environment(env, name, args.margin)
        offset = study.travel_offset(env, name)
        if any(offset):
            print(f"shovel study: the {name} field ({env.fields[name]}) lies outside the "
                  f"rig's travel; moved by {offset} into it", file=sys.stderr)
    # the output folder before any run (after the inputs: a bad field makes no folder)
    from shovel.config.output import output_folder

    _, created = output_folder(args.out, "--out")
    print(f"shovel study: writing into {args.out}/" + (" (created)" if created else ""),
          file=sys.stderr)
    if args.progress is False:
        progress = None
    elif args.progress or sys.stderr.isatty():
        progress = _ProgressBar(sys.stderr)
    else:
        progress = _ProgressLines(sys.stderr)
    t0 = time.perf_counter()
    outputs = study.run_studies(
        args.name, args.out, env, jobs=args.jobs, quick=args.quick,
        cutoff=args.cutoff or study.CUTOFF, cost=args.cost, margin=args.margin,
        plots=not args.no_plots,
        on_result=progress)
    return _report(args, names, outputs, wall=time.perf_counter() - t0,
                   jobs=args.jobs or study.default_jobs())


def _report(args: argparse.Namespace, names: list[str], outputs: list, wall: float,
            jobs: int) -> int:
    from shovel.daemon.jsonio import dumps
    from shovel.planning.study import study

    summary = {
        "ok": True, "studies": names, "out": str(args.out), "wall_s": wall, "jobs": jobs,
        "runs": {o.name: len(o.rows) for o in outputs},
        "not_completed": {o.name: sum(study.outcome(r) != "ok" for r in o.rows)
                          for o in outputs},
        "files": [str(f) for o in outputs for f in o.files],
    }
    if args.json:
        print(dumps(summary))
    else:
        for o in outputs:
            bad = summary["not_completed"][o.name]
            print(f"{o.name}: {len(o.rows)} runs, {bad} not completed")
            for f in o.files:
                print(f"  {f}")
        print(f"{wall:.1f} s wall time")
    return 0
