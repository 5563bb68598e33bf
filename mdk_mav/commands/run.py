"""`mdk-mav run`: the live companion daemon (see mdk_mav/daemon/run.py)."""

from __future__ import annotations

HELP = "run the live twin on a MAVLink link and report credibility to the GCS (the companion daemon)"


def add_arguments(p) -> None:
    p.add_argument("--connect", metavar="URL",
                   help="pymavlink URL: udpin:0.0.0.0:14550, udpout:HOST:PORT, tcp:HOST:PORT, "
                        "/dev/ttyACM0,115200 (default: link.connect)")
    p.add_argument("--model", metavar="CKPT", help="base model checkpoint (default: the bundled model)")
    p.add_argument("--reset", action="store_true",
                   help="start from the base model: move evolved checkpoints in the state dir aside")
    p.add_argument("--state-dir", metavar="DIR",
                   help="where evolved checkpoints live (default: persist.state_dir)")
    p.add_argument("--sysid", type=int, metavar="N",
                   help="vehicle sysid to follow (default: link.sysid, 0 = first)")


def run(args, cfg) -> int:
    from mdk_mav.daemon import run as daemon

    if args.connect:
        cfg = cfg.replace("link", connect=args.connect)
    if args.sysid is not None:
        cfg = cfg.replace("link", sysid=args.sysid)
    if args.state_dir:
        cfg = cfg.replace("persist", state_dir=args.state_dir)
    return daemon.main(cfg, model_path=args.model, reset=args.reset)
