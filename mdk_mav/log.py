"""structlog setup: JSON lines when stderr is not a TTY (journald, files), readable lines on a terminal."""

from __future__ import annotations

import logging
import sys

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


class _StderrLogger:
    """Writes each line to whatever sys.stderr is *now*: a stream captured at setup time may be closed
    later (pytest's capture, a redirected stderr in an embedding program), and logging must never raise."""

    def msg(self, message: str) -> None:
        try:
            print(message, file=sys.stderr, flush=True)
        except (ValueError, OSError):
            pass

    log = debug = info = warn = warning = error = err = critical = fatal = exception = msg


def _factory(*_args) -> _StderrLogger:
    return _StderrLogger()


def setup(level: str = "info", json: str = "auto") -> None:
    as_json = json == "always" or (json == "auto" and not sys.stderr.isatty())
    renderer = structlog.processors.JSONRenderer() if as_json else structlog.dev.ConsoleRenderer(colors=False)
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS.get(level, logging.INFO)),
        logger_factory=_factory,
        cache_logger_on_first_use=False,
    )


def get(name: str = "mdk_mav"):
    return structlog.get_logger(name)


# Library use (bench scripts, notebooks) gets the same renderer at info level instead of structlog's
# print-everything default; the CLI calls setup() again with the configured level.
if not structlog.is_configured():
    setup()
