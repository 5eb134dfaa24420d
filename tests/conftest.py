"""Shared fixtures: a small, fast camera configuration, a way to run the CLI as a user does, the
real footage (never silently missing in CI), and the ``hardware`` and ``realtime`` markers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings as hypothesis_settings

from urbop.config import Config, load_config

# Property tests: in CI the same examples every run (derandomized, seeded by each test's name), so
# that a landing never fails on a case a random draw found that day; at a desk a fresh draw each
# run, to go on finding them (a found case becomes an @example).
hypothesis_settings.register_profile("ci", derandomize=True, database=None)

SRC = Path(__file__).resolve().parents[1] / "src"
ROOT = SRC.parent

pytest_plugins = ["pytester"]    # tests/test_conftest.py runs the markers on small inner suites


def small_camera_overrides(scale: int = 3) -> dict:
    """The default rig at 1/scale resolution (same field of view)."""
    return {"camera.width_px": 1920 // scale, "camera.height_px": 1080 // scale,
            "camera.fx_px": 1400.0 / scale, "camera.fy_px": 1400.0 / scale}


@pytest.fixture
def small_cfg() -> Config:
    return load_config(overrides=small_camera_overrides())


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "urbop", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout)


def run_cli_with_hook(target: str, hook: str, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """``urbop ARGS`` in a child Python in which the function ``target`` ("package.module.name",
    looked up by the command when it gets there) first runs the statements ``hook`` (``os`` and
    ``signal`` imported), then itself: a signal sent or an error raised there lands in that
    window of the command every time."""
    import textwrap

    mod, name = target.rsplit(".", 1)
    code = (f"import os, signal, sys\nimport {mod} as m\norig = m.{name}\n"
            "def hooked(*a, **k):\n" + textwrap.indent(hook.strip(), "    ") + "\n    return orig(*a, **k)\n"
            f"m.{name} = hooked\nfrom urbop.cli import main\nsys.exit(main({list(args)!r}))\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=timeout,
                          stdin=subprocess.DEVNULL)


@pytest.fixture
def cli():
    return run_cli


# -- real footage ----------------------------------------------------------------------------
def footage_candidates() -> list[Path]:
    """Where the real footage may be: $URBOP_FOOTAGE, else ../shared/footage beside the checkout
    (main, CI), else two levels up (a worktree in wt/NAME)."""
    if os.environ.get("URBOP_FOOTAGE"):
        return [Path(os.environ["URBOP_FOOTAGE"])]
    return [ROOT.parent / "shared" / "footage", ROOT.parents[1] / "shared" / "footage"]


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


if in_ci():
    hypothesis_settings.load_profile("ci")


def find_footage() -> Path | None:
    return next((p for p in footage_candidates() if (p / "giusenso_green_test2.mp4").is_file()), None)


FOOTAGE_SKIPS: list[str] = []


@pytest.fixture
def footage(request) -> Path:
    """The real footage folder. Missing: a failure in CI (CI=true; CI has it), a skip naming
    where it was looked for elsewhere (listed again at the end of the run)."""
    found = find_footage()
    if found is None:
        where = " or ".join(str(p) for p in footage_candidates())
        why = (f"real footage not found (looked in {where}; it is github.com/giusenso/Ball-Balancing-PID-System "
               f"ball_tracker/samples plus our labels, see README 'Tests and CI'; set URBOP_FOOTAGE=DIR)")
        if in_ci():
            pytest.fail(f"CI=true but {why}", pytrace=False)
        FOOTAGE_SKIPS.append(request.node.nodeid)
        pytest.skip(why)
    return found


# -- markers ---------------------------------------------------------------------------------
def pytest_collection_modifyitems(config, items):
    """``hardware`` tests need a real UR3e or camera: skipped unless URBOP_HARDWARE=1."""
    if os.environ.get("URBOP_HARDWARE") == "1":
        return
    skip = pytest.mark.skip(reason="needs a real UR3e or camera: set URBOP_HARDWARE=1 (and URBOP_ROBOT_IP)")
    for item in items:
        if item.get_closest_marker("hardware"):
            item.add_marker(skip)


def _load() -> str:
    try:
        one, five, _ = os.getloadavg()
    except OSError:
        return "load average unknown"
    return f"load average {one:.1f} (5 min {five:.1f}) on {os.cpu_count()} cores"


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    """A failed ``realtime`` test (wall-clock bounds) says how loaded the machine was."""
    if not item.get_closest_marker("realtime"):
        return (yield)
    before = _load()
    try:
        return (yield)
    except BaseException:
        item.add_report_section("call", "load", f"realtime test: before {before}; after {_load()}")
        raise


def pytest_terminal_summary(terminalreporter):
    if FOOTAGE_SKIPS:
        terminalreporter.section("REAL FOOTAGE MISSING", sep="!", yellow=True, bold=True)
        terminalreporter.write_line(f"{len(FOOTAGE_SKIPS)} tests on real footage were SKIPPED "
                                    f"(in CI they fail); see the skip reasons above:", yellow=True)
        for nodeid in FOOTAGE_SKIPS:
            terminalreporter.write_line(f"  {nodeid}", yellow=True)


def controller_log(vurc, n: int = 12) -> str:
    """The last ``n`` lines of a virtual controller's own log, for a failure message (a string:
    pytest shortens the repr of a long tuple, not a message)."""
    try:
        entries = vurc.faults.log()[-n:]
    except Exception as exc:  # noqa: BLE001 - a failure message must not fail
        return f"(controller log not available: {exc})"
    return "controller log:\n" + "\n".join(f"  {t:.3f} {text}" for t, text in entries)


def product_twin(**kw):
    """A virtual controller for an in-process live run, started as ``run --sim`` starts its own
    (SCHED_FIFO 30 where permitted, else normal priority). With the arm made by
    ``URRtdeArm.from_config`` (its client's relay thread at [robot] rt_priority) the run has the
    priorities a user's run has. A CI run with this twin and the arm's client both at normal
    priority (the loop and streamer threads raised) once saw the client send no watchdog kick
    for 0.5 s, and the twin stopped the program."""
    from urbop.sim.vurc.launcher import TWIN_RT_PRIORITY, VurcProcess

    return VurcProcess(host="auto", rt_priority=TWIN_RT_PRIORITY, rt_if_permitted=True, **kw)
