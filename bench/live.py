"""The live daemon's per-sample cost and memory, against the targets.

    python3 bench/live.py [--model CKPT] [--seconds 40] [--speed 4] [--pace 1]

1. Step latency of the daemon's own per-sample path (``TwinStage.step``: Twin.step, then every part's
   on_step: GCS output and alert policy, saver check, stats), on samples assembled from a real tlog by
   the StateAssembler: once with evolution off, once with gamma=1 and no cooldown, so a fine-tune is
   running in the evolver's worker thread back to back; steps are grouped by whether a fine-tune was running.
   Targets: p99 <= 0.5 ms; a running fine-tune adds <= 2 ms to any step (max with - p99 without).
2. Resident memory of a real `mdk-mav run` (evolution forced with gamma=1) fed by tests/fake_vehicle.py over
   UDP (VmHWM, the peak, after at least one finished fine-tune), against
   a bare `python -c "import torch"`. Target: <= +100 MB.
3. Under a flood (issue 14): a real `mdk-mav run` fed at the flight's own pace, once quiet and once while
   200 other sockets send it 20k datagrams in 10 s: the MDK_CRED rate at the GCS output, the step
   latency p99 (the daemon's stats line) and the datagrams the flood sockets got back (must be 0).
   ``--flood-only`` runs just this part.

Uses the bundled model when it exists, else an MDK fitted for one epoch on a synthetic flight.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

P99_TARGET_MS = 0.5
FINETUNE_ADD_TARGET_MS = 2.0
RSS_TARGET_MB = 100.0


def model_path(arg: str | None, workdir: Path, tlog: Path) -> tuple[Path, str]:
    from mdk_mav.config import Config, ModelConfig, TrainConfig
    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log

    if arg:
        return Path(arg), arg
    p = checkpoint.default_model_path()
    if p.exists():
        return p, str(p)
    ser = assemble_log(tlog, Config().state)
    m = checkpoint.build(ModelConfig())
    from mdk_mav.training.fit import fit
    fit(m, ser.segments, None, TrainConfig(epochs=1), progress=False, rate_hz=ser.rate_hz)
    out = checkpoint.save(m, workdir / "mdk_1epoch.pt")
    return out, "MDK fitted 1 epoch on a synthetic flight (no bundled model yet)"


def samples_of(tlog: Path, rate_hz: float):
    from mdk_mav.config import Config
    from mdk_mav.sources.tlog import iter_tlog
    from mdk_mav.state.assembly import StateAssembler

    asm = StateAssembler(Config().state, rate_hz)
    out = []
    for t, msg in iter_tlog(tlog):
        out += asm.push(t, msg)
    return out


def step_latencies(cfg, ckpt: Path, samples, busy_mode: bool, pace: float = 1.0):
    """(ms of steps without a fine-tune running, ms of steps with one running, counters)."""
    from mdk_mav.daemon.run import Daemon

    if busy_mode:
        cfg = cfg.replace("evolution", gamma=1.0, cooldown_s=0.0, enabled=True, background=True,
                          trigger_after_s=0.0, probation_s=0.0)  # fine-tunes back to back
    else:
        cfg = cfg.replace("evolution", enabled=False)
    d = Daemon(cfg, model_path=str(ckpt))  # no link opened: alerts are encoded, nothing is sent
    idle, busy, swaps = [], [], []
    warm = d.twin.history + 5
    # Paced at the samples' own rate (x speed), as the link delivers them: a loop that never waits would
    # starve the fine-tune's thread of the GIL, which no real telemetry stream does.
    tick = time.perf_counter()
    for k, s in enumerate(samples):
        if k and pace > 0:
            tick += max(0.0, float(s.t - samples[k - 1].t)) / pace
            time.sleep(max(0.0, tick - time.perf_counter()))
        running = d.twin.evolver is not None and d.twin.evolver.busy
        a = time.perf_counter()
        r = d.stage.step(s, time.monotonic())
        ms = (time.perf_counter() - a) * 1e3
        if k >= warm:
            (busy if running else idle).append(ms)
            if r is not None and r.evolved:
                swaps.append(ms)
    d.twin.close(timeout=30)
    d.state_lock.release()  # the next run of this bench opens the same state dir (one daemon per dir)
    return np.array(idle), np.array(busy), dict(d.twin.counters) | {"swap_ms": np.array(swaps)}


def save_ms(ckpt: Path, work: Path, n: int = 10) -> float:
    """Median wall time of one atomic evolved-checkpoint save (serialize + fsync + rename + prune)."""
    from mdk_mav.daemon.persist import CheckpointStore
    from mdk_mav.model import checkpoint

    model = checkpoint.load(ckpt)
    store = CheckpointStore(work / "save-bench", keep=3)
    ts = []
    for i in range(n):
        a = time.perf_counter()
        store.save(model, {"evolved_accepted": i})
        ts.append((time.perf_counter() - a) * 1e3)
    return float(np.median(ts))


def vm(pid: int) -> dict:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "VmHWM:")):
            k, v = line.split(":")
            out[k] = float(v.split()[0]) / 1024.0
    return out


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def rss_daemon(ckpt: Path, tlog: Path, speed: float, workdir: Path) -> dict:
    port = free_port()
    cfg = workdir / "cfg.yaml"
    # gamma = 1: fine-tunes start at once and keep coming, so the peak is the worst case, not a lucky flight.
    cfg.write_text(f"persist: {{state_dir: {workdir / 'state'}}}\nlog: {{json: always, stats_every_s: 5}}\n"
                   "evolution: {gamma: 1.0, cooldown_s: 1.0, trigger_after_s: 0.0, probation_s: 0.0}\n")
    env = dict(os.environ, MAVLINK20="1")
    d = subprocess.Popen([sys.executable, "-m", "mdk_mav", "run", "--config", str(cfg), "--connect",
                          f"udpin:127.0.0.1:{port}", "--model", str(ckpt)], cwd=str(ROOT), env=env,
                         stdout=subprocess.DEVNULL, stderr=open(workdir / "daemon.log", "w"))
    try:
        time.sleep(4.0)  # imports + model load
        v = subprocess.run([sys.executable, str(ROOT / "tests" / "fake_vehicle.py"), str(tlog), "--connect",
                            f"udpout:127.0.0.1:{port}", "--speed", str(speed)], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
        if v.returncode != 0:
            raise SystemExit("bench: fake vehicle failed")
        # The peak includes a finished fine-tune (torch.optim's first step imports a lot): wait for one.
        end = time.monotonic() + 120
        while '"event": "evolution"' not in (workdir / "daemon.log").read_text() and time.monotonic() < end:
            time.sleep(0.5)
        m = vm(d.pid)
    finally:
        d.terminate()
        d.wait(30)
    log = (workdir / "daemon.log").read_text()
    m["fine_tunes"] = log.count('"event": "evolution"')
    return m


def rss_bare_torch() -> dict:
    p = subprocess.Popen([sys.executable, "-c", "import torch, time; torch.zeros(1); time.sleep(30)"])
    try:
        time.sleep(6.0)
        return vm(p.pid)
    finally:
        p.kill()
        p.wait()


FLOOD_SOCKETS, FLOOD_DATAGRAMS, FLOOD_S = 200, 20000, 10.0


def flood_run(ckpt: Path, tlog: Path, work: Path, flood: bool) -> dict:
    """One daemon run at the flight's pace; with ``flood``, the flood starts 2 s after link up."""
    import mavgen
    from test_daemon import Gcs, daemon, vehicle, write_cfg

    name = "flood" if flood else "quiet"
    dport, gport = free_port(), free_port()
    cfg = write_cfg(work / f"{name}.yaml", work / f"{name}-state", log={"stats_every_s": 1.0},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    g = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(FLOOD_SOCKETS)]
    for x in socks:
        x.setblocking(False)
    back = [0]
    try:
        d.wait_event("link_connecting", timeout=60)
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 1, "--start-delay", 0.3,
                    "--end-at", FLOOD_S + 4)
        d.wait_event("link_up", timeout=30)
        time.sleep(2.0)
        t0 = time.time()
        if flood:
            hb = mavgen.frame_bytes(mavgen.gcs_heartbeat())
            per_round = FLOOD_SOCKETS
            rounds = FLOOD_DATAGRAMS // per_round
            for k in range(rounds):
                for x in socks:
                    x.sendto(hb, ("127.0.0.1", dport))
                for x in socks:
                    try:
                        while True:
                            x.recv(4096)
                            back[0] += 1
                    except OSError:
                        pass
                time.sleep(max(0.0, t0 + (k + 1) * FLOOD_S / rounds - time.time()))
        else:
            time.sleep(FLOOD_S)
        t1 = time.time()
        stats = [e for e in d.events() if e.get("event") == "stats"][-1]
        v.wait_event("done", which="out", timeout=60)
        d.stop()
    finally:
        for x in socks:
            x.close()
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    cred = [t for t, _ in g.named("MDK_CRED") if t0 <= t <= t1]
    return {"cred_hz": len(cred) / (t1 - t0), "p99_ms": stats.get("p99_ms"), "p50_ms": stats.get("p50_ms"),
            "steps": stats.get("steps"), "back": back[0], "seconds": t1 - t0}


