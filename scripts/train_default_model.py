"""The bundled model's recipe: simulate varied training flights, train, write the checkpoint + its report.

    nice -n 10 .venv/bin/python scripts/train_default_model.py [-o mdk_mav/data/default_model.pt]
        [--config FILE] [--set KEY=VALUE ...] [--epochs 20] [--rate-hz 30.303] [--seed 0] [--cache DIR]
        [--train-set default|20hz|none] [--train-seconds 60] [--no-eval]

Training data: tlogs/train_nominal.tlog (660 s, the four original shapes, 50/30/50 Hz streams) plus
bench/flights.py's TRAIN set (60 s each, streams 50/30/50 Hz: 0.6x speed, 1.4x speed, a 2 m/s breeze with
2x sensor noise; simulated once into --cache); validation (early stopping): tlogs/val_nominal.tlog. The
training job and its checkpoint cache are bench/gen_jobs.py's, so the bench's seed-0 model is this model.
The grid is 30.303 Hz, the quick-start demo's own (a 30 Hz LOCAL_POSITION_NED): logs with slower streams
(40/20/25 Hz, 10 Hz) need ``replay --force-rate`` and then run the model on a coarser grid than it was
trained for. ``--train-set 20hz --rate-hz 20`` reruns the 2026-12-19 20 Hz candidate (0.6x at 25 Hz
streams, 1.4x at 40/25/40 Hz), which lost to constant velocity on the demo.
None of bench/generalise.py's held-out flights is used. Deterministic for a machine and thread count (1).

Then (unless --no-eval) it prints the model on the held-out families (bench/generalise.py's evaluate),
so a new bundled model is only committed when it beats the old one there and on the quick-start demo
(``mdk-mav replay tlogs/fault_motor.tlog -o out/demo --model OUT``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import flights as fl  # noqa: E402  (bench/flights.py)
import gen_jobs as jobs  # noqa: E402  (bench/gen_jobs.py)
import generalise as gen  # noqa: E402  (bench/generalise.py)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--output", default=str(ROOT / "mdk_mav" / "data" / "default_model.pt"),
                   help="checkpoint to write; its report goes next to it as .json")
    p.add_argument("--config", help="YAML config to train with")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--rate-hz", type=float, default=fl.TRAIN_RATE_HZ,
                   help=f"training grid rate (default {fl.TRAIN_RATE_HZ:g}; 0 = auto, the streams')")
    p.add_argument("--train-set", choices=("default", "20hz", "none"), default="default",
                   help="simulated training flights: bench/flights.py TRAIN (default), TRAIN_20HZ (the "
                        "2026-12-19 20 Hz candidate's) or none (tlogs/train_nominal.tlog alone, a control)")
    p.add_argument("--train-seconds", type=float, default=fl.TRAIN_S,
                   help=f"length of each simulated training flight (default {fl.TRAIN_S:g} s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", default=str(ROOT / "tmp" / "generalise"), help="simulated flights go here")
    p.add_argument("--jobs", type=int, default=2, help="flights simulated at a time")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation")
    args = p.parse_args(argv)

    import torch

    from mdk_mav import config, process
    from mdk_mav.errors import MdkError
    from mdk_mav.model import checkpoint
    from mdk_mav.training.report import format_report

    process.configure("warning")
    torch.set_num_threads(1)
    fl.nice10()

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    try:
        cfg = gen.apply_sets(config.load(args.config), args.set)
        cfg = cfg.replace("train", epochs=args.epochs, threads=1)
        cfg = cfg.replace("state", rate_hz=args.rate_hz if args.rate_hz > 0 else "auto")
        cache = Path(args.cache)
        flights = {"default": fl.TRAIN, "20hz": fl.TRAIN_20HZ, "none": {}}[args.train_set]
        sim = fl.ensure(flights, args.train_seconds, cache, args.jobs, say)
        train = [*(ROOT / "tlogs" / n for n in fl.TLOGS_TRAIN), *(sim[n] for n in flights)]
        val = [ROOT / "tlogs" / n for n in fl.TLOGS_VAL]
        # the bench's training job and cache: the same recipe is trained once, whoever asks first
        ((ckpt, report),) = jobs.train_all(train, val, cfg, [args.seed], cache, 1, say)
        model = checkpoint.load(ckpt)
        recipe = {"script": "scripts/train_default_model.py",
                  "argv": argv if argv is not None else sys.argv[1:],
                  "train_flights": {"tlogs": list(fl.TLOGS_TRAIN), "sim": flights,
                                    "sim_seconds": args.train_seconds},
                  "val_flights": {"tlogs": list(fl.TLOGS_VAL)}, "train_wall_s": report.get("train_wall_s")}
        path = checkpoint.save(model, args.output, {"recipe": recipe})
        out_json = Path(args.output).with_suffix(".json")
        tmp = out_json.with_name(out_json.name + ".part")
        tmp.write_text(json.dumps({**report, "recipe": recipe, "checkpoint": path.name}, indent=2,
                                  default=float) + "\n")
        tmp.replace(out_json)
        print(format_report(report))
        print(f"wrote {path} and {out_json} (training {report.get('train_wall_s', 0):.0f} s wall)")
        if not args.no_eval:
            held = fl.ensure(fl.HELD_OUT, fl.HELD_OUT_S, cache, args.jobs, say)
            results = jobs.eval_all([path], cfg.replace("state", rate_hz="auto"), held, args.jobs, say)
            rows = gen.summarise(results)
            print(gen.markdown(rows, f"Held-out families (bench/flights.py), {path.name}:"))
    except MdkError as e:
        print(f"train_default_model: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
