"""Ingest speed: assembling a flight vs a bare pymavlink scan of the same message types in the same file.

    python3 bench/ingest.py [FLIGHT.tlog] [--bin FLIGHT.bin]

The tlog: FLIGHT.tlog, else tlogs/train_nominal.tlog when it exists, else a generated 10-minute 50 Hz
flight (tests/mavgen.py). The DataFlash log: --bin, else the longest 50 Hz Erle flight in ../shared/logs
when that exists. For each: seconds for both and the ratio scan/assemble (target >= 0.8: assembly costs at
most ~25% over parsing). The .bin scan is pymavlink's ``mavlink_connection`` + ``recv_match`` over ATT,
the EKF record and RCOU (DFReader's type-filtered path, the fast way to read a DataFlash log with it).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
ERLE = ROOT.parent / "shared" / "logs" / "ardupilot_erle"
DEFAULT_BIN = ERLE / "6-3-2014_7.BIN"  # 50 / 50 / 10 Hz, the largest of the set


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


def measure(path: Path, scan, label: str) -> None:
    from mdk_mav.config import Config
    from mdk_mav.state.logs import assemble_log

    cfg = Config().state
    scan(path)  # warm the page cache and the readers' imports for both
    best_scan = best_asm = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        n = scan(path)
        best_scan = min(best_scan, time.perf_counter() - t)
        t = time.perf_counter()
        s = assemble_log(path, cfg)
        best_asm = min(best_asm, time.perf_counter() - t)
    print(f"[{label}] file  {path} ({path.stat().st_size / 1e6:.1f} MB, {n} state messages)")
    print(f"[{label}] series {s.n_samples} samples, {len(s.segments)} segment(s), {s.rate_hz:g} Hz, "
          f"{s.duration_s:.0f} s, position {s.position_source}")
    print(f"[{label}] bare scan     {best_scan:.3f} s  (recv_match over the 3 state messages, best of 3)")
    print(f"[{label}] assemble_log  {best_asm:.3f} s  (read + plan + assembly, best of 3)")
    print(f"[{label}] ratio scan/assemble = {best_scan / best_asm:.2f}  (target >= 0.8)")


def main() -> None:
    from mdk_mav import process

    process.configure("warning")  # as the CLI sets up the process: MAVLink 2 for both readers, logging

    args = sys.argv[1:]
    bin_path = None
    if "--bin" in args:
        i = args.index("--bin")
        bin_path = Path(args[i + 1])
        del args[i:i + 2]
    elif DEFAULT_BIN.exists():
        bin_path = DEFAULT_BIN
    if args:
        path = Path(args[0])
    elif (ROOT / "tlogs" / "train_nominal.tlog").exists():
        path = ROOT / "tlogs" / "train_nominal.tlog"
    else:
        import mavgen

        path = Path(tempfile.mkdtemp()) / "flight_600s.tlog"
        print(f"generating a 10-minute 50 Hz flight: {path}")
        mavgen.sample_flight(path, duration_s=600, rate_hz=50)
    measure(path, bare_scan, "tlog")
    if bin_path is not None:
        measure(bin_path, bare_scan_bin, ".bin")
    else:
        print("[.bin] no DataFlash log (pass --bin FILE.bin)")


if __name__ == "__main__":
    main()
