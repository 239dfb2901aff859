# The daemon's one asyncio supervisor: owns every task, restarts device tasks, safe-stops on the rest.
"""Supervisor.

Every long-lived task of the daemon (acquisition, planning, motion, panel, watchdog) runs under one
Supervisor, which keeps a strong reference to it (asyncio only keeps weak ones) and logs every exception
except cancellation (after Moonraker's event-loop wrapper).

Restart policy:

- a *device* task (it owns a device: encoder and camera, robot link, panel) that fails, or ends while the
  daemon is running, is started again after an exponential back-off (RESTART_INITIAL_S, doubling up to
  RESTART_MAX_S). A run that lasted STABLE_RUN_S counts as healthy and resets the back-off. After
  MAX_RESTARTS consecutive failed runs the fault is not recoverable;
- any other task (planning, a one-shot procedure) that raises is not recoverable at once;
- a task may raise SafeStopRequest to say so itself (e.g. target practice over its limit).

A fault that is not recoverable becomes a SAFE STOP: the daemon's on_safe_stop callback runs first (it stops
the motion queue so the robot is told nothing more and shows the fault on the LEDs), then every task that is
not marked keep_in_safe_stop is cancelled, and the fault is logged. The daemon stays up in SAFE STOP (the
panel keeps showing the fault; the systemd watchdog is no longer fed, so systemd restarts the service)
until it is told to stop.

Fault history: ``faults`` and ``backoffs`` keep the FAULT_HISTORY most recent task failures and restart
back-offs (a device that keeps failing for days must not grow the daemon); ``fault_counts`` and
``restart_counts`` count every one by task. A task that recovers from a fault by itself (the belt's drive
fault reset) records it with ``record_fault``, so the product records of the products it touched name it.

Heartbeats: tasks call ``heartbeats.beat(name)`` while they are alive and well; ``run_watchdog`` sends
systemd's WATCHDOG=1 on an absolute-deadline schedule only while the named heartbeats are fresh.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter, deque
from collections.abc import Awaitable, Callable, Coroutine, Iterable
from dataclasses import dataclass, field
from typing import Any

import structlog

from appliance.daemon.sdnotify import Notifier
from appliance.errors import ApplianceError
from firmware_io.runtime import clock

log = structlog.get_logger(__name__)

RESTART_INITIAL_S = 0.5  # back-off before the first restart of a failed device task
RESTART_FACTOR = 2.0
RESTART_MAX_S = 8.0
MAX_RESTARTS = 4  # consecutive failed runs of one device task before its fault is not recoverable
STABLE_RUN_S = 30.0  # a device task that ran this long before failing starts its back-off afresh
HEARTBEAT_MAX_AGE_S = 2.0  # a heartbeat older than this means the task is not alive
STOP_TIMEOUT_S = 5.0  # tasks get this long to end after cancellation before we stop waiting
FAULT_HISTORY = 256  # recent task failures (and restart back-offs) kept; older ones only counted


class DaemonError(ApplianceError):
    """The daemon could not start or run (devices, state, configuration)."""


class SafeStopRequest(DaemonError):
    """Raised by a task to ask for a safe stop at once (no restart); the message says why."""

    def __init__(self, message: str, *, kind: str = "fault") -> None:
        super().__init__(message)
        self.kind = kind


class TaskEnded(DaemonError):
    """A device task returned although the daemon was still running."""


@dataclass(frozen=True)
class Fault:
    source: str  # the task that failed
    kind: str  # short machine-readable kind (exception class name or SafeStopRequest.kind)
    message: str
    t_s: float  # host time (time.time())


@dataclass
class _Spec:
    name: str
    factory: Callable[[], Coroutine[Any, Any, Any]]
    device: bool
    keep_in_safe_stop: bool
    runs: int = 0
    failures: int = 0  # consecutive failed runs
    task: asyncio.Task[None] | None = field(default=None, repr=False)


class Heartbeats:
    """Last-alive times of named tasks on a monotonic clock."""

    def __init__(self, clock: Callable[[], float] = clock.monotonic_s) -> None:
        self._clock = clock
        self._last: dict[str, float] = {}

    def beat(self, name: str) -> None:
        self._last[name] = self._clock()

    def forget(self, name: str) -> None:
        self._last.pop(name, None)

    def age_s(self, name: str) -> float:
        t = self._last.get(name)
        return float("inf") if t is None else self._clock() - t

    def fresh(self, names: Iterable[str], max_age_s: float = HEARTBEAT_MAX_AGE_S) -> bool:
        return all(self.age_s(n) <= max_age_s for n in names)

    def stale(self, names: Iterable[str], max_age_s: float = HEARTBEAT_MAX_AGE_S) -> list[str]:
        return [n for n in names if self.age_s(n) > max_age_s]


class Supervisor:
    """Owns the daemon's tasks. Constants are class attributes so tests can shrink them."""

    RESTART_INITIAL_S = RESTART_INITIAL_S
    RESTART_FACTOR = RESTART_FACTOR
    RESTART_MAX_S = RESTART_MAX_S
    MAX_RESTARTS = MAX_RESTARTS
    STABLE_RUN_S = STABLE_RUN_S
    STOP_TIMEOUT_S = STOP_TIMEOUT_S
    FAULT_HISTORY = FAULT_HISTORY

    def __init__(self, *, on_safe_stop: Callable[[Fault], Awaitable[None]] | None = None,
                 clock: Callable[[], float] = clock.monotonic_s) -> None:
        self._on_safe_stop = on_safe_stop
        self._clock = clock
        self._specs: dict[str, _Spec] = {}
        self._background: set[asyncio.Task[Any]] = set()
        self._stop = asyncio.Event()
        self._safe_stopped = asyncio.Event()
        self.heartbeats = Heartbeats(clock)
        self.fault: Fault | None = None  # the fault that caused the safe stop
        # The most recent task failures (recovered or not) and restart back-offs (task, delay_s), oldest
        # first, bounded: a device that keeps failing for days must not grow the daemon. Every one is
        # counted by task in fault_counts / restart_counts.
        self.faults: deque[Fault] = deque(maxlen=self.FAULT_HISTORY)
        self.backoffs: deque[tuple[str, float]] = deque(maxlen=self.FAULT_HISTORY)
        self.fault_counts: Counter[str] = Counter()
        self.restart_counts: Counter[str] = Counter()
        self.stop_reason = ""

    # ---- tasks ---------------------------------------------------------------------------------------------

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        """A background task with a strong reference whose exception (not cancellation) is logged."""
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._background.add(task)
        task.add_done_callback(self._background_done)
        return task

    def _background_done(self, task: asyncio.Task[Any]) -> None:
        self._background.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None:
            log.error("daemon.task_exception", task=task.get_name(), error=repr(exc), exc_info=exc)

    def add(self, name: str, factory: Callable[[], Coroutine[Any, Any, Any]], *, device: bool,
            keep_in_safe_stop: bool = False) -> None:
        """Run factory() now under the restart policy (see module doc); a new coroutine for every run."""
        if name in self._specs:
            raise DaemonError(f"supervisor: a task named {name!r} is already running")
        if self.safe_stopped or self.stopping:
            raise DaemonError(f"supervisor: cannot start {name!r} after a stop")
        spec = _Spec(name, factory, device, keep_in_safe_stop)
        self._specs[name] = spec
        spec.task = self.spawn(self._run(spec), name=f"supervised:{name}")

    def record_fault(self, fault: Fault) -> None:
        """Keep a fault in the bounded history and count it (also for faults a task recovered from by
        itself, e.g. a conveyor drive fault reset)."""
        self.faults.append(fault)
        self.fault_counts[fault.source] += 1

    @property
    def fault_total(self) -> int:
        return sum(self.fault_counts.values())

    def restarts(self, name: str) -> int:
        spec = self._specs.get(name)
        return 0 if spec is None else max(0, spec.runs - 1)

    def running(self, name: str) -> bool:
        spec = self._specs.get(name)
        return spec is not None and spec.task is not None and not spec.task.done()

    async def cancel_task(self, name: str) -> None:
        """Cancel one supervised task (no restart) and wait for it; nothing if it is not running."""
        spec = self._specs.get(name)
        if spec is not None:
            await self._cancel([spec.task])

    @property
    def task_names(self) -> list[str]:
        return list(self._specs)

    async def _run(self, spec: _Spec) -> None:
        delay_s = self.RESTART_INITIAL_S
        while not self._stop.is_set():
            spec.runs += 1
            t0 = self._clock()
            try:
                await spec.factory()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # every failure is logged and decided on below
                error: Exception = exc
            else:
                if self._stop.is_set() or not spec.device:
                    return  # a one-shot task finished, or a device task stopped because we stop
                error = TaskEnded(f"{spec.name} ended while the daemon was running")
            fault = Fault(spec.name, getattr(error, "kind", type(error).__name__), str(error) or repr(error),
                          clock.now_s())
            self.record_fault(fault)
            if self._stop.is_set():
                log.info("daemon.task_failed_while_stopping", task=spec.name, error=repr(error))
                return
            if isinstance(error, SafeStopRequest) or not spec.device:
                log.error("daemon.task_failed", task=spec.name, error=repr(error), exc_info=error,
                          recoverable=False)
                await self.safe_stop(fault)
                return
            if self._clock() - t0 >= self.STABLE_RUN_S:
                spec.failures = 0
                delay_s = self.RESTART_INITIAL_S
            spec.failures += 1
            if spec.failures > self.MAX_RESTARTS:
                log.error("daemon.task_failed", task=spec.name, error=repr(error), failures=spec.failures,
                          recoverable=False)
                await self.safe_stop(Fault(spec.name, fault.kind,
                                           f"{fault.message} (still failing after {self.MAX_RESTARTS} "
                                           f"restarts)", fault.t_s))
                return
            log.warning("daemon.task_failed", task=spec.name, error=repr(error), failures=spec.failures,
                        restart_in_s=round(delay_s, 3), recoverable=True)
            self.backoffs.append((spec.name, delay_s))
            self.restart_counts[spec.name] += 1
            await asyncio.sleep(delay_s)
            delay_s = min(delay_s * self.RESTART_FACTOR, self.RESTART_MAX_S)
            if self.safe_stopped:
                return
            log.info("daemon.task_restart", task=spec.name, run=spec.runs + 1)

    # ---- stopping ------------------------------------------------------------------------------------------

    @property
    def safe_stopped(self) -> bool:
        """True from the moment a safe stop begins."""
        return self.fault is not None

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    async def safe_stop(self, fault: Fault) -> None:
        """No more motion: the daemon's callback, then cancel every task not kept; idempotent."""
        if self.safe_stopped:
            return
        self.fault = fault
        log.error("daemon.safe_stop", source=fault.source, kind=fault.kind, fault=fault.message)
        if self._on_safe_stop is not None:
            try:
                await self._on_safe_stop(fault)
            except Exception as exc:  # the stop itself must go on
                log.error("daemon.safe_stop_callback_failed", error=repr(exc), exc_info=exc)
        current = asyncio.current_task()
        doomed = [s.task for s in self._specs.values()
                  if s.task is not None and not s.keep_in_safe_stop and s.task is not current]
        await self._cancel(doomed)
        self._safe_stopped.set()

    def request_stop(self, reason: str = "") -> None:
        """Ask the daemon to stop (SIGTERM); wait_stop_requested() returns."""
        if not self._stop.is_set():
            self.stop_reason = reason
            log.info("daemon.stop_requested", reason=reason)
        self._stop.set()

    async def wait_stop_requested(self) -> None:
        await self._stop.wait()

    async def wait_safe_stop(self) -> Fault:
        """The fault, once the safe stop is complete (motion tasks ended)."""
        await self._safe_stopped.wait()
        assert self.fault is not None
        return self.fault

    async def close(self) -> None:
        """Cancel and await every task (supervised and background)."""
        self._stop.set()
        current = asyncio.current_task()
        await self._cancel([t for t in [*(s.task for s in self._specs.values()), *self._background]
                            if t is not None and t is not current])

    async def _cancel(self, tasks: list[asyncio.Task[Any] | None]) -> None:
        live = [t for t in tasks if t is not None and not t.done()]
        for t in live:
            t.cancel()
        if live:
            _, pending = await asyncio.wait(live, timeout=self.STOP_TIMEOUT_S)
            for t in pending:
                log.error("daemon.task_would_not_stop", task=t.get_name())

    # ---- systemd watchdog ----------------------------------------------------------------------------------

    async def run_watchdog(self, notifier: Notifier, alive: Iterable[str], *,
                           max_age_s: float = HEARTBEAT_MAX_AGE_S, interval_s: float | None = None) -> None:
        """WATCHDOG=1 every interval (by absolute deadline, so it does not drift) while every heartbeat in
        ``alive`` is fresh; when one goes stale the pings stop (systemd will restart us) and it is logged."""
        names = tuple(alive)
        period_s = interval_s if interval_s is not None else notifier.watchdog_interval_s
        if period_s is None or period_s <= 0:
            return
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        withheld = False
        while True:
            stale = self.heartbeats.stale(names, max_age_s)
            if not stale and not self.safe_stopped:
                notifier.watchdog()
                if withheld:
                    log.info("daemon.watchdog_resumed")
                withheld = False
            elif not withheld:
                log.warning("daemon.watchdog_withheld", stale=stale, safe_stop=self.safe_stopped)
                withheld = True
            deadline += period_s
            now = loop.time()
            if deadline <= now:  # we were held up for longer than a period: re-align, never burst
                deadline = now + period_s
            await asyncio.sleep(deadline - now)


def with_context(coro_fn: Callable[..., Coroutine[Any, Any, Any]], *args: Any,
                 **kwargs: Any) -> Callable[[], Coroutine[Any, Any, Any]]:
    """A factory for Supervisor.add: a fresh coroutine of coro_fn(*args, **kwargs) per run."""
    return lambda: coro_fn(*args, **kwargs)


async def cancel_and_wait(task: asyncio.Task[Any] | None) -> None:
    """Cancel a task and wait for it, swallowing its cancellation."""
    if task is None or task.done():
        return
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError, Exception):
        await task
