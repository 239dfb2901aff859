# systemd's notification protocol (sd_notify) without a library: datagrams to $NOTIFY_SOCKET.
"""Service notification for Type=notify units.

systemd passes the socket in $NOTIFY_SOCKET: a path, or an abstract socket written with a leading '@'
(the kernel name starts with a NUL byte). Each message is one datagram of newline-separated KEY=VALUE
assignments (READY=1, STATUS=..., WATCHDOG=1, STOPPING=1). The socket is non-blocking: a notification
must never stall the event loop, so a full socket buffer or a vanished manager costs one logged warning,
never an exception in the daemon.

The watchdog interval comes from $WATCHDOG_USEC (and $WATCHDOG_PID, which must be ours when set); the
daemon pings at half of it, as sd_watchdog_enabled(3) recommends.
"""

from __future__ import annotations

import os
import socket
from collections import deque
from collections.abc import Mapping

import structlog

log = structlog.get_logger(__name__)

WATCHDOG_PING_FRACTION = 0.5  # ping at this fraction of WatchdogSec
MAX_STATUS_CHARS = 200  # STATUS= is shown by systemctl status on one line; keep it short
ENV_SOCKET = "NOTIFY_SOCKET"
ENV_WATCHDOG_USEC = "WATCHDOG_USEC"
ENV_WATCHDOG_PID = "WATCHDOG_PID"


def socket_address(value: str) -> str | bytes:
    """$NOTIFY_SOCKET as an AF_UNIX address: '@name' is the abstract socket '\\0name'."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


def watchdog_interval_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """Seconds between WATCHDOG=1 pings (half of WATCHDOG_USEC), or None when no watchdog is asked for."""
    env = os.environ if env is None else env
    usec = env.get(ENV_WATCHDOG_USEC, "")
    if not usec:
        return None
    wpid = env.get(ENV_WATCHDOG_PID, "")
    if wpid and wpid.strip() != str(os.getpid() if pid is None else pid):
        return None  # the watchdog is meant for another process (e.g. our parent)
    try:
        value = int(usec)
    except ValueError:
        log.warning("sdnotify.bad_watchdog_usec", value=usec)
        return None
    if value <= 0:
        return None
    return value * 1e-6 * WATCHDOG_PING_FRACTION


def _clean_status(text: str) -> str:
    one_line = " ".join(str(text).split())
    return one_line[:MAX_STATUS_CHARS]


SENT_KEPT = 1000


class Notifier:
    """Sends notifications when started under systemd; does nothing (enabled False) otherwise."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get(ENV_SOCKET, "")
        self.address: str | bytes | None = socket_address(path) if path else None
        self.watchdog_interval_s = watchdog_interval_s(env)
        self._sock: socket.socket | None = None
        # the last SENT_KEPT messages, in order (for tests and the log): a watchdog ping every few seconds
        # for days must not grow the daemon
        self.sent: deque[str] = deque(maxlen=SENT_KEPT)
        self.failures = 0
        self.last_status = ""

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def _socket(self) -> socket.socket:
        if self._sock is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            s.setblocking(False)
            self._sock = s
        return self._sock

    def notify(self, message: str) -> bool:
        """Send one datagram; True when it was sent (False when disabled or on error, which is logged)."""
        if self.address is None:
            return False
        try:
            self._socket().sendto(message.encode(), self.address)
        except OSError as exc:
            self.failures += 1
            log.warning("sdnotify.send_failed", error=str(exc), message=message.split("\n", 1)[0])
            return False
        self.sent.append(message)
        return True

    def ready(self, status: str | None = None) -> bool:
        lines = ["READY=1"]
        if status is not None:
            self.last_status = _clean_status(status)
            lines.append(f"STATUS={self.last_status}")
        lines.append(f"MAINPID={os.getpid()}")
        return self.notify("\n".join(lines))

    def status(self, text: str) -> bool:
        clean = _clean_status(text)
        if clean == self.last_status:
            return False
        self.last_status = clean
        return self.notify(f"STATUS={clean}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        lines = ["STOPPING=1"]
        if status is not None:
            self.last_status = _clean_status(status)
            lines.append(f"STATUS={self.last_status}")
        return self.notify("\n".join(lines))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
