# structlog set-up: JSON events one per line on stdout for the daemon (journald), readable text on stderr for
# interactive commands.
from __future__ import annotations

import logging
import sys

import structlog


class _CurrentStream:
    """Writes to whatever sys.stdout/sys.stderr is at the time of writing (they get replaced by test
    harnesses and redirections after configuration)."""

    def __init__(self, name: str) -> None:
        self._name = name

    def write(self, text: str) -> int:
        return getattr(sys, self._name).write(text)

    def flush(self) -> None:
        getattr(sys, self._name).flush()


def configure(*, json_stdout: bool = False, level: int = logging.INFO) -> None:
    """Configure structlog once per process (calling again replaces the configuration)."""
    processors: list = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    if json_stdout:
        processors += [structlog.processors.format_exc_info, structlog.processors.JSONRenderer()]
        stream = _CurrentStream("stdout")
    else:
        processors += [structlog.dev.ConsoleRenderer(colors=False)]
        stream = _CurrentStream("stderr")
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )
