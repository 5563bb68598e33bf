"""`mdk-mav train LOG... -o model.pt`: fit a twin model offline on recorded flights (any supported format)."""

from __future__ import annotations

import json
import sys

HELP = "train a twin model (MDK or a baseline) on telemetry logs and save a checkpoint"

KINDS = ("mdk", "koopman", "lstm", "gru", "bilstm", "bigru", "dmdc", "persistence", "constvel")


def add_arguments(parser) -> None:
    parser.add_argument("tlogs", nargs="+", metavar="LOG",
                        help="training flight log(s): .tlog, DataFlash .bin/.log or PX4 .ulg (by content); "
                             "a directory (every log under it) or @LIST (a file of paths)")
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
    fleet = parser.add_argument_group("fleet (README: Training on a fleet; always on under torchrun)")
    fleet.add_argument("--stream", action="store_true",
                       help="stream windows from the segment cache in chunks (memory bounded), resumable")
    fleet.add_argument("--jobs", type=int, default=None, help="assembly processes (default: train.jobs)")
    fleet.add_argument("--no-cache", action="store_true", help="parse every log again (train.cache false)")
    fleet.add_argument("--fresh", action="store_true", help="ignore (delete) OUTPUT.resume.pt, start over")


def run(args, cfg) -> int:
    from mdk_mav.errors import InputError
    from mdk_mav.model import checkpoint
    from mdk_mav.training.pipeline import train_files
    from mdk_mav.training.report import fleet_line, format_report, verdict_lines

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
    if args.jobs is not None:
        if args.jobs < 0:
            raise InputError(f"--jobs: must be >= 0, got {args.jobs}")
        changes["jobs"] = args.jobs
    if args.no_cache:
        changes["cache"] = False
    if changes:
        cfg = cfg.replace("train", **changes)
    if args.model or args.formulation:
        mch = {}
        if args.model:
            mch["kind"] = args.model
        if args.formulation:
            mch["formulation"] = args.formulation
        cfg = cfg.replace("model", **mch)
    from mdk_mav.sources.inputs import check_file, expand
    from mdk_mav.training import distributed

    logs = [str(p) for p in expand(args.tlogs)]
    val = [str(p) for p in expand(args.val)] if args.val else None
    ctx = distributed.from_env()
    stream = args.stream or ctx.torchrun
    if not stream:  # a fleet skips bad logs; one run refuses them before any long work
        for p in logs + (val or []):
            check_file(p)
    try:
        model, report = train_files(logs, cfg, val_paths=val, progress=not args.no_progress, stream=stream,
                                    output=args.output, fresh=args.fresh, ctx=ctx)
        if not ctx.is_main:  # rank 0 writes the checkpoint and the report
            return 0
        path = checkpoint.save(model, args.output)
        distributed.drop_resume(distributed.resume_path(args.output))
    finally:
        distributed.shutdown()
    if args.json:
        json.dump({**report, "checkpoint": str(path)}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        for line in verdict_lines(report):  # stdout is JSON for a program; a person still reads stderr
            if line.startswith("WARNING"):
                print(line, file=sys.stderr)
    else:
        print(format_report(report))
        if "fleet" in report:
            print(fleet_line(report["fleet"]))
        print(f"saved {path}")
    return 0

