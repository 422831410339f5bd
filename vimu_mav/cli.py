"""Command line: ``vimu-mav <command>``. The only place that configures logging.

Each sub-command is declared here (its flags are a contract other work relies on) and implemented by a
``main_<command>(args) -> int`` function in the module that owns it, imported lazily so that
``vimu-mav dump`` does not pay for matplotlib or the estimator.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# MAVLink 2 everywhere (ODOMETRY, HIGHRES_IMU.id, signing): must be set before pymavlink is imported.
os.environ.setdefault("MAVLINK20", "1")


def _add_sim(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run the simulated TM4C + BNO055 board",
                       description="Write a capture of the simulated board's wire bytes with ground truth "
                                   "beside it, or stream it in real time on a pseudo-terminal.")
    p.add_argument("--scenario", default="static", help="motion scenario (see --list)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--imus", type=int, default=2, help="number of BNO055 on the board")
    p.add_argument("--rate", type=float, default=100.0, help="board poll rate per IMU, Hz")
    p.add_argument("--full", action="store_true", help="send IMU_FULL (chip NDOF quaternion)")
    p.add_argument("--t0-us", type=int, default=0, help="start value of the board's t_us (u32)")
    p.add_argument("--fault", action="append", default=[], metavar="IMU:KIND:T0:T1[:VALUE]",
                   help="inject a fault on one IMU (or 'link') in a time window; repeatable")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--out", metavar="CAPTURE.bin", help="write the wire bytes here (+ .truth.npz)")
    g.add_argument("--pty", action="store_true", help="create a pseudo-terminal and stream in real time")
    g.add_argument("--list", action="store_true", help="list scenarios and fault kinds")
    p.add_argument("--can", metavar="URL", help="stream the CAN mapping to a python-can bus instead "
                                               "(e.g. can://virtual/vimu)")
    p.set_defaults(module="sim")


def _add_dump(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dump", help="decode a source and print one line per sample")
    p.add_argument("source", help="source URL or path (serial, can://, sim://, capture file)")
    p.add_argument("--count", type=int, default=0, help="stop after N samples (0: until the end)")
    p.add_argument("--json", action="store_true", help="one JSON object per sample, summary last")
    p.add_argument("--timeout", type=float, default=0.0,
                   help="stop after this many seconds without data (0: never for live sources)")
    p.set_defaults(module="sources")


def _add_estimate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("estimate", help="run one IMU's estimator offline on a CSV or BROAD .npz")
    p.add_argument("input")
    p.add_argument("--output", required=True, metavar="OUT.csv")
    p.add_argument("--method", choices=("quaternion", "paper"), default="quaternion")
    p.add_argument("--no-mag", action="store_true", help="6D: ignore the magnetometer")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="block-average the input down to this rate first")
    p.set_defaults(module="estimate")


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="hard/soft-iron, gyro bias and rest noise from a recording")
    p.add_argument("source", help="capture, tlog, or live source URL of a calibration rotation")
    p.add_argument("--out", required=True, metavar="CALIB.toml")
    p.add_argument("--imu", type=int, action="append", help="only these IMU indices (repeatable)")
    p.add_argument("--duration", type=float, default=0.0, help="for live sources: seconds to record")
    p.set_defaults(module="calibrate")


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the service (default: embedded simulated board, standalone)")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--source", metavar="URL")
    p.add_argument("--endpoint", action="append", metavar="URL")
    p.add_argument("--tlog", metavar="PATH")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0: run forever)")
    p.set_defaults(module="service")


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the whole pipeline on a recorded input as fast as it can")
    p.add_argument("input", help="our tlog, a raw board capture, or an autopilot tlog")
    p.add_argument("--out", required=True, metavar="OUT.tlog")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(module="replay")


def _add_check_config(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-config", help="validate a configuration file and exit")
    p.add_argument("file")
    p.set_defaults(module="config")


def _add_plot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="draw the paper's figures and a fault timeline from a tlog")
    p.add_argument("tlog")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--config", metavar="FILE", help="the session's configuration (IMU mountings) for the "
                                                   "per-IMU re-run of recorded samples; default: embedded")
    p.set_defaults(module="plot")


def _add_status(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="live view of a running service, over MAVLink on loopback")
    p.add_argument("--connect", default="udpin:127.0.0.1:14551", metavar="URL")
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument("--timeout", type=float, default=5.0)
    p.set_defaults(module="status")


COMMANDS = (_add_sim, _add_dump, _add_estimate, _add_calibrate, _add_run, _add_replay,
            _add_check_config, _add_plot, _add_status)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    parser = argparse.ArgumentParser(prog="vimu-mav", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"vimu-mav {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="-v info, -vv debug")
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING, ERROR")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def setup_logging(verbose: int, level: str | None) -> None:
    if level is None:
        level = ("WARNING", "INFO", "DEBUG")[min(verbose, 2)]
    # under systemd the journal adds its own timestamps; elsewhere we add them
    fmt = "%(levelname)s %(name)s: %(message)s" if os.environ.get("JOURNAL_STREAM") else \
        "%(asctime)s %(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=fmt, stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        args = parser.parse_args(["run", *(argv or [])])
    setup_logging(args.verbose, args.log_level)
    module = importlib.import_module(f"vimu_mav.{args.module}")
    func = getattr(module, "main_" + args.command.replace("-", "_"))
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
