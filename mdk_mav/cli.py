"""`mdk-mav` entry point: one subcommand per module in mdk_mav/commands/.

Each command module defines ``HELP``, ``add_arguments(parser)`` and ``run(args, cfg) -> int`` and keeps
heavy imports (torch, matplotlib) inside ``run`` so that ``mdk-mav inspect`` starts fast; importing every
command module for the parser is therefore cheap, and one that fails to import is a bug that must show.
User errors (``MdkError``) are one line on stderr and exit code 2; nothing prints a traceback unless
``--debug`` is given.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mdk_mav import __version__
from mdk_mav.errors import MdkError

COMMANDS = ("inspect", "export-state", "simulate", "train", "calibrate", "replay", "run")


def one_line(text: str) -> str:
    """The error line with control characters escaped: a file name may hold a newline, and the message
    must stay one line (a log reader, a systemd journal, a test take the first line as the error)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _module(name: str):
    return importlib.import_module("mdk_mav.commands." + name.replace("-", "_"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mdk-mav",
                                description="MAVLink digital twin (multi-layer deep Koopman)")
    p.add_argument("--version", action="version", version=f"mdk-mav {__version__}")
    p.add_argument("--config", "-c", help="YAML config (default: built-in defaults, configs/reference.yaml)")
    p.add_argument("--preset", help="values applied under the config's own: paper (configs/reference.yaml)")
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        mod = _module(name)
        sp = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        sp.add_argument("--config", "-c", default=argparse.SUPPRESS, help="YAML config")
        sp.add_argument("--preset", default=argparse.SUPPRESS, help="named value set: paper")
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
        mod.add_arguments(sp)
        sp.set_defaults(_run=mod.run)
    return p


def main(argv: list[str] | None = None) -> int:
    from mdk_mav.daemon import signals

    live = "run" in (sys.argv[1:] if argv is None else argv)
    if live:  # first of all: a SIGTERM/SIGHUP while pymavlink and torch load must end in a clean stop
        signals.Stop().install()
    parser = build_parser()
    args = parser.parse_args(argv)
    if live and args.command != "run":
        signals.uninstall()  # "run" was an argument (a file name), not the command
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    debug = getattr(args, "debug", False)
    try:
        from mdk_mav import config, log, process

        cfg = config.load(getattr(args, "config", None), preset=getattr(args, "preset", None))
        process.configure("debug" if debug else cfg.log.level, cfg.log.json, live=args.command == "run")
        research = config.research_changes(cfg)
        if research:  # a method variant, not an operator's setting (configs/reference.yaml [research])
            log.get(__name__).info("config_research_keys", preset=cfg.preset,
                                   keys=", ".join(f"{k}={v}" for k, v in research.items()))
        return int(args._run(args, cfg) or 0)
    except MdkError as e:
        print(f"mdk-mav: error: {one_line(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mdk-mav: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as e:  # a bug: still one line for the user, the traceback with --debug
        if debug:
            raise
        print(f"mdk-mav: internal error: {type(e).__name__}: {one_line(str(e))} "
              "(run with --debug for details)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
