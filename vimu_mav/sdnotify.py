"""A minimal sd_notify(3) client: no dependency, one AF_UNIX datagram per notification.

Under systemd (``Type=notify``) the service manager sets ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the
abstract namespace) and, with ``WatchdogSec=``, ``$WATCHDOG_USEC`` / ``$WATCHDOG_PID``. Outside systemd
every call is a no-op that returns False, so the same service code runs from a shell.

The service calls :meth:`Notifier.watchdog` only when its pipeline made progress since the last call, so a
stalled pipeline stops petting and systemd restarts the service.
"""
from __future__ import annotations

import logging
import os
import socket
import time
from typing import Callable

logger = logging.getLogger(__name__)

__all__ = ["Notifier", "notifier", "ready", "status", "watchdog", "stopping", "watchdog_interval_s"]


class Notifier:
    """Sends ``KEY=VALUE`` lines to ``$NOTIFY_SOCKET`` (read once, at construction)."""

    def __init__(self, env: dict[str, str] | None = None,
                 clock: "Callable[[], float]" = time.monotonic) -> None:
        env = os.environ if env is None else env
        self._clock = clock
        addr = env.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):
            addr = "\0" + addr[1:]             # abstract namespace
        self._addr = addr if addr and (addr[0] in "/\0") else ""
        if addr and not self._addr:
            logger.warning("NOTIFY_SOCKET=%r is neither a path nor @abstract: notifications disabled", addr)
        self._sock: socket.socket | None = None
        self._failed = False
        self._watchdog_s = _parse_watchdog(env)
        # pets closer together than this are not sent (a fast loop would flood the socket)
        self._pet_every_s = self._watchdog_s / 4.0 if self._watchdog_s else 0.5
        self._last_pet: float | None = None

    @property
    def enabled(self) -> bool:
        """True under a service manager that listens (``$NOTIFY_SOCKET`` set)."""
        return bool(self._addr)

    def notify(self, text: str) -> bool:
        """Send one notification (``"READY=1"``, several lines joined by ``\\n``); False if not sent."""
        if not self._addr:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)      # never stall the service loop on a full queue
            self._sock.sendto(text.encode("utf-8", "replace"), self._addr)
        except OSError as exc:
            if not self._failed:                   # one line per state change, not per call
                logger.warning("sd_notify to %r failed: %s", self._addr.replace("\0", "@"), exc)
                self._failed = True
            return False
        if self._failed:
            logger.info("sd_notify works again")
            self._failed = False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Start-up finished (``READY=1``), optionally with a first status line."""
        return self.notify("READY=1" + (f"\nSTATUS={_one_line(status)}" if status else ""))

    def status(self, text: str) -> bool:
        """Free-form status shown by ``systemctl status`` (``STATUS=…``)."""
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """Pet the watchdog (``WATCHDOG=1``): call only when the pipeline made progress.

        Calls may come as often as the loop turns; one datagram goes out per quarter of the watchdog
        interval (0.5 s when unknown). True when the watchdog counts as petted.
        """
        if not self._addr:
            return False
        now = self._clock()
        if self._last_pet is not None and now - self._last_pet < self._pet_every_s:
            return True
        ok = self.notify("WATCHDOG=1")
        if ok:
            self._last_pet = now
        return ok

    def stopping(self) -> bool:
        """Shutdown has begun (``STOPPING=1``)."""
        return self.notify("STOPPING=1")

    def watchdog_interval_s(self) -> float | None:
        """``WatchdogSec`` in seconds when the watchdog is armed for this process, else None.

        Pet at least twice per interval (sd_watchdog_enabled(3) recommends half of it).
        """
        return self._watchdog_s

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _one_line(text: str) -> str:
    return " ".join(str(text).splitlines())


def _parse_watchdog(env) -> float | None:
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    try:
        us = int(usec)
    except ValueError:
        logger.warning("WATCHDOG_USEC=%r is not an integer: watchdog ignored", usec)
        return None
    if us <= 0:
        return None
    pid = env.get("WATCHDOG_PID", "")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None                     # meant for another process (e.g. our parent)
        except ValueError:
            return None
    return us / 1e6


_default: Notifier | None = None


def notifier() -> Notifier:
    """The process-wide notifier (created on first use from the environment)."""
    global _default
    if _default is None:
        _default = Notifier()
    return _default


def ready(status_text: str | None = None) -> bool:
    return notifier().ready(status_text)


def status(text: str) -> bool:
    return notifier().status(text)


def watchdog() -> bool:
    return notifier().watchdog()


def stopping() -> bool:
    return notifier().stopping()


def watchdog_interval_s() -> float | None:
    return notifier().watchdog_interval_s()
