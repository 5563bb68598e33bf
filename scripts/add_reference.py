"""Add the poisoning guard's reference (held-out samples, mdk_mav/model/checkpoint.py store_reference) to a
checkpoint trained before `mdk-mav train` stored one (issue 23).

    .venv/bin/python scripts/add_reference.py CKPT LOG [LOG ...] [-o OUT] [--config FILE]

LOG: the flights the model was *validated* on (its meta["data"]["val"] names them with their sha256; any
other file is refused unless --any-logs: the reference must be data the model was not fitted on and that
no live link supplied). They are assembled on the model's grid and cut to their nominal airborne stretches
as `mdk-mav train` does; the picked windows go into meta["reference"] of a copy of the checkpoint (OUT,
default CKPT itself, atomic). Nothing else changes. For the bundled model the checksum file next to it
(default_model.pt.sha256) is rewritten too:

    .venv/bin/python scripts/add_reference.py mdk_mav/data/default_model.pt tlogs/val_nominal.tlog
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
    p.add_argument("--any-logs", action="store_true", help="accept logs the checkpoint does not name as val")
    a = p.parse_args(argv)
    process.configure()
    try:
        n = add_from_logs(a.ckpt, a.logs, config.load(a.config), a.any_logs, a.output)
    except MdkError as e:
        print(f"add_reference: {e}", file=sys.stderr)
        return 2
    return 0 if n else 1


def add_from_logs(ckpt: str, logs: list[str], cfg, any_logs: bool = False, out: str | None = None) -> int:
    import torch

    from mdk_mav.errors import InputError
    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.data import airborne_parts

    model = checkpoint.load(ckpt)
    known = {d.get("sha256") for d in (model.meta.get("data") or {}).get("val", [])}
    scfg = dataclasses.replace(cfg.state, rate_hz=float(model.meta.get("rate_hz") or cfg.state.rate_hz))
    parts = []
    for log in logs:
        if not any_logs and checkpoint.sha256_file(log) not in known:
            raise InputError(f"{log}: not one of the flights {ckpt} was validated on (its "
                             "meta['data']['val']); pass --any-logs to take it anyway")
        segs, _ = airborne_parts(assemble_log(log, scfg), cfg)
        parts += segs
    n = checkpoint.store_reference(model, parts)
    if not n:
        print("add_reference: no airborne stretch long enough in the logs", file=sys.stderr)
        return 0
    # only meta["reference"] is added: the stored blob is otherwise written back as it was read
    blob = torch.load(ckpt, map_location="cpu", weights_only=True)
    blob["meta"] = checkpoint._plain({**blob.get("meta", {}), checkpoint.REFERENCE_KEY:
                                      model.meta[checkpoint.REFERENCE_KEY]})
    dst = Path(out or ckpt)
    checkpoint.write_atomic(dst, blob, "checkpoint")
    if dst.resolve() == checkpoint.default_model_path().resolve():
        sums = checkpoint.bundled_checksum_path()
        sums.write_text(f"{checkpoint.sha256_file(dst)}  {dst.name}\n")
        print(f"{sums} updated")
    wins = len(model.meta[checkpoint.REFERENCE_KEY]["windows"])
    print(f"reference of {n} samples ({wins} windows) written to {dst}")
    return n


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
