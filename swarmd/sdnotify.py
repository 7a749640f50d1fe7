"""A minimal systemd notify client (``Type=notify`` services), with no dependency.

systemd passes ``$NOTIFY_SOCKET`` (an ``AF_UNIX`` datagram socket; a leading ``@``
names the abstract namespace) and, with ``WatchdogSec=``, ``$WATCHDOG_USEC``.
Outside systemd there is no socket and every call is a silent no-op, so the daemon
can call it unconditionally. Ping :meth:`Notifier.watchdog` from the main loop's
own tick, so a stuck loop really trips the watchdog.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    """Sends ``KEY=value`` datagrams to systemd; never raises."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        self._env = os.environ if environ is None else environ
        path = self._env.get("NOTIFY_SOCKET", "")
        self._address = "\0" + path[1:] if path.startswith("@") else path
        self._sock: socket.socket | None = None
        if self._address:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            except OSError:
                self._sock = None

    @property
    def enabled(self) -> bool:
        """Whether a notify socket was given (i.e. we run under systemd ``Type=notify``)."""
        return self._sock is not None

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines (``notify(READY=1, STATUS="up")``); False if not delivered."""
        if self._sock is None or not fields:
            return False
        message = "\n".join(f"{k}={v}" for k, v in fields.items())
        try:
            self._sock.sendto(message.encode(), self._address)
        except OSError:
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Start-up finished: systemd starts dependent units and ``systemctl start`` returns."""
        if status is None:
            return self.notify(READY=1)
        return self.notify(READY=1, STATUS=status.replace("\n", " "))

    def status(self, text: str) -> bool:
        """A one-line status shown by ``systemctl status``."""
        return self.notify(STATUS=text.replace("\n", " "))

    def watchdog(self) -> bool:
        """Keep-alive ping; must come at least every :meth:`watchdog_interval` seconds."""
        return self.notify(WATCHDOG=1)

    def stopping(self) -> bool:
        """Shutdown has begun (so a slow stop is not taken for a hang)."""
        return self.notify(STOPPING=1)

    def watchdog_interval(self) -> float | None:
        """Half of ``$WATCHDOG_USEC`` in s, if the watchdog is on and meant for this process."""
        pid = self._env.get("WATCHDOG_PID")
        if pid and pid != str(os.getpid()):
            return None
        try:
            usec = int(self._env.get("WATCHDOG_USEC", ""))
        except ValueError:
            return None
        return usec / 2e6 if usec > 0 else None

    def close(self) -> None:
        """Release the socket (later calls are no-ops)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
