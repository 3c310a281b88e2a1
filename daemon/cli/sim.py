"""``shovel sim FIELD ...``: closed-loop simulation of the MPC on the loopback plant.

Plans the coarse route (§4), then runs the controller (§5, §7; defaults App. C) against
the loopback plant: ``--plant real`` the full App. D models with whole-count encoders,
``--plant model`` the controller's own models. Prints a summary, or with ``--json``
``{"ok": true, "reached", "steps", "sim_time_s", "collided", "min_clearance",
"p50_solve_ms", "p99_solve_ms", "max_solve_ms", "fallbacks", "trajectory", ...}``.

Exit codes (docs/reference.md § Exit codes): 0 the goal was reached without a collision,
3 the simulation ran but did not reach the goal (``--max-steps``, the cut-off) or collided,
2 bad input.
"""

from __future__ import annotations

import argparse
import sys

#: exit code of a simulation that ran but did not reach the goal, or collided
NOT_REACHED = 3


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim", help="closed-loop simulation: coarse plan + MPC + loopback plant",
        description=__doc__.split("\n\n")[1] + " Exit 0: reached without collision; 3: "
                    "ran but not reached, or collided; 2: bad input. Field units: x the "
                    "shoulder in deg, y the z height in mm (docs/reference.md).")
    p.add_argument("field", metavar="FIELD",
                   help="field file, or the name of one in config/fields/")
    p.add_argument("--start", nargs="+", type=float, metavar="X",
                   help="X Y (X Y Z in a 3D field; default: the field's own)")
    p.add_argument("--goal", nargs="+", type=float, metavar="X",
                   help="X Y (X Y Z in a 3D field; default: the field's own)")
    p.add_argument("--dt", type=float, help="step in s (default: rig.step, 0.03)")
    p.add_argument("--horizon", type=int, help="prediction horizon Np (default 5)")
    p.add_argument("--control-horizon", type=int, help="control horizon Nc <= Np (default 5)")
    p.add_argument("--weights", help="W1 .. W8 or a vector, last prediction first (default W1)")
    p.add_argument("--reference", type=int, choices=(1, 2, 3),
                   help="reference method of §7.1 (default 2)")
    p.add_argument("--cost", choices=("l1", "l2"), help="l1 (the report's) or l2 (default)")
    p.add_argument("--plant", choices=("model", "real"), default="real",
                   help="real: full App. D models, whole-count encoders (default); "
                        "model: the controller's own models")
    p.add_argument("--radius", type=float, default=0.0, help="turning radius for the planner")
    p.add_argument("--margin", type=float, default=0.0, help="grow obstacles by this margin")
    p.add_argument("--max-steps", type=int, help="stop after this many steps")
    p.add_argument("--config", help="rig configuration (default config/rig.toml; "
                                    "config/rig3d.toml for a 3D field)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="draw field, route, references, trajectory")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from shovel.config.rig import load_config
    from shovel.daemon.jsonio import dumps
    from shovel.planning.coarse.field import load_field
    from shovel.planning.control.mpc import parse_weights
    from shovel.planning.study.sim import SimOptions, plot, simulate

    if args.plot:  # checked before the work: output_error at once, with the real name
        from shovel.config.output import picture_file

        args.plot = str(picture_file(args.plot))
    if args.max_steps is not None and args.max_steps < 1:
        from shovel.config.errors import InvalidConfig

        raise InvalidConfig(f"--max-steps must be >= 1, got {args.max_steps}")
    fld = load_field(args.field)
    if args.config is None:  # the rig of the field's dimension (3D: docs/field3d.md)
        from shovel.planning.coarse.space import space_of

        args.config = space_of(fld.dim).rig_path()
    cfg = load_config(args.config)
    opts = SimOptions(dt=args.dt, horizon=args.horizon, control_horizon=args.control_horizon,
                      weights=None if args.weights is None else parse_weights(args.weights),
                      reference=args.reference, cost=args.cost, plant=args.plant,
                      radius=args.radius, margin=args.margin, max_steps=args.max_steps)
    from shovel.daemon.cli.progress import saying

    # announced only past a few seconds: a mistake found while setting up stays one line
    with saying("shovel sim", f"simulating {fld.name} ({args.plant} plant)", after=5.0):
        res = simulate(fld, args.start, args.goal, opts, cfg=cfg)
    if args.plot:
        with saying("shovel sim", f"drawing {args.plot}", after=1.0):
            plot(res, args.plot)
    out = res.to_json()
    code = 0 if out["reached"] and not out["collided"] else NOT_REACHED
    if args.json:
        print(dumps(out))
        return code
    print(f"{fld.name}: {'reached the goal' if out['reached'] else 'did NOT reach the goal'} "
          f"in {out['steps']} steps ({out['sim_time_s']:.2f} s), "
          f"{'COLLIDED' if out['collided'] else 'no collision'}"
          + (f", min clearance {out['min_clearance']:.4g}"
             if out["min_clearance"] is not None else ""))
    print(f"solve p50 {out['p50_solve_ms']:.3f} ms, p99 {out['p99_solve_ms']:.3f} ms, "
          f"max {out['max_solve_ms']:.3f} ms; step p99 {out['p99_step_ms']:.3f} ms; "
          f"fallbacks {out['fallbacks']}, steps with slack {out['slack_steps']}")
    if args.plot:
        print(f"plot: {args.plot}", file=sys.stderr)
    return code
