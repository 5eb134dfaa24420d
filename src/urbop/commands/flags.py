"""Command-line flags shared by the commands that run the loop (``sim``, ``run``, ``replay``,
``track``, ``sweep``), the configuration overrides they make, and the output-folder checks
every command does before starting work."""

from __future__ import annotations

import argparse
import datetime as _dt
from pathlib import Path
from typing import Any

from urbop import cli
from urbop.errors import ConfigError


def add_record_flags(p: argparse.ArgumentParser, key: str) -> None:
    """--record DIR and --record-video CODEC (``key``: the [record] key the codec sets)."""
    from urbop.config import VIDEO_CODEC_NAMES

    p.add_argument("--record", metavar="DIR", type=Path,
                   help="also write a run record into DIR (video, per-frame detections and controller "
                        "inputs/outputs, events, configuration, calibration, metadata) for 'urbop replay'")
    p.add_argument("--record-video", metavar="CODEC", choices=VIDEO_CODEC_NAMES,
                   help=f"codec of the record's video: {', '.join(VIDEO_CODEC_NAMES)} (default: [record] {key})")
    p.set_defaults(record_video_key=key)


def add_config_flags(p: argparse.ArgumentParser) -> None:
    """Flags shared by the commands that run the loop (sim, run --sim, replay)."""
    p.add_argument("--config", metavar="FILE", type=Path, help="TOML file overriding the defaults")
    p.add_argument("--duration", metavar="S", type=cli.positive_float, help="simulated seconds (default 10)")
    p.add_argument("--seed", metavar="N", type=cli.nonneg_int, help="random seed (default 0)")
    p.add_argument("--start", metavar="X_MM,Y_MM", type=cli.pair_mm, help="release point in mm (default 80,0)")
    p.add_argument("--latency", metavar="FILE", type=Path,
                   help="latency file of 'urbop calibrate latency': its camera and arm latencies replace "
                        "[camera] latency_s and [actuator] latency_s in the controller's model")
    add_controller_flags(p)


def add_controller_flags(p: argparse.ArgumentParser) -> None:
    """The controller's flags (gains, type, arm streaming), shared with ``urbop replay``."""
    p.add_argument("--kp", metavar="RAD_PER_M", type=cli.nonneg_float,
                   help="PID Kp, rad of tilt per m of error (selects the PID)")
    p.add_argument("--ki", metavar="RAD_PER_M_S", type=cli.nonneg_float, help="PID Ki, rad per (m s)")
    p.add_argument("--kd", metavar="RAD_S_PER_M", type=cli.nonneg_float, help="PID Kd, rad per (m/s)")
    p.add_argument("--controller", choices=("pid", "place", "lqr", "mpc"),
                   help="pid: PID on the raw measurement; place: pole placement; lqr: constrained "
                        "LQR; mpc (servo mode only): a plan of tilt ramps at the arm's rate limit "
                        "(all three with a Kalman filter and latency compensation); default lqr, or pid when "
                        "--kp/--ki/--kd/--preset are given, place when --poles is")
    p.add_argument("--preset", choices=("paper",),
                   help="PID gains of the UR3e paper (Kp 1.4, Ki 0.13, Kd 3.7 in a fitted unit of "
                        "0.068 rad/m); replaces --kp/--ki/--kd")
    p.add_argument("--poles", metavar="P1,P2", type=cli.pair_poles,
                   help="closed-loop poles per axis for --controller place, in 1/s (e.g. -3,-4)")
    p.add_argument("--mode", choices=("move", "servo"), help="arm streaming: 3 Hz moves or high-rate servo")
    p.add_argument("--rate-hz", metavar="HZ", type=cli.positive_float,
                   help="rate of new tilt targets (move mode; default 3) or of servo streaming (servo mode)")


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    o: dict[str, Any] = {}
    if args.duration is not None:
        o["sim.duration_s"] = args.duration
    if args.seed is not None:
        o["sim.seed"] = args.seed
    if args.start is not None:
        o["sim.start_mm"] = list(args.start)
    if getattr(args, "latency", None) is not None:
        from urbop.control.latency import read_latency_file
        o["camera.latency_s"], o["actuator.latency_s"] = read_latency_file(args.latency)
    for flag, key in (("kp", "kp_rad_per_m"), ("ki", "ki_rad_per_m_s"), ("kd", "kd_rad_s_per_m")):
        if getattr(args, flag) is not None:
            o[f"control.{key}"] = getattr(args, flag)
    gains_given = [f"--{f}" for f in ("kp", "ki", "kd") if getattr(args, f) is not None]
    if getattr(args, "preset", None) is not None:
        gains_given.append(f"--preset {args.preset}")
    if args.controller is not None and args.controller != "pid" and gains_given:
        # PID gains would be silently ignored by the place/LQR controllers.
        raise ConfigError(f"{', '.join(gains_given)} set{'s' if len(gains_given) == 1 else ''} PID gains, "
                          f"but --controller {args.controller} has none (drop them, or use --controller pid)")
    if args.controller is not None:
        o["control.controller"] = args.controller
    elif getattr(args, "preset", None) is not None or any(getattr(args, f) is not None for f in ("kp", "ki", "kd")):
        o["control.controller"] = "pid"       # PID gains on the command line mean a PID
    elif getattr(args, "poles", None) is not None:
        o["control.controller"] = "place"     # poles mean pole placement
    preset = getattr(args, "preset", None)
    if preset is not None:
        given = [f"--{f}" for f in ("kp", "ki", "kd") if getattr(args, f) is not None]
        if given:
            raise ConfigError(f"--preset {preset} sets the PID gains; it cannot be combined with {', '.join(given)}")
        o["control.pid_preset"] = preset
    poles = getattr(args, "poles", None)
    if poles is not None:
        o["control.place_poles_per_s"] = list(poles)
    if args.mode is not None:
        o["actuator.mode"] = args.mode
    if args.rate_hz is not None:
        mode = args.mode
        key = "actuator.servo_rate_hz" if mode == "servo" else "actuator.rate_hz"
        o[key] = args.rate_hz
    if getattr(args, "no_render", False):
        o["sim.render"] = False
    if getattr(args, "record_video", None) is not None:
        o[f"record.{args.record_video_key}"] = args.record_video
    return o


