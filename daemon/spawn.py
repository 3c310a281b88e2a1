"""Run ``shovel run`` (and ``shovel router``, :class:`RouterProcess`) as a child process on a
free loopback port (demo, bench, tests), and the parent-death watch of the daemon's children.

A child must not outlive the process that started it: a planner process left behind by a
SIGKILLed daemon keeps planning for nobody, and a daemon left behind by a killed test or
demo keeps the rig's port and drives the rig with nobody watching. :func:`watch_parent`
ends a child once its parent is gone (it checks ``getppid()``: a dead parent's children
are re-parented), whatever thread started it; the planner process (daemon/goals.py) runs
it, and ``shovel run`` does when :data:`PARENT_ENV` names its parent (:class:`DaemonProcess`
sets it), stopping as on SIGTERM: outputs zero, the log finalized.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from shovel.config.errors import StartupFailed

#: the environment variable that asks ``shovel run`` to stop when this pid is gone
PARENT_ENV = "SHOVEL_PARENT_PID"


def watch_parent(parent: int, on_death: Callable[[], None] | None = None,
                 interval: float = 0.2) -> threading.Thread:
    """Call ``on_death`` (default: exit at once) from a thread once ``parent`` is no longer
    this process's parent, checked every ``interval`` seconds."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        if on_death is not None:
            on_death()
        else:
            os._exit(1)

    t = threading.Thread(target=watch, name="parent-watch", daemon=True)
    t.start()
    return t


def watch_parent_from_env() -> bool:
    """In ``shovel run``: if :data:`PARENT_ENV` names a parent, SIGTERM this process when
    it is gone (a clean stop). True if watching."""
    try:
        parent = int(os.environ.get(PARENT_ENV, ""))
    except ValueError:
        return False
    if os.getppid() != parent:   # gone already: stop before starting anything
        sys.exit(f"shovel run: the process that started it ({parent}) is gone")
    watch_parent(parent, lambda: os.kill(os.getpid(), signal.SIGTERM))
    return True


