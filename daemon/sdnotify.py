"""systemd's readiness and watchdog protocol, written directly (``sd_notify(3)``).

A notification is one datagram of ``KEY=VALUE`` lines sent over an ``AF_UNIX``
``SOCK_DGRAM`` socket to the path in ``$NOTIFY_SOCKET``; a path starting with ``@`` is in
the abstract namespace (the ``@`` stands for a leading NUL byte). ``$WATCHDOG_USEC`` (with
``$WATCHDOG_PID``, if set, naming this process) asks for ``WATCHDOG=1`` at least that
often; we ping at least every half of it, as sd_watchdog_enabled(3) advises.

Sending never blocks the loop: the socket is non-blocking and a datagram the manager
cannot take at once is dropped and counted (the next ping follows within the interval).
Without ``$NOTIFY_SOCKET`` (not run by systemd) every call is a cheap no-op.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


def _address(path: str) -> str | bytes:
    if path.startswith("@"):
        return b"\0" + path[1:].encode()
    return path


class Notifier:
    """A client of ``$NOTIFY_SOCKET``.

    Parameters
    ----------
    socket_path
        The notification socket; default ``$NOTIFY_SOCKET`` (None or empty: disabled).
    watchdog_usec
        The watchdog timeout in microseconds; default ``$WATCHDOG_USEC`` when
        ``$WATCHDOG_PID`` is unset or names this process.
    """

    def __init__(self, socket_path: str | None = None, watchdog_usec: int | None = None,
                 environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.socket_path = socket_path if socket_path is not None else env.get("NOTIFY_SOCKET")
        if watchdog_usec is None:
            pid = env.get("WATCHDOG_PID")
            usec = env.get("WATCHDOG_USEC")
            if usec and (not pid or pid == str(os.getpid())):
                try:
                    watchdog_usec = int(usec)
                except ValueError:
                    watchdog_usec = None
        self.watchdog_usec = watchdog_usec if watchdog_usec and watchdog_usec > 0 else None
        self.sent = 0
        self.dropped = 0
        self._last_watchdog: float | None = None
        self._sock: socket.socket | None = None
        if self.socket_path:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
            self._addr = _address(self.socket_path)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @property
    def watchdog_interval(self) -> float | None:
        """Seconds between pings: half the watchdog timeout (None: no watchdog asked for)."""
        return None if self.watchdog_usec is None else self.watchdog_usec / 2e6

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=VALUE`` lines, e.g. ``notify(READY=1, STATUS="idle")``."""
        return self.send("\n".join(f"{k}={v}" for k, v in fields.items()))

    def send(self, text: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(text.encode("utf-8", "replace"), self._addr)
        except (BlockingIOError, ConnectionRefusedError, FileNotFoundError, OSError):
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        fields: dict[str, object] = {"READY": 1, "MAINPID": os.getpid()}
        if status:
            fields["STATUS"] = status
        return self.notify(**fields)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text.replace("\n", " "))

    def stopping(self, status: str | None = None) -> bool:
        fields: dict[str, object] = {"STOPPING": 1}
        if status:
            fields["STATUS"] = status
        return self.notify(**fields)

    def failed(self, status: str, errno: int | None = None) -> bool:
        """Why the service cannot run: ``STATUS=`` (shown by ``systemctl status``) and the
        ``ERRNO=`` of the failure when there is one; sent before the exit."""
        fields: dict[str, object] = {"STATUS": status.replace("\n", " ")}
        if errno:
            fields["ERRNO"] = int(errno)
        return self.notify(**fields)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def watchdog_due(self, now: float, healthy: bool) -> bool:
        """Ping the watchdog if it is due and the caller is healthy; True if sent.

        An unhealthy caller sends nothing, so systemd's watchdog fires once the
        timeout passes: that is the point of pinging only while healthy.
        """
        interval = self.watchdog_interval
        if interval is None or not healthy:
            return False
        # ping at twice the required rate: a cycle's jitter never makes a ping late
        if self._last_watchdog is not None and now - self._last_watchdog < interval / 2:
            return False
        self._last_watchdog = now
        return self.watchdog()

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
