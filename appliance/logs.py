# structlog set-up: JSON events one per line on stdout for the daemon (journald), readable text on stderr for
# interactive commands.
from __future__ import annotations

import logging
import sys

import structlog


def configure(*, json_stdout: bool = False, level: int = logging.INFO) -> None:
    """Configure structlog once per process (calling again replaces the configuration)."""
    processors: list = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    if json_stdout:
        processors += [structlog.processors.format_exc_info, structlog.processors.JSONRenderer()]
        stream = sys.stdout
    else:
        processors += [structlog.dev.ConsoleRenderer(colors=False)]
        stream = sys.stderr
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )
