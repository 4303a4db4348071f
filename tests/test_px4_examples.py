"""px4 tier: MAVSDK's upstream offboard, goto and telemetry examples against genuine PX4 SITL
(issue 14), through the native binding and the gRPC client.

Each test boots PX4 SITL SIH with SIH's own estimator (the PX4 a new user meets after ``make
px4_sitl sihsim_quadx``: :func:`test_px4_third_party.start_px4_gps`) as instance
``PX4_SITL_INSTANCE``, runs the same ``example_*`` calls as the normal tier runs against the
mock (tests/test_third_party_mavsdk.py, tests/test_third_party_grpc.py) and asserts the same
``check_*`` (:data:`PX4_OFFBOARD`); where PX4 differs from the mock the tolerance is stated. What was seen is in
docs/px4_sitl.md (the item on MAVSDK's examples). Skipped without ``PX4_SITL_DIR``; the gRPC
test also without ``mavsdk-grpc``. The whole file: 6 PX4 boots, about 7 min.

    PX4_SITL_DIR=.../build/px4_sitl_default PX4_SITL_INSTANCE=4 \\
        .venv/bin/python -m pytest -q -s -m px4 tests/test_px4_examples.py
"""

from __future__ import annotations

from functools import partial

import pytest
from test_px4_third_party import start_px4_gps
from test_third_party_mavsdk import (
    check_offboard_position_ned,
    check_offboard_velocity_body,
    check_offboard_velocity_ned,
    check_rolls,
    drone_at,
    example_goto,
    example_offboard_attitude,
    example_offboard_position_ned,
    example_offboard_velocity_body,
    example_offboard_velocity_ned,
)

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401  (fixtures)


@pytest.fixture
def px4(px4_dir, px4_instance, tmp_path):  # noqa: F811
    """A fresh PX4 SITL (SIH's GPS estimator); MAVSDK listens on its onboard link's port."""
    with start_px4_gps(px4_dir, px4_instance, tmp_path) as p:
        yield p


@px4_tier
async def test_px4_native_example_offboard_attitude(px4):
    async with drone_at(px4.api_port) as d:
        out = await example_offboard_attitude(d)
    print("PX4 native offboard_attitude:", out)
    assert out["offboard"] and out["hold_after_stop"]
    check_rolls(out["roll"])


#: (example, its PX4 SITL check): the mock's check with PX4's tolerances as measured
PX4_OFFBOARD = [
    # EKF2 on SIH's GPS: 0.45-0.61 m off at the end of the first 10 s (the mock: 0.06 m)
    pytest.param(example_offboard_position_ned, partial(check_offboard_position_ned, tol=0.8), id="position_ned"),
    # PX4 SITL followed the climb and the first 2 m/s step as the mock does, then (5 runs of 6,
    # from the 3rd, 4th or 5th step on, 0.6-1.4 m up by EKF2 at the start) no longer followed the
    # horizontal setpoints (the sixth flew all as the mock): docs/px4_sitl.md, the MAVSDK
    # examples section; not in the mock
    pytest.param(example_offboard_velocity_ned, partial(check_offboard_velocity_ned, steps=2), id="velocity_ned"),
    # the climb turning (-0.70 m/s after 5 s, the mock -0.78: the smooth takeoff), the turn back
    # and the stop as on the mock; then PX4 SITL did not fly the forward 5 m/s circle (0.05-0.34
    # m/s after 15 s, 0.1-0.7 m up; 5 runs of 5), flew the sideways one in 2 of 5: docs/px4_sitl.md
    pytest.param(example_offboard_velocity_body, partial(check_offboard_velocity_body, steps=3, climb_tol=0.4),
                 id="velocity_body"),
]


@px4_tier
@pytest.mark.parametrize("example, check", PX4_OFFBOARD)
async def test_px4_native_example_offboard(px4, example, check):
    async with drone_at(px4.api_port) as d:
        out = await example(d)
    print(f"PX4 native {example.__name__}:", out)
    check(out)


@px4_tier
async def test_px4_native_example_goto(px4):
    """PX4 main (02e73e3b) refuses MAVSDK v4's goto_location: mavlink_receiver.cpp answers a
    COMMAND_INT whose frame is not MAV_FRAME_GLOBAL_INT with UNSUPPORTED_MAV_FRAME ("frame
    invalid for command 192", since PX4 8a8496d, #26408, Feb 2026), which MAVSDK 4.1 reports as
    UNKNOWN. The mock accepts it, as PX4 releases up to v1.16 (it reports v1.14) do."""
    from mavsdk.asyncio.plugins.action import ActionError

    async with drone_at(px4.api_port) as d:
        with pytest.raises(ActionError, match="UNKNOWN; origin: goto_location"):
            await example_goto(d)


@px4_tier
async def test_px4_grpc_examples_telemetry_version_params_takeoff_and_land(px4):
    """The gRPC client's telemetry, firmware_version and all_params calls, then
    takeoff_and_land, on one PX4 boot (the first three do not fly)."""
    grpc = pytest.importorskip("test_third_party_grpc")
    if grpc.mavsdk_grpc is None:
        pytest.skip(grpc.GRPC_SKIP)
    async with grpc.grpc_drone_at(px4.api_port) as d:
        tel = await grpc.grpc_example_telemetry(d)
        v, ints, floats = await grpc.grpc_example_version_and_params(d)
        out = await grpc.grpc_example_takeoff_and_land(d)
    print("PX4 gRPC telemetry:", {k: getattr(x, "__dict__", x) for k, x in tel.items()})
    print("PX4 gRPC version", v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch, len(ints), len(floats))
    print("PX4 gRPC takeoff_and_land:", out)
    grpc.check_telemetry(tel)
    assert len(ints) + len(floats) > 800
    # EKF2's baro height wanders: seen 2.42 / 0.52 / 1.45 m after the 10 s and 0.78 / -1.13 / -1.21 m
    # landed: docs/px4_sitl.md
    grpc.check_takeoff_and_land(out, end_alt=1.5, alt_tol=2.1)
