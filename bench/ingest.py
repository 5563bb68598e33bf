"""Ingest speed: assembling a flight's state vs a bare pymavlink scan of the same message types in one file.

    python3 bench/ingest.py [FLIGHT.tlog ...] [--long LONG.tlog] [--real] [--bin FLIGHT.bin] [--repeat N]

The tlogs: the FLIGHT.tlog arguments, else tlogs/train_nominal.tlog when it exists, else a generated
10-minute 50 Hz flight (tests/mavgen.py); ``--long``: a 60-minute flight, simulated first when the file does
not exist (``mdk-mav simulate --scenario nominal --duration 3600``; minutes on a 2-core machine); ``--real``:
also every tlog in ../shared/tlogs/real. For each tlog, best of N: the bare scan (pymavlink's
``mavmmaplog`` + ``recv_match(type=[ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW])``, its type-filtered
fast way), ``assemble_log`` (the fast path: frames filtered on message id before decoding) and, once,
``assemble_mavlink(fast=False)`` (every frame decoded, the path before 2026-12-16). Printed: MB/s of each and
the ratio assemble speed / bare scan speed (target >= 3; issue 10's target was >= 0.8).

The DataFlash log: --bin, else the longest 50 Hz Erle flight in ../shared/logs when that exists; its
scan is ``recv_match`` over ATT, the EKF record and RCOU (DFReader's type-filtered path). Its reader already
filters on the format id (the DFReader index: only the needed record types are unpacked).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
ERLE = ROOT.parent / "shared" / "logs" / "ardupilot_erle"
DEFAULT_BIN = ERLE / "6-3-2014_7.BIN"  # 50 / 50 / 10 Hz, the largest of the set
REAL = ROOT.parent / "shared" / "tlogs" / "real"


def bare_scan(path: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    n = 0
    while conn.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"]) is not None:
        n += 1
    conn.close()
    return n


def bare_scan_bin(path: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    types = ["ATT", "RCOU", *(t for t in ("XKF1", "NKF1", "EKF1") if t in conn.name_to_id)]
    n = 0
    while conn.recv_match(type=types) is not None:
        n += 1
    conn.close()
    return n


def best(fn, repeat: int) -> tuple[float, object]:
    out, b = None, float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        b = min(b, time.perf_counter() - t)
    return b, out


def measure(path: Path, scan, label: str, repeat: int, decoding: bool = False) -> None:
    from mdk_mav.config import Config
    from mdk_mav.errors import InputError
    from mdk_mav.state.logs import assemble_log, assemble_mavlink

    cfg = Config().state
    mb = path.stat().st_size / 1e6
    scan(path)  # warm the page cache and the readers' imports for both
    t_scan, n = best(lambda: scan(path), repeat)
    try:
        t_asm, s = best(lambda: assemble_log(path, cfg), repeat)
    except InputError as e:
        print(f"[{label}] {path.name}: {e}")
        return
    print(f"[{label}] file  {path} ({mb:.2f} MB, {n} state messages)")
    print(f"[{label}] series {s.n_samples} samples, {len(s.segments)} segment(s), {s.rate_hz:g} Hz, "
          f"{s.duration_s:.0f} s, position {s.position_source}")
    print(f"[{label}] bare scan     {t_scan:.3f} s  {mb / t_scan:6.2f} MB/s  (recv_match over the 3 state "
          f"messages, best of {repeat})")
    print(f"[{label}] assemble_log  {t_asm:.3f} s  {mb / t_asm:6.2f} MB/s  (read + plan + assembly, best of "
          f"{repeat})")
    if decoding:
        t_old, _ = best(lambda: assemble_mavlink(path, cfg, fast=False), 1)
        print(f"[{label}] decoding path {t_old:.3f} s  {mb / t_old:6.2f} MB/s  "
              "(assemble_mavlink(fast=False), every frame decoded, once)")
    target = "target >= 3" if decoding else "issue 10's target >= 0.8"
    print(f"[{label}] ratio assemble/bare-scan speed = {t_scan / t_asm:.2f}  ({target})")


def long_flight(path: Path) -> Path:
    if not path.exists():
        print(f"simulating a 60-minute flight: {path} (takes minutes)", flush=True)
        exe = Path(sys.executable).parent / "mdk-mav"
        subprocess.run([str(exe), "simulate", "--scenario", "nominal", "--duration", "3600", "--no-progress",
                        "-o", str(path)], check=True)
    return path


def _option(args: list[str], name: str) -> str | None:
    if name not in args:
        return None
    i = args.index(name)
    value = args[i + 1]
    del args[i:i + 2]
    return value


def main() -> None:
    from mdk_mav import process

    process.configure("warning")  # as the CLI sets up the process: MAVLink 2 for both readers, logging

    args = sys.argv[1:]
    repeat = int(_option(args, "--repeat") or 3)
    bin_arg = _option(args, "--bin")
    long_arg = _option(args, "--long")
    real = "--real" in args
    args = [a for a in args if a != "--real"]
    bin_path = Path(bin_arg) if bin_arg else (DEFAULT_BIN if DEFAULT_BIN.exists() else None)
    tlogs = [Path(a) for a in args]
    if not tlogs and long_arg is None:
        if (ROOT / "tlogs" / "train_nominal.tlog").exists():
            tlogs = [ROOT / "tlogs" / "train_nominal.tlog"]
        else:
            import mavgen

            path = Path(tempfile.mkdtemp()) / "flight_600s.tlog"
            print(f"generating a 10-minute 50 Hz flight: {path}")
            tlogs = [mavgen.sample_flight(path, duration_s=600, rate_hz=50)]
    if long_arg is not None:
        tlogs.append(long_flight(Path(long_arg)))
    if real:
        tlogs += sorted(REAL.glob("*.tlog"))
    for path in tlogs:
        measure(path, bare_scan, "tlog", repeat, decoding=True)
    if bin_path is not None:
        measure(bin_path, bare_scan_bin, ".bin", repeat)
    else:
        print("[.bin] no DataFlash log (pass --bin FILE.bin)")


if __name__ == "__main__":
    main()
