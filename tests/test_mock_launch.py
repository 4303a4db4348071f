"""The one mock launcher (issue 17): :class:`mock_fcu.launch.MockLauncher`, which ``offboard fly
--mock`` (:class:`offboard.commands.fly.MockFCU`) and the tests (:func:`mock_fcu.testing.start_mock`)
start the mock by; its refusals in each caller's shape."""

from __future__ import annotations

import os
import sys

import pytest

from mock_fcu.launch import MockLauncher, MockStartError
from mock_fcu.testing import free_udp_port, running_mock, start_mock
from offboard.cli import CommandError
from offboard.commands.fly import MockFCU
from offboard.flight.config import load_flight

from _shared import REPO


def test_the_command_line_is_built_around_the_ports_given(tmp_path):
    m = MockLauncher(40001, 40002, tmp_path, ["--speed", "2"], ["--seed", "3"])
    assert m.command() == [sys.executable, "-m", "mock_fcu", "--api-port", "40001", "--api-local-port", "0",
                           "--gcs-local-port", "0", "--gcs-port", "40002", "--ready-file", str(tmp_path / "ready.json"),
                           "--stats-file", str(tmp_path / "stats.json"), "--speed", "2",
                           "--parent-pid", str(os.getpid()), "--seed", "3"]
    assert "--parent-pid" not in MockLauncher(1, 2, tmp_path, parent_pid=False).command()


def test_fly_and_the_tests_launch_the_mock_by_it(tmp_path):
    cfg = load_flight(REPO / "flights" / "yaw30.toml", {"lockstep": True}, load_airframe=False)
    fly = MockFCU(cfg, 40001, tmp_path, extra_args=["--lockstep-spin", "0.1"])
    assert isinstance(fly, MockLauncher) and fly.new_session
    argv = fly.command()
    assert argv[:argv.index("--speed")] == MockLauncher(40001, fly.gcs_port, tmp_path, ready_name="mock_ready.json",
                                                       stats_name="mock_stats.json").command()[:-2]
    assert argv[-4:] == ["--parent-pid", str(os.getpid()), "--lockstep-spin", "0.1"]
    assert "--lockstep" in argv and fly.log_path == tmp_path / "mock.log"
    with running_mock() as mock:
        assert isinstance(mock.launcher, MockLauncher) and mock.proc is mock.launcher.proc
        assert mock.api_local_port > 0 and mock.proc.poll() is None
    assert mock.proc.returncode is not None


def test_a_mock_that_exits_before_it_is_ready_is_one_error_in_each_callers_shape(tmp_path):
    m = MockLauncher(free_udp_port(), free_udp_port(), tmp_path, ["--no-such-option"], log_name="mock.log")
    with pytest.raises(MockStartError) as e:
        m.start(20.0)
    assert e.value.exited and "exited with code 2" in str(e.value) and "--no-such-option" in str(e.value)
    cfg = load_flight(REPO / "flights" / "yaw30.toml", load_airframe=False)
    fly = MockFCU(cfg, free_udp_port(), tmp_path / "fly", extra_args=["--no-such-option"])
    with pytest.raises(CommandError, match="the mock FCU exited with code 2: .*unrecognized arguments"):
        fly.start(20.0)
    with pytest.raises(RuntimeError, match="exited with code 2"):
        start_mock("--no-such-option")


def test_a_mock_not_ready_in_time_is_stopped(tmp_path):
    m = MockLauncher(free_udp_port(), free_udp_port(), tmp_path, log_name="mock.log")
    with pytest.raises(MockStartError) as e:
        m.start(0.0)
    assert not e.value.exited and "did not get ready within 0 s" in str(e.value)
    assert m.proc is not None and m.proc.poll() is not None
    assert m.stop() == m.proc.returncode  # idempotent
