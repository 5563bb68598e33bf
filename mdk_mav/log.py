"""structlog for mdk-mav: JSON lines when stderr is not a TTY (journald, files), short lines on a terminal.

Importing this module configures nothing: ``setup`` is process-wide, so the CLI makes it once through
``mdk_mav.process.configure`` (a bench script or a notebook calls that itself). Library code only asks for
a logger: ``logger = log.get(__name__)``.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from typing import Any

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def _active_bars() -> bool:
    # tqdm only if something already imported it: a log line must not pull in a progress-bar library.
    tq = sys.modules.get("tqdm.std")
    return tq is not None and bool(getattr(tq.tqdm, "_instances", None))


class _StderrLogger:
    """Writes each line to whatever sys.stderr is *now*: a stream captured at setup time may be closed
    later (pytest's capture, a redirected stderr in an embedding program), and logging must never raise.
    While a tqdm bar is on screen the line goes through ``tqdm.write``, which clears the bars, writes the
    line and redraws them below it, instead of splicing the line into a half-drawn bar."""

    def msg(self, message: str) -> None:
        try:
            if _active_bars():
                sys.modules["tqdm.std"].tqdm.write(message, file=sys.stderr)
                sys.stderr.flush()
            else:
                print(message, file=sys.stderr, flush=True)
        except (ValueError, OSError):
            pass

    log = debug = info = warn = warning = error = err = critical = fatal = exception = msg


def _factory(*_args) -> _StderrLogger:
    return _StderrLogger()


def _plain(value: Any) -> Any:
    """numpy scalars and arrays -> Python numbers and lists (paths -> str), so both renderers show ``7.33``
    instead of ``np.float64(7.33)`` and JSON never falls back to ``repr``."""
    if isinstance(value, (str, bytes, bool, int, float)) or value is None:
        return value
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    np = sys.modules.get("numpy")
    if np is not None:
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    return value


def plain_numbers(_logger, _method, event_dict: dict) -> dict:
    return {k: _plain(v) for k, v in event_dict.items()}


def _short(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower() if value is not None else "null"
    if isinstance(value, float):
        # 4 significant digits, but never an exponent for a large value (a log's Unix time, a byte count)
        return f"{value:.1f}" if abs(value) >= 1e4 else f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_short(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_short(v)}" for k, v in value.items()) + "}"
    text = str(value)
    return repr(text) if (not text or any(c in text for c in " =\t\n\"'")) else text


class CompactRenderer:
    """``12:04:05 WARN  link_stale last_s=2.01 url=udpin:0.0.0.0:14550``: time of day, level, event, then
    key=value with floats at 4 significant digits, one decimal from 10^4 up (JSON keeps full precision)."""

    def __call__(self, _logger, method: str, event_dict: dict) -> str:
        ev = dict(event_dict)
        level = str(ev.pop("level", method)).upper()
        level = {"WARNING": "WARN", "CRITICAL": "CRIT", "EXCEPTION": "ERROR"}.get(level, level)
        event = str(ev.pop("event", ""))
        ev.pop("timestamp", None)
        exc = ev.pop("exception", None)
        parts = [time.strftime("%H:%M:%S"), f"{level:<5}", event]
        parts += [f"{k}={_short(v)}" for k, v in ev.items()]
        line = " ".join(parts)
        return f"{line}\n{exc}" if exc else line


def setup(level: str = "info", json: str = "auto") -> None:
    """Process-wide: route every mdk-mav logger to stderr at ``level``. Called by process.configure."""
    as_json = json == "always" or (json == "auto" and not sys.stderr.isatty())
    tail = ([structlog.processors.TimeStamper(fmt="iso", utc=True), structlog.processors.format_exc_info,
             structlog.processors.JSONRenderer()] if as_json
            else [structlog.processors.format_exc_info, CompactRenderer()])
    structlog.configure(
        processors=[structlog.processors.add_log_level, plain_numbers, *tail],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS.get(level, logging.INFO)),
        logger_factory=_factory,
        cache_logger_on_first_use=False,
    )


def get(name: str = "mdk_mav"):
    return structlog.get_logger(name)
