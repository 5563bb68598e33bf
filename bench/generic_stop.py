"""The generic twin on a user's first logs (issue 22 item 1): every shared real log through `mdk-mav replay`
without a model, and the WARNING latency after a motor stops in flight.

    nice -n 10 python3 bench/generic_stop.py [--sims DIR] [--skip-all] [--out FILE]

1. Every log of ../shared/logs (Erle, CUAV, ArduPilot SITL, PX4) and ../shared/tlogs/real through the CLI
   (``python -m mdk_mav replay LOG -o OUT``, report.png included, no --model): exit code, wall time, whether
   the result is labelled generic, its WARNINGs and first finding.
2. Motor stops: the eight ArduPilot SITL logs (10 Hz; the onset read here from the log's own RCOU records
   with pymavlink's DataFlash reader: the first sample with one output <= 1010 us while another is > 1400,
   as SOURCES.md defines it) and the project's simulator at 10 Hz and 50 Hz telemetry: ``stuck-motor``
   (``mdk-mav simulate``) and a motor-degradation of 100 % (the CLI caps the magnitude below 0.9, so the
   flight is flown here through mdk_mav.sim with the same steps, the sidecar written by hand; quad and
   hexa). Per flight: the first WARNING after the onset minus the onset, and the WARNINGs before it.
Times: a WARNING's t is the replay's sample clock (credibility.csv t), the onset on the same clock.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"
PY = sys.executable


def replay(path: Path, out: Path) -> dict:
    """One CLI replay without a model: exit code, wall s, the summary's facts (None when it failed)."""
    t0 = time.perf_counter()
    r = subprocess.run([PY, "-m", "mdk_mav", "replay", str(path), "-o", str(out), "--force", "-q"],
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t0
    row = {"log": path.name, "rc": r.returncode, "wall_s": wall,
           "error": r.stderr.strip().splitlines()[-1] if r.returncode else None}
    if r.returncode == 0:
        s = json.loads((out / "summary.json").read_text())
        with open(out / "credibility.csv") as fh:
            next(fh)
            t_first = float(next(fh).split(",")[0])
        warn = [a for a in s["alerts"]["statustexts"] if a["severity"] == "WARNING"]
        row.update(generic=bool(s.get("generic")), label=(s.get("generic") or {}).get("label"),
                   rate_hz=s["rate_hz"], motors=s["input_log"]["motors"], t_first=t_first,
                   warnings=[(t_first + a["t_rel_s"], a["text"]) for a in warn],
                   finding=(s.get("findings") or [{}])[0].get("text"),
                   png=(out / "report.png").exists(), onset=s.get("fault_onset_t"))
    return row


def rcou_onset(path: Path) -> float | None:
    """The first RCOU record with one motor <= 1010 us while another is > 1400 us (SOURCES.md), on the
    replay's clock (the DataFlash TimeUS / TimeMS in seconds)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    while (m := conn.recv_match(type="RCOU")) is not None:
        d = m.to_dict()
        pwm = [v for k, v in d.items() if k in ("C1", "C2", "C3", "C4", "C5", "C6", "C7", "C8") and v > 0]
        pwm = pwm[:6] if "hexa" in path.name else pwm[:4]
        if min(pwm) <= 1010 and max(pwm) > 1400:
            return (d.get("TimeUS") or d.get("TimeMS") * 1000) * 1e-6
    return None


def fly_total_loss(out: Path, frame: str, rate: int, seed: int = 3, onset: float = 30.0,
                   duration: float = 45.0) -> Path:
    """A 100 % thrust loss of motor 1 at ``onset`` s: `mdk-mav simulate`'s steps (scenario.simulate) with a
    MotorFault of magnitude 1 (the CLI refuses >= 0.9) and a sidecar carrying the onset on the tlog clock."""
    import numpy as np

    from mdk_mav.sim import airframes
    from mdk_mav.sim import scenario as sc
    from mdk_mav.sim.faults import MotorFault
    from mdk_mav.sim.mavwriter import Timing, scaled_noise, write_tlog

    path = out / f"loss100_{frame}_{rate}.tlog"
    if path.exists():
        return path
    fr = airframes.get(frame)
    req = sc.SimRequest("motor-degradation", duration, seed, path, frame=frame, fault_onset=onset,
                        fault_magnitude=0.5, fault_rotor=1, fault_profile="abrupt")
    plan = sc.build_plan(req.duration, req.seed, req.trajectory, req.speed_scale)
    dist, _ = sc.draw_disturbances(req, plan)
    dist.motor = MotorFault(rotor=fr.ap_to_rotorpy[0], magnitude=1.0, onset=onset, ramp_s=0.0,
                            n_rotors=fr.n_rotors)
    rec = sc.fly(plan, dist, seed=seed, physics_hz=req.physics_hz, frame=fr)
    trng = np.random.default_rng([seed, 5])
    timing = Timing(epoch0=sc.EPOCH_BASE + (seed % 1000) * 3600.0, boot_offset_s=float(trng.uniform(15, 45)))
    hz = {k: float(rate) for k in ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW")}
    write_tlog(rec, path, seed=seed, timing=timing, noise=scaled_noise(1.0), frame=fr, stream_hz=hz)
    path.with_suffix(".json").write_text(json.dumps({"format": sc.SIDECAR_FORMAT, "fault": {
        "kind": "motor-degradation", "magnitude": 1.0, "motor": 1, "onset_tlog": timing.epoch0 + onset}}))
    return path


def stuck(out: Path, rate: int, seed: int = 3) -> Path:
    path = out / f"stuck_quad_{rate}.tlog"
    if not path.exists():
        subprocess.run([PY, "-m", "mdk_mav", "simulate", "--scenario", "stuck-motor", "--duration", "45",
                        "--fault-onset", "30", "--fault-rotor", "1", "--seed", str(seed), "--rates",
                        f"{rate},{rate},{rate}", "--no-progress", "-o", str(path)], check=True,
                       capture_output=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return path


def latency(row: dict, onset: float | None) -> tuple[float | None, int, str | None]:
    """(first WARNING after the onset - onset, WARNINGs before the onset, its text)."""
    if onset is None or not row.get("warnings"):
        return None, len(row.get("warnings") or []) if onset is None else 0, None
    before = [w for w in row["warnings"] if w[0] < onset]
    after = [w for w in row["warnings"] if w[0] >= onset]
    return (after[0][0] - onset if after else None), len(before), (after[0][1] if after else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sims", default="/tmp/mdk-generic-stop", help="simulated flights (made when missing)")
    ap.add_argument("--skip-all", action="store_true", help="only the motor stops, not every shared log")
    ap.add_argument("--out", help="append the tables to this file (e.g. docs/RESULTS.md)")
    a = ap.parse_args(argv)
    sims = Path(a.sims)
    sims.mkdir(parents=True, exist_ok=True)
    outs = sims / "replays"
    head = (f"bench/generic_stop.py, {time.strftime('%Y-%m-%d %H:%M')}, {platform.node()} "
            f"({os.cpu_count()} cores, load {os.getloadavg()[0]:.1f})")
    lines = [head, ""]
    if not a.skip_all:
        dirs = ("logs/ardupilot_erle", "logs/ardupilot_cuav", "logs/ardupilot_sitl", "logs/px4", "tlogs/real")
        logs = sorted(p for d in dirs for p in (SHARED / d).glob("*")
                      if p.suffix.lower() in (".bin", ".ulg", ".tlog", ".log"))
        lines += ["| log | exit | wall s | labelled generic | rate Hz | motors | WARNINGs | first finding |",
                  "|---|---|---|---|---|---|---|---|"]
        for p in logs:
            r = replay(p, outs / p.parent.name / p.stem)
            if r["rc"]:
                lines.append(f"| {p.parent.name}/{p.name} | {r['rc']} | {r['wall_s']:.1f} | - | - | - | - | "
                             f"{r['error']} |")
            else:
                lines.append(f"| {p.parent.name}/{p.name} | 0 | {r['wall_s']:.1f} | {r['generic']} | "
                             f"{r['rate_hz']:.3g} | {r['motors']} | {len(r['warnings'])} | "
                             f"{r['finding'] or '-'} |")
            print(lines[-1], flush=True)
        lines.append("")
    lines += ["| motor stop | rate Hz | onset (s, replay clock) | first WARNING after it | latency s | "
              "WARNINGs before | wall s |", "|---|---|---|---|---|---|---|"]
    cases = [(p, rcou_onset(p)) for p in sorted((SHARED / "logs" / "ardupilot_sitl").glob("*.bin"))]
    for rate in (10, 50):
        cases.append((stuck(sims, rate), None))
        for frame in ("quad", "hexa"):
            cases.append((fly_total_loss(sims, frame, rate), None))
    for p, onset in cases:
        r = replay(p, outs / "stops" / p.stem)
        if r["rc"]:
            lines.append(f"| {p.name} | - | - | exit {r['rc']}: {r['error']} | - | - | {r['wall_s']:.1f} |")
            continue
        onset = onset if onset is not None else r["onset"]
        lat, before, text = latency(r, onset)
        rel = onset - r["t_first"] if onset is not None else None
        lines.append(f"| {p.name} | {r['rate_hz']:.3g} | {rel:.2f} | {text or 'none'} | "
                     f"{'-' if lat is None else f'{lat:.2f}'} | {before} | {r['wall_s']:.1f} |")
        print(lines[-1], flush=True)
    print("\n".join(lines))
    if a.out:
        with open(a.out, "a") as fh:
            fh.write("\n" + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
