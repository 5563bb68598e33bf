"""Issue 23 case 4 (the load half) and the model inputs of case 5: every checkpoint is checked when it is
loaded - its zip CRCs, finite weights and buffers, a sane meta - and the bundled one against its recorded
sha256 (mdk_mav/data/default_model.pt.sha256). A bad model is one line and exit 2, never a twin that
sends MDK_CRED 1.0 through a motor fault or a replay that exits 0 with "scored 0"."""

from __future__ import annotations

import hashlib
import shutil
import zipfile

import pytest
import torch
from daemonkit import TLOGS, cli, error_line

from mdk_mav.errors import CheckpointError
from mdk_mav.model import checkpoint


def _bundled_copy(tmp_path):
    src = checkpoint.default_model_path()
    if not src.exists():
        pytest.skip("bundled model not generated yet")
    dst = tmp_path / "model.pt"
    shutil.copy(src, dst)
    return dst


def _edit(path, fn):
    """Rewrite a checkpoint's stored blob through ``fn(blob)`` (a forged or damaged model)."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    fn(blob)
    torch.save(blob, path)
    return path


def test_the_bundled_model_matches_its_recorded_checksum():
    """Fails when someone replaces mdk_mav/data/default_model.pt without updating the .sha256 next to it
    (`sha256sum default_model.pt > default_model.pt.sha256` in mdk_mav/data/)."""
    p = checkpoint.default_model_path()
    recorded = checkpoint.bundled_checksum_path().read_text().split()
    assert recorded[1:] == [p.name]
    assert hashlib.sha256(p.read_bytes()).hexdigest() == recorded[0]
    checkpoint.load(p)


def test_a_replaced_bundled_model_is_refused(tmp_path, monkeypatch):
    fake = _bundled_copy(tmp_path)
    (tmp_path / "model.pt.sha256").write_text("0" * 64 + "  model.pt\n")
    monkeypatch.setattr(checkpoint, "default_model_path", lambda: fake)
    with pytest.raises(CheckpointError, match="does not match its recorded sha256"):
        checkpoint.load(fake)
    (tmp_path / "model.pt.sha256").unlink()
    with pytest.raises(CheckpointError, match="checksum file .* is missing"):
        checkpoint.load(fake)


def test_a_four_byte_bit_flip_is_refused(tmp_path):
    """Before: torch.load does not check the zip CRCs, the flipped weights loaded as other numbers."""
    p = _bundled_copy(tmp_path)
    data = bytearray(p.read_bytes())
    with zipfile.ZipFile(p) as z:
        info = max(z.infolist(), key=lambda i: i.file_size)  # the largest weight tensor
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    data[start + 64:start + 68] = b"\x00\x00\x80\x7f"  # a float32 +inf, 4 bytes
    p.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="damaged .CRC mismatch"):
        checkpoint.load(p)


@pytest.mark.parametrize("how", ["one_inf", "all_nan", "nan_buffer"])
def test_non_finite_weights_are_refused_with_a_clear_line(tmp_path, how):
    p = _bundled_copy(tmp_path)

    def poison(blob):
        sd = blob["state_dict"]
        floats = [k for k, v in sd.items() if v.is_floating_point()]
        if how == "one_inf":
            sd[floats[len(floats) // 2]].view(-1)[0] = float("inf")
        elif how == "all_nan":
            for k in floats:
                sd[k].fill_(float("nan"))
        else:  # a normalisation buffer (mean / std), not a parameter
            buf = next(k for k in floats if "mean" in k or "std" in k)
            sd[buf].view(-1)[0] = float("nan")

    _edit(p, poison)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(p)
    msg = str(e.value)
    assert "not finite" in msg and "\n" not in msg, msg
    if how == "all_nan":  # the count says how much of the model is gone
        import re

        # "all N weights" when every float tensor was poisoned (the bundled model since 2026-12-23 stores
        # every buffer); "B of N" when the load filled a buffer an older checkpoint lacks (finite defaults)
        m = re.search(r"(all|(\d+) of) (\d+) weights", msg)
        assert m, msg
        total = int(m.group(3))
        bad = total if m.group(1) == "all" else int(m.group(2))
        assert total > 0 and bad > 0.99 * total, msg
        # the same blob without a buffer older checkpoints lack (kappa): the load's finite default counts
        _edit(p, lambda blob: blob["state_dict"].pop("kappa"))
        with pytest.raises(CheckpointError) as e:
            checkpoint.load(p)
        m = re.search(r"(\d+) of (\d+) weights", str(e.value))
        assert m and 0.99 * int(m.group(2)) < int(m.group(1)) < int(m.group(2)), str(e.value)


@pytest.mark.parametrize("rate", [0, float("nan"), "fast", -30.0, float("inf"), True])
def test_an_absurd_meta_rate_is_refused(tmp_path, rate):
    """Before: meta.rate_hz 0 / NaN / "fast" were silently ignored (the grid fell back to the config)."""
    p = _edit(_bundled_copy(tmp_path), lambda b: b["meta"].__setitem__("rate_hz", rate))
    with pytest.raises(CheckpointError, match="rate_hz"):
        checkpoint.load(p)


def test_a_zero_error_level_is_refused(tmp_path):
    p = _edit(_bundled_copy(tmp_path),
              lambda b: b["meta"]["val_error_level"]["pose"].__setitem__("mean", 0.0))
    with pytest.raises(CheckpointError, match="val_error_level.pose.mean"):
        checkpoint.load(p)


def test_replay_and_run_refuse_an_inf_weight_model_in_one_line(tmp_path):
    """Before: replay exited 0 with "scored 0"; the daemon sent MDK_CRED 1.0, ERR 0, ALRM 0 all flight."""
    def poison(blob):
        k = next(k for k, v in blob["state_dict"].items() if v.is_floating_point() and v.numel() > 10)
        blob["state_dict"][k].view(-1)[3] = float("inf")

    p = _edit(_bundled_copy(tmp_path), poison)
    line = error_line(cli("replay", TLOGS / "sample_short.tlog", "--model", p, "-o", tmp_path / "out", "-q",
                          "--no-plot", timeout=120))
    assert "not finite" in line, line
    line = error_line(cli("run", "--model", p, "--state-dir", tmp_path / "state", "--connect",
                          "udpin:127.0.0.1:1", timeout=120))
    assert "not finite" in line, line
