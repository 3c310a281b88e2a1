"""``shovel run``: the daemon put together — driver, controller, loop, bus, log, systemd.

Start-up order matters for real-time scheduling: the helper threads (MCAP writer, Zenoh's
runtime and the request workers, the Foxglove server and its viz thread) and the
planner process are started first, at the normal policy; then the main thread — the
loop — takes SCHED_FIFO, memory locking and its CPU (threads created later would inherit
the policy); then the driver is opened and read, and only then does systemd hear
``READY=1``. SIGTERM and SIGINT end the loop after the current cycle; the outputs are
zeroed, ``STOPPING=1`` is sent and the MCAP file is finalized.
"""

from __future__ import annotations

import itertools
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shovel.config.errors import InvalidConfig, ShovelError, StartupFailed
from shovel.config.rig import RigConfig
from shovel.config.settings import BusConfig, DaemonConfig, LogConfig, VizConfig
from shovel.daemon.bus import DEFAULT_ENDPOINT, DaemonBus, TransportLimits, decode_json
from shovel.daemon.goals import (
    PlannerProcess,
    check_target,
    join_moving,
    parse_goal_request,
    plane_travel,
)
from shovel.daemon.jobs import entry_field, parse_job_request, rig_for_driver
from shovel.daemon.lifecycle import JOBS, Lifecycle, Verdict
from shovel.daemon.logger import McapLogger
from shovel.daemon.loop import ControlLoop
from shovel.daemon.realtime import apply_realtime
from shovel.daemon.sdnotify import Notifier
from shovel.daemon.viz import Viz, scene_schemas
from shovel.planning.coarse.space import space_of

#: Added to a goal's reason when its route could not keep the controller's clearance.
NO_ROOM_NOTE = ("; the rig or the goal lies within the controller's clearance of an "
                "obstacle (or a gap is narrower than twice it): planned around the margin "
                "alone, so the route may run along a face within an encoder count")


@dataclass
class DaemonSettings:
    """What ``shovel run`` runs with: the rig's ``[daemon]`` and ``[log]`` settings, and its
    name, endpoints and log folder once the command line (and ``$LOGS_DIRECTORY``) have
    had their say."""

    rig: str
    listen: list[str] | None     # None: the endpoints of zenoh_file
    connect: list[str]
    log_dir: Path
    zenoh_file: str | None
    daemon: DaemonConfig
    log: LogConfig
    max_obstacles: int
    bus: BusConfig = BusConfig()
    fault_injection: bool = False   # serve shovel/R/sim (loopback rig, tests)
    viz: VizConfig = VizConfig()    # the Foxglove view (listen None: no server)

    @classmethod
    def from_config(cls, cfg: RigConfig, rig: str | None = None,
                    listen: list[str] | None = None, log_dir: str | None = None,
                    zenoh_file: str | None = None, connect: list[str] | None = None,
                    fault_injection: bool = False,
                    foxglove: str | None = None) -> DaemonSettings:
        """``cfg``'s settings (``[daemon]``, ``[log]``, ``[bus]``, ``[viz]``) with these
        overrides (``foxglove``: HOST:PORT or 0, read as ``[viz] listen``)."""
        from shovel.config.validate import read_table

        viz = cfg.viz if foxglove is None else \
            read_table(VizConfig, {"listen": foxglove}, "--foxglove", base=cfg.viz)
        bus = cfg.bus
        default_dir = os.environ.get("LOGS_DIRECTORY", "").split(":")[0] or cfg.log.dir
        zfile = zenoh_file or bus.zenoh_config
        if listen:
            listen_eps: list[str] | None = list(listen)
        elif zfile:
            listen_eps = None
        else:
            listen_eps = list(bus.listen) if bus.listen is not None else [DEFAULT_ENDPOINT]
        return cls(rig=rig or cfg.name, listen=listen_eps,
                   connect=list(connect) if connect else list(bus.connect),
                   log_dir=Path(log_dir or default_dir), zenoh_file=zfile, daemon=cfg.daemon,
                   log=cfg.log, max_obstacles=cfg.limits.max_obstacles, bus=bus,
                   fault_injection=fault_injection, viz=viz)

    def transport_limits(self) -> TransportLimits:
        """The Zenoh limits of the built-in configuration, from ``[bus]``."""
        b = self.bus
        return TransportLimits(max_message_bytes=int(b.max_message_kb * 1024),
                               accept_timeout_ms=int(b.accept_timeout * 1000),
                               accept_pending=b.accept_pending, max_sessions=b.max_sessions)


