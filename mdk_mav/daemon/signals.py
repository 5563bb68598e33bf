"""The daemon's stop request, installed by the CLI before any heavy import (pymavlink, numpy, torch).

SIGTERM, SIGINT and SIGHUP all ask for the same clean stop: the loop ends within ~0.1 s, a running
fine-tune is waited for, the evolved twin is saved (persist rules), exit 0. SIGHUP does not reload:
a daemon that re-reads its config mid-flight would swap the model under a running probation; systemd's
``systemctl restart`` is the reload. This module imports nothing heavy, so the CLI can install it first.
"""

from __future__ import annotations

import signal

SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
_installed: Stop | None = None


class Stop:
    """Set by a signal (``install``) or by a caller; the loop checks it between slices."""

    def __init__(self) -> None:
        self.requested = False
        self.signal: str | None = None

    def __call__(self, signum=None, _frame=None) -> None:
        self.requested = True
        if signum is not None and self.signal is None:
            self.signal = signal.Signals(signum).name

    def install(self) -> Stop:
        global _installed
        for s in SIGNALS:
            signal.signal(s, self)
        _installed = self
        return self


def installed() -> Stop | None:
    """The Stop the CLI installed, if any (a signal before the daemon started is not lost)."""
    return _installed


def uninstall() -> None:
    """Back to the defaults (a command other than `run` must die on SIGTERM as usual)."""
    global _installed
    for s in SIGNALS:
        signal.signal(s, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    _installed = None
