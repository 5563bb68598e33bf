"""The live daemon's sections: ``link`` (the MAVLink link), ``gcs`` (what the GCS sees) and ``persist``
(evolved checkpoints and the poisoning guard) (mdk_mav/daemon/).

Declared here, beside the code that reads them; mdk_mav/config.py composes them into ``Config``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.settings.base import _f


@dataclass
class LinkConfig:
    connect: str = _f("udpin:127.0.0.1:14550")
    sysid: int = _f(0, min=0, max=255)
    compid: int = _f(191, min=1, max=255)
    # with sysid: the vehicle's component (1 = the autopilot), a hard pin - no other component is ever
    # followed; 0 = the autopilot component of that system whose telemetry streams (sources/lock.py)
    vehicle_compid: int = _f(0, min=0, max=255)
    # udpin: the vehicle's (or its router's) address "IPv4:PORT"; only its frames are taken and our output
    # goes there only; "" = the address the vehicle's telemetry first came from (sources/sameid.py)
    peer: str = _f("")
    stream_hz: float = _f(50.0, min=0.1, max=500.0)
    heartbeat_timeout_s: float = _f(30.0, min=0.1)
    stale_s: float = _f(2.0, min=0.1)
    retry_backoff_s: list[float] = _f([1.0, 30.0])
    # the locked vehicle silent this long while another autopilot streams -> follow that one
    relock_s: float = _f(2.0, min=0.1)
    signing_key_file: str = _f("")  # MAVLink 2 signing key (64 hex digits or a passphrase); "" = off


@dataclass
class GcsConfig:
    send_hz: float = _f(5.0, min=0.1, max=100.0)
    extra_output: str = _f("")
    alert_after_s: float = _f(2.0, min=0.0)
    critical_after_failures: int = _f(3, min=1)
    statustext_min_interval_s: float = _f(2.0, min=0.0)


@dataclass
class PersistConfig:
    state_dir: str = _f("~/.local/state/mdk-mav")
    save_every: int = _f(5, min=1)
    keep: int = _f(3, min=1)
    # the poisoning guard (daemon/saver.py): an evolved model is saved only if its one-step error on the
    # stored reference set (reference_samples nominal samples) is at most (1 + max_drift) x the base's
    max_drift: float = _f(3.0, min=0.0)
    # ... and only if a frozen twin with it has at most this much more of the reference set below
    # evolution.gamma than the base model (a share, 0.05 = 5 points). bench/poison_bound.py (2026-12-23):
    # the one-step ratio above let evolutions through that put clean flights 43 % below gamma; this one
    # refused all 13 kept under a spoofer's bias and let 3 motor-fault adaptations through
    max_below_increase: float = _f(0.05, min=0.0, max=1.0)
    reference_samples: int = _f(600, min=10)
    max_saves_per_hour: int = _f(6, min=1)
    retry_s: float = _f(30.0, min=0.1)  # a failed save (full disk) waits this long, doubling to 16x
