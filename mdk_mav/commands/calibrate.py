"""`mdk-mav calibrate MODEL LOG... [-o OUT]`: recalibrate a model's credibility scales on nominal flights."""

from __future__ import annotations

import json
import sys

HELP = ("recalibrate a model's credibility scales on nominal flights of the vehicle (none it trained on) "
        "so the GCS's false WARNINGs stay within credibility.false_alarms_per_hour")


def add_arguments(parser) -> None:
    parser.add_argument("model", metavar="MODEL", help="checkpoint (.pt) to recalibrate")
    parser.add_argument("logs", nargs="+", metavar="LOG",
                        help="healthy flights of this vehicle (any format), all of them: the calibration is "
                             "made on these alone; the model's earlier evidence is kept under 'previous'")
    parser.add_argument("-o", "--output", default=None,
                        help="checkpoint to write (default: MODEL itself, the old one kept as MODEL.bak)")
    parser.add_argument("--budget", type=float, default=None,
                        help="false WARNINGs per airborne hour (default: credibility.false_alarms_per_hour)")
    parser.add_argument("--json", action="store_true", help="print the calibration as JSON")


def run(args, cfg) -> int:
    import shutil
    from pathlib import Path

    from mdk_mav.errors import InputError
    from mdk_mav.model import checkpoint
    from mdk_mav.offline import runner
    from mdk_mav.sources.inputs import expand
    from mdk_mav.training import calibrate as calibration

    if args.budget is not None:
        if not args.budget > 0:
            raise InputError(f"--budget: must be > 0 false WARNINGs per hour, got {args.budget:g}")
        cfg = cfg.replace("credibility", false_alarms_per_hour=args.budget)
    if cfg.credibility.calibration != "model":
        raise InputError("calibrate: credibility.calibration is off in this config (the paper preset?): the "
                         "stored scales would not be used; set credibility.calibration: model")
    cfg = runner.replay_config(cfg, no_evolve=True)
    model_path = Path(args.model)
    model = checkpoint.load(model_path)
    trained = {d.get("sha256") for d in (model.meta.get("data") or {}).get("train", [])}
    flights = []
    for p in expand(args.logs):
        if checkpoint.sha256_file(p) in trained:
            raise InputError(f"{p}: the model trained on this flight; calibrating on it would hide its false "
                             "alarms (give flights it has not seen)")
        # the config's credibility keys, not the model's: a recalibration may move them (settle() is not
        # asked here; the twin replays with calibration off anyway)
        prep = runner.prepare(p, cfg.replace("credibility", calibration="off"), model=model)
        flights.append(calibration.nominal_flight(prep.model, cfg, prep.series, Path(p).name))
    previous = model.meta.get("calibration")
    cal = calibration.calibrate_model(model, cfg, flights, "calibrate: nominal flights")
    if previous:
        cal["previous"] = {k: previous.get(k) for k in ("method", "flights", "airborne_hours", "factor",
                                                         "date", "signature")}
        moved = {k: (v, cal["signature"][k]) for k, v in (previous.get("signature") or {}).items()
                 if cal["signature"].get(k) != v}
        if moved:
            cal["notes"].append("recalibrated under other credibility keys (model facts now): " + ", ".join(
                f"credibility.{k} {a!r} -> {b!r}" for k, (a, b) in sorted(moved.items())))
    out = Path(args.output) if args.output else model_path
    if out.resolve() == model_path.resolve():
        shutil.copy2(model_path, model_path.with_name(model_path.name + ".bak"))
    checkpoint.save(model, out)
    if args.json:
        json.dump({**cal, "checkpoint": str(out)}, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for line in calibration.describe(cal):
            print(line)
        print(f"saved {out}")
    return 0
