"""Evolved-checkpoint store: real files, real torch modules, a real process killed with SIGKILL mid-save."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mdk_mav.daemon import persist
from mdk_mav.daemon.persist import CheckpointStore
from mdk_mav.training.fit import fit

HERE = Path(__file__).resolve().parent


class Tiny(torch.nn.Module):
    def __init__(self, width: int = 3):
        super().__init__()
        self.lin = torch.nn.Linear(width, 2)
        self.meta: dict = {}


def tiny_save(model, path, meta):
    torch.save({"width": model.lin.in_features, "state": model.state_dict(), "meta": meta}, path)


def tiny_load(path):
    blob = torch.load(path, weights_only=True)
    m = Tiny(blob["width"])
    m.load_state_dict(blob["state"])
    m.meta = blob["meta"]
    return m


def _store(d, fp="base-A", keep=3):
    return CheckpointStore(d, keep=keep, base_fingerprint=fp, save_fn=tiny_save, load_fn=tiny_load)


def _filled(value: float, width: int = 3) -> Tiny:
    m = Tiny(width)
    with torch.no_grad():
        for p in m.parameters():
            p.fill_(value)
    return m


def _value(m) -> float:
    return float(m.lin.weight[0, 0].detach())


def test_save_load_newest_and_prune(tmp_path):
    st = _store(tmp_path, keep=2)
    base = _filled(0.0)
    assert st.load_latest(base) == (base, None)
    for v in (1.0, 2.0, 3.0):
        st.save(_filled(v), {"accepted": int(v)})
    names = [p.name for p in st.checkpoints()]
    assert names == ["evolved-000003.pt", "evolved-000002.pt"]  # keep=2
    m, p = st.load_latest(base)
    assert _value(m) == 3.0 and p.name == "evolved-000003.pt"
    assert m.meta["base_fingerprint"] == "base-A" and m.meta["accepted"] == 3
    assert not list(tmp_path.glob(".evolved-*"))  # no temp file left


def test_corrupt_incompatible_and_other_base_are_skipped(tmp_path):
    st = _store(tmp_path, keep=5)
    base = _filled(0.0)
    st.save(_filled(1.0))  # 1: good
    st.save(_filled(2.0, width=4))  # 2: wrong shapes
    (tmp_path / "evolved-000003.pt").write_bytes(b"not a checkpoint")  # 3: corrupt
    other = _store(tmp_path, fp="base-B", keep=5)
    other.save(_filled(4.0))  # 4: evolved from another base model
    nan = _filled(5.0)
    assert st.save(nan) is not None
    with torch.no_grad():
        nan.lin.bias[0] = float("nan")
    assert st.save(nan) is None  # never persist non-finite weights
    tiny_save(nan, tmp_path / "evolved-000009.pt", {"base_fingerprint": "base-A"})  # written behind our back
    m, p = st.load_latest(base)
    assert p.name == "evolved-000005.pt" and _value(m) == 5.0


def test_reset_moves_checkpoints_aside(tmp_path):
    st = _store(tmp_path)
    base = _filled(0.0)
    st.save(_filled(1.0))
    aside = st.reset()
    assert aside is not None and (aside / "evolved-000001.pt").exists()
    assert st.checkpoints() == []
    assert st.load_latest(base) == (base, None)
    assert st.reset() is None


def test_unwritable_state_dir_is_one_clear_error(tmp_path):
    f = tmp_path / "a-file"
    f.write_text("x")
    with pytest.raises(persist.MdkError, match="persist.state_dir"):
        _store(f / "sub")


# The child stops for good between its fsynced temp file and the rename (os.replace patched in that
# process only), the moment a power cut hurts most.
CHILD = """
import os, sys, time
sys.path.insert(0, {here!r})
from test_persist import _store, _filled
os.replace = lambda *a, **k: time.sleep(60)
_store({d!r}).save(_filled(2.0))
"""


def test_kill_9_in_the_middle_of_a_save_keeps_the_previous_checkpoint(tmp_path):
    st = _store(tmp_path)
    st.save(_filled(1.0))
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(here=str(HERE), d=str(tmp_path))])
    try:
        deadline = time.monotonic() + 20
        while not list(tmp_path.glob(".evolved-*.tmp")) and time.monotonic() < deadline:
            assert child.poll() is None, "child exited before pausing"
            time.sleep(0.05)
        tmp = list(tmp_path.glob(".evolved-*.tmp"))
        assert tmp, "the child never wrote its temp file"
        # Wait until the temp file is fully written (the pause comes after write + fsync).
        size = -1
        while tmp[0].stat().st_size != size:
            size = tmp[0].stat().st_size
            time.sleep(0.2)
        assert size > 0
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    assert [p.name for p in st.checkpoints()] == ["evolved-000001.pt"]
    fresh = _store(tmp_path)  # a restarted daemon: drops the leftover temp file, loads the previous save
    assert not list(tmp_path.glob(".evolved-*.tmp"))
    m, p = fresh.load_latest(_filled(0.0))
    assert p.name == "evolved-000001.pt" and _value(m) == 1.0


def test_atomic_write_failure_leaves_nothing(tmp_path):
    def boom(tmp):
        Path(tmp).write_bytes(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError):
        persist.atomic_write(tmp_path / "evolved-000001.pt", boom)
    assert list(tmp_path.iterdir()) == []


def test_failed_rename_leaves_no_temp_file_and_keeps_what_was_there(tmp_path):
    """A real failure after the temp file is complete: the rename target is a non-empty directory, which
    os.replace refuses (also for root, unlike a read-only directory)."""
    final = tmp_path / "evolved-000001.pt"
    final.mkdir()
    (final / "keep").write_text("x")
    with pytest.raises(OSError):
        persist.atomic_write(final, lambda tmp: Path(tmp).write_bytes(b"complete"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evolved-000001.pt"]
    assert (final / "keep").read_text() == "x"


def test_with_real_forecaster_checkpoints(tmp_path):
    """The store's default save/load are mdk_mav.model.checkpoint's; meta survives the round trip."""
    import numpy as np

    from mdk_mav.config import Config
    from mdk_mav.model import baselines, checkpoint

    X = np.cumsum(np.full((200, 10), 0.01), axis=0)
    f = baselines.ConstVel()
    fit(f, [X], [X], Config().train, progress=False, rate_hz=50.0)
    base_path = checkpoint.save(f, tmp_path / "base.pt")
    st = CheckpointStore(tmp_path / "state", keep=2, base_fingerprint=persist.fingerprint(base_path))
    base = checkpoint.load(base_path)
    assert st.load_latest(base) == (base, None)
    p = st.save(base, {"evolved_accepted": 5})
    m, got = st.load_latest(base)
    assert got == p and m.meta["evolved_accepted"] == 5 and m.meta["rate_hz"] == 50.0
    # a different base model (other weights file) does not pick up these evolved checkpoints
    other = CheckpointStore(tmp_path / "state", base_fingerprint="0" * 64)
    assert other.load_latest(base) == (base, None)
