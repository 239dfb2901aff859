# Supervisor with fake tasks: strong references, restart with back-off, safe stop, stop requests.
from __future__ import annotations

import asyncio

import pytest

from appliance.daemon import supervisor as sv
from appliance.daemon.supervisor import Fault, SafeStopRequest, Supervisor


class FastSupervisor(Supervisor):
    RESTART_INITIAL_S = 0.01
    RESTART_MAX_S = 0.04
    MAX_RESTARTS = 3
    STOP_TIMEOUT_S = 1.0


def test_constants_are_named_and_sane():
    assert 0 < sv.RESTART_INITIAL_S <= sv.RESTART_MAX_S
    assert sv.RESTART_FACTOR > 1 and sv.MAX_RESTARTS >= 1


@pytest.mark.asyncio
async def test_device_task_restarts_with_growing_backoff_then_recovers():
    sup = FastSupervisor()
    runs: list[int] = []
    ok = asyncio.Event()

    async def flaky() -> None:
        runs.append(1)
        if len(runs) <= 2:
            raise OSError("port gone")
        ok.set()
        await asyncio.Event().wait()  # healthy from now on

    sup.add("encoder", flaky, device=True)
    await asyncio.wait_for(ok.wait(), 5)
    assert list(sup.backoffs) == [("encoder", 0.01), ("encoder", 0.02)]
    assert sup.restarts("encoder") == 2
    assert not sup.safe_stopped
    assert [f.kind for f in sup.faults] == ["OSError", "OSError"]
    await sup.close()


@pytest.mark.asyncio
async def test_exhausted_restarts_become_safe_stop_and_cancel_other_tasks():
    calls: list[Fault] = []

    async def on_safe_stop(fault: Fault) -> None:
        calls.append(fault)

    sup = FastSupervisor(on_safe_stop=on_safe_stop)
    motion_cancelled = asyncio.Event()
    panel_alive = asyncio.Event()

    async def broken() -> None:
        raise ConnectionError("robot port vanished")

    async def motion() -> None:
        try:
            await asyncio.Event().wait()
        except asyncio.CancelledError:
            motion_cancelled.set()
            raise

    async def panel() -> None:
        panel_alive.set()
        await asyncio.Event().wait()

    sup.add("motion", motion, device=True)
    sup.add("panel", panel, device=True, keep_in_safe_stop=True)
    sup.add("robot", broken, device=True)
    fault = await asyncio.wait_for(sup.wait_safe_stop(), 5)
    assert fault.source == "robot" and "robot port vanished" in fault.message
    assert "after 3 restarts" in fault.message
    assert calls == [fault]
    assert sup.restarts("robot") == 3
    await asyncio.wait_for(motion_cancelled.wait(), 2)
    assert sup.running("panel") and not sup.running("motion") and not sup.running("robot")
    await sup.close()
    assert not sup.running("panel")


@pytest.mark.asyncio
async def test_non_device_failure_and_explicit_request_stop_at_once():
    sup = FastSupervisor()

    async def planner() -> None:
        raise ValueError("bug in planning")

    sup.add("planning", planner, device=False)
    fault = await asyncio.wait_for(sup.wait_safe_stop(), 5)
    assert fault.kind == "ValueError" and sup.restarts("planning") == 0
    await sup.close()

    sup2 = FastSupervisor()

    async def practice() -> None:
        raise SafeStopRequest("target practice missed by 4.2 mm (limit 3.0 mm)", kind="target_practice")

    sup2.add("calibration", practice, device=True)
    fault2 = await asyncio.wait_for(sup2.wait_safe_stop(), 5)
    assert fault2.kind == "target_practice" and sup2.restarts("calibration") == 0
    await sup2.close()


@pytest.mark.asyncio
async def test_device_task_that_returns_is_restarted_but_one_shot_is_not():
    sup = FastSupervisor()
    n = {"dev": 0, "once": 0}
    third = asyncio.Event()

    async def dev() -> None:
        n["dev"] += 1
        if n["dev"] == 3:
            third.set()
            await asyncio.Event().wait()

    async def once() -> None:
        n["once"] += 1

    sup.add("dev", dev, device=True)
    sup.add("once", once, device=False)
    await asyncio.wait_for(third.wait(), 5)
    assert n == {"dev": 3, "once": 1}
    assert [f.kind for f in sup.faults] == ["TaskEnded", "TaskEnded"]
    assert not sup.safe_stopped
    await sup.close()


@pytest.mark.asyncio
async def test_stop_request_ends_tasks_without_restart_and_safe_stop_callback_errors_are_contained():
    sup = FastSupervisor()
    started = asyncio.Event()

    async def dev() -> None:
        started.set()
        await asyncio.Event().wait()

    sup.add("acquisition", dev, device=True)
    await started.wait()
    sup.request_stop("SIGTERM")
    await asyncio.wait_for(sup.wait_stop_requested(), 1)
    await sup.close()
    assert sup.stop_reason == "SIGTERM" and sup.restarts("acquisition") == 0
    with pytest.raises(sv.DaemonError):
        sup.add("late", dev, device=True)

    async def bad_callback(fault: Fault) -> None:
        raise RuntimeError("LEDs unreachable")

    sup3 = FastSupervisor(on_safe_stop=bad_callback)

    async def boom() -> None:
        raise SafeStopRequest("stop now")

    sup3.add("x", boom, device=False)
    assert (await asyncio.wait_for(sup3.wait_safe_stop(), 5)).message == "stop now"
    await sup3.close()


@pytest.mark.asyncio
async def test_background_tasks_are_kept_until_done():
    sup = Supervisor()

    async def fails() -> None:
        raise KeyError("lost")

    task = sup.spawn(fails(), "bg")
    assert task in sup._background
    await asyncio.gather(task, return_exceptions=True)
    await asyncio.sleep(0)
    assert task not in sup._background
    await sup.close()


@pytest.mark.asyncio
async def test_fault_history_stays_bounded_while_a_device_keeps_failing():
    class Bounded(FastSupervisor):
        RESTART_INITIAL_S = 0.0
        RESTART_MAX_S = 0.0
        STABLE_RUN_S = 0.0  # every run counts as healthy: it is restarted for ever, never safe-stopped
        FAULT_HISTORY = 8

    sup = Bounded()
    runs: list[int] = []
    done = asyncio.Event()

    async def flapping() -> None:
        runs.append(1)
        if len(runs) > 50:
            done.set()
            await asyncio.Event().wait()
        raise OSError(f"cable loose {len(runs)}")

    sup.add("encoder", flapping, device=True)
    await asyncio.wait_for(done.wait(), 5)
    assert not sup.safe_stopped
    assert len(sup.faults) == 8 and len(sup.backoffs) == 8
    assert sup.fault_counts["encoder"] == 50 and sup.fault_total == 50
    assert sup.restart_counts["encoder"] == 50
    assert [f.message for f in sup.faults][-1] == "cable loose 50"  # the newest kept, oldest forgotten
    await sup.close()
