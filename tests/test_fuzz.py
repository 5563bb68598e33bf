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
