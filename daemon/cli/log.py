"""``shovel log summary FILE``, ``shovel log plot FILE OUT.png`` and ``shovel log recover IN
OUT``: a run's MCAP log."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("log", help="summarize or plot a daemon's MCAP log",
                       description="Read back an MCAP log of `shovel run` (also one cut off "
                                   "by a crash: it is read up to its last whole chunk).")
    ls = p.add_subparsers(dest="log_command", metavar="ACTION")
    ls.required = True
    s = ls.add_parser("summary", help="duration, cycles, overruns, goals, faults, timing",
                      description="Summarize one or more logs (a folder: its newest log). "
                                  "With --json, one file gives its summary object, several "
                                  "a list of them, in the order given.")
    s.add_argument("files", metavar="FILE.mcap", nargs="+",
                   help="log files (out/logs/*.mcap), or a folder for its newest")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=run_summary)
    q = ls.add_parser("plot", help="trajectory over the field; positions, references, inputs "
                                   "and solve times over time")
    q.add_argument("file", metavar="FILE.mcap", help="a log, or a folder for its newest")
    q.add_argument("out", metavar="OUT.png", help="the picture (PNG unless it ends .pdf, .svg, "
                                                  "...); its folder must exist")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=run_plot)
    r = ls.add_parser("recover", help="rewrite a killed daemon's file as a valid, indexed MCAP",
                      description="Rewrite an MCAP log cut off by a crash or a SIGKILL (no "
                                  "summary, no footer: the mcap library's indexed readers "
                                  "and Foxglove see no message in it) into a valid, "
                                  "finalized, indexed file with every record that is "
                                  "readable in it. The input is left as it is.")
    r.add_argument("file", metavar="IN.mcap")
    r.add_argument("out", metavar="OUT.mcap")
    r.add_argument("--json", action="store_true", help="print JSON")
    r.set_defaults(func=run_recover)


def run_summary(args: argparse.Namespace) -> int:
    from shovel.daemon.cli.progress import saying
    from shovel.daemon.jsonio import dumps
    from shovel.daemon.logview import load, summary_text

    summaries = []
    for f in args.files:
        file = _log_file(f)
        with saying("shovel log", f"reading {file}", after=3.0):
            summaries.append(load(file)[1])
    if args.json:
        print(dumps(summaries[0] if len(summaries) == 1 else summaries))
    else:
        print("\n\n".join(summary_text(s) for s in summaries))
    return 0


def _log_file(arg: str) -> str:
    """A log file argument: a file as given; a folder stands for its newest ``*.mcap``."""
    from pathlib import Path

    from shovel.config.errors import LogUnreadable

    p = Path(arg)
    if not p.is_dir():
        return arg
    logs = sorted(p.glob("*.mcap"), key=lambda q: (q.stat().st_mtime, q.name))
    if not logs:
        raise LogUnreadable(f"{arg}: a folder with no .mcap log in it")
    return str(logs[-1])


def run_plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from shovel.config.output import picture_file
    from shovel.daemon.cli.progress import saying
    from shovel.daemon.jsonio import dumps
    from shovel.daemon.logger import read_log
    from shovel.daemon.logview import plot_log

    out = picture_file(args.out, "OUT.png")  # before reading: output_error at once
    file = _log_file(args.file)
    with saying("shovel log", f"reading {file}"):
        contents = read_log(file)
    with saying("shovel log", f"drawing {out}", after=1.0):
        out = plot_log(contents, out, title=Path(file).name)
    print(dumps({"ok": True, "plot": str(out)}) if args.json else f"wrote {out}")
    return 0


def run_recover(args: argparse.Namespace) -> int:
    import sys

    from shovel.daemon.jsonio import dumps
    from shovel.daemon.logger import recover

    def progress(done: int, total: int) -> None:
        if sys.stderr.isatty() and total:
            print(f"\r  recovering: {100 * done / total:5.1f} %", end="", file=sys.stderr,
                  flush=True)

    r = recover(args.file, args.out, progress)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    if args.json:
        print(dumps({"ok": True, "out": args.out, "messages": r.messages, "topics": r.topics,
                     "truncated": r.truncated, "finalized": r.finalized}))
    else:
        state = ("was finalized already" if r.finalized else
                 "was cut off: its tail (a partial record) is not in the output"
                 if r.truncated else "had no footer")
        print(f"wrote {args.out}: {r.messages} messages "
              f"({', '.join(f'{t} {k}' for t, k in sorted(r.topics.items()))}); the input "
              f"{state}")
    return 0
