"""Fleet training under torchrun (issue 13): two real gloo ranks on 127.0.0.1, a real SIGKILL mid-run, a
resume from the resume file, and what each result is expected to equal (training/pipeline.py's docstring).

* 2 ranks killed after an epoch and started again = 2 ranks never killed, bit for bit;
* 2 ranks vs one process: not the same model (each rank steps on half of every chunk), validation error
  within the tolerance below;
* one process streaming (``--stream``) = ``mdk-mav train``, bit for bit; a resume file of another run is
  refused in one line (exit 2) and ``--fresh`` starts over.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mdk_mav import cli
from mdk_mav.training import distributed

TLOG = Path(__file__).resolve().parents[1] / "tlogs" / "sample_short.tlog"
EPOCHS = 2
# a small MDK: the test is about the distributed machinery, its cost is the ranks' start and these epochs
SMALL = "model:\n  latent: 16\n  hidden: 16\n"
# 2 ranks vs 1 process, validation pose RMSE (z-scores), measured 2026-12-16 (2-core sandbox): 0.0557 on
# one process, 0.0558 on two ranks; the bound leaves room for other boxes and torch versions
VAL_RTOL = 0.25

pytestmark = pytest.mark.skipif(not TLOG.exists(), reason="tlogs/sample_short.tlog not in the checkout")


def _port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _config(tmp: Path) -> Path:
    p = tmp / "small.yaml"
    p.write_text(SMALL)
    return p


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _kill_job(p: subprocess.Popen) -> None:
    """SIGKILL torchrun and its ranks, as a node failure would (the ranks run in sessions of their own)."""
    for pid in _children(p.pid):
        os.kill(pid, signal.SIGKILL)
    os.killpg(p.pid, signal.SIGKILL)


def _torchrun(out: Path, tmp: Path) -> subprocess.Popen:
    argv = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr",
            "127.0.0.1", "--master_port", str(_port()), "-m", "mdk_mav", "train", str(TLOG), "-o", str(out),
            "--epochs", str(EPOCHS), "--no-progress", "--json", "-c", str(_config(tmp))]
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp / "cache"), "OMP_NUM_THREADS": "1"}
    # its own session: the kill below reaches torchrun and both ranks, nothing else
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, stdin=subprocess.DEVNULL)


def _finish(p: subprocess.Popen) -> dict:
    out, err = p.communicate(timeout=240)
    assert p.returncode == 0, err[-2000:]
    return json.loads(out)


def _weights(path: Path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


def test_two_ranks_killed_and_resumed_equal_two_ranks_never_killed(tmp_path):
    ref = _finish(_torchrun(tmp_path / "ref.pt", tmp_path))
    assert ref["fleet"]["world_size"] == 2 and ref["epochs_run"] == EPOCHS

    out = tmp_path / "run.pt"
    res = distributed.resume_path(out)
    p = _torchrun(out, tmp_path)
    killed_at = None
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and p.poll() is None:
        if res.exists():
            killed_at = int(torch.load(res, weights_only=True)["epoch"])
            _kill_job(p)
            break
        time.sleep(0.01)
    p.communicate(timeout=60)
    assert killed_at is not None and 1 <= killed_at < EPOCHS, "the run was not killed between epochs"
    assert not out.exists()  # killed before its checkpoint: only the resume file is there

    again = _finish(_torchrun(out, tmp_path))
    assert again["fleet"]["resumed_from_epoch"] == killed_at
    a, b = _weights(tmp_path / "ref.pt"), _weights(out)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    hist = [torch.load(p, weights_only=True)["meta"]["metrics"]["loss_history"]
            for p in (tmp_path / "ref.pt", out)]
    assert [h["val_loss"] for h in hist[0]] == [h["val_loss"] for h in hist[1]]
    assert not res.exists()  # finished: nothing left to resume

    one = tmp_path / "one.pt"
    rc = cli.main(["train", str(TLOG), "-o", str(one), "--epochs", str(EPOCHS), "--no-progress",
                   "-c", str(_config(tmp_path))])
    assert rc == 0
    v1 = torch.load(one, weights_only=True)["meta"]["metrics"]["val"]["rmse_pose"]
    v2 = ref["val"]["rmse_pose"]
    print(f"val pose RMSE: 1 process {v1:.4f}, 2 ranks {v2:.4f}")
    assert abs(v2 - v1) <= VAL_RTOL * v1, (v1, v2)


def test_streaming_on_one_process_is_mdk_mav_train_and_a_foreign_resume_file_is_refused(tmp_path, capsys,
                                                                                           monkeypatch):
    """Two flights: one trained on, one held out whole (train.val_split flights), airborne samples only."""
    import mavgen

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    other = mavgen.sample_flight(tmp_path / "other.tlog", duration_s=40, rate_hz=20, seed=5)
    plain, stream = tmp_path / "plain.pt", tmp_path / "stream.pt"
    args = [str(TLOG), str(other), "--epochs", "2", "--no-progress", "-c", str(_config(tmp_path))]
    assert cli.main(["train", *args, "-o", str(plain)]) == 0
    distributed.save_resume(distributed.resume_path(stream), {"fingerprint": "another run"})
    capsys.readouterr()
    assert cli.main(["train", *args, "-o", str(stream), "--stream"]) == 2
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip() and not x.startswith("{")]
    assert len(err) == 1 and "from another run" in err[0] and "--fresh" in err[0], err
    assert cli.main(["train", *args, "-o", str(stream), "--stream", "--fresh"]) == 0
    a, b = _weights(plain), _weights(stream)
    assert all(torch.equal(a[k], b[k]) for k in a)
    ma, mb = (torch.load(p, weights_only=True)["meta"] for p in (plain, stream))
    assert ma["validation"] == mb["validation"] and ma["validation"]["split"] == "flights"
    assert ma["metrics"]["val"] == mb["metrics"]["val"] and ma["excluded"] == mb["excluded"]
    ca, cb = ({k: v for k, v in (m.get("calibration") or {}).items() if k != "date"} for m in (ma, mb))
    assert ca == cb and ca  # the same calibration on the held-out flight (made at another second)
    assert not distributed.resume_path(stream).exists()


def test_a_fleet_larger_than_a_chunk_trains_chunk_by_chunk_and_deterministically(tmp_path, monkeypatch):
    """Four flights in a directory (one held out for validation), chunks of 1300 samples: every epoch two
chunks, one of them mixing two flights."""
    import mavgen

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    fleet = tmp_path / "fleet" / "sub"
    fleet.mkdir(parents=True)
    for i in range(4):
        mavgen.sample_flight(fleet / f"f{i}.tlog", duration_s=30, rate_hz=20, seed=i)
    cfg = _config(tmp_path)
    cfg.write_text(SMALL + "train:\n  chunk_samples: 1300\n")
    runs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.pt"
        assert cli.main(["train", str(tmp_path / "fleet"), "-o", str(out), "--stream", "--epochs", "2",
                         "--no-progress", "-c", str(cfg), "--jobs", "1"]) == 0
        runs.append(torch.load(out, weights_only=True))
    meta = runs[0]["meta"]
    assert len(meta["data"]["train"]) == 3 and len(meta["data"]["val"]) == 1
    assert meta["world_size"] == 1 and meta["fleet"]["chunks"] == 2
    assert all(torch.equal(runs[0]["state_dict"][k], runs[1]["state_dict"][k]) for k in runs[0]["state_dict"])
    hist = meta["metrics"]["loss_history"]
    assert len(hist) == 2 and all(h["val_loss"] == h["val_loss"] for h in hist)  # finite, not NaN
