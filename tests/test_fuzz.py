"""Seeded corruptions of a tlog through the real CLI: no exception escapes, exit 0 or 2, one error line."""

from __future__ import annotations

import contextlib
import io

import mavgen
import numpy as np
import pytest

from mdk_mav.cli import main

N_CASES = 240


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    # 20 s at 10 Hz keeps each CLI run short; MAVLink 1 and 2 frames mixed
    recs = mavgen.flight_records(duration_s=20, rate_hz=10, seed=3)
    for i in range(0, len(recs), 7):
        t, m = recs[i]
        m._mavgen_src = (*m._mavgen_src[:2], True)
    return mavgen.tlog_bytes(recs)


def corrupt(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    kind = rng.integers(5)
    for _ in range(int(rng.integers(1, 4))):
        n = len(b)
        if n < 16:
            break
        i = int(rng.integers(0, n))
        if kind == 0:  # byte flips
            for j in rng.integers(0, n, size=int(rng.integers(1, 50))):
                b[j] ^= 1 << int(rng.integers(8))
        elif kind == 1:  # cut
            del b[i:i + int(rng.integers(1, n - i + 1))]
        elif kind == 2:  # inserted garbage
            b[i:i] = rng.bytes(int(rng.integers(1, 400)))
        elif kind == 3:  # duplicated chunk
            j = min(n, i + int(rng.integers(1, 3000)))
            b[j:j] = b[i:j]
        else:  # truncated
            b = b[: int(rng.integers(0, n))]
    return bytes(b)


def test_fuzz_cli(tmp_path, sample):
    rng = np.random.default_rng(20240)
    outcomes = {0: 0, 2: 0}
    for case in range(N_CASES):
        p = tmp_path / f"c{case % 4}.tlog"
        p.write_bytes(corrupt(sample, rng))
        out = str(tmp_path / "o.npz")
        cmd = ["inspect", str(p)] if case % 3 == 0 else ["export-state", str(p), "-o", out]
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(cmd)
        text = err.getvalue()
        assert rc in (0, 2), (case, rc, text)
        errors = [ln for ln in text.splitlines() if ln.startswith("mdk-mav: error")]
        assert len(errors) <= 1 and "Traceback" not in text, (case, text)
        if rc == 2:
            assert len(errors) == 1, (case, text)
        outcomes[rc] += 1
    assert outcomes[0] > N_CASES // 4  # most damage leaves something readable


# ---- onboard logs: DataFlash binary / text and ULog ---------------------------------------------------

N_ONBOARD = {"bin": 110, "log": 30, "ulg": 110}


@pytest.fixture(scope="module")
def onboard_samples():
    import onboardgen

    return {"bin": onboardgen.dataflash_bytes(duration_s=8),
            "log": onboardgen.dataflash_text(duration_s=4).encode(),
            "ulg": onboardgen.ulog_bytes(duration_s=8)}


def _run_cli(cmd: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    out = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main(cmd)
    return rc, err.getvalue() + out.getvalue()


def _check(case, rc: int, text: str) -> None:
    assert rc in (0, 2), (case, rc, text)
    errors = [ln for ln in text.splitlines() if ln.startswith("mdk-mav: error")]
    assert len(errors) <= 1 and "Traceback" not in text, (case, text)
    if rc == 2:
        assert len(errors) == 1, (case, text)
        assert "internal error" not in errors[0], (case, text)


@pytest.mark.parametrize("ext", ["bin", "log", "ulg"])
def test_fuzz_onboard_cli(tmp_path, onboard_samples, ext):
    """Seeded corruptions of each onboard format (flips, cuts, garbage, duplicated chunks, truncation)
    through inspect and export-state: exit 0 or 2, one error line, never a traceback or internal error."""
    rng = np.random.default_rng({"bin": 7, "log": 8, "ulg": 9}[ext])
    sample = onboard_samples[ext]
    outcomes = {0: 0, 2: 0}
    for case in range(N_ONBOARD[ext]):
        p = tmp_path / f"c{case % 4}.{ext}"
        data = corrupt(sample, rng)
        if ext == "log":  # a text log stays text: damage by lines, not bytes that make it binary
            data = bytes(b if b < 128 else 0x3F for b in data)
        p.write_bytes(data)
        out = str(tmp_path / "o.npz")
        cmd = ["inspect", str(p)] if case % 3 == 0 else ["export-state", str(p), "-o", out]
        rc, text = _run_cli(cmd)
        _check((ext, case), rc, text)
        outcomes[rc] += 1
    assert outcomes[0] > N_ONBOARD[ext] // 5, outcomes  # damage mostly leaves something readable
    assert outcomes[2] > 0, outcomes  # and some damage is fatal: the test reaches the error paths


def _named_cases():
    import onboardgen

    good_bin = onboardgen.dataflash_bytes(duration_s=4)
    good_ulg = onboardgen.ulog_bytes(duration_s=4)
    return {
        "bin_no_att.bin": (onboardgen.dataflash_bytes(duration_s=4, with_att=False), "no ATT records"),
        "bin_wrong_magic.bin": (b"\x00\x00" + good_bin[2:], "not a recognised log"),
        "bin_no_fmt.bin": (good_bin[good_bin.index(b"\xa3\x95\x83"):], "without the FMT record"),
        "bin_header_only.bin": (good_bin[:89 * 3], "no ATT records"),
        "bin_cut_in_fmt.bin": (good_bin[:50], None),
        "ulg_no_topics.ulg": (onboardgen.ulog_bytes(duration_s=4, topics=("vehicle_status",)),
                              "no vehicle_attitude topic"),
        "ulg_no_motors.ulg": (onboardgen.ulog_bytes(duration_s=4, topics=("vehicle_attitude",
                                                                          "vehicle_local_position")),
                              "no actuator_motors or actuator_outputs topic"),
        "ulg_bad_magic_tail.ulg": (good_ulg[:6] + b"\x99" + good_ulg[7:], "a damaged ULog header"),
        "ulg_header_only.ulg": (good_ulg[:16], None),
        "ulg_wrong_magic.ulg": (b"ULOG" + good_ulg[4:], "not a recognised log"),
        "text_no_att.log": (b"FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns\n", None),
        "random.bin": (np.random.default_rng(1).bytes(5000), "not a recognised log"),
        "empty.ulg": (b"", "empty file"),
    }


def test_fuzz_onboard_named(tmp_path):
    """The named bad inputs of each format: exit 2 with the one line that names the problem."""
    for name, (data, needle) in _named_cases().items():
        p = tmp_path / name
        p.write_bytes(data)
        for cmd in (["inspect", str(p)], ["export-state", str(p), "-o", str(tmp_path / "o.csv")]):
            rc, text = _run_cli(cmd)
            _check(name, rc, text)
            fatal = ("not a recognised log", "empty file", "a damaged ULog header", "without the FMT record")
            if cmd[0] == "export-state" or needle in fatal:
                assert rc == 2, (name, cmd[0], text)
                if needle:
                    assert needle in text, (name, cmd[0], text)
