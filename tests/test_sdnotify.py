# sd_notify protocol against a real AF_UNIX datagram socket (path and abstract), and the watchdog schedule.
from __future__ import annotations

import asyncio
import os
import socket

import pytest

from appliance.daemon import sdnotify
from appliance.daemon.sdnotify import Notifier, socket_address, watchdog_interval_s
from appliance.daemon.supervisor import Supervisor


def _receiver(tmp_path, abstract: bool) -> tuple[socket.socket, str]:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"appliance-test-{os.getpid()}-{id(s)}"
        s.bind(b"\0" + name.encode())
        env_value = "@" + name
    else:
        path = str(tmp_path / "notify.sock")
        s.bind(path)
        env_value = path
    s.settimeout(2.0)
    return s, env_value


@pytest.mark.parametrize("abstract", [False, True])
def test_messages_arrive_as_datagrams(tmp_path, abstract):
    rx, value = _receiver(tmp_path, abstract)
    try:
        n = Notifier({"NOTIFY_SOCKET": value})
        assert n.enabled
        assert n.ready(status="assembling A")
        got = rx.recv(4096).decode().split("\n")
        assert got[0] == "READY=1"
        assert "STATUS=assembling A" in got
        assert f"MAINPID={os.getpid()}" in got
        assert n.status("teaching\nproduct   B")
        assert rx.recv(4096) == b"STATUS=teaching product B"
        assert not n.status("teaching product B")  # unchanged: not sent again
        assert n.watchdog()
        assert rx.recv(4096) == b"WATCHDOG=1"
        assert n.stopping("stopping")
        assert rx.recv(4096) == b"STOPPING=1\nSTATUS=stopping"
        assert n.sent[-1].startswith("STOPPING=1")
        n.close()
    finally:
        rx.close()


def test_the_sent_log_keeps_only_the_newest_messages(tmp_path):
    rx, value = _receiver(tmp_path, False)
    try:
        n = Notifier({"NOTIFY_SOCKET": value})
        for _ in range(sdnotify.SENT_KEPT + 5):
            assert n.watchdog()
            rx.recv(64)
        assert n.status("assembling A")
        assert len(n.sent) == sdnotify.SENT_KEPT and n.sent[-1] == "STATUS=assembling A"
        n.close()
    finally:
        rx.close()


def test_disabled_without_socket_and_failure_is_not_an_exception(tmp_path):
    n = Notifier({})
    assert not n.enabled and not n.ready() and list(n.sent) == []
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    assert gone.enabled
    assert not gone.watchdog()
    assert gone.failures == 1


def test_address_forms():
    assert socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert socket_address("@abc") == b"\0abc"


def test_watchdog_interval_is_half_and_respects_pid():
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000"}) == pytest.approx(2.0)
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}) == \
        pytest.approx(2.0)
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "nonsense"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({}) is None
    assert sdnotify.WATCHDOG_PING_FRACTION == 0.5


@pytest.mark.asyncio
async def test_watchdog_only_while_heartbeats_fresh(tmp_path):
    rx, value = _receiver(tmp_path, abstract=True)
    rx.setblocking(False)
    n = Notifier({"NOTIFY_SOCKET": value, "WATCHDOG_USEC": "40000"})  # ping every 20 ms
    sup = Supervisor()
    beats = sup.heartbeats
    task = asyncio.create_task(sup.run_watchdog(n, ("acquisition", "motion"), max_age_s=3600.0))

    def drain() -> list[bytes]:
        out = []
        while True:
            try:
                out.append(rx.recv(64))
            except BlockingIOError:
                return out

    try:
        await asyncio.sleep(0.1)
        assert drain() == []  # neither task has ever beaten: not alive
        beats.beat("acquisition")
        await asyncio.sleep(0.1)
        assert drain() == []  # motion still missing
        beats.beat("motion")
        for _ in range(100):
            await asyncio.sleep(0.02)
            if len(got := drain()) >= 2:
                break
        assert got and set(got) == {b"WATCHDOG=1"}
        beats.forget("motion")  # motion dies
        await asyncio.sleep(0.05)
        drain()
        await asyncio.sleep(0.1)
        assert drain() == []
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        rx.close()
        n.close()
