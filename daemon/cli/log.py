"""``shovel log summary FILE`` and ``shovel log plot FILE OUT.png``: a run's MCAP log."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("log", help="summarize or plot a daemon's MCAP log",
                       description="Read back an MCAP log of `shovel run` (also one cut off "
                                   "by a crash: it is read up to its last whole chunk).")
    ls = p.add_subparsers(dest="log_command", metavar="ACTION")
    ls.required = True
    s = ls.add_parser("summary", help="duration, cycles, overruns, goals, faults, timing")
    s.add_argument("file", metavar="FILE.mcap")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=run_summary)
    q = ls.add_parser("plot", help="trajectory over the field; positions, references, inputs "
                                   "and solve times over time")
    q.add_argument("file", metavar="FILE.mcap")
    q.add_argument("out", metavar="OUT.png")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=run_plot)


def run_summary(args: argparse.Namespace) -> int:
    from shovel.daemon.jsonio import dumps
    from shovel.daemon.logview import load, summary_text

    _, summary = load(args.file)
    print(dumps(summary) if args.json else summary_text(summary))
    return 0


def run_plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from shovel.daemon.jsonio import dumps
    from shovel.daemon.logger import read_log
    from shovel.daemon.logview import plot_log

    out = plot_log(read_log(args.file), args.out, title=Path(args.file).name)
    print(dumps({"ok": True, "plot": str(out)}) if args.json else f"wrote {out}")
    return 0
