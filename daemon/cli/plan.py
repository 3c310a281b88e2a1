"""``shovel plan FIELD``: the shortest collision-free route through an obstacle field.

Report §4.1-4.2 and §4.6. FIELD is a path or the name of a file in ``config/fields/``.
With ``--json`` success prints ``{"ok": true, "length", "waypoints", "nodes", "edges",
"edges_pruned", ...}``; a failure ``{"ok": false, "error", "message"}`` and exit 2.
"""

from __future__ import annotations

import argparse
import sys

#: Seconds a plan runs before it says so and shows its progress (phase and fraction on
#: stderr: a bar on a terminal, lines otherwise; daemon/cli/progress.py).
PROGRESS_AFTER = 3.0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "plan", help="plan the shortest collision-free route through an obstacle field",
        description="Plan the shortest collision-free route (visibility graph + Dijkstra, "
                    "report §4.1-4.2). FIELD is a JSON field file or the name of one in "
                    "config/fields/ (e.g. narrow-passage). Coordinates are in field units, "
                    "the axes of the rig's plane: on the default rig x is the shoulder angle "
                    "in degrees and y the z height in mm above the work origin "
                    "(docs/reference.md § Units).")
    p.add_argument("field", metavar="FIELD", help="field file, or a name in config/fields/")
    p.add_argument("--start", nargs="+", type=float, metavar="X",
                   help="start point X Y (X Y Z in a 3D field; default: the field's own)")
    p.add_argument("--goal", nargs="+", type=float, metavar="X",
                   help="goal point X Y (X Y Z in a 3D field; default: the field's own)")
    p.add_argument("--margin", type=float, default=0.0, metavar="M",
                   help="grow every obstacle by M on each side (report §6, fig. 6.1)")
    p.add_argument("--radius", type=float, default=0.0, metavar="R",
                   help="minimum turning radius in field units (report §4.3-4.4; 0: straight "
                        "lines); in the deg x mm plane R is R deg across and R mm up, a "
                        "circle only in field units (docs/reference.md § Units)")
    p.add_argument("--turn", choices=("circle", "ellipse"), default="circle",
                   help="turning circle of --radius, or the turning ellipse of the axis "
                        "limits (report §4.5)")
    p.add_argument("--axis-limits", nargs="+", type=float, metavar="V",
                   help="VX AX VY AY: max velocity and acceleration of the two plane axes "
                        "for --turn ellipse (VX AX VY AY VZ AZ in a 3D field; default: the "
                        "rig configuration's)")
    p.add_argument("--config", help="rig configuration for the axis limits "
                                    "(default config/rig.toml; config/rig3d.toml for a 3D "
                                    "field)")
    p.add_argument("--sample", type=float, metavar="DS",
                   help="also give the smooth route sampled every DS of arc length "
                        "(JSON 'samples')")
    p.add_argument("--edge-spacing", type=float, default=None, metavar="H",
                   help="3D fields: points every H along the box edges (default: each edge "
                        "in 4 pieces; inf: corners only); a shortest route with k bends on "
                        "edges is over-estimated by at most k*H (docs/field3d.md)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="OUT.png",
                   help="draw the field, the graph before/after pruning and the route")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from shovel.config.errors import InvalidConfig, InvalidField, PlanningError
    from shovel.daemon.jsonio import dumps
    from shovel.planning.coarse.field import load_field
    from shovel.planning.coarse.planner import plan
    from shovel.planning.coarse.space import space_of
    from shovel.planning.coarse.turning import sample_route

    if args.plot:  # checked before the work: output_error at once, with the real name
        from shovel.config.output import picture_file

        args.plot = str(picture_file(args.plot))
    field = load_field(args.field)
    space = space_of(field.dim)
    if args.edge_spacing is not None and field.dim != 3:
        raise InvalidConfig(f"--edge-spacing places points along box edges in a 3D field; "
                            f"{field.name} is {field.dim}D")
    limits = _turning_args(args, space)
    from shovel.daemon.cli.progress import saying

    try:
        with saying("shovel plan", f"planning {field.name} ({field.n} obstacles)",
                    after=PROGRESS_AFTER) as progress:
            result = plan(field, start=args.start, goal=args.goal, margin=args.margin,
                          radius=args.radius, turn=args.turn, axis_limits=limits,
                          keep_unpruned=bool(args.plot) and space.keep_unpruned,
                          edge_spacing=args.edge_spacing, progress=progress)
    except PlanningError as e:
        # a picture of why (e.g. fig. 4.7, the start inside a block) when asked for one
        if args.plot and not isinstance(e, InvalidField):
            _plot_failure(field, space, args, e)
        raise
    picture = None
    if args.plot:
        with saying("shovel plan", f"drawing {args.plot}", after=3.0):
            picture = _plot(result, field, space, args.plot)
    samples = None if args.sample is None else sample_route(result.segments, args.sample,
                                                            field.dim)
    if args.json:
        out = result.to_json()
        if samples is not None:
            out["samples"] = samples
        if picture is not None:
            out["plot"] = str(picture)
        print(dumps(out))
    else:
        print(summary(result))
        if samples is not None:
            print(f"  {len(samples)} samples every {args.sample:g} (all of them with --json)")
        if picture is not None:
            print(f"picture: {picture}")
    return 0


