"""`mdk-mav inspect FILE.tlog [--json]`: what is in a telemetry log and how it would be assembled."""

from __future__ import annotations

import json
import sys

HELP = "show message types, rates, vehicle, armed time, available state fields and damage of a .tlog"


def add_arguments(parser) -> None:
    parser.add_argument("file", help="telemetry log (.tlog)")
    parser.add_argument("--json", action="store_true", help="machine-readable JSON instead of a table")


def run(args, cfg) -> int:
    from mdk_mav.state.inspect import format_report, inspect_tlog

    report = inspect_tlog(args.file, cfg.state)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(report))
    return 0
