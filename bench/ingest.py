"""Ingest speed: assembling a 10-minute flight vs a bare pymavlink scan of the same file.

    python3 bench/ingest.py [FLIGHT.tlog]

Default: tlogs/train_nominal.tlog when it exists, else a generated 10-minute 50 Hz flight (tests/mavgen.py).
Prints seconds for both and the ratio scan/assemble (target >= 0.8: assembly costs at most ~25% over parsing).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def bare_scan(path: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    n = 0
    while conn.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"]) is not None:
        n += 1
    conn.close()
    return n


def main() -> None:
    from mdk_mav import process
    from mdk_mav.config import Config
    from mdk_mav.state.assembly import assemble_tlog

    process.configure("warning")  # as the CLI sets up the process: MAVLink 2 for both readers, logging

    if len(sys.argv) > 1:
        path = Path(sys.argv[1])
    elif (ROOT / "tlogs" / "train_nominal.tlog").exists():
        path = ROOT / "tlogs" / "train_nominal.tlog"
    else:
        import mavgen

        path = Path(tempfile.mkdtemp()) / "flight_600s.tlog"
        print(f"generating a 10-minute 50 Hz flight: {path}")
        mavgen.sample_flight(path, duration_s=600, rate_hz=50)
    cfg = Config().state
    bare_scan(path)  # warm the page cache and pymavlink's imports for both
    best_scan = best_asm = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        n = bare_scan(path)
        best_scan = min(best_scan, time.perf_counter() - t)
        t = time.perf_counter()
        s = assemble_tlog(path, cfg)
        best_asm = min(best_asm, time.perf_counter() - t)
    print(f"file            {path} ({path.stat().st_size / 1e6:.1f} MB, {n} state messages)")
    print(f"series          {s.n_samples} samples, {len(s.segments)} segment(s), {s.rate_hz:g} Hz, "
          f"{s.duration_s:.0f} s, position {s.position_source}")
    print(f"bare scan       {best_scan:.3f} s  (recv_match over the 3 state messages, best of 3)")
    print(f"assemble_tlog   {best_asm:.3f} s  (pre-scan + decode + assembly, best of 3)")
    print(f"ratio scan/assemble = {best_scan / best_asm:.2f}  (target >= 0.8)")


if __name__ == "__main__":
    main()
