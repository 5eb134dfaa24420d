"""``urbop vurc``: the virtual UR3e controller, as a separate process on a loopback address."""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import sys

from urbop import cli

DEFAULT_POLYSCOPE = "5.11.1"


def loopback_host(text: str) -> str:
    from urbop.sim.vurc.server import check_loopback
    try:
        return check_loopback(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def polyscope_version(text: str) -> tuple[int, int, int, int]:
    """``5.MINOR.BUGFIX`` or ``5.MINOR.BUGFIX.BUILD`` (a UR3e runs PolyScope 5); without a
    build, the release's build number (5.11.1 -> 108318, see ``release_build``)."""
    from urbop.sim.vurc.controller import release_build

    m = re.fullmatch(r"(\d+)\.(\d+)\.(\d+)(?:\.(\d+))?", text.strip())
    if m is None or int(m.group(1)) != 5 or (m.group(4) is not None and int(m.group(4)) == 0):
        raise argparse.ArgumentTypeError(
            f"expected a PolyScope 5 version 5.MINOR.BUGFIX[.BUILD] with BUILD > 0 (a UR3e runs PolyScope 5), "
            f"e.g. 5.11.1 or 5.11.1.108318, got {text!r}")
    minor, bugfix = int(m.group(2)), int(m.group(3))
    build = int(m.group(4)) if m.group(4) is not None else release_build(5, minor, bugfix)[0]
    return (5, minor, bugfix, build)


def six_degrees(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 6 or not all(math.isfinite(v) and -360.0 <= v <= 360.0 for v in values):
        raise argparse.ArgumentTypeError(f"expected six joint angles in degrees within +-360, "
                                         f"comma-separated, e.g. 0,-90,90,-90,-90,0; got {text!r}")
    return values


def box_mm(text: str) -> tuple[float, ...]:
    try:
        v = tuple(float(p) for p in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 6 or not all(math.isfinite(x) for x in v) or not all(v[i] < v[i + 3] for i in range(3)):
        raise argparse.ArgumentTypeError(f"expected XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX in mm with each min < max, "
                                         f"got {text!r}")
    return v


def port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 1024 <= value <= 65535 or value in (29999, 30001, 30002, 30003, 30004):
        raise argparse.ArgumentTypeError(f"expected a free TCP port 1024-65535 other than the controller's "
                                         f"own (29999, 30001-30004), got {text!r}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("vurc", help="run the virtual UR3e controller (RTDE, dashboard, script ports) on loopback",
                       description="A virtual UR3e controller that the real ur-rtde client drives: RTDE on 30004, "
                                   "dashboard on 29999, script ports 30001-30003, a fault side channel (JSON "
                                   "lines) on --fault-port. Binds to one loopback address only; run several on "
                                   "127.0.0.2, 127.0.0.3, ... Stops on SIGTERM or Ctrl-C.")
    p.add_argument("--host", type=loopback_host, default="127.0.0.1", help="loopback address (default 127.0.0.1)")
    p.add_argument("--polyscope", type=polyscope_version, default=polyscope_version(DEFAULT_POLYSCOPE),
                   metavar="5.X.Y", help=f"PolyScope version to report (default {DEFAULT_POLYSCOPE})")
    p.add_argument("--home-deg", type=six_degrees, metavar="Q1,...,Q6",
                   help="joint angles at start, degrees (default 0,-90,90,-90,-90,0: flange pointing down)")
    p.add_argument("--fault-port", type=port, default=30100, help="port of the fault side channel (default 30100)")
    p.add_argument("--serial", default="20235500001", help="serial number the dashboard reports")
    p.add_argument("--power-off", action="store_true", help="start powered off (as after boot): power on and "
                                                            "brake release through the dashboard")
    p.add_argument("--local-control", action="store_true", help="report local control (remote control off)")
    p.add_argument("--pstop-unlock-delay", type=cli.nonneg_float, default=5.0, metavar="S",
                   help="seconds after a protective stop before it can be unlocked (default 5, as the real arm)")
    p.add_argument("--tcp-speed-limit", type=cli.positive_float, default=1.5, metavar="M_PER_S",
                   help="TCP speed limit of the safety system, m/s (default 1.5)")
    p.add_argument("--boundary-mm", type=box_mm, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="safety boundary for the TCP in the base frame, mm (default -600,-600,0,600,600,800)")
    p.add_argument("--nice", type=int, default=0, metavar="N",
                   help="change the process's niceness by N (e.g. -10: scheduled ahead of other work, which "
                        "keeps the 500 Hz stream steady on a busy machine; negative needs privilege)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="run the server under SCHED_FIFO at priority N (1-99), as a real controller's "
                        "real-time kernel would; it sleeps between its 2 ms cycles, so it takes a "
                        "fraction of a core (needs root or CAP_SYS_NICE)")
    p.add_argument("--rt-if-permitted", action="store_true",
                   help="with --rt-priority: where SCHED_FIFO is not permitted, run at normal priority "
                        "instead of refusing to start (the side channel's hello says which)")
    p.add_argument("--quiet", action="store_true", help="do not print the ready line")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="exit when the process that started this one ends (the Python launcher sets it, so "
                        "a killed test run leaves no server behind)")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace):
    from urbop.sim.vurc.arm import ArmLimits
    from urbop.sim.vurc.controller import HOME_DEG, VurcOptions

    limits = ArmLimits(tcp_speed_max_mps=args.tcp_speed_limit)
    if args.boundary_mm is not None:
        b = [v / 1000.0 for v in args.boundary_mm]
        limits = ArmLimits(tcp_speed_max_mps=args.tcp_speed_limit, boundary_min_m=tuple(b[:3]),
                           boundary_max_m=tuple(b[3:]))
    home = tuple(math.radians(v) for v in (args.home_deg or HOME_DEG))
    return VurcOptions(host=args.host, polyscope=args.polyscope, home_q=home, serial=args.serial,
                       fault_port=args.fault_port, powered=not args.power_off,
                       remote_control=not args.local_control, pstop_unlock_delay_s=args.pstop_unlock_delay,
                       limits=limits)


def run(args: argparse.Namespace) -> int:
    from urbop.errors import ConfigError
    from urbop.sim.vurc import kinematics as kin
    from urbop.sim.vurc.server import Server

    opts = options_from_args(args)
    home_pose = kin.fk(opts.home_q)
    if not opts.limits.pose_inside(home_pose):
        raise ConfigError(f"--home-deg puts the flange at ({home_pose[0]:.3f}, {home_pose[1]:.3f}, "
                          f"{home_pose[2]:.3f}) m, outside the safety boundary; choose another home or --boundary-mm")
    if args.nice:
        if not -20 <= args.nice <= 19:
            raise ConfigError(f"--nice {args.nice}: expected a niceness change within -20..19")
        try:
            os.nice(args.nice)
        except PermissionError:
            raise ConfigError(f"--nice {args.nice}: not permitted to raise the priority (needs root or "
                              f"CAP_SYS_NICE); leave out --nice") from None
    if args.rt_if_permitted and not args.rt_priority:
        raise ConfigError("--rt-if-permitted needs --rt-priority N (the SCHED_FIFO priority to ask for)")
    scheduling = "normal"
    if args.rt_priority:
        if not 1 <= args.rt_priority <= 99:
            raise ConfigError(f"--rt-priority {args.rt_priority}: expected a SCHED_FIFO priority within 1..99")
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
            scheduling = f"SCHED_FIFO {args.rt_priority}"
        except PermissionError:
            if not args.rt_if_permitted:
                raise ConfigError(f"--rt-priority {args.rt_priority}: not permitted to use SCHED_FIFO (needs root "
                                  f"or CAP_SYS_NICE); leave out --rt-priority") from None
            scheduling = "normal (SCHED_FIFO not permitted)"
    server = Server(opts, out=None if args.quiet else sys.stdout,
                    parent_pid=os.getppid() if args.exit_with_parent else None, scheduling=scheduling)
    stopped_by: list[int] = []

    def stop(signum, frame):
        stopped_by.append(signum)
        server.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    server.serve_forever()
    return 130 if signal.SIGINT in stopped_by else 0
