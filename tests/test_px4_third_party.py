"""px4 tier: the third-party client scripts of test_third_party.py against genuine PX4 SITL.

Each test starts PX4 SITL (SIH, the ANT-X mapped as ``offboard fly --px4-sitl`` does, with SIH's GPS
estimator: :func:`start_px4_gps`) as
instance ``PX4_SITL_INSTANCE`` (its onboard link sends to 127.0.0.1:14540+N, 14549 for every
instance above 9: one PX4 at a time), runs the same ``script_*`` function as the normal tier
runs against the mock (test_third_party.py, test_mock_streams.py), asserts the same
``check_*`` and stops PX4. Skipped without ``PX4_SITL_DIR``. The whole file: 11 PX4 boots,
about 8 min.

    PX4_SITL_DIR=.../build/px4_sitl_default PX4_SITL_INSTANCE=3 \\
        .venv/bin/python -m pytest -q -m px4 tests/test_px4_third_party.py
"""

from __future__ import annotations

import pytest
from test_third_party import (
    PX4_CAPABILITIES,
    Peer,
    check_param_list,
    check_param_types,
    check_return,
    check_takeoff_10m,
    check_takeoff_below_current_altitude,
    script_capabilities,
    script_fence_upload,
    script_param_list,
    script_param_types,
    script_return,
    script_takeoff_10m,
    script_takeoff_below_current_altitude,
)

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401  (fixtures)


def start_px4_gps(build_dir, instance: int, folder):
    """:func:`_px4.start_px4` with PX4 SITL SIH's own estimator set-up (``estimator="gps"``:
    EKF2 on SIH's GPS, baro and magnetometer), the PX4 a third-party client meets after
    ``make px4_sitl sihsim_quadx``; ``offboard fly --px4-sitl`` defaults to the mocap set-up
    since 4148edf, which changes the streams, the parameters and the AMSL altitude these
    scripts compare."""
    from _px4 import start_px4

    return start_px4(build_dir, instance, folder, estimator="gps")


@pytest.fixture
def px4_peer(px4_dir, px4_instance, tmp_path):  # noqa: F811
    """A fresh PX4 SITL (SIH's GPS estimator) for a script, and a client on its onboard link."""
    with start_px4_gps(px4_dir, px4_instance, tmp_path) as px4:
        peer = Peer(px4.api_port, host="0.0.0.0")
        try:
            peer.connect()
            yield px4, peer
        finally:
            peer.close()


@px4_tier
def test_px4_params_types_capabilities_fence_and_connect_list(px4_peer):
    """Three scripts on one PX4 boot (they do not fly): wrong-type PARAM_SET, capabilities and
    a fence upload, the parameter list clients read on connect."""
    _, peer = px4_peer
    check_param_types(script_param_types(peer))
    assert script_capabilities(peer) == PX4_CAPABILITIES
    assert script_fence_upload(peer) == -100  # PX4 stores fences: it asks for item 0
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


@px4_tier
def test_px4_takeoff_to_10m(px4_peer):
    _, peer = px4_peer
    out = script_takeoff_10m(peer)
    print("PX4 takeoff 10 m:", out)
    check_takeoff_10m(out)


@px4_tier
async def test_px4_mavsdk_examples_takeoff_and_land_version_params(px4_peer):
    """The native MAVSDK v4 examples takeoff_and_land, firmware_version and all_params against
    PX4 SITL (the calls of test_third_party_mavsdk.py): the altitudes the mock now answers
    (2.5 / 30 m) are PX4 SITL's; PX4's parameter types match the mock's for the names both have."""
    from test_third_party_mavsdk import drone_at, example_takeoff_and_land, example_version_and_params

    from mock_fcu.params import MAV_PARAM_TYPE_INT32, ParamStore, default_param_defs
    from offboard.vehicles.airframe import load_airframe

    px4, peer = px4_peer
    peer.close()  # MAVSDK listens on the same port
    async with drone_at(px4.api_port) as d:
        v, ints, floats = await example_version_and_params(d)
        print("PX4 version", v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch, len(ints), len(floats))
        assert len(ints) + len(floats) > 800
        store = ParamStore(default_param_defs(load_airframe()))
        common = [n for n in store.names if n in ints or n in floats]
        wrong = [n for n in common if (n in ints) != (store.mav_type(n) == MAV_PARAM_TYPE_INT32)]
        assert not wrong, wrong
        missing = [n for n in store.names if n not in common and not n.startswith("SIM_")]
        print("mock parameters PX4 SITL does not have:", missing)
        # EKF2's baro height drifts on SIH: 0.2-1.02 m seen at the end, 1.33 m with the machine at load 5
        await example_takeoff_and_land(d, end_alt=1.5)


@px4_tier
def test_px4_offboard_position_step_and_descent(px4_peer):
    """Issue 14 (6): the offboard 5 m step and the step to the ground of test_third_party.py
    against PX4 SITL; the same check, the error after 10 s and the final height within
    EKF2's wander (0.5 m, 1.2 m: its baro height drifts up to 1 m, docs/px4_sitl.md)."""
    from test_third_party import check_position_step, script_position_step

    _, peer = px4_peer
    out = script_position_step(peer)
    print("PX4 position step:", out)
    # PX4's peak by EKF2's GPS estimate: 0.25-0.49 m past the step quiet, 0.65 m with the machine at load 5
    check_position_step(out, err_10s=0.5, end_height=1.2, overshoot=0.75)


@px4_tier
def test_px4_onboard_streams_and_replies(px4_peer):
    """Issue 14 (7): the stream set and rates of PX4 SITL's onboard link and its answers to
    FLIGHT_INFORMATION, set_rate of RC_CHANNELS / SCALED_IMU / RAW_IMU and LOG_REQUEST_LIST,
    with the script and the check the mock passes (tests/test_mock_streams.py)."""
    from test_mock_streams import check_streams, script_streams

    _, peer = px4_peer
    out = script_streams(peer)
    print("PX4 streams:", {k: round(v, 2) for k, v in sorted(out["rates"].items())})
    check_streams(out)


@px4_tier
async def test_px4_mavsdk_streams_flight_information_pressure_distance_and_set_rates(px4_peer):
    """Issue 14 (7): the MAVSDK v4 calls of test_third_party_mavsdk.example_streams against
    PX4 SITL, with the same check."""
    from test_third_party_mavsdk import check_example_streams, drone_at, example_streams

    px4, peer = px4_peer
    peer.close()  # MAVSDK listens on the same port
    async with drone_at(px4.api_port) as d:
        out = await example_streams(d)
    print("PX4 MAVSDK streams:", out)
    check_example_streams(out)


@px4_tier
def test_px4_offboard_takeoff_from_the_ground(px4_peer):
    """Issue 14 (6): test_third_party.script_offboard_takeoff against PX4 SITL, same check."""
    from test_third_party import check_offboard_takeoff, script_offboard_takeoff

    _, peer = px4_peer
    out = script_offboard_takeoff(peer)
    print("PX4 offboard takeoff:", out)
    check_offboard_takeoff(out)
