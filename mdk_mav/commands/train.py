"""`mdk-mav train LOG... -o model.pt`: fit a twin model offline on recorded flights (any supported format)."""

from __future__ import annotations

import json
import sys

HELP = "train a twin model (MDK or a baseline) on telemetry logs and save a checkpoint"

KINDS = ("mdk", "koopman", "lstm", "gru", "bilstm", "bigru", "dmdc", "persistence", "constvel")


def add_arguments(parser) -> None:
    parser.add_argument("tlogs", nargs="+", metavar="LOG",
                        help="training flight log(s): .tlog, DataFlash .bin/.log or PX4 .ulg (by content)")
    parser.add_argument("-o", "--output", required=True, help="checkpoint to write (.pt)")
    parser.add_argument("--model", choices=KINDS, default=None, help="model kind (default: model.kind)")
    parser.add_argument("--formulation", choices=("relative", "absolute", "kinematic", "damped"),
                        default=None,
                        help="default: config model.formulation")
    parser.add_argument("--epochs", type=int, default=None, help="default: config train.epochs")
    parser.add_argument("--seed", type=int, default=None, help="default: config train.seed")
    parser.add_argument("--val", nargs="+", metavar="LOG", default=None,
                        help="validation log(s); default: the last train.val_fraction of each flight")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: train.threads)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args, cfg) -> int:
    from mdk_mav.errors import InputError
    from mdk_mav.twin import checkpoint
    from mdk_mav.twin.train import format_report, train_files, verdict_lines

    changes = {}
    if args.epochs is not None:
        if args.epochs < 1:
            raise InputError(f"--epochs: must be >= 1, got {args.epochs}")
        changes["epochs"] = args.epochs
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.threads is not None:
        if args.threads < 0:
            raise InputError(f"--threads: must be >= 0, got {args.threads}")
        changes["threads"] = args.threads
    if changes:
        cfg = cfg.replace("train", **changes)
    if args.model or args.formulation:
        mch = {}
        if args.model:
            mch["kind"] = args.model
        if args.formulation:
            mch["formulation"] = args.formulation
        cfg = cfg.replace("model", **mch)
    model, report = train_files(args.tlogs, cfg, val_paths=args.val, progress=not args.no_progress)
    path = checkpoint.save(model, args.output)
    if args.json:
        json.dump({**report, "checkpoint": str(path)}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        for line in verdict_lines(report):  # stdout is JSON for a program; a person still reads stderr
            if line.startswith("WARNING"):
                print(line, file=sys.stderr)
    else:
        print(format_report(report))
        print(f"saved {path}")
    return 0
