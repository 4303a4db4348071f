"""``mock-fcu`` with a link port already taken (issue 15, third bullet, the mock side): the
error names the link, the port, the option and the process holding the port (pid, command),
as ``ss -lunp`` would; exit 2, nothing else started."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

from mock_fcu.ports import udp_port_holders
from mock_fcu.testing import free_udp_port


def _mock(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mock_fcu", *args, "--duration", "1"],
                          capture_output=True, text=True, timeout=60)


def test_port_clash_names_the_port_and_the_process_holding_it():
    """Before: ``mock-fcu: cannot open the links: [Errno 98] Address already in use``."""
    holder = subprocess.Popen([sys.executable, "-c",
                               "import socket, sys, time\n"
                               "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
                               "s.bind(('127.0.0.1', 0)); print(s.getsockname()[1], flush=True)\n"
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        port = int(holder.stdout.readline())
        (pid, cmd), = udp_port_holders(port)
        assert pid == holder.pid and cmd.startswith(f"{sys.executable} -c import socket, sys, time s = socket"), cmd
        assert len(cmd) <= 120 and cmd.endswith("..."), cmd  # one line, cut
        r = _mock("--api-port", str(free_udp_port()), "--gcs-port", str(free_udp_port()),
                  "--api-local-port", str(port), "--gcs-local-port", "0")
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr
        line = lines[0]
        assert line.startswith(f"mock-fcu: cannot open the links: api link: cannot bind UDP 127.0.0.1:{port} "
                               "(--api-local-port): Address already in use; held by "
                               f"pid {holder.pid} ({sys.executable} -c import socket"), line
        assert line.endswith("; choose another --api-local-port or stop that process"), line
    finally:
        holder.kill()
        holder.wait()


def test_gcs_port_clash_names_this_process_and_frees_the_api_port():
    """The GCS link's port held by this test process itself (a MockFCU built in process):
    the error names this pid, and the API port bound before it is released at once."""
    import pytest

    from mock_fcu.server import Config, LinkBindError, MockFCU

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    api_local = free_udp_port()
    try:
        with pytest.raises(LinkBindError) as e:
            MockFCU(Config(api_port=free_udp_port(), gcs_port=free_udp_port(), api_local_port=api_local,
                           gcs_local_port=port))
        assert str(e.value).startswith(f"gcs link: cannot bind UDP 127.0.0.1:{port} (--gcs-local-port): "
                                       f"Address already in use; held by pid {os.getpid()} ("), str(e.value)
        t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t.bind(("127.0.0.1", api_local))  # free again
        t.close()
    finally:
        s.close()


def test_holders_of_a_free_port_and_without_proc(tmp_path):
    port = free_udp_port()
    assert udp_port_holders(port) == []
    assert udp_port_holders(port, proc=str(tmp_path)) == []  # no /proc: nothing, no error
