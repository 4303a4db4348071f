"""px4 tier: the third-party client scripts of test_third_party.py against genuine PX4 SITL.

Each test starts PX4 SITL (SIH, the ANT-X mapped as ``offboard fly --px4-sitl`` does) as
instance ``PX4_SITL_INSTANCE`` (engineer D's: 9; its onboard link sends to
127.0.0.1:14549), runs the same ``script_*`` function as the normal tier runs against the
mock, asserts the same ``check_*`` and stops PX4. Skipped without ``PX4_SITL_DIR``.

    PX4_SITL_DIR=.../build/px4_sitl_default PX4_SITL_INSTANCE=9 \\
        .venv/bin/python -m pytest -q -m px4 tests/test_px4_third_party.py
"""

from __future__ import annotations

import pytest

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401  (fixtures)
from _px4 import SKIP_REASON, px4_build_dir
from test_third_party import (PX4_CAPABILITIES, Peer, check_param_list, check_param_types,
                              check_return, check_takeoff_below_current_altitude, script_capabilities, script_fence_upload,
                              script_param_list, script_param_types, script_return,
                              script_takeoff_below_current_altitude)


@pytest.fixture(scope="module")
def px4_idle(tmp_path_factory):
    """One PX4 SITL for the scripts that do not fly, and a client on its onboard link."""
    d = px4_build_dir()
    if d is None:
        pytest.skip(SKIP_REASON)
    import os
    n = int(os.environ.get("PX4_SITL_INSTANCE", "0"))
    with start_px4(d, n, tmp_path_factory.mktemp("px4")) as px4:
        peer = Peer(px4.api_port, host="0.0.0.0")
        try:
            peer.connect()
            assert peer.sysid == px4.target_system
            yield px4, peer
        finally:
            peer.close()


@pytest.fixture
def px4_peer(px4_dir, px4_instance, tmp_path):  # noqa: F811
    """A fresh PX4 SITL for a script that flies, and a client on its onboard link."""
    with start_px4(px4_dir, px4_instance, tmp_path) as px4:
        peer = Peer(px4.api_port, host="0.0.0.0")
        try:
            peer.connect()
            yield px4, peer
        finally:
            peer.close()


@px4_tier
def test_px4_param_set_of_the_wrong_type(px4_idle):
    _, peer = px4_idle
    check_param_types(script_param_types(peer))


@px4_tier
def test_px4_capabilities_and_fence_upload(px4_idle):
    _, peer = px4_idle
    assert script_capabilities(peer) == PX4_CAPABILITIES
    assert script_fence_upload(peer) == -100  # PX4 stores fences: it asks for item 0


@px4_tier
def test_px4_parameters_clients_read_on_connect(px4_idle):
    _, peer = px4_idle
    out = script_param_list(peer)
    check_param_list(out)
    assert out["count"] > 800


@px4_tier
def test_px4_takeoff_below_the_current_altitude(px4_peer):
    _, peer = px4_peer
    out = script_takeoff_below_current_altitude(peer)
    print("PX4 takeoff below:", out)
    check_takeoff_below_current_altitude(out)


@px4_tier
@pytest.mark.parametrize("trigger", ["command", "mode", "offboard_loss"])
def test_px4_return(px4_peer, trigger):
    _, peer = px4_peer
    out = script_return(peer, trigger)
    print("PX4 return:", out)
    check_return(out)