def _turning_args(args: argparse.Namespace, space):  # noqa: ANN001, ANN202
    """Check the turning options; the ellipse's axis limits (from the config if not
    given as --axis-limits: the rig of the field's dimension, docs/field3d.md)."""
    import math

    from shovel.config.errors import InvalidConfig

    if args.sample is not None and not (math.isfinite(args.sample) and args.sample > 0):
        raise InvalidConfig(f"--sample must be a finite number > 0, got {args.sample:g}")
    if args.turn == "circle":
        if args.axis_limits is not None:
            raise InvalidConfig("--axis-limits sets the turning ellipse: use it with "
                                "--turn ellipse")
        return None
    if args.radius:
        raise InvalidConfig("--turn ellipse takes its size from the axis limits, not "
                            "--radius")
    if args.axis_limits is not None:
        need = 2 * space.dim
        if len(args.axis_limits) != need:  # (the API's two semi-axes are not an option here)
            names = " ".join(f"V{a} A{a}" for a in "XYZ"[:space.dim])
            raise InvalidConfig(f"--axis-limits takes {need} numbers in a {space.dim}D field, "
                                f"{names} (velocity and acceleration per axis), got "
                                f"{len(args.axis_limits)}")
        return args.axis_limits
    from shovel.config.rig import load_config

    return space.axis_limits(load_config(args.config or space.rig_path()))


def summary(result) -> str:  # noqa: ANN001 - a planner.Plan; kept import-free
    """A short human summary of a plan."""
    w = result.waypoints
    pts = " -> ".join("(" + ", ".join(f"{v:g}" for v in p) + ")" for p in w)
    f = result.field
    grown = f", obstacles grown by {f.margin:g}" if f.margin else ""
    return (f"{f.name}: route of length {result.length:.6g} through {len(w) - 2} corner(s)"
            f"{grown}\n  {pts}\n  graph: {result.nodes} nodes, {result.edges} edges, "
            f"{result.edges_pruned} pruned" + _turning_summary(result)
            + (f"\n  3D: {result.edge_spacing_rule}; {result.bends_on_edges} bend(s) inside "
               f"edges" if getattr(result, "edge_spacing_rule", "") else ""))


def _turning_summary(result) -> str:  # noqa: ANN001
    if getattr(result, "turning", None) is None:
        return ""
    arcs = sum(s["type"] != "line" for s in result.segments)
    return (f"\n  smooth route with the {result.turning.shape.describe()}: length "
            f"{result.smooth_length:.6g}, {arcs} arcs")


def _plot(result, field, space, out: str):  # noqa: ANN001, ANN202
    from shovel.config.errors import OutputError

    try:
        return space.plot_plan(result, out, units=_plane_units(space), original=field)
    except OSError as e:
        raise OutputError(f"cannot write the plot {out}: {e.strerror or e}") from None


def _plot_failure(field, space, args: argparse.Namespace,  # noqa: ANN001
                  error: Exception) -> None:
    try:
        grown = field.grown(args.margin).with_endpoints(args.start, args.goal)
        space.plot_field(grown, args.plot, title=f"{field.name}: {error.code}",
                         units=_plane_units(space))
        print(f"shovel plan: picture of the failure: {args.plot}", file=sys.stderr)
    except Exception:  # the failure itself is what the user must see, not the plot's
        pass


def _plane_units(space) -> tuple[str, ...] | None:  # noqa: ANN001
    """Axis labels from the plane of the default rig of the field's dimension (e.g.
    'shoulder [deg]', 'z [mm]'; for a 3D field config/rig3d.toml, docs/field3d.md)."""
    from shovel.config.errors import ShovelError
    from shovel.config.rig import load_config

    try:
        return space.axis_units(load_config(space.rig_path()))
    except (ShovelError, OSError, KeyError):  # cosmetic: never fail a plot on the config
        print("shovel plan: note: rig config not readable, plot axes unlabelled",
              file=sys.stderr)
        return None