def make_controller(cfg):
    """The rig's MPC (issue 4) with its ``[mpc]`` settings."""
    from shovel.planning.control.controller import PlaneController

    return PlaneController(cfg)


def _say(msg: str) -> None:
    print(f"shovel run: {msg}", file=sys.stderr, flush=True)


class _StartupLines:
    """The start-up lines, held back until the start has succeeded: a failed start says one
    line (its error, docs/reference.md § Exit codes), not the steps that came before."""

    def __init__(self) -> None:
        self.lines: list[str] | None = []

    def say(self, msg: str) -> None:
        if self.lines is None:
            _say(msg)
        else:
            self.lines.append(msg)

    def release(self) -> None:
        lines, self.lines = self.lines or [], None
        for msg in lines:
            _say(msg)


class Daemon:
    """One run of the daemon; :meth:`run` returns the exit code."""

    def __init__(self, cfg, settings: DaemonSettings, driver=None, controller=None,
                 notifier: Notifier | None = None, driver_kind: str | None = None,
                 sim_start: list[float] | None = None) -> None:
        self.cfg = cfg
        self.driver_kind = driver_kind
        self.sim_start = sim_start
        self.s = settings
        self.driver = driver
        self.controller = controller
        self.notifier = notifier or Notifier()
        self.logger: McapLogger | None = None
        self.bus: DaemonBus | None = None
        self.planner: PlannerProcess | None = None
        self.loop: ControlLoop | None = None
        self.viz: Viz | None = None
        self.field = None
        self._goal_ids = itertools.count(1)
        self._travel = plane_travel(cfg)
        self._field_dirs = self._fields_dirs()
        self._startup = _StartupLines()

    def _fields_dirs(self) -> list[Path]:
        from shovel.config import FIELDS_DIR

        dirs = [FIELDS_DIR]
        if self.cfg.field_path is not None and self.cfg.field_path.parent not in dirs:
            dirs.insert(0, self.cfg.field_path.parent)
        return dirs

    # -- start-up and shutdown ---------------------------------------------------------
    def _load_field(self):
        from shovel.planning.coarse.field import Field, load_field

        if self.cfg.field_path is not None:
            return load_field(self.cfg.field_path, max_obstacles=self.s.max_obstacles)
        dim = len(self.cfg.plane)
        return Field("empty", np.zeros((0, dim)), np.zeros((0, dim)), source="no field")

    def _build(self) -> None:
        from shovel.drivers.registry import make_driver

        if self.driver is None:
            options = {}
            if self.sim_start is not None:
                kind = self.driver_kind or self.cfg.driver.kind
                if kind != "loopback":
                    raise InvalidConfig(f"--sim-start places the simulated rig; the {kind} "
                                        f"driver is a real one")
                if len(self.sim_start) != len(self.cfg.plane):
                    raise InvalidConfig(f"--sim-start needs {len(self.cfg.plane)} numbers")
                options["initial_counts"] = {
                    a: self.cfg.axes[a].to_counts(float(v))
                    for a, v in zip(self.cfg.plane, self.sim_start, strict=True)}
            self.driver = make_driver(self.cfg, self.driver_kind, **options)
        step_cfg = rig_for_driver(self.cfg, self.driver)
        if step_cfg.step != self.cfg.step:
            self._startup.say(f"the {self.driver.kind} driver runs the loop at "
                              f"{step_cfg.step:g} s ([rig] step {self.cfg.step:g} s)")
            self.cfg = step_cfg
        if self.controller is None:
            self.controller = make_controller(self.cfg)
        self.field = self._load_field()
        if self.sim_start is not None:
            self._check_sim_start(np.asarray(self.sim_start, dtype=float))
        d, lg = self.s.daemon, self.s.log
        lifecycle = Lifecycle(d.arrival_tolerance, d.settle_time, d.arrived_time)
        v = self.s.viz
        self.viz = Viz(v.listen, scene_rate=v.scene_rate, backlog=v.backlog,
                       name=f"shovel {self.s.rig}")
        self.logger = McapLogger(
            self.s.log_dir, self.s.rig, queue_bytes=int(lg.queue_mb * 1024 * 1024),
            chunk_size=int(lg.chunk_kb * 1024), flush_interval=lg.flush_interval,
            rotate_bytes=int(lg.rotate_mb * 1024 * 1024), compression=lg.compression,
            max_lag=lg.max_lag, refused_per_s=lg.refused_per_s,
            metadata={"config": str(self.cfg.path), "step": repr(self.cfg.step),
                      "plane": ",".join(self.cfg.plane), "field": self.field.name,
                      "driver": self.driver.kind},
            schemas=scene_schemas(), tap=self.viz.tap)
        self.viz.log = self.logger.log
        # fault injection (shovel/R/sim) exists only when asked for, on a rig that has it
        if self.s.fault_injection and not self.driver.injectable:
            raise InvalidConfig(f"--allow-fault-injection: the {self.driver.kind} driver "
                                f"has no fault injection (the loopback rig has)")
        kinds = ["goal", "field", "cmd"] + (["sim"] if self.s.fault_injection else [])
        self.bus = DaemonBus(self.s.rig, self.handle, listen=self.s.listen,
                             connect=self.s.connect, kinds=kinds,
                             max_request_bytes=self.cfg.limits.max_request_bytes,
                             zenoh_file=self.s.zenoh_file, on_oversized=self._log_oversized,
                             limits=self.s.transport_limits(),
                             max_sessions_per_user=self.s.bus.max_sessions_per_user,
                             on_session_refused=self._log_session_refused)
        self.planner = PlannerProcess(timeout=d.planning_timeout)
        self.loop = ControlLoop(
            self.cfg, self.driver, self.controller, lifecycle,
            publish_state=self.bus.publish_state, publish_fault=self.bus.publish_fault,
            log=self.logger.log, notifier=self.notifier, range_slack=d.range_slack_counts,
            healthy=lambda: self.logger.alive, log_failure=lambda: self.logger.failure,
            reopen_log=self.logger.reopen, max_fallback_cycles=d.max_fallback_cycles,
            progress_timeout=d.progress_timeout, log_lag=lambda: self.logger.lag,
            max_late_steps=d.max_late_steps)
        self.loop.field = self.field

    def _check_sim_start(self, p: np.ndarray) -> None:
        """``--sim-start`` within the axes' travel and outside the field's obstacles (grown
        by the margin), refused at start-up with why (not a fault from cycle 0)."""
        from shovel.planning.coarse.field import first_obstacle_containing

        lo, hi = self._travel
        for k, a in enumerate(self.cfg.plane):
            if not lo[k] <= p[k] <= hi[k]:
                raise InvalidConfig(f"--sim-start: {p[k]:g} on axis {a} is outside its "
                                    f"travel [{lo[k]:g}, {hi[k]:g}]")
        margin = self.s.daemon.margin
        k = first_obstacle_containing(self.field.grown(margin) if margin else self.field, p)
        if k is not None:
            raise InvalidConfig(f"--sim-start ({', '.join(f'{v:g}' for v in p)}) lies inside "
                                f"obstacle {k} of field {self.field.name!r}"
                                + (f" (grown by margin {margin:g})" if margin else ""))

    def _where_the_rig_is(self, e: ShovelError, start: Any, field: Any) -> ShovelError:
        """A planner refusal of the *start* (the user never gave one: it is where the rig
        is) said as such, with what to do."""
        from shovel.config.errors import OutOfBounds, StartInObstacle

        if not isinstance(e, (StartInObstacle, OutOfBounds)) or "start" not in e.message:
            return e
        here = ", ".join(f"{v:g}" for v in np.asarray(start, dtype=float))
        where = "inside an obstacle of" if isinstance(e, StartInObstacle) else "outside"
        out = type(e)(f"the rig is at ({here}), {where} the active field {field.name!r} "
                      f"({e.message}): jog it clear (`shovel jog AXIS DISTANCE`) or make a "
                      f"field that holds it the active one (`shovel goal X Y --field F "
                      f"--replace-field`, or shovel/R/field)")
        out.code = e.code
        return out

    def run(self) -> int:
        self._build()
        loop = self.loop
        stop_reason = {"signal": None}

        def on_signal(signum, _frame):
            stop_reason["signal"] = signal.Signals(signum).name
            loop.stop()

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        failed = False
        started = False   # the loop ran: its log is the run's record, kept whatever follows
        say = self._startup.say
        try:
            # the helper threads (MCAP writer, Zenoh's runtime, request workers) inherit
            # this: real-time below the loop, off the loop's CPU, so that a normal process
            # never preempts one while it holds the interpreter lock the loop needs next
            d = self.s.daemon
            others = sorted(set(os.sched_getaffinity(0)) - set(d.cpus))
            helpers = apply_realtime(min(d.helper_priority, max(0, d.realtime_priority - 1)),
                                     others if d.cpus and others else None,
                                     timer_slack=False)
            try:
                path = self.logger.start()
            except OSError as e:
                raise StartupFailed(f"cannot write the log in {self.s.log_dir}: "
                                    f"{e.strerror}") from None
            say(f"logging to {path}")
            try:  # the bus before the planner: a port taken ends the start-up at once
                self.bus.open()
            except ShovelError as e:  # one line on stderr, exit 2; systemd is told why
                failed = True
                self.notifier.failed(f"{e.code}: {e.message}", getattr(e, "errno", None))
                raise
            try:
                self.viz.start()
            except ShovelError as e:
                failed = True
                self.notifier.failed(f"{e.code}: {e.message}", getattr(e, "errno", None))
                raise
            self.viz.set_field(self.field)
            self.planner.start()  # (no goal reaches it before the loop runs)
            where = ", ".join(self.s.listen) if self.s.listen is not None else \
                f"the endpoints of {self.s.zenoh_file}"
            say(f"rig {self.s.rig!r} on {where or '(no listen)'}"
                + (f", connected to {', '.join(self.s.connect)}" if self.s.connect else ""))
            cap = self.s.bus.max_sessions_per_user
            say(f"bus limits: {self.bus.limits.line()}, "
                + (f"{cap} per user" if cap else "no cap per user")
                + ("; fault injection on shovel/R/sim" if self.s.fault_injection else ""))
            say(self.viz.line())
            # the loop thread's scheduling, after the helper threads exist
            sys.setswitchinterval(0.001)
            rt = apply_realtime(d.realtime_priority, list(d.cpus), d.mlockall)
            rt.merge_helpers(helpers)
            say(rt.line())
            self.logger.log("/log", {"event": "started", "realtime": rt.line(),
                                     "rig": self.s.rig, "listen": self.s.listen,
                                     "field": self.field.to_json(),
                                     "plane": list(self.cfg.plane),
                                     "units": [self.cfg.axes[a].units for a in self.cfg.plane],
                                     "step": self.cfg.step})
            from shovel.daemon.requests import install_field
            from shovel.planning.coarse.field import field_digest

            install_field(loop, self.field, {"name": self.field.name,
                                             "digest": field_digest(self.field)},
                          {"field": self.field.to_json()})
            try:
                loop.start()
            except ShovelError as e:
                raise StartupFailed(f"driver: {e.code}: {e.message}") from None
            started = True
            self._startup.release()
            for w in self.driver.health().detail.get("warnings") or []:
                _say(f"WARNING: {w}")
            if not self.driver.homed:
                _say("the rig is not homed: goals are refused until `shovel cmd home`")
            _say(f"ready: step {self.cfg.step:g} s, field {self.field.name!r}, "
                 f"mode {loop.mode.value}")
            self._quiet_gc()
            loop.run()
            _say(f"stopping ({stop_reason['signal'] or 'loop ended'}): {loop.status_line()}")
            return 0
        finally:
            self.notifier.stopping(None if failed else f"stopping: {loop.status_line()}")
            self._shutdown()
            for s, h in old.items():
                signal.signal(s, h)
            if self.logger is not None and not started:
                self.logger.discard()   # a failed start leaves no log with no cycle in it
            elif self.logger is not None and self.logger.paths:
                _say("log: " + ", ".join(str(p) for p in self.logger.paths))

    def _quiet_gc(self) -> None:
        """Keep the garbage collector's pauses out of the loop.

        A full collection walks every live object while holding the interpreter lock —
        tens to hundreds of ms in a process with numpy, scipy, PIQP and Zenoh loaded. All
        that exists at start-up is moved out of the collector's sight (``gc.freeze``);
        what a cycle allocates is freed by reference counting, so the young collections
        that remain are short. Collections longer than 2 ms are logged on ``/log``.
        """
        import gc

        gc.collect()
        gc.freeze()
        started: dict[str, float] = {}

        def on_gc(phase: str, info: dict) -> None:
            if phase == "start":
                started["t"] = time.perf_counter()
            elif "t" in started:
                ms = (time.perf_counter() - started.pop("t")) * 1e3
                if ms > 2.0:
                    self.logger.log("/log", {"event": "gc", "generation": info["generation"],
                                             "ms": ms, "collected": info["collected"]})

        gc.callbacks.append(on_gc)

    def _shutdown(self) -> None:
        for step in (lambda: self.driver.stop(), lambda: self.driver.close(),
                     lambda: self.bus.close(), lambda: self.viz.close(),
                     lambda: self.planner.close(),
                     lambda: self.logger.close()):
            try:
                step()
            except Exception as e:  # shut down the rest regardless
                _say(f"during shutdown: {type(e).__name__}: {e}")
        self.notifier.close()

    # -- requests (bus worker threads) ---------------------------------------------------
    def handle(self, kind: str, payload: bytes) -> dict:
        try:
            obj = decode_json(payload, self.cfg.limits.max_request_bytes,
                              self.cfg.limits.max_json_depth)
        except ValueError as e:
            reply = {"accepted": False, "error": "invalid_request", "reason": str(e)}
            if kind in ("goal", "field"):
                self._log_goal({"event": "rejected" if kind == "goal" else "field",
                                "request": payload[:2000].decode("utf-8", "replace"),
                                **reply})
            return reply
        if kind == "goal":
            return self._goal(obj)
        if kind == "field":
            return self._field(obj)
        if kind == "cmd":
            return self._cmd(obj)
        if kind == "sim":
            return self._sim(obj)
        return {"accepted": False, "error": "unknown", "reason": f"no such request {kind!r}"}

    def _log_session_refused(self, user: str, remote: str) -> None:
        self.logger.log("/log", {"event": "session_refused", "user": user, "remote": remote,
                                 "cap": self.s.bus.max_sessions_per_user})

    def _log_oversized(self, kind: str, size: int, reply: dict) -> None:
        """A goal or field request the bus refused for its size, never copied."""
        if kind in ("goal", "field"):
            self.logger.log_request("/goal", {"id": None, "event": "rejected" if kind == "goal"
                                              else "field", **reply}, size)

    def _log_goal(self, record: dict) -> None:
        # a refusal as the digest of the payload served, rate-limited (daemon/logger.py)
        self.logger.log_request("/goal", record, self.bus.current_payload())

    @staticmethod
    def _verdict(v: Verdict, **extra: Any) -> dict:
        out = {"accepted": v.accepted, "reason": v.reason, **extra}
        if v.error:
            out["error"] = v.error
        return out

    def _goal(self, obj: Any) -> dict:
        """A goal (module docs/daemon.md "The command path"): checked, planned on the active
        field (or, with ``replace_field``, on the field it carries, made the active one as
        by ``shovel/R/field`` first), prepared off the loop, swapped in."""
        goal_id = next(self._goal_ids)
        arrived = self.bus.current_arrival() if self.bus is not None else None
        arrived = time.monotonic_ns() if arrived is None else arrived
        t0 = time.monotonic()
        request = obj if not isinstance(obj, dict) or "field" not in obj or \
            not isinstance(obj.get("field"), dict) else {**obj, "field": "<inline>"}

        def refuse(v: Verdict, **extra: Any) -> dict:
            reply = self._verdict(v, id=goal_id, **extra)
            self._log_goal({"id": goal_id, "event": "rejected", "request": request, **reply})
            return reply

        try:
            req = parse_goal_request(obj, len(self.cfg.plane), self._field_dirs,
                                     self.s.max_obstacles)
            if req.field is not None:
                replaced = self._goal_field(req)
                if replaced is not None and not replaced["accepted"]:
                    return refuse(Verdict(False, f"the goal's field was not made the active "
                                          f"one: {replaced['reason']}",
                                          replaced.get("error")))
            prep = self.loop.request("prepare_goal", arrived_ns=arrived)
            if isinstance(prep, Verdict):     # not answered (timeout): not carried out
                prep = {"verdict": prep}
            if not prep["verdict"].accepted:
                return refuse(prep["verdict"])
            start, field = prep["start"], prep["field"]
            check_target(field, req.target, self._travel, self.s.daemon.margin, self.cfg.plane)
            spec = self.controller.route_spec()
            try:
                plan, route, with_room = self._plan_route(spec, field, start, req)
            except ShovelError as e:
                raise self._where_the_rig_is(e, start, field) from None
            if prep.get("moving"):           # the move went on meanwhile: join it
                snap = self.loop.request("snapshot")
                if isinstance(snap, Verdict):
                    return refuse(snap)
                route = join_moving(plan, route, snap["plane"], spec)
            # the QP for the route's shape, built here if it differs (never on the loop)
            mpc = self.controller.prepare_mpc(route.rows)
            v = self.loop.request("start_goal", goal_id=goal_id, plan=plan,
                                  target=req.target, start=start, arrived_ns=arrived,
                                  route=route, mpc=mpc, field_version=prep["field_version"],
                                  joined=bool(prep.get("moving")))
            if not v.accepted:
                return refuse(v)
        except ShovelError as e:
            return refuse(Verdict(False, e.message, e.code))
        plan_json = plan.to_json()
        plan_json.pop("ok", None)
        planning_ms = (time.monotonic() - t0) * 1e3
        fid = dict(prep.get("field_id") or {"name": field.name,
                                             "version": prep["field_version"]})
        self.logger.log("/plan", {"id": goal_id, **plan_json, "planning_ms": planning_ms,
                                  "clearance": with_room,
                                  "field": field.to_json(), "field_id": fid,
                                  "start": np.asarray(start).tolist()})
        self.viz.set_plan(plan_json, field, req.target.tolist())
        reply = {"accepted": True, "id": goal_id, "planning_ms": planning_ms,
                 "reason": f"planned: {len(plan.waypoints)} waypoints, length "
                           f"{plan.length:.6g}, from "
                           f"({', '.join(f'{v:g}' for v in start)}), on field "
                           f"{field.name!r} version {prep['field_version']}"
                           + ("" if with_room else NO_ROOM_NOTE),
                 "plan": plan_json, "field": fid, "clearance": with_room}
        self._log_goal({"id": goal_id, "event": "accepted", "request": request,
                        "target": req.target.tolist(), "start": np.asarray(start).tolist(),
                        "accepted": True, "reason": reply["reason"], "field": fid})
        return reply

    def _plan_route(self, spec: Any, field: Any, start: Any, req: Any) -> tuple:
        """The plan, its prepared route and whether it keeps the controller's clearance,
        from the planner process.

        Planned around the boxes grown by the margin and then by the controller's
        clearance (its corridor tightening, ``spec.backoff``:
        ``PlaneController.clearance``), its corridors prepared around the boxes grown by
        the margin only, so the route lies inside every tightened corridor (issue 18: no
        slack at the faces, no corner cut between samples, no livelock in a slot). Where
        that plan does not exist (the rig, or the goal, within the clearance of a box; a
        gap narrower than it) the plan around the margin alone, as before."""
        from shovel.config.errors import PlannerFailed, PlanningError, PlanningTimeout
        from shovel.planning.control.controller import room_for_control

        kw = dict(start=np.asarray(start).tolist(), goal=req.target.tolist(),
                  radius=self.s.daemon.radius if req.radius is None else req.radius,
                  turn=req.turn or self.s.daemon.turn, count_unpruned=False,
                  axis_limits=space_of(len(self.cfg.plane)).axis_limits(self.cfg))
        base = entry_field(field, start, self._travel)
        margin = self.s.daemon.margin
        work = self.cfg.limits.max_route_work
        grown = base.grown(margin)
        try:
            return (*self.planner.plan_route(spec, work, obstacles=grown, margin=0.0,
                                             field=room_for_control(grown, spec.backoff),
                                             **kw), True)
        except (PlanningTimeout, PlannerFailed):
            raise
        except PlanningError:           # no route with the room: the margin's, below
            pass
        return (*self.planner.plan_route(spec, work, field=base, margin=margin, **kw), False)

    def _goal_field(self, req: Any) -> dict | None:
        """A goal's own field: None if it is the active one; else the reply of replacing
        the active field with it (``replace_field``), or :class:`FieldMismatch`."""
        from shovel.config.errors import FieldMismatch
        from shovel.planning.coarse.field import field_digest

        active = self.loop.field_id or {}
        digest = field_digest(req.field)
        if digest == active.get("digest"):
            return None
        if not req.replace_field:
            raise FieldMismatch(
                f"the goal carries field {req.field.name!r} ({digest[:12]}), not the active "
                f"field {active.get('name')!r} version {active.get('version')} "
                f"({str(active.get('digest'))[:12]}): leave the field out to plan on the "
                f"active one, or ask to replace it (replace_field: true; shovel goal "
                f"--field F --replace-field)")
        return self._replace_field(req.field, digest)

    def _field(self, obj: Any) -> dict:
        from shovel.planning.coarse.field import parse_field

        try:
            field = parse_field(obj, source="field request", max_obstacles=self.s.max_obstacles)
        except ShovelError as e:
            reply = {"accepted": False, "error": e.code, "reason": e.message}
            self._log_goal({"id": None, "event": "field", **reply})
            return reply
        return self._replace_field(field)

    def _replace_field(self, field: Any, digest: str | None = None) -> dict:
        """The checks and the reply of ``shovel/R/field`` for a parsed field: its
        dimension, the rig's position outside its (grown) obstacles; then it is the active
        field, its next version logged whole on ``/field``."""
        from shovel.config.errors import InvalidField, StartInObstacle
        from shovel.planning.coarse.field import field_digest, first_obstacle_containing

        try:
            if field.dim != len(self.cfg.plane):
                raise InvalidField(f"the field is {field.dim}-D, the rig's plane "
                                   f"{len(self.cfg.plane)}-D")
            snap = self.loop.request("snapshot")
            if isinstance(snap, Verdict):
                return self._verdict(snap)
            here = snap["hold"] if snap["hold"] is not None else snap["plane"]
            grown = field.grown(self.s.daemon.margin)
            k = first_obstacle_containing(grown, here)
            if k is not None:
                raise StartInObstacle(f"the rig's position ({', '.join(f'{v:g}' for v in here)})"
                                      f" lies inside obstacle {k} of the new field")
        except ShovelError as e:
            reply = {"accepted": False, "error": e.code, "reason": e.message}
            self._log_goal({"id": None, "event": "field", **reply})
            return reply
        from shovel.daemon.jsonio import encode

        ident = {"name": field.name, "digest": digest or field_digest(field)}
        as_json = field.to_json()
        # the /field record, encoded here for the version it will have (set_field refuses
        # it if another replacement came first)
        record = encode({**ident, "version": snap["field_version"] + 1, "field": as_json})
        v = self.loop.request("set_field", field=field, ident=ident, record=record,
                              expect_version=snap["field_version"])
        if v.accepted:
            self.viz.set_field(field)
        self._log_goal({"id": None, "event": "field", "accepted": v.accepted,
                        "reason": v.reason, "field": as_json})
        fid = dict(self.loop.field_id) if v.accepted and self.loop.field_id else None
        return self._verdict(v, field=field.name, **({"field_id": fid} if fid else {}))

    def _cmd(self, obj: Any) -> dict:
        if isinstance(obj, dict) and isinstance(obj.get("cmd"), str) and obj["cmd"] in JOBS:
            return self._job_cmd(obj)
        if not isinstance(obj, dict) or not isinstance(obj.get("cmd"), str) or \
                set(obj) - {"cmd"}:
            return {"accepted": False, "error": "invalid_request",
                    "reason": 'a command is {"cmd": "stop" | "hold" | "reset"}'}
        v = self.loop.request("cmd", cmd=obj["cmd"])
        return self._verdict(v, mode=self.loop.mode.value)

    def _job_cmd(self, obj: dict) -> dict:
        """``{"cmd": "home"}``, or ``{"cmd": "jog", "axis": A, "distance": D, "seconds"?: S}``
        (``D`` in the axis's units, signed; ``S`` default the longest a jog may last)."""
        try:
            args = parse_job_request(obj, self.cfg, self.driver)
        except ShovelError as e:
            return {"accepted": False, "error": "invalid_request", "reason": e.message}
        v = self.loop.request(obj["cmd"], **args)
        return self._verdict(v, mode=self.loop.mode.value)

    def _sim(self, obj: Any) -> dict:
        """Loopback rig only: ``{"inject": FAULT, "axis"?, "counts"?}`` or ``{"clear": true}``;
        FAULT ``"solver"`` (with ``"cycles"``) makes the QP solver fail that many cycles,
        ``"freeze"`` (with ``"ms"``) blocks the loop thread that long."""
        if not isinstance(obj, dict):
            return {"accepted": False, "error": "invalid_request", "reason": "expected object"}
        if obj.get("clear"):
            v = self.loop.request("clear_faults")
            return self._verdict(v)
        fault = obj.get("inject")
        if not isinstance(fault, str):
            return {"accepted": False, "error": "invalid_request",
                    "reason": 'expected {"inject": FAULT} or {"clear": true}'}
        params = {k: obj[k] for k in ("counts", "cycles", "ms") if isinstance(obj.get(k), int)}
        axis = obj.get("axis") if isinstance(obj.get("axis"), str) else None
        v = self.loop.request("inject", fault=fault, axis=axis, **params)
        return self._verdict(v)
