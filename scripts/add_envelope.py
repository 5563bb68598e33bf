"""Add a training envelope (mdk_mav/credibility/envelope.py) to a checkpoint trained before it was recorded.

    .venv/bin/python scripts/add_envelope.py CKPT LOG [LOG ...] [-o OUT] [--config FILE]

LOG: the flights the model was trained and validated on (its meta["data"] names them with their sha256;
a file that does not match is refused unless --any-logs). They are assembled on the model's grid and cut
to their nominal airborne stretches exactly as `mdk-mav train` does (training.data.airborne_parts); the
envelope is fitted on all of them and written into a copy of the checkpoint (OUT, default CKPT itself,
atomic). Nothing else in the checkpoint changes. Example (the bundled model):

    .venv/bin/python scripts/add_envelope.py mdk_mav/data/default_model.pt \
        tlogs/train_nominal.tlog tlogs/val_nominal.tlog
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


def main(argv=None) -> int:
    from mdk_mav import config, process
    from mdk_mav.errors import MdkError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ckpt")
    p.add_argument("logs", nargs="+")
    p.add_argument("-o", "--output", default=None)
    p.add_argument("--config", default=None)
    p.add_argument("--any-logs", action="store_true", help="accept logs the checkpoint does not name")
    a = p.parse_args(argv)
    process.configure()
    try:
        cfg = config.load(a.config)
        env = fit_from_logs(a.ckpt, a.logs, cfg, a.any_logs, a.output)
    except MdkError as e:
        print(f"add_envelope: {e}", file=sys.stderr)
        return 2
    return 0 if env is not None else 1


def fit_from_logs(ckpt: str, logs: list[str], cfg, any_logs: bool = False,
                  out: str | None = None) -> dict | None:
    from mdk_mav.credibility import envelope
    from mdk_mav.errors import InputError
    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.data import airborne_parts

    model = checkpoint.load(ckpt)
    known = {d["sha256"] for part in ("train", "val") for d in (model.meta.get("data") or {}).get(part, [])}
    rate = float(model.meta.get("rate_hz") or cfg.state.rate_hz)
    scfg = dataclasses.replace(cfg.state, rate_hz=rate)
    parts = []
    for log in logs:
        if not any_logs and checkpoint.sha256_file(log) not in known:
            raise InputError(f"{log}: not one of the flights {ckpt} was trained on (its meta['data']); "
                             "pass --any-logs to fit the envelope on it anyway")
        segs, _ = airborne_parts(assemble_log(log, scfg), cfg)
        parts += segs
    env = envelope.fit(parts, rate, model=model)
    if env is None:
        print(f"add_envelope: fewer than {envelope.MIN_SAMPLES} airborne samples in the logs",
              file=sys.stderr)
        return None
    # only meta["envelope"] is added: the rest of the stored blob (weights, format fields, the absence of
    # n_motors in a checkpoint from before frames other than the quad) is written back as it was read
    import torch

    blob = torch.load(ckpt, map_location="cpu", weights_only=True)
    blob["meta"] = checkpoint._plain({**blob.get("meta", {}), "envelope": env})
    out = Path(out or ckpt)
    checkpoint.write_atomic(out, blob, "checkpoint")
    print(f"envelope of {env['samples']} samples written to {out}: "
          + ", ".join(f"{k} {v['lo']:.2f}..{v['hi']:.2f}" for k, v in env["features"].items()))
    return env


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