def free_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/127.0.0.1:PORT`` with a port that was free a moment ago."""
    return f"tcp/{free_address(host)}"


def free_address(host: str = "127.0.0.1") -> str:
    """``127.0.0.1:PORT`` with a port that was free a moment ago."""
    s = socket.socket()
    s.bind((host, 0))
    port = s.getsockname()[1]
    s.close()
    return f"{host}:{port}"


class _ChildProcess:
    """What a daemon and a router started as subprocesses share: the process, its stderr
    kept in a file, and the ways it ends."""

    proc: subprocess.Popen | None = None
    stderr_path: Path
    _stderr = None

    def _popen(self, mode: str) -> None:
        self._stderr = open(self.stderr_path, mode)  # noqa: SIM115 - closed in wait()
        self.proc = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL,
                                     stdout=self._stderr, stderr=self._stderr,
                                     env={**os.environ, PARENT_ENV: str(os.getpid()),
                                          **self.env})

    def stderr(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.running():
            self.proc.send_signal(sig)

    def wait(self, timeout: float = 20.0) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is not None and self._stderr is not None \
                    and not self._stderr.closed:
                self._stderr.close()

    def terminate(self, timeout: float = 20.0) -> int:
        """SIGTERM, then wait (SIGKILL if it does not end in ``timeout``)."""
        self.signal(signal.SIGTERM)
        try:
            return self.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        if self.running():
            self.proc.kill()
        if self.proc is not None:
            self.wait(10)


class DaemonProcess(_ChildProcess):
    """``python -m shovel.daemon run`` in a subprocess, its stderr kept in a file.

    Parameters
    ----------
    log_dir
        The daemon's ``--log-dir`` (its stderr goes to ``daemon-stderr.txt`` beside).
    config, rig, driver
        ``--config``, ``--rig``, ``--driver`` (None: the defaults).
    endpoint
        ``--listen`` endpoint; default a free loopback port.
    env
        Extra environment variables (e.g. ``NOTIFY_SOCKET``).
    zenoh_config, client_config
        ``--zenoh-config`` of the daemon (TLS, access control) and the Zenoh
        configuration its clients here use (credentials); None: plain loopback TCP.
    connect, listen
        ``--connect`` endpoints (a fleet's router); with ``listen=False`` the daemon gets no
        ``--listen`` and ``endpoint`` is where its clients reach it (the router).
    args
        More ``shovel run`` options (e.g. ``["--sim-start", "1", "16"]``).
    fault_injection
        Run with ``--allow-fault-injection`` (the ``shovel/R/sim`` queryable of tests).
    foxglove
        ``--foxglove``: the Foxglove server's HOST:PORT, ``"0"`` for none; default a free
        loopback port (so daemons side by side never contend for 8765).
    """

    def __init__(self, log_dir: str | Path, *, config: str | Path | None = None,
                 rig: str = "rt100", driver: str | None = None, endpoint: str | None = None,
                 env: dict[str, str] | None = None, zenoh_config: str | Path | None = None,
                 client_config: str | Path | None = None,
                 args: list[str] | None = None, fault_injection: bool = False,
                 connect: list[str] | None = None, listen: bool = True,
                 foxglove: str | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.config = config
        self.rig = rig
        self.driver = driver
        self.endpoint = endpoint or free_endpoint()
        self.env = dict(env or {})
        self.zenoh_config = zenoh_config
        self.client_config = client_config
        self.args = list(args or []) + (["--allow-fault-injection"] if fault_injection else [])
        self.connect = list(connect or [])
        self.listen = listen
        self.foxglove = foxglove or free_address()
        self.stderr_path = self.log_dir / "daemon-stderr.txt"

    def command(self) -> list[str]:
        cmd = [sys.executable, "-m", "shovel.daemon", "run", "--log-dir", str(self.log_dir),
               "--rig", self.rig, "--foxglove", self.foxglove] + \
            (["--listen", self.endpoint] if self.listen else [])
        for ep in self.connect:
            cmd += ["--connect", ep]
        if self.config is not None:
            cmd += ["--config", str(self.config)]
        if self.driver is not None:
            cmd += ["--driver", self.driver]
        if self.zenoh_config is not None:
            cmd += ["--zenoh-config", str(self.zenoh_config)]
        return cmd + self.args

    def start(self, timeout: float = 60.0) -> DaemonProcess:
        """Start it and wait until its liveliness token is on the bus."""
        from shovel.config.errors import NoDaemon

        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._popen("wb")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise StartupFailed(f"the daemon exited with {self.proc.returncode}: "
                                    f"{self.stderr()[-2000:]}")
            if "ready:" in self.stderr():
                try:
                    with self.client() as c:
                        if c.alive(timeout=1.0):
                            return self
                except NoDaemon:
                    pass
            time.sleep(0.1)
        self.kill()
        raise StartupFailed(f"the daemon did not come up within {timeout:g} s: "
                            f"{self.stderr()[-2000:]}")

    def client(self):
        from shovel.daemon.bus import BusClient

        cfg = None if self.client_config is None else str(self.client_config)
        return BusClient(self.rig, [self.endpoint], cfg)

    def log_paths(self) -> list[Path]:
        return sorted(self.log_dir.glob("*.mcap"))

    def __enter__(self) -> DaemonProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self.running():
            try:
                self.terminate()
            except subprocess.TimeoutExpired:
                pass


class RouterProcess(_ChildProcess):
    """``python -m shovel.daemon router`` in a subprocess (a fleet's router in tests), its
    stderr kept in a file; :meth:`start` again after :meth:`kill` is a router restart."""

    def __init__(self, folder: str | Path, endpoint: str | None = None,
                 zenoh_config: str | Path | None = None, args: list[str] | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.folder = Path(folder)
        self.env = dict(env or {})
        self.endpoint = endpoint or free_endpoint()
        self.zenoh_config = zenoh_config
        self.args = list(args or [])
        self.stderr_path = self.folder / "router-stderr.txt"

    def command(self) -> list[str]:
        cmd = [sys.executable, "-m", "shovel.daemon", "router", "--listen", self.endpoint]
        if self.zenoh_config is not None:
            cmd += ["--zenoh-config", str(self.zenoh_config)]
        return cmd + self.args

    def start(self, timeout: float = 30.0) -> RouterProcess:
        """Start it and wait for its ``ready:`` line."""
        self.folder.mkdir(parents=True, exist_ok=True)
        start = self.stderr_path.stat().st_size if self.stderr_path.exists() else 0
        self._popen("ab")  # appended: a restart's lines after the last run's
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if "ready:" in self.stderr()[start:]:
                return self
            if self.proc.poll() is not None:
                raise StartupFailed(f"the router exited with {self.proc.returncode}: "
                                    f"{self.stderr()[-2000:]}")
            time.sleep(0.05)
        self.kill()
        raise StartupFailed(f"the router did not come up within {timeout:g} s: "
                            f"{self.stderr()[-2000:]}")

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.kill()