def flood_part(ckpt: Path, tlog: Path, work: Path) -> None:
    q = flood_run(ckpt, tlog, work, flood=False)
    f = flood_run(ckpt, tlog, work, flood=True)
    for name, r in (("quiet", q), ("flood", f)):
        print(f"{name}: MDK_CRED {r['cred_hz']:.2f} Hz over {r['seconds']:.1f} s, "
              f"step p50 {r['p50_ms']:.3f} ms p99 {r['p99_ms']:.3f} ms ({r['steps']} steps)"
              + (f"; {FLOOD_DATAGRAMS} datagrams from {FLOOD_SOCKETS} sockets in {FLOOD_S:g} s, "
                 f"{r['back']} sent back to them" if name == "flood" else ""))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model")
    ap.add_argument("--tlog", help="flight to stream (default: a 40 s synthetic flight from tests/mavgen.py)")
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--speed", type=float, default=4.0)
    ap.add_argument("--pace", type=float, default=1.0,
                    help="step-latency part: samples at their own rate x PACE (0 = as fast as possible)")
    ap.add_argument("--flood-only", action="store_true", help="only part 3 (quiet vs flooded daemon)")
    a = ap.parse_args()

    import mavgen
    import torch

    from mdk_mav import process
    from mdk_mav.config import Config

    process.configure("error", "never", live=True)  # as `mdk-mav run` does: MAVLink 2, GIL switch interval
    work = Path(tempfile.mkdtemp(prefix="mdk-bench-live-"))
    tlog = Path(a.tlog) if a.tlog else mavgen.sample_flight(work / "flight.tlog", duration_s=a.seconds)
    ckpt, src = model_path(a.model, work, tlog)
    from mdk_mav.model import checkpoint

    rate = float(checkpoint.load(ckpt).meta.get("rate_hz") or 50.0)
    samples = samples_of(tlog, rate)
    cfg = Config().replace("persist", state_dir=str(work / "state"))
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} CPUs, load average {load[0]:.2f} (latency numbers are only meaningful "
          f"on an otherwise idle machine)")
    print(f"model: {src}; {len(samples)} samples at {rate:g} Hz from {tlog.name}; torch {torch.__version__}")
    if a.flood_only:
        flood_part(ckpt, tlog, work)
        shutil.rmtree(work, ignore_errors=True)
        return 0

    idle0, _, _ = step_latencies(cfg, ckpt, samples, busy_mode=False, pace=a.pace)
    idle1, busy1, counters = step_latencies(cfg, ckpt, samples, busy_mode=True, pace=a.pace)
    p50, p99 = np.percentile(idle0, [50, 99])
    print(f"step, no fine-tune:        n={len(idle0)} p50={p50:.3f} ms p99={p99:.3f} ms "
          f"max={idle0.max():.3f} ms  -> p99 / target {P99_TARGET_MS} ms = {p99 / P99_TARGET_MS:.2f}")
    if len(busy1):
        b50, b99 = np.percentile(busy1, [50, 99])
        add = busy1.max() - p99
        print(f"step, fine-tune running:   n={len(busy1)} p50={b50:.3f} ms p99={b99:.3f} ms "
              f"max={busy1.max():.3f} ms  ({counters.get('triggers', 0)} triggers, "
              f"{counters.get('accepted', 0)} accepted, {counters.get('rolled_back', 0)} rolled back)")
        print(f"  added by a running fine-tune: max - p99(no fine-tune) = {add:.3f} ms, "
              f"p99 - p99 = {b99 - p99:.3f} ms  -> max added / target {FINETUNE_ADD_TARGET_MS} ms = "
              f"{add / FINETUNE_ADD_TARGET_MS:.2f}")
        sw = counters["swap_ms"]
        if len(sw):
            print(f"  of those, steps that swapped a new model in: n={len(sw)} p50={np.median(sw):.3f} ms "
                  f"p99={np.percentile(sw, 99):.3f} ms max={sw.max():.3f} ms")
    else:
        print("step, fine-tune running:   no step ran while a fine-tune was running (nothing measured)")
    print(f"checkpoint save (CheckpointStore.save, in the daemon's save thread): "
          f"{save_ms(ckpt, work):.1f} ms median")

    d = rss_daemon(ckpt, tlog, a.speed, work)
    b = rss_bare_torch()
    extra = d["VmHWM"] - b["VmHWM"]
    print(f"RSS: daemon peak {d['VmHWM']:.1f} MB (now {d['VmRSS']:.1f} MB, after {d['fine_tunes']} "
          f"fine-tunes), bare 'import torch' "
          f"{b['VmHWM']:.1f} MB -> +{extra:.1f} MB; / target +{RSS_TARGET_MB:.0f} MB = "
          f"{extra / RSS_TARGET_MB:.2f}")
    flood_part(ckpt, tlog, work)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