def default_out(kind: str) -> Path:
    return Path("out") / f"{kind}-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"


def check_outputs(out: Path, produces, args: argparse.Namespace, *, record: Path | None = None,
                  command: str = "") -> None:
    """The --out folder and the --record folder, checked before any work starts (one line each
    for a file, an unwritable place, earlier results without --overwrite, a record in --out)."""
    from urbop.outdir import check_out_dir, prepare_out_dir

    if record is not None:
        from urbop.record.writer import check_record_folder
        check_record_folder(record, out)
    prepare_out_dir(out, produces, overwrite=getattr(args, "overwrite", False), command=command)
    if record is not None:
        check_out_dir(record, flag="--record")


def add_view_flags(p: argparse.ArgumentParser, what: str = "the run") -> None:
    """--view [PORT] and --view-host ADDR (the live view in the browser, urbop[view])."""
    from urbop.view.server import view_port

    p.add_argument("--view", metavar="PORT", nargs="?", const=0, default=None, type=view_port,
                   help=f"watch {what} in a browser: serve the live view on 127.0.0.1:PORT (0 or no PORT: a free "
                        "port; the URL is printed). Needs pip install 'urbop[view]'")
    p.add_argument("--view-host", metavar="ADDR", default=None,
                   help="loopback address for --view (127.x.y.z or ::1; default 127.0.0.1)")


def start_view(args: argparse.Namespace, kind: str, meta: dict[str, Any], *, command: str, can_stop: bool = True):
    """Start the live view of --view (before any robot work: a port in use is one line and exit
    2), print its URL; returns ``(feed, server)``, or ``(None, None)`` without --view, when the
    loops do no view work at all. With ``can_stop``, the page's STOP button ends the command
    through the same path as Ctrl-C: SIGINT to the main thread."""
    view = getattr(args, "view", None)
    host = getattr(args, "view_host", None)
    if view is None:
        if host is not None:
            raise ConfigError("--view-host sets where --view serves: add --view [PORT], or drop --view-host")
        return None, None
    from urbop.view.feed import ViewFeed
    from urbop.view.server import check_view_host, make_view_server

    server = make_view_server(ViewFeed(kind, meta), check_view_host(host) if host is not None else "127.0.0.1", view)
    if can_stop:
        server.feed.allow_stop(_interrupt_main)
    url = server.start()
    import sys
    sys.stdout.write(f"{command}: live view at {url}" + (" (STOP on the page ends it as Ctrl-C does)"
                                                        if can_stop else "") + "\n")
    sys.stdout.flush()
    return server.feed, server


def _interrupt_main() -> None:
    """What Ctrl-C does: SIGINT delivered to the main thread (its handler raises
    KeyboardInterrupt there, waking it from a sleep or a blocking read)."""
    import signal
    import threading

    signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)


def close_view(feed, server, outcome: str | None = None, ok: bool = False) -> None:
    """Tell the page how it ended (if nobody did yet) and stop the server."""
    if server is None:
        return
    if feed.outcome is None:
        import sys
        exc = sys.exc_info()[1]
        text = outcome or ("interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt)
                           else f"ended with an error: {exc}" if exc is not None else "ended")
        feed.finish(text, ok)
    server.close()
