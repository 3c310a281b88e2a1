"""The one place that decides between the plane (report §4) and space (§8).

A field is 2D (the report's plane of two axes) or 3D (the shovel's swing, crowd and hoist
at once, beyond the report). Most of the coarse planner is written once for both: the
box geometry (:mod:`.boxes`), the segment test and the visibility graph's skeleton
(:mod:`.visibility`), Dijkstra's label-setting loop (:mod:`.search`), the planner
(:mod:`.planner`) and the smooth route's lengths, samples and clearance
(:mod:`.turning`). What really differs is listed here, one line a part, the plane's
implementation beside the space's: ``space_of(dim)`` gives the :class:`Space` of a
dimension and its attributes are those implementations, imported when first used (so
that scipy and matplotlib stay out of start-up)::

    from shovel.planning.coarse.space import space_of

    space = space_of(field.dim)
    limits = space.axis_limits(load_config(space.rig_path()))
    space.plot_plan(plan, "out.png")

Callers outside the coarse planner (the controller, the simulator, the daemon and the
CLI) never test the dimension themselves: they call the dimension-general functions, or
ask this module.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from shovel.config.errors import InvalidConfig, InvalidField

_PACKAGE = "shovel.planning.coarse"


class _Part:
    """A part that differs by dimension, ``"module:name"`` in the plane and in space,
    resolved (and its module imported) when read through a :class:`Space`."""

    def __init__(self, plane: str, space: str) -> None:
        self.where = {2: plane, 3: space}

    def __get__(self, space: Space | None, owner: type | None = None) -> Any:
        if space is None:
            return self
        module, name = self.where[space.dim].split(":")
        return getattr(import_module(f"{_PACKAGE}.{module}"), name)


class Space:
    """What the coarse planner does differently in the plane and in space.

    Attributes
    ----------
    dim : 2 or 3.
    rig_file : the rig configuration a field of this dimension is driven by by default
        (``config/rig.toml``: two plane axes; ``config/rig3d.toml``: three).
    keep_unpruned : whether ``shovel plan --plot`` draws the graph before pruning (fig.
        4.1a; only the plane's picture has a panel for it).
    ellipse : what the turning ellipse is called ("ellipse", "ellipsoid").

    The parts, one line each in the class body (the plane's, then the space's):

    visibility : the visibility graph's pieces
        (:class:`~shovel.planning.coarse.visibility.GraphPieces`: nodes, direction index,
        seams, pair filter) for :func:`~shovel.planning.coarse.visibility.visibility_graph`
        and :func:`~shovel.planning.coarse.visibility.segments_clear`.
    turn_ellipse : ``(radius, axis_limits) -> semi-axes`` of the turning ellipse
        (ellipsoid), for :func:`~shovel.planning.coarse.turning.turn_shape`.
    turning_dijkstra : the modified reverse Dijkstra with turning limits (§4.4).
    plan_class : what :func:`~shovel.planning.coarse.planner.plan` returns (``Plan``,
        ``Plan3D``).
    arc_length, sampler, arcs_enter : one arc segment's true length, the route's samples
        and whether arc segments enter an obstacle, for the smooth route's functions in
        :mod:`.turning`.
    plot_plan, plot_field, plot_sim : the pictures (matplotlib, imported when drawing).
    """

    # part = _Part(the plane's, the space's)
    visibility = _Part("visibility:PLANE", "visibility3d:SPACE")
    turn_ellipse = _Part("turning:ellipse_semi_axes", "turning3d:ellipsoid_semi_axes")
    turning_dijkstra = _Part("turning:turning_dijkstra", "turning3d:turning_dijkstra_3d")
    plan_class = _Part("planner:Plan", "planner3d:Plan3D")
    arc_length = _Part("turning:arc_segment_length", "turning3d:arc_segment_length_3d")
    sampler = _Part("turning:sample_plane_route", "turning3d:sample_route_3d")
    arcs_enter = _Part("turning:arc_segments_enter", "turning3d:arc_segments_enter_3d")
    plot_plan = _Part("plot:plot_plan", "plot3d:plot_plan_3d")
    plot_field = _Part("plot:plot_field", "plot3d:plot_field_3d")
    plot_sim = _Part("plot:plot_sim", "plot3d:plot_sim_3d")

    def __init__(self, dim: int, rig_file: str, keep_unpruned: bool, ellipse: str) -> None:
        self.dim = dim
        self.rig_file = rig_file
        self.keep_unpruned = keep_unpruned
        self.ellipse = ellipse

    def __repr__(self) -> str:
        return f"Space(dim={self.dim})"

    def rig_path(self) -> Any:
        """The default rig configuration's path for this dimension."""
        from shovel.config import CONFIG_DIR

        return CONFIG_DIR / self.rig_file

    def axis_limits(self, cfg: Any) -> tuple[float, ...]:
        """``(v1, a1, v2, a2[, v3, a3])``: maximum velocity and acceleration of the rig's
        first ``dim`` plane axes (``[axes.NAME] max_velocity, max_acceleration``,
        engineering units), the turning ellipse's limits (§4.5)."""
        if len(cfg.plane) < self.dim:
            count = {2: "two", 3: "three"}[self.dim]
            raise InvalidConfig(f"{cfg.path}: a {self.dim}D field needs a rig with {count} "
                                f"plane axes (e.g. config/{self.rig_file}), this one has "
                                f"{len(cfg.plane)}")
        out: list[float] = []
        for name in cfg.plane[:self.dim]:
            out += [cfg.axes[name].max_velocity, cfg.axes[name].max_acceleration]
        return tuple(out)

    def axis_units(self, cfg: Any) -> tuple[str, ...]:
        """Axis labels of the rig's first ``dim`` plane axes, e.g. ``'z [mm]'``."""
        return tuple(f"{a} [{cfg.axes[a].units}]" for a in cfg.plane[:self.dim])


PLANE = Space(2, "rig.toml", keep_unpruned=True, ellipse="ellipse")
SPACE = Space(3, "rig3d.toml", keep_unpruned=False, ellipse="ellipsoid")


def space_of(dim: int) -> Space:
    """The :class:`Space` of a field's (or a rig plane's) dimension, 2 or 3."""
    if dim == 2:
        return PLANE
    if dim == 3:
        return SPACE
    raise InvalidField(f"fields are 2D or 3D, not {dim}D")
