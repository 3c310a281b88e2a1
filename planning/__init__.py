"""Planning: the report's algorithms, pure (no I/O, no sleeping), in three parts by role.

* :mod:`shovel.planning.coarse`: the coarse planner (§4, §8): obstacle fields, the
  visibility graph, Dijkstra, turning circles and ellipses, in 2D and 3D;
* :mod:`shovel.planning.control`: following the route (App. D, §5-§7.1): axis models,
  reduction, the estimator, references, corridors, the MPC's QP, the controller, and the
  simulated plant the loopback driver and the simulator share;
* :mod:`shovel.planning.study`: the offline study (ch. 7): closed-loop simulation, the
  report's study grids and their figures.

Each subpackage imports only the ones listed before it.
"""
