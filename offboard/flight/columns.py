"""The columns of a flight log's ``timeseries.csv`` (DESIGN.md "Logs").

Written by :class:`~offboard.flight.log.FlightLog` and read back by :mod:`offboard.flight.export`
and :mod:`offboard.flight.ulog`: the one list both ends import (standard library only), so the
writer and the reader do not import each other.
"""

from __future__ import annotations

__all__ = ["DESIGN_COLUMNS", "EXTRA_COLUMNS", "COLUMNS", "STRING_COLUMNS"]

#: Columns every log and CSV export starts with, in this order (DESIGN.md "Logs"). SI units,
#: NED/FRD; angles rad; ``roll_d pitch_d yaw_d`` = Euler angles of the unfiltered ``R_d``;
#: ``p_d q_d r_d`` = the commanded ``w_v``; ``thrust`` = collective 0..1; ``motor1..4`` = rotor
#: thrust as a fraction of ``T_max`` (NaN without motor telemetry); ``mode`` = flight mode name.
DESIGN_COLUMNS: tuple[str, ...] = (
    "t", "x", "y", "z", "vx", "vy", "vz", "x_d", "y_d", "z_d", "qw", "qx", "qy", "qz",
    "roll", "pitch", "yaw", "roll_d", "pitch_d", "yaw_d", "p", "q", "r", "p_d", "q_d", "r_d",
    "thrust", "motor1", "motor2", "motor3", "motor4", "mode",
)

#: Extra columns after the DESIGN ones: ``phase`` (runner state), ``yaw_sp`` (the trajectory's
#: yaw_d, rad, not wrapped), ``att_err`` (index (5.3)), ``thrust_N`` (T_c, N), ``tau_x..z``
#: (normalized torque, torque mode), ``state_age_ms`` (age of the newest telemetry sample),
#: ``step_us`` (compute time of the control step), ``exc_roll exc_pitch exc_yaw`` (the
#: ``[excitation]`` signal added at the step: rad/s on ``p_d q_d r_d`` in body-rate mode,
#: normalized torque on ``tau_x..z`` in torque mode; 0 on the other axes and outside the
#: signal's window in the EXPERIMENT phase, NaN in other phases and in a flight without one;
#: ``offboard identify``'s reference for the frequency response), ``motors_age_ms`` (how much
#: older ``motor1..4`` are than the row's state, in VEHICLE time, ms: the state's time minus the
#: rotor-output message's own ``time_usec``, PX4's ``actuator_outputs.timestamp``; a row's outputs
#: may be a sample older than its state, since they arrive after it: ``offboard identify`` lines
#: them up by it; NaN when the link does not give it).
EXTRA_COLUMNS: tuple[str, ...] = (
    "phase", "yaw_sp", "att_err", "thrust_N", "tau_x", "tau_y", "tau_z", "state_age_ms", "step_us",
    "exc_roll", "exc_pitch", "exc_yaw", "motors_age_ms",
)

COLUMNS: tuple[str, ...] = DESIGN_COLUMNS + EXTRA_COLUMNS

#: Columns holding text; every other column is a float.
STRING_COLUMNS = frozenset({"mode", "phase"})
