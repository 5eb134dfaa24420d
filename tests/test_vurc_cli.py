"""``urbop vurc`` as a user runs it, and the Python launcher."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from urbop.errors import RobotError
from urbop.sim.vurc import VurcProcess
from urbop.sim.vurc.launcher import fifo_permitted, free_host, ports_free


@pytest.mark.parametrize("host", ["192.168.1.5", "0.0.0.0", "::1", "example.com"])
def test_non_loopback_hosts_are_refused_in_one_line(cli, host):
    res = cli("vurc", "--host", host)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "loopback" in lines[0] and "Traceback" not in res.stderr


@pytest.mark.parametrize("args, expect", [
    (["--polyscope", "3.15.7"], "PolyScope 5 version"),
    (["--polyscope", "five"], "PolyScope 5 version"),
    (["--home-deg", "0,-90,90"], "six joint angles"),
    (["--fault-port", "30004"], "free TCP port"),
    (["--boundary-mm", "0,0,0,-1,1,1"], "each min < max"),
    (["--tcp-speed-limit", "-1"], "positive number"),
    (["--nice", "50"], "within -20..19"),
    (["--rt-priority", "100"], "within 1..99"),
    (["--polyscope", "5.11.1.0"], "BUILD > 0"),
    (["--rt-if-permitted"], "needs --rt-priority"),
])
def test_bad_flags_are_one_line_errors(cli, args, expect):
    res = cli("vurc", "--host", "127.0.0.1", *args)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and expect in res.stderr


def test_a_home_outside_the_boundary_is_refused(cli):
    res = cli("vurc", "--host", free_host(), "--home-deg", "0,90,0,0,0,0", timeout=20)   # flange below the table
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "outside the safety boundary" in res.stderr


def test_address_in_use_is_one_line_and_names_the_port(cli):
    with VurcProcess() as v:
        res = cli("vurc", "--host", v.host, timeout=30)
        assert res.returncode == 1
        assert res.stderr.strip().count("\n") == 0
        assert "address already in use" in res.stderr and v.host in res.stderr


def test_cli_runs_until_sigterm_and_prints_a_ready_line(tmp_path):
    host = free_host()
    env = dict(os.environ, PYTHONPATH=os.path.join(os.path.dirname(__file__), "..", "src"))
    proc = subprocess.Popen([sys.executable, "-m", "urbop", "vurc", "--host", host], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert line.startswith("urbop vurc: UR3e virtual controller, PolyScope 5.11.1.108318, on " + host)
        assert not ports_free(host)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert ports_free(host)


def test_launcher_stops_the_process_and_frees_the_ports():
    v = VurcProcess()
    v.start()
    pid, host = v.pid, v.host
    assert v.running() and not ports_free(host)
    assert v.stop() == 0
    assert not v.running() and v.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert ports_free(host)


def test_a_twin_that_asks_for_sched_fifo_where_permitted_says_what_it_got():
    """run --sim and sweep --sim start their controller so; it starts either way."""
    expected = "SCHED_FIFO 10" if fifo_permitted() else "normal (SCHED_FIFO not permitted)"
    with VurcProcess(rt_priority=10, rt_if_permitted=True) as v:
        assert v.scheduling == expected
        with open(f"/proc/{v.pid}/stat") as fh:
            policy = int(fh.read().rsplit(")", 1)[1].split()[38])     # field 41: policy
        assert policy == (1 if expected.startswith("SCHED_FIFO") else 0)
    with VurcProcess() as v:
        assert v.scheduling == "normal"


def test_launcher_reports_a_child_that_dies_at_start():
    with VurcProcess() as v:
        clash = VurcProcess(host=v.host)
        with pytest.raises(RobotError, match="address already in use"):
            clash.start()
        assert not clash.running()


def test_launcher_refuses_a_non_loopback_host():
    with pytest.raises(ValueError, match="loopback"):
        VurcProcess(host="10.0.0.1")


def test_several_servers_run_in_parallel_on_their_own_addresses():
    servers = [VurcProcess().start() for _ in range(3)]
    try:
        hosts = {s.host for s in servers}
        assert len(hosts) == 3
        for s in servers:
            assert s.faults.state()["robot_mode_name"] == "RUNNING"
        servers[0].faults.home([0.1, -1.5, 1.5, -1.6, -1.57, 0.0])
        assert servers[1].faults.state()["actual_q"][0] == 0.0
    finally:
        for s in servers:
            s.stop()


def test_a_server_started_by_the_launcher_exits_when_its_parent_dies():
    code = ("import sys, time; sys.path.insert(0, sys.argv[1]);"
            "from urbop.sim.vurc import VurcProcess; v = VurcProcess().start();"
            "print(v.pid, v.host, flush=True); time.sleep(60)")
    src = os.path.join(os.path.dirname(__file__), "..", "src")
    parent = subprocess.Popen([sys.executable, "-c", code, src], stdout=subprocess.PIPE, text=True)
    try:
        pid, host = parent.stdout.readline().split()
        parent.kill()                              # no clean-up runs in the parent
        parent.wait()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            os.kill(int(pid), signal.SIGKILL)
            pytest.fail("the server outlived its parent")
        assert ports_free(host)
    finally:
        if parent.poll() is None:
            parent.kill()
