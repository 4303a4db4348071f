"""Flight files (TOML): the key table, parsing, validation and the file as flown.

A flight file describes one experiment of chapter 6: the airframe, the MAVLink link, the
control law and its gains, the trajectory, the safety envelope and the mock FCU's settings.
Every key is declared once, in :data:`KEYS` (type, default, unit, range, meaning, whether it is
written back); the same table drives the tables a file may hold (:data:`SECTIONS`), the reading
and validation (:meth:`_Reader.section`: a table's keys by leaf, the keyword arguments of its
dataclass, :func:`section_classes`), the file as flown (:meth:`FlightConfig.to_dict`, by
:func:`_written`), the override options (:func:`add_override_arguments`), ``offboard fly
--help`` / ``offboard check`` (:func:`keys_text`), ``docs/flight_schema.md``
(:func:`keys_markdown`) and the digest :meth:`FlightConfig.summary` (:data:`DIGEST` places the
keys; one it does not place is shown after its lines).

:func:`load_flight` reads a file, applies the command-line overrides
(:data:`OVERRIDES`: ``--law``, ``--feedforward``, ``--transport``, ``--saturation``,
``--gains``, ``--url``, ``--seed``, ``--speed``, ``--lockstep``, ``--integrator``) *before* validating, and
returns a frozen :class:`FlightConfig`. A refused file raises :class:`FlightFileError`, whose
``str`` is one line, ``"FILE: KEY: REASON"``: a missing key, a wrong type, a value out of
range, an unknown key (a typo is never ignored), an unknown law, a ``K_r`` violating
Proposition 2.2 strictly, both or neither of ``K_r`` / ``K_bar``, a missing or malformed gains
file, an airframe that cannot be loaded, a bad link URL.
:meth:`FlightConfig.to_toml` writes the file as flown (every key resolved, overrides and gains
file applied), which :func:`load_flight` reads back to the same configuration.

What this module shares with the other user files (issue 17: one of each): the file is read by
:func:`offboard.files.userfile.load_toml` and written by :func:`offboard.files.userfile.dump_toml`, its
error is a :class:`offboard.files.userfile.KeyedFileError`, the URL grammar is
:func:`offboard.link.linkurl.parse_url` and a gains file is checked by
:func:`offboard.files.gainsfile.check_gains` (the rules of ``offboard tune``'s reader).

Units are SI; angles are rad inside, degrees only in keys ending ``_deg`` (DESIGN.md).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
from bisect import bisect_left
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from offboard.files.gainsfile import check_gains
from offboard.files.userfile import KeyedFileError, dump_toml, load_toml, toml_value
from offboard.link.linkurl import LinkUrl, parse_url

__all__ = [
    "REQUIRED",
    "Key",
    "KEYS",
    "SECTIONS",
    "OVERRIDES",
    "LAWS",
    "FlightFileError",
    "LinkUrl",
    "parse_url",
    "FlightSection",
    "LinkConfig",
    "CommandFilterConfig",
    "HierarchicalConfig",
    "GeodesicConfig",
    "InnerConfig",
    "PositionConfig",
    "ControlConfig",
    "StepConfig",
    "CircleConfig",
    "WaypointConfig",
    "LemniscateConfig",
    "CsvConfig",
    "TrajectoryConfig",
    "SafetyConfig",
    "MockConfig",
    "ExcitationConfig",
    "FlightConfig",
    "load_flight",
    "flight_from_dict",
    "load_gains",
    "read_gains_file",
    "add_override_arguments",
    "override_help",
    "overrides_from_args",
    "keys_text",
    "keys_markdown",
    "section_classes",
    "to_toml",
]


# ----------------------------------------------------------------------------- key table
class _Required:
    """Sentinel default of a required key."""

    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED = _Required()


@dataclass(frozen=True)
class Key:
    """One key of a flight file.

    Attributes
    ----------
    name : str
        Dotted path, e.g. ``"control.command_filter.omega_n"``; ``"trajectory.steps[].t"`` for a
        key of each ``[[trajectory.steps]]`` table.
    type : str
        ``"string"``, ``"float"``, ``"integer"``, ``"boolean"``, ``"float[3]"``, ``"integer[3]"``
        or ``"float[3] | float[3][3]"`` (a diagonal or a full matrix).
    default : object
        The default value; :data:`REQUIRED` for a required key; ``None`` for an optional key
        without a default (its meaning is in :attr:`default_text`).
    unit : str
        SI unit (``""`` when dimensionless).
    help : str
        Meaning, one or two sentences.
    choices : tuple of str
        Allowed values of a string key (empty: any).
    lo, hi : float or None
        Range of a number (each element of a vector); ``lo_open`` / ``hi_open`` exclude the bound.
    max_len : int or None
        Longest string accepted, characters (a string key).
    default_text : str
        How the default is shown when it is not a plain value (e.g. ``"= control.rate_hz"``).
    written : bool
        Written to the flight as flown (:meth:`FlightConfig.to_dict`); False for a key that is
        only input, its value resolved into others (``K_bar`` into ``K_r``, a waypoint's
        ``speed`` into its ``t``, the gains file into the gains).
    written_when : tuple or None
        ``(dotted key, value)``: written only when that key has that value (the motion-capture
        keys only with ``link.position_source = "mocap"``).
    digest : bool
        Shown by :meth:`FlightConfig.summary`: where :data:`DIGEST` places it, else on a line of
        its table's keys after the placed ones (a new key shows without editing the digest);
        False for a key the digest leaves out (the safety envelope, the integral clamps, ...).
    """

    name: str
    type: str
    default: Any
    unit: str
    help: str
    choices: tuple[str, ...] = ()
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    default_text: str = ""
    max_len: int | None = None
    written: bool = True
    written_when: tuple[str, Any] | None = None
    digest: bool = True

    @property
    def leaf(self) -> str:
        """The last part of the name (``"omega_n"``), the dataclass field it fills."""
        return self.name.rsplit(".", 1)[1]

    @property
    def section(self) -> str:
        """The table of the key (``"control.command_filter"``, ``"trajectory.steps[]"``)."""
        return self.name.rsplit(".", 1)[0]

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def default_str(self) -> str:
        """The default as shown in the docs (TOML syntax)."""
        if self.default_text:
            return self.default_text
        if self.default is REQUIRED:
            return "required"
        if self.default is None:
            return "(none)"
        return toml_value(self.default)

    def range_str(self) -> str:
        """The allowed values, e.g. ``"(0, 1]"`` or ``"hierarchical | geodesic"``."""
        if self.choices:
            return " | ".join(f'"{c}"' for c in self.choices)
        if self.max_len is not None:
            return f"at most {self.max_len} characters"
        if self.lo is None and self.hi is None:
            return ""
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        left = "(" if (self.lo_open or self.lo is None) else "["
        right = ")" if (self.hi_open or self.hi is None) else "]"
        return f"{left}{lo}, {hi}{right}"


# Table 6.2 (inner-loop 2-DOF PID, H-inf tuned with the Table 6.1 weights); "T_f" is the
# derivative filter coefficient N of Kd s / (s/N + 1) (DESIGN.md).
_TABLE_6_2 = {
    "Kp": (0.046, 0.046, 0.077),
    "Ki": (0.038, 0.024, 0.32),
    "Kd": (1e-3, 1e-3, 1.5e-3),
    "N": (108.76, 104.67, 99.82),
}

LAWS = ("hierarchical", "geodesic")

# Limits on values that would be physically meaningless (each repeated, with its reason, in the
# help of its key and so in docs/flight_schema.md; checked by flight_from_dict).
#: Longest ``flight.name``: the run folder ``<name>-<yyyymmddTHHMMSSZ>[-k]`` (name + 17 + a few
#: characters) must fit NAME_MAX (255 bytes on Linux and macOS file systems) with room to spare.
NAME_MAX_LEN = 64
#: Longest ``flight.description`` (a paragraph; it is copied to every run folder and printed).
DESCRIPTION_MAX_LEN = 1000
#: Longest path key (PATH_MAX of Linux, 4096 bytes).
PATH_MAX_LEN = 4096
#: Longest ``link.url``.
URL_MAX_LEN = 1024
#: Most ``[[trajectory.steps]]`` (each one a summary line; a flight of 1 h with a step every
#: 3.6 s; the issue's 20,000 steps 1 us apart printed 20,006 summary lines).
MAX_STEPS = 1000
#: Most ``[[trajectory.waypoints]]``: the minimum-jerk spline is one dense linear system of
#: 6 x waypoints unknowns (200: 1200 unknowns, ~0.1 s to solve when the file is read).
MAX_WAYPOINTS = 200
#: Largest trajectory CSV file, bytes, and its most rows (a 1000 s export at 100 Hz).
CSV_MAX_BYTES = 8 * 1024 * 1024
CSV_MAX_ROWS = 100_000
#: Largest magnitude of a CSV value (m, m/s, m/s^2, rad, s): beyond it the splines overflow.
CSV_MAX_ABS = 1e4
#: Columns a trajectory CSV may have (header line, any order): t (s), x y z (NED m), yaw (rad)
#: or yaw_deg (deg), vx vy vz (m/s) with ax ay az (m/s^2), yaw_rate (rad/s).
CSV_COLUMNS = ("t", "x", "y", "z", "yaw", "yaw_deg", "vx", "vy", "vz", "ax", "ay", "az", "yaw_rate")
#: Finest time step of the envelope check of a trajectory (waypoints, csv, lemniscate), s, and
#: the most samples it takes (a longer experiment is checked more coarsely).
ENVELOPE_DT = 0.01
ENVELOPE_MAX_SAMPLES = 100_000
#: The gyro's measuring range, deg/s: PX4's IMU drivers set the gyros to +-2000 deg/s full
#: scale (e.g. ICM-20602, ICM-42688-P, BMI088); a larger rate can be neither measured nor flown.
GYRO_RANGE_DEG_S = 2000.0
#: Largest omega h of a loop closed once per control step h = 1/control.rate_hz: the usual
#: rule omega_c h = 0.15-0.5 for sampled control (Astrom & Wittenmark, Computer-Controlled
#: Systems, ch. 8), the lenient end: a faster loop is not represented by its samples.
MAX_OMEGA_H = 0.5

#: ``excitation.axis`` choices (index 0, 1, 2 of the body rate / torque vector, FRD).
EXCITATION_AXES = ("roll", "pitch", "yaw")
#: ``excitation.signal`` choices (offboard.ident.signals).
EXCITATION_SIGNALS = ("prbs", "multisine", "3211")
#: Largest excitation amplitude in torque mode, normalized torque (a quarter of the range, as
#: a quarter of safety.max_rate in body-rate mode).
EXCITATION_MAX_TORQUE = 0.25
#: Largest multisine built at load, lines x samples (the signal is a sum of cosines: memory
#: and time grow with the product; 0.1-10 Hz over 40 s at 250 Hz is 3.96e6).
EXCITATION_MAX_WORK = 2e7

#: Every key of a flight file, in file order.
KEYS: tuple[Key, ...] = (
    # [flight]
    Key("flight.name", "string", REQUIRED, "",
        "Name of the flight; prefix of the log folder logs/<name>-<UTC time>/: letters, digits, "
        "'-', '_', '.', starting with a letter or a digit (not a hidden folder, never taken for an "
        f"option), at most {NAME_MAX_LEN} characters (the folder name, name + 17 characters, must "
        "fit the file systems' 255-byte NAME_MAX with room).", max_len=NAME_MAX_LEN),
    Key("flight.description", "string", "", "",
        f"Free text, copied to the log and printed by `offboard check`; at most "
        f"{DESCRIPTION_MAX_LEN} characters, no control characters but tab and newline.",
        max_len=DESCRIPTION_MAX_LEN),
    Key("flight.airframe", "string", "antx", "",
        "Packaged airframe name (offboard/vehicles/airframes/<name>.toml) or path to an airframe "
        "TOML; relative paths are taken from the flight file's folder, then from the current "
        "folder. Gives mass and T_max (thrust scaling) and the mock's plant. Read as a regular "
        "file of at most 1 MiB (not a directory, device or FIFO).", max_len=PATH_MAX_LEN),
    Key("flight.duration", "float", REQUIRED, "s",
        "Length of the experiment, counted from the moment the vehicle has settled at the start "
        "point; at least one control period 1/control.rate_hz (no control step otherwise) and at "
        "most 1 h.", lo=0.0, lo_open=True, hi=3600.0),
    Key("flight.settle_time", "float", 2.0, "s",
        "Time spent hovering at the start point before the experiment begins.", lo=0.0, hi=600.0),
    # [link]
    Key("link.url", "string", "udpin://0.0.0.0:14540", "",
        "MAVLink connection: udpin://HOST:PORT (listen), udpout://HOST:PORT (send to), "
        "tcpin://HOST:PORT, tcpout://HOST:PORT or serial:///dev/DEVICE:BAUD. PX4 SITL's "
        "offboard link is udpin://0.0.0.0:14540.", max_len=URL_MAX_LEN),
    Key("link.transport", "string", "pymavlink", "", "MAVLink library used for the link.",
        choices=("pymavlink", "mavsdk")),
    Key("link.target_system", "integer", 1, "", "MAVLink system id of the vehicle.", lo=1, hi=255),
    Key("link.source_system", "integer", 245, "",
        "Our MAVLink system id (component 191, MAV_COMP_ID_ONBOARD_COMPUTER).", lo=1, hi=255),
    Key("link.signing_key", "string", None, "",
        "MAVLink 2 signing key file: 64 hex characters (the 32-byte secret) or a passphrase "
        "(its SHA-256 is the key, as MAVProxy). Signs what we send; unsigned or wrongly signed "
        "telemetry is dropped; with --mock the mock gets the same key. pymavlink transport only "
        "(MAVSDK v4 cannot sign). Relative paths as flight.airframe. The file must be a regular "
        "file of at most 4 KiB holding one line: 64 hex characters, or a passphrase of 8-1024 "
        "printable characters (a shorter one is guessed offline from one signed frame); a file "
        "readable by group or others is used with a warning. See docs/reliability.md.",
        max_len=PATH_MAX_LEN, digest=False),
    Key("link.telemetry_hz", "float", None, "Hz",
        "Rate asked for ATTITUDE_QUATERNION, ODOMETRY and LOCAL_POSITION_NED.",
        lo=0.0, lo_open=True, hi=1000.0, default_text="same as control.rate_hz"),
    Key("link.position_source", "string", "px4", "",
        "Where the position loop's position and velocity come from: px4 = the vehicle's estimate "
        "(EKF2: ODOMETRY / LOCAL_POSITION_NED); mocap = a motion-capture system's pose received on "
        "link.mocap_url (MAVLink ODOMETRY or ATT_POS_MOCAP, as a lab's bridge sends PX4), fused "
        "with the vehicle's velocity estimate by a complementary filter (offboard/flight/mocap.py); "
        "attitude and body rates still come from the vehicle. With mocap the flight waits for a "
        "pose before arming and a pose older than safety.telemetry_timeout while flying is a "
        "breach (safety.on_breach). offboard fly --px4-sitl forwards its motion-capture relay "
        "there.", choices=("px4", "mocap"), written_when=("link.position_source", "mocap")),
    Key("link.mocap_url", "string", "udpin://0.0.0.0:14600", "",
        "With link.position_source = mocap: udpin://HOST:PORT the motion-capture poses arrive on.",
        max_len=URL_MAX_LEN, written_when=("link.position_source", "mocap")),
    # [control]
    Key("control.rate_hz", "float", 250.0, "Hz", "Control-loop rate (one setpoint per step).",
        lo=1.0, hi=1000.0),
    Key("control.setpoint_mode", "string", "body_rate", "",
        "body_rate: w_v + collective thrust in SET_ATTITUDE_TARGET (PX4's rate PID closes the "
        "inner loop); torque: the inner 2-DOF PID (2.36) runs here and sends normalized torque "
        "in SET_ACTUATOR_CONTROL_TARGET (PX4 <= 1.13 and the ANT-X firmware only; removed in "
        "PX4 1.14).", choices=("body_rate", "torque")),
    Key("control.law", "string", REQUIRED, "",
        "Outer-loop law: hierarchical (2.23) with gamma_R of Prop. 2.2, or geodesic (4.20)-(4.24). "
        "Overridden by --law.", choices=LAWS),
    Key("control.feedforward", "boolean", True, "",
        "Use the command filter's w_d, dw_d in (2.23); false sets w_d = dw_d = 0. Overridden by "
        "--feedforward / --no-feedforward."),
    Key("control.attitude_rule", "string", "lee", "",
        "How R_d is built from (b_d3, yaw_d): lee (b2 = b3 x b1c / |.|, as the thesis flew) or "
        "px4 (PX4's bodyzToAttitude).", choices=("lee", "px4")),
    Key("control.gains", "string", None, "",
        "Gains file written by `offboard tune` (tables [roll] [pitch] [yaw] with Kp Ki Kd N K_bar "
        "K_r). Its values replace control.inner.Kp/Ki/Kd/N and control.hierarchical.K_r. "
        "Relative paths as flight.airframe. Overridden by --gains (relative to the current folder). "
        "Read as a regular file of at most 1 MiB.", max_len=PATH_MAX_LEN, written=False),
    Key("control.command_filter.omega_n", "float", REQUIRED, "rad/s",
        "Natural frequency of the geometric command filter (2.37). At least 1/(xi flight.duration): "
        "the filter's time constant 1/(xi omega_n) must fit in the experiment (a slower filter "
        "gives w_d ~ 0; 1e-300 divided by zero in flight); at most pi control.rate_hz, the "
        "Nyquist frequency of the control rate the filter is stepped at.",
        lo=0.0, lo_open=True, hi=1000.0),
    Key("control.command_filter.xi", "float", 1.0, "", "Damping ratio of the command filter (2.37).",
        lo=0.0, lo_open=True, hi=10.0),
    Key("control.hierarchical.K_r", "float[3] | float[3][3]", None, "1/s",
        "gamma_R = -vee(skew(K_r R_e)) (Prop. 2.2), diagonal or symmetric matrix; tr(K_r) I - K_r "
        "must be positive definite (equal eigenvalues only warn). Exactly one of K_r, K_bar, "
        "unless a gains file is given. Table 6.4: [3, 3, 17]. Hierarchical law: the largest "
        "eigenvalue of K_bar, which is the largest rate |gamma_R| the feedback ever commands "
        f"(at a 90 deg error), at most {GYRO_RANGE_DEG_S:g} deg/s = "
        f"{math.radians(GYRO_RANGE_DEG_S):.1f} rad/s (the gyro's range) and at most "
        f"{MAX_OMEGA_H:g} control.rate_hz (omega h <= {MAX_OMEGA_H:g} for a loop closed once per "
        "control step); the same for a gains file's K_r.", default_text="(one of K_r, K_bar)"),
    Key("control.hierarchical.K_bar", "float[3]", None, "1/s",
        "Linearized gain K_bar = (tr(K_r) I - K_r)/2 (3.28); converted with K_r = tr(K_bar) I - "
        "2 K_bar. Table 6.3: [10, 10, 3]. Bounded as K_r (its largest value is the largest rate "
        "the feedback commands).", lo=0.0, lo_open=True, default_text="(one of K_r, K_bar)",
        written=False),
    Key("control.geodesic.k2", "float", 5.0, "1/s",
        "Reduced-attitude gain of (4.20); (6.4): 5. Geodesic law: sqrt(k2^2 + 4 k_max^2), the "
        "largest rate (4.20) commands (gamma = k2 a x c - 2 k (a . v) a, orthogonal parts), is "
        "bounded as K_r's largest K_bar eigenvalue (gyro range, omega h).",
        lo=0.0, lo_open=True),
    Key("control.geodesic.k_max", "float", 3.0, "1/s",
        "k(Psi) at Psi = 0 in (4.21); (6.4): 3. Bounded with k2 (see k2).", lo=0.0, lo_open=True),
    Key("control.geodesic.k_min", "float", 0.01, "1/s", "k(Psi) at Psi = 1 in (4.21); (6.4): 0.01; "
        "at most k_max.", lo=0.0),
    Key("control.geodesic.n", "integer", 4, "",
        "Exponent of (4.21), not printed in the thesis; 4 matches Figure 5.5 (DESIGN.md).", lo=1, hi=16),
    Key("control.geodesic.feedforward_mask", "integer[3]", (1, 1, 0), "",
        "Per body axis, 1 keeps the feedforward R_e^T w_d in w_v, 0 drops it; section 6.2.4 "
        "keeps it on the first two axes only.", lo=0, hi=1),
    Key("control.inner.Kp", "float[3]", _TABLE_6_2["Kp"], "1/(rad/s)",
        "Rate PID proportional gain (2.36), normalized torque per rad/s (Table 6.2). Torque "
        "mode; also what `offboard params push` sets (MC_*RATE_P). Torque mode (the loop runs here, "
        "once per control step): the rate loop's crossover b Kp (b = the airframe plant's C B, "
        f"450.71 rad/s^2 for the ANT-X roll) at most {MAX_OMEGA_H:g} control.rate_hz "
        f"(omega h <= {MAX_OMEGA_H:g}); Table 6.2 gives 20.7 rad/s.", lo=0.0),
    Key("control.inner.Ki", "float[3]", _TABLE_6_2["Ki"], "1/rad",
        "Rate PID integral gain (Table 6.2; MC_*RATE_I).", lo=0.0),
    Key("control.inner.Kd", "float[3]", _TABLE_6_2["Kd"], "s/rad",
        "Rate PID derivative gain on the measured rate (Table 6.2; MC_*RATE_D).", lo=0.0),
    Key("control.inner.N", "float[3]", _TABLE_6_2["N"], "rad/s",
        "Derivative filter coefficient of Kd s/(s/N + 1) (Table 6.2's 'T_f'). Torque mode: at most "
        "pi control.rate_hz, the Nyquist frequency of the loop.", lo=0.0, lo_open=True),
    Key("control.inner.i_limit", "float", 0.3, "",
        "Clamp of the rate integrator, normalized torque (MC_*R_INT_LIM).", lo=0.0, lo_open=True, hi=1.0),
    Key("control.inner.anti_windup", "string", "antx", "",
        "antx: integrator clamped at +-i_limit only (the thesis's inner loop); px4: PX4's "
        "(reduced at large errors, frozen when saturated).", choices=("antx", "px4")),
    Key("control.position.kp", "float[3]", (4.0, 4.0, 4.0), "1/s^2",
        "Position gain of a = kp e + kd e' + ki int e (2.16); > 0 (0 has no restoring force: it "
        "flew with a 239 cm mean error). Per axis the closed loop of the double integrator, "
        "s^3 + kd s^2 + kp s + ki, must be stable (kd kp > ki, Routh-Hurwitz) and slower than the "
        "attitude loop it commands: every root of magnitude below the attitude loop's tilt gain "
        "(hierarchical: the smaller roll / pitch eigenvalue of K_bar, 10 in Table 6.3; geodesic: "
        "k2). The defaults' roots: 0.27, 1.17, 2.56 rad/s; with anti_windup = px4 the denominator "
        "is s^3 + kd s^2 + (kp + c) s + ki with c = (ki/kp)(kd - ki/kp) (roots 0.20 and 2.00 "
        "rad/s, damping 0.95), whose root at -ki/kp the zero of (kp s + ki) cancels: the step "
        "response is kp / (s^2 + (kd - ki/kp) s + kp); kd kp > ki still required.", lo=0.0, lo_open=True),
    Key("control.position.kd", "float[3]", (4.0, 4.0, 4.0), "1/s",
        "Velocity gain; > 0 (kd = 0 leaves the loop undamped). See kp.", lo=0.0, lo_open=True),
    Key("control.position.ki", "float[3]", (0.8, 0.8, 0.8), "1/s^3",
        "Integral gain; >= 0 and below kd kp (see kp).", lo=0.0),
    Key("control.position.i_limit", "float", 2.0, "m s", "Clamp of each position-error integral.",
        lo=0.0, digest=False),
    Key("control.position.tilt_max_deg", "float", 45.0, "deg", "Largest tilt of the thrust vector.",
        lo=0.0, lo_open=True, hi=90.0, hi_open=True),
    Key("control.position.thrust_max", "float", 0.9, "",
        "Largest collective thrust, fraction of 4 T_max x saturation (vertical axis has priority).",
        lo=0.0, lo_open=True, hi=1.0),
    Key("control.position.anti_windup", "string", "px4", "",
        "px4: PX4's position -> velocity cascade (v_sp = v_d + (kp/kd) e, a = a_d + kd (v_sp - v) + "
        "a_i, a_i integrating ki e + c (v_d - v), c = (ki/kp)(kd - ki/kp), so that the zero at -ki/kp "
        "cancels the slow closed-loop pole (not PX4's own mapping (ki kd/kp)(v_sp - v), which "
        "leaves a 1.5 % mode at 0.20 1/s)) with conditional integration (weighted by the speed "
        "error, off while a tilt / thrust limit holds the axis): the step responses of (6.5), "
        "(6.10)-(6.11) without windup; clamp: a_i integrates ki e, clamped only (DESIGN.md's "
        "reference simulation: after the 4 m steps 14-17 % overshoot and 38-44 cm off 5 s later).",
        choices=("px4", "clamp")),
    Key("control.position.i_speed", "float", 0.3, "m/s",
        "px4: the integral is weighted by max(0, 1 - |v - v_d|^2 / i_speed^2): off while the vehicle "
        "moves relative to its reference, full at rest or on it.", lo=0.0, lo_open=True, hi=10.0),
    Key("control.position.vel_max_xy", "float", 0.0, "m/s",
        "px4: largest horizontal speed setpoint (PX4's MPC_XY_VEL_MAX; the position part first); "
        "0 = no limit.", lo=0.0, hi=20.0),
    Key("control.position.vel_max_up", "float", 0.0, "m/s",
        "px4: largest climb speed setpoint (MPC_Z_VEL_MAX_UP); 0 = no limit.", lo=0.0, hi=20.0),
    Key("control.position.vel_max_down", "float", 0.0, "m/s",
        "px4: largest descent speed setpoint (MPC_Z_VEL_MAX_DN); 0 = no limit.", lo=0.0, hi=20.0),
    Key("control.position.drag_compensation", "boolean", True, "",
        "Feed the airframe's drag (2.19) forward: f_d += R C_p R^T v + c_a |v| v, with the measured R, v.",
        digest=False),
    Key("control.position.yaw_mode", "string", "step", "",
        "step: the trajectory's yaw_d goes to R_d as it is (ideal steps, as (6.5)).",
        choices=("step",), digest=False),
    # [trajectory]
    Key("trajectory.kind", "string", REQUIRED, "",
        "hover (hold the start point), steps (position / yaw steps, (6.5), (6.10)-(6.11)), "
        "circle (constant-rate circle, section 6.2.3), waypoints (positions and yaws joined by the "
        "minimum-jerk spline), csv (a planner's export: t, x, y, z, yaw and optionally v, a) or "
        "lemniscate (figure-eight of Gerono). Every kind but hover and steps gives the law the "
        "analytic v_d, a_d (feedforward); waypoints, csv and lemniscate are sampled every "
        f"{ENVELOPE_DT:g} s when the file is read: inside the geofence, above the ground, a tilt "
        "a_d asks for within control.position.tilt_max_deg and a thrust within "
        "control.position.thrust_max (airframe).",
        choices=("hover", "steps", "circle", "waypoints", "csv", "lemniscate")),
    Key("trajectory.start", "float[3]", None, "m",
        "NED start point: take-off target and the experiment's initial setpoint. Required for "
        "hover, steps and waypoints; for a circle, a lemniscate or a csv it defaults to (and must "
        "be, within 1 cm) the trajectory's first point.",
        default_text="(required; circle, lemniscate, csv: its first point)"),
    Key("trajectory.start_yaw_deg", "float", 0.0, "deg", "Yaw setpoint at the start point "
        "(circle, lemniscate: their yaw_deg; csv: its first yaw).",
        lo=-360.0, hi=360.0),
    Key("trajectory.takeoff_speed", "float", 1.0, "m/s",
        "Largest speed of the take-off ramp (vertical climb, then the horizontal leg, each a quintic "
        "smoothstep from rest to rest, 1.875 x the constant-speed time); at least 0.05 m/s "
        "(the 12 m diagonal of a 6 x 12 m hall in 7.5 min; a slower ramp never ends in practice).",
        lo=0.05, hi=5.0),
    Key("trajectory.smoothing", "float", 0.0, "s",
        "steps: time constant tau of a critically damped 2nd-order prefilter 1/(tau s + 1)^2 on "
        "the position steps (analytic v_d, a_d); 0 = ideal steps as (6.5); otherwise at least "
        "one control period (a shorter prefilter is an ideal step at the control rate, and its "
        "a_d ~ 1/tau^2 overflows).", lo=0.0, hi=10.0),
    Key("trajectory.yaw_smoothing", "float", 0.0, "s",
        "steps: the same prefilter on the yaw steps; 0 = ideal steps as (6.5); otherwise at least "
        "one control period.", lo=0.0, hi=10.0),
    Key("trajectory.steps[].t", "float", REQUIRED, "s",
        "Time of the step after the experiment start (< flight.duration), at least one control "
        "period 1/control.rate_hz after the previous step (closer steps are one step at the "
        f"control rate); at most {MAX_STEPS} steps (one summary line each).",
        lo=0.0),
    Key("trajectory.steps[].position", "float[3]", None, "m",
        "NED setpoint from t on.", default_text="(previous setpoint)"),
    Key("trajectory.steps[].yaw_deg", "float", None, "deg",
        "Yaw setpoint from t on (absolute, not wrapped: 135 turns +135 deg).", lo=-720.0, hi=720.0,
        default_text="(previous yaw)"),
    Key("trajectory.waypoint_speed", "float", 0.5, "m/s",
        "waypoints: mean speed of a leg whose waypoint gives no t nor speed (the leg takes "
        f"max(L / speed, |delta yaw| / {45:g} deg/s, 0.5 s), L its straight length).",
        lo=0.0, lo_open=True, hi=5.0, written_when=("trajectory.kind", "waypoints"), digest=False),
    Key("trajectory.waypoints[].position", "float[3]", None, "m",
        "NED position of the waypoint.", default_text="(previous position)"),
    Key("trajectory.waypoints[].yaw_deg", "float", None, "deg",
        "Yaw at the waypoint (absolute, not wrapped).", lo=-720.0, hi=720.0,
        default_text="(previous yaw)"),
    Key("trajectory.waypoints[].t", "float", None, "s",
        "Time the spline passes the waypoint, after the experiment start: after the previous "
        "waypoint by at least one control period, at most flight.duration (the last waypoint is "
        f"held to the end); at most {MAX_WAYPOINTS} waypoints. The spline is minimum-jerk: "
        "quintic segments, p, v, a, jerk and snap continuous, at rest at the start and at the "
        "last waypoint.", lo=0.0, lo_open=True, default_text="(timed by speed)"),
    Key("trajectory.waypoints[].speed", "float", None, "m/s",
        "Mean speed of the leg to this waypoint when it gives no t.", lo=0.0, lo_open=True, hi=5.0,
        default_text="= trajectory.waypoint_speed", written=False, digest=False),
    Key("trajectory.csv.file", "string", REQUIRED, "",
        "CSV of a planner's export; relative paths from the flight file's folder. A header line "
        f"names the columns ({', '.join(CSV_COLUMNS)}; any order, '#' lines and blank lines "
        "skipped): t (s, strictly increasing, taken from the first row), x, y, z (NED m) required; "
        "yaw (rad) or yaw_deg optional (else start_yaw_deg); vx, vy, vz with ax, ay, az optional "
        "(all six or none: with them the samples are joined by quintic Hermite segments through "
        "p, v, a, without them by a clamped cubic spline; v_d, a_d are the interpolant's "
        "derivatives); yaw_rate (rad/s) optional. Every value finite; at least 2 and at most "
        f"{CSV_MAX_ROWS} rows, at most {CSV_MAX_BYTES // (1024 * 1024)} MiB. After its last row the "
        "last point is held (the file must end at rest, below 0.1 m/s, if it ends before "
        "flight.duration).", max_len=PATH_MAX_LEN),
    Key("trajectory.lemniscate.center", "float[3]", REQUIRED, "m",
        "NED crossing point of the figure-eight (the first point); its z is the altitude."),
    Key("trajectory.lemniscate.half_length", "float", REQUIRED, "m",
        "a of Gerono's lemniscate x = a sin phi, y = w sin 2 phi (the figure is 2 a long).",
        lo=0.0, lo_open=True, hi=10.0),
    Key("trajectory.lemniscate.half_width", "float", None, "m",
        "w: each lobe's largest distance from the long axis.", lo=0.0, lo_open=True, hi=10.0,
        default_text="half_length / 2 (Gerono's own)"),
    Key("trajectory.lemniscate.omega", "float", REQUIRED, "rad/s",
        "Rate of the phase phi (a full figure takes 2 pi / omega s); not 0.", lo=-20.0, hi=20.0),
    Key("trajectory.lemniscate.yaw_deg", "float", 0.0, "deg", "Constant yaw setpoint.",
        lo=-360.0, hi=360.0),
    Key("trajectory.lemniscate.heading_deg", "float", 0.0, "deg",
        "Direction of the long axis, from north (x) towards east (y).", lo=-360.0, hi=360.0),
    Key("trajectory.lemniscate.spinup", "float", 0.0, "s",
        "The phase rate ramps from 0 to omega over this time (quintic smoothstep), as the "
        "circle's; tracking metrics are taken after it.", lo=0.0, hi=60.0),
    Key("trajectory.circle.center", "float[3]", REQUIRED, "m",
        "NED centre of the horizontal circle; its z is the altitude (-1.5 in section 6.2.3)."),
    Key("trajectory.circle.radius", "float", REQUIRED, "m", "Radius (not printed in the thesis).",
        lo=0.0, lo_open=True, hi=10.0),
    Key("trajectory.circle.omega", "float", REQUIRED, "rad/s",
        "Angular rate Omega (1.5, 2.0, 2.5 in the thesis); the sign sets the direction "
        "(positive: x towards y, clockwise seen from above in NED).", lo=-20.0, hi=20.0),
    Key("trajectory.circle.yaw_deg", "float", 0.0, "deg", "Constant yaw setpoint on the circle.",
        lo=-360.0, hi=360.0),
    Key("trajectory.circle.phase_deg", "float", 0.0, "deg",
        "Angle of the first point from the centre, from north (x) towards east (y).",
        lo=-360.0, hi=360.0, digest=False),
    Key("trajectory.circle.spinup", "float", 0.0, "s",
        "The angular rate ramps from 0 to omega over this time (quintic smoothstep); 0 starts "
        "at full rate; otherwise at least one control period. Tracking metrics are taken after the "
        "spin-up.", lo=0.0, hi=60.0),
    # [safety]
    Key("safety.max_tilt_deg", "float", 70.0, "deg", "Abort when the tilt exceeds this.",
        lo=0.0, lo_open=True, hi=180.0, digest=False),
    Key("safety.max_rate_deg_s", "float", 900.0, "deg/s",
        f"Abort when |w| exceeds this; at most {GYRO_RANGE_DEG_S:g} deg/s, the gyro's range "
        "(a larger rate is never measured).", lo=0.0, lo_open=True, hi=GYRO_RANGE_DEG_S, digest=False),
    Key("safety.telemetry_timeout", "float", 0.25, "s",
        "Abort when the newest attitude or position sample is older than this.", lo=0.0,
        lo_open=True, hi=10.0, digest=False),
    Key("safety.geofence_min", "float[3]", (-6.0, -6.0, -4.0), "m",
        "NED lower corner of the allowed box (every setpoint must be inside).", digest=False),
    Key("safety.geofence_max", "float[3]", (6.0, 6.0, 0.5), "m", "NED upper corner of the allowed box.",
        digest=False),
    Key("safety.on_breach", "string", "land", "",
        "What to do on an envelope breach or stale telemetry: land (AUTO.LAND) or hold "
        "(AUTO.LOITER).", choices=("land", "hold"), digest=False),
    Key("safety.on_interrupt", "string", "land", "", "What to do on Ctrl-C / SIGTERM.",
        choices=("land", "hold"), digest=False),
    Key("safety.sensor_check", "string", "auto", "",
        "Preflight health rule. auto: follow the vehicle's own arming verdict where it reports one "
        "(PX4: the MAV_SYS_STATUS_PREARM_CHECK bit of SYS_STATUS health, waited for up to 10 s; "
        "the arm's COMMAND_ACK and PX4's STATUSTEXT reasons then decide), else require every "
        "enabled SYS_STATUS sensor healthy. all: both (our stricter rule: PX4 SITL without RC "
        "fails it on the RC bit 0x10000 though PX4 arms). off: neither; only the arm's answer "
        "decides.", choices=("auto", "all", "off"), digest=False),
    # [excitation]
    Key("excitation.axis", "string", REQUIRED, "",
        "Body axis excited in the EXPERIMENT phase (identification flights, docs/identification.md): "
        "the signal is added to that axis's body-rate setpoint (body_rate mode) or normalized "
        "torque (torque mode) before the envelope clamp and the send; logged as exc_roll..yaw.",
        choices=EXCITATION_AXES),
    Key("excitation.signal", "string", "prbs", "",
        "prbs (maximum-length sequence, Ljung 1999 section 13.3), multisine (Schroeder phases, "
        "Schroeder 1970 eq. (11)) or 3211 (3-2-1-1 multistep, Jategaonkar 2006 section 2.5); built "
        "once at load by offboard.ident.signals at control.rate_hz.", choices=EXCITATION_SIGNALS),
    Key("excitation.amplitude", "float", REQUIRED, "rad/s | 1",
        "Level (prbs, 3211) or peak (multisine): rad/s on the rate setpoint in body_rate mode, "
        "normalized torque (-1..1) in torque mode. At most safety.max_rate_deg_s / 4 (in rad/s) in "
        f"body_rate mode, at most {EXCITATION_MAX_TORQUE:g} in torque mode, so the law keeps the rest.",
        lo=0.0, lo_open=True),
    Key("excitation.clock_period", "float", 0.02, "s",
        "PRBS: time between possible switches, a whole number of control periods (at least one); "
        "the spectrum is flat to about 0.44 / clock_period Hz.", lo=0.0, lo_open=True, hi=10.0),
    Key("excitation.bits", "integer", 10, "",
        "PRBS: shift-register length n; the sequence repeats every (2^n - 1) clock periods.",
        lo=3, hi=16),
    Key("excitation.seed", "integer", 1, "", "PRBS: initial register state (any gives the same "
        "sequence, shifted).", lo=1, hi=65535),
    Key("excitation.f_lo", "float", 0.1, "Hz", "Multisine: lowest frequency of the band.",
        lo=0.0, lo_open=True),
    Key("excitation.f_hi", "float", 10.0, "Hz",
        "Multisine: highest frequency of the band; at least f_lo and below the Nyquist frequency "
        "control.rate_hz / 2.", lo=0.0, lo_open=True),
    Key("excitation.period", "float", None, "s",
        "Multisine: period (frequency resolution 1 / period); at most excitation.duration; the band "
        "must hold a harmonic of 1 / period.", lo=0.0, lo_open=True, default_text="= excitation.duration"),
    Key("excitation.unit", "float", 0.1, "s",
        "3211: time unit (pulses of 3, 2, 1, 1 units, 7 units in all, then zero); a whole number of "
        "control periods.", lo=0.0, lo_open=True, hi=60.0),
    Key("excitation.start", "float", 0.0, "s",
        "When the signal starts, s after the experiment's t = 0 (zero before).", lo=0.0, hi=3600.0),
    Key("excitation.duration", "float", None, "s",
        "Length of the signal (zero after); start + duration must fit in flight.duration.",
        lo=0.0, lo_open=True, hi=3600.0, default_text="flight.duration - start"),
    # [mock]
    Key("mock.saturation", "float", 1.0, "",
        "Usable fraction of T_max per rotor in the mock (0.7 in section 6.3.3). Overridden by "
        "--saturation.", lo=0.0, lo_open=True, hi=1.0),
    Key("mock.integrator", "string", "antx", "",
        "The mock's rate-controller integrator: antx (clamp only, the ANT-X firmware) or px4.",
        choices=("antx", "px4")),
    Key("mock.seed", "integer", 1, "", "Seed of the mock's noise and disturbances. Overridden by --seed.",
        lo=0),
    Key("mock.noise", "boolean", False, "", "Add the airframe's sensor noise in the mock."),
    Key("mock.speed", "float", 1.0, "",
        "Simulated seconds per wall-clock second of the mock. Overridden by --speed.",
        lo=0.0, lo_open=True, hi=100.0),
    Key("mock.lockstep", "boolean", False, "",
        "The mock advances only when a setpoint arrives (deterministic). Overridden by --lockstep."),
)

_KEY_BY_NAME: dict[str, Key] = {k.name: k for k in KEYS}
#: table -> its keys, in file order
_SECTION_KEYS: dict[str, tuple[Key, ...]] = {
    sec: tuple(k for k in KEYS if k.section == sec) for sec in dict.fromkeys(k.section for k in KEYS)}

#: Tables a flight file may contain (``trajectory.steps[]`` is an array of tables): the tables of
#: the keys of :data:`KEYS`, in file order.
SECTIONS: tuple[str, ...] = tuple(_SECTION_KEYS)

#: Command-line overrides: override name -> dotted key.
OVERRIDES: dict[str, str] = {
    "law": "control.law",
    "feedforward": "control.feedforward",
    "transport": "link.transport",
    "saturation": "mock.saturation",
    "gains": "control.gains",
    "url": "link.url",
    "seed": "mock.seed",
    "speed": "mock.speed",
    "lockstep": "mock.lockstep",
    "integrator": "mock.integrator",
    "position_source": "link.position_source",
    "mocap_url": "link.mocap_url",
}

# ----------------------------------------------------------------------------- the digest
@dataclass(frozen=True)
class DigestLine:
    """One line of :meth:`FlightConfig.summary`, ``label`` then its parts.

    A part is a template, or ``(template, condition)``: the part is shown only when
    ``condition(config)`` holds. A template names keys of :data:`KEYS` by their dotted names,
    ``{control.law}`` (the value), ``{flight.duration:u}`` (the value and the key's unit),
    ``{control.hierarchical.K_bar:unit}`` (the unit), each value shown by its key's type
    (:func:`_digest_value`), and what the digest adds that is no key, ``{=name}``
    (:data:`_DIGEST_DERIVED`). The line is left out when a key it names sits in a table the
    flight does not have (``[control.hierarchical]`` with the geodesic law, no ``[excitation]``)
    or when ``when(config)`` is false; ``each``, an array of tables (``"trajectory.steps[]"``):
    one line per element. ``also``: keys the line shows by being there (the motion-capture line,
    ``link.position_source``).
    """

    label: str
    parts: tuple[Any, ...]
    when: Any = None
    each: str | None = None
    rstrip: str = ""
    also: tuple[str, ...] = ()


def _is(dotted: str, value: Any):
    """A digest condition: key ``dotted`` has ``value``."""
    return lambda cfg: _dotted_get(cfg, dotted) == value


def _positive(dotted: str):
    """A digest condition: key ``dotted`` is above 0."""
    return lambda cfg: _dotted_get(cfg, dotted) > 0.0


def _airframe_text(cfg) -> str:
    af = cfg.airframe
    return "" if af is None else f" ({af.name}, m = {af.mass:g} kg, T_max = {af.T_max:g} N)"


def _smoothed(cfg) -> bool:
    tr = cfg.trajectory
    return tr.kind == "steps" and bool(tr.smoothing or tr.yaw_smoothing)


#: what the digest shows that is not a key's value: ``{=name}`` -> (the keys it shows, how)
_DIGEST_DERIVED: dict[str, tuple[tuple[str, ...], Any]] = {
    "airframe": ((), _airframe_text),
    "K_r_source": ((), lambda cfg: cfg.control.hierarchical.source),
    "gains_from": (("control.gains",), lambda cfg: f", from {cfg.gains_path}" if cfg.gains_path else ""),
    "lemniscate_size": (("trajectory.lemniscate.half_length", "trajectory.lemniscate.half_width"),
                        lambda cfg: f"{2 * cfg.trajectory.lemniscate.half_length:g} x "
                                    f"{2 * cfg.trajectory.lemniscate.half_width:g}"),
    "csv_rows": ((), lambda cfg: f"{cfg.trajectory.csv.rows} rows over {float(cfg.trajectory.csv.t[-1]):g} s, "
                                 f"columns {', '.join(cfg.trajectory.csv.columns)}"),
    "excitation_unit": ((), lambda cfg: "normalized torque" if cfg.control.setpoint_mode == "torque" else "rad/s"),
    "excitation_end": (("excitation.duration",),
                       lambda cfg: f"{cfg.excitation.start + cfg.excitation.duration:g}"),
    "excitation_samples": ((), lambda cfg: str(cfg.excitation.values.shape[0])),
    "overrides": ((), lambda cfg: ", ".join(f"{k} = {toml_value(v)}" for k, v in cfg.overrides.items())),
}

#: :meth:`FlightConfig.summary`, line by line: where the digest places the keys of :data:`KEYS`
#: (a key declared ``digest=True`` that no line places is shown after them, on a line of its table)
DIGEST: tuple[DigestLine, ...] = (
    DigestLine("flight", ("{flight.name}: {flight.description}",), rstrip=": "),
    DigestLine("airframe", ("{flight.airframe}{=airframe}",)),
    DigestLine("link", ("{link.url} via {link.transport}, system {link.target_system}, ours {link.source_system}",)),
    DigestLine("position", ("motion capture on {link.mocap_url} (fused with the vehicle's velocity)",),
               when=_is("link.position_source", "mocap"), also=("link.position_source",)),
    DigestLine("rates", ("control {control.rate_hz:u} ({control.setpoint_mode}), telemetry {link.telemetry_hz:u}",)),
    DigestLine("law", ("{control.law}, feedforward {control.feedforward}, R_d by {control.attitude_rule}, "
                       "command filter omega_n = {control.command_filter.omega_n:u}, "
                       "xi = {control.command_filter.xi}",)),
    DigestLine("hierarchical", ("K_r = {control.hierarchical.K_r} (K_bar = {control.hierarchical.K_bar}) "
                                "{control.hierarchical.K_bar:unit}, from {=K_r_source}",)),
    DigestLine("geodesic", ("k2 = {control.geodesic.k2}, k_max = {control.geodesic.k_max}, "
                            "k_min = {control.geodesic.k_min}, n = {control.geodesic.n}, "
                            "feedforward mask {control.geodesic.feedforward_mask}",)),
    DigestLine("inner PID", ("Kp {control.inner.Kp} Ki {control.inner.Ki} Kd {control.inner.Kd} N {control.inner.N}, "
                             "i_limit {control.inner.i_limit} ({control.inner.anti_windup}){=gains_from}",)),
    DigestLine("position", (
        "kp {control.position.kp} kd {control.position.kd} ki {control.position.ki}, "
        "tilt <= {control.position.tilt_max_deg:u}, thrust <= {control.position.thrust_max}, "
        "integral {control.position.anti_windup}",
        (" (i_speed {control.position.i_speed:u})", _is("control.position.anti_windup", "px4")),
        (", vel_max_xy {control.position.vel_max_xy:u}", _positive("control.position.vel_max_xy")),
        (", vel_max_up {control.position.vel_max_up:u}", _positive("control.position.vel_max_up")),
        (", vel_max_down {control.position.vel_max_down:u}", _positive("control.position.vel_max_down")))),
    DigestLine("trajectory", ("{trajectory.kind} from {trajectory.start:u}, yaw {trajectory.start_yaw_deg:u}; "
                              "take-off at {trajectory.takeoff_speed:u}, settle {flight.settle_time:u}, "
                              "experiment {flight.duration:u}",)),
    DigestLine("  step", ("t = {trajectory.steps[].t:u} -> {trajectory.steps[].position:u}, "
                          "yaw {trajectory.steps[].yaw_deg:u}",), each="trajectory.steps[]"),
    DigestLine("  smoothing", ("position tau {trajectory.smoothing:u}, yaw tau {trajectory.yaw_smoothing:u}",),
               when=_smoothed),
    DigestLine("  waypoint", ("t = {trajectory.waypoints[].t:u} -> {trajectory.waypoints[].position:u}, "
                              "yaw {trajectory.waypoints[].yaw_deg:u}",), each="trajectory.waypoints[]"),
    DigestLine("  lemniscate", ("(Gerono) centre {trajectory.lemniscate.center:u}, {=lemniscate_size} "
                                "{trajectory.lemniscate.half_length:unit}, heading "
                                "{trajectory.lemniscate.heading_deg:u}, omega {trajectory.lemniscate.omega:u}, "
                                "yaw {trajectory.lemniscate.yaw_deg:u}, spin-up {trajectory.lemniscate.spinup:u}",)),
    DigestLine("  csv", ("{trajectory.csv.file}: {=csv_rows}",)),
    DigestLine("  circle", ("centre {trajectory.circle.center:u}, radius {trajectory.circle.radius:u}, "
                            "omega {trajectory.circle.omega:u}, yaw {trajectory.circle.yaw_deg:u}, "
                            "spin-up {trajectory.circle.spinup:u}",)),
    DigestLine("mock", ("saturation {mock.saturation}, integrator {mock.integrator}, seed {mock.seed}, "
                        "noise {mock.noise}, speed {mock.speed}, lockstep {mock.lockstep}",)),
    DigestLine("excitation", (
        "{excitation.signal} on {excitation.axis}, amplitude {excitation.amplitude} {=excitation_unit}, ",
        ("clock {excitation.clock_period:u}, {excitation.bits} bits, seed {excitation.seed}",
         _is("excitation.signal", "prbs")),
        ("{excitation.f_lo}-{excitation.f_hi:u}, period {excitation.period:u}", _is("excitation.signal", "multisine")),
        ("unit {excitation.unit:u}", _is("excitation.signal", "3211")),
        ", t = {excitation.start}..{=excitation_end} s ({=excitation_samples} samples)")),
)

#: the digest line that closes :meth:`FlightConfig.summary` (the command line's overrides)
_DIGEST_OVERRIDES = DigestLine("overrides", ("{=overrides}",), when=lambda cfg: bool(cfg.overrides))

_PLACEHOLDER = re.compile(r"\{(=?)([\w.\[\]]+)(?::(u|unit))?\}")


class _NotInFlight(Exception):
    """A digest placeholder's key sits in a table the flight does not have."""


def _digest_value(spec: Key, v: Any) -> str:
    """A key's value as the digest shows it: a number by ``:g`` (an integer as it is), a vector or
    matrix by :func:`_fmt`, a boolean on / off, a string as it is."""
    if spec.type == "boolean":
        return "on" if v else "off"
    if spec.type == "float":
        return f"{v:g}"
    if spec.type.startswith(("float[", "integer[")):
        return _fmt(v)
    return str(v)


def _digest_get(root: Any, dotted: str) -> Any:
    """:func:`_dotted_get`, raising :class:`_NotInFlight` for a table that is None."""
    for part in dotted.split("."):
        if root is None:
            raise _NotInFlight(dotted)
        root = getattr(root, part)
    return root


def _render(template: str, cfg: Any, element: Any = None, each: str | None = None) -> str:
    def one(m: re.Match) -> str:
        derived, name, fmt = m.groups()
        if derived:
            return _DIGEST_DERIVED[name][1](cfg)
        spec = _KEY_BY_NAME[name]
        if fmt == "unit":
            return spec.unit
        if each is not None and name.startswith(each + "."):
            v = getattr(element, spec.leaf)
        else:
            v = _digest_get(cfg, name)
        text = _digest_value(spec, v)
        return f"{text} {spec.unit}" if fmt == "u" and spec.unit else text

    return _PLACEHOLDER.sub(one, template)


def _render_line(line: DigestLine, cfg: Any) -> list[str]:
    elements = [None] if line.each is None else list(_digest_get(cfg, line.each[:-2]))
    out = []
    for el in elements:
        try:
            parts = [p for p in line.parts if isinstance(p, str)]
            for p in parts:  # a table the flight lacks leaves the line out, before the conditions run
                _render(p, cfg, el, line.each)
            if line.when is not None and not line.when(cfg):
                return []
            text = "".join(p if isinstance(p, str) else (p[0] if p[1](cfg) else "") for p in line.parts)
            text = _render(text, cfg, el, line.each)
        except _NotInFlight:
            return []
        head = f"{line.label:<11} {text}"
        out.append(head.rstrip(line.rstrip) if line.rstrip else head)
    return out


def digest_keys() -> set[str]:
    """The keys :data:`DIGEST` places (its templates, its derived values, its lines' ``also``)."""
    placed: set[str] = set()
    for line in DIGEST:
        placed.update(line.also)
        for p in line.parts:
            for derived, name, _ in _PLACEHOLDER.findall(p if isinstance(p, str) else p[0]):
                placed.update(_DIGEST_DERIVED[name][0] if derived else (name,))
    return placed


def _digest_rest(cfg: Any) -> list[str]:
    """The lines of the keys declared ``digest=True`` that :data:`DIGEST` does not place: one line
    a table (an element of an array of tables), ``leaf = value unit``, in :data:`KEYS` order."""
    placed = digest_keys()
    lines = []
    for sec, keys in _SECTION_KEYS.items():
        rest = [k for k in keys if k.digest and k.name not in placed]
        if not rest:
            continue
        try:
            tables = (list(enumerate(_digest_get(cfg, sec[:-2]))) if sec.endswith("[]")
                      else [(None, _digest_get(cfg, sec))])
        except _NotInFlight:
            continue
        for i, table in tables:
            if table is None:
                continue
            shown = []
            for k in rest:
                v = getattr(table, k.leaf, None)
                if v is not None:
                    text = _digest_value(k, v)
                    shown.append(f"{k.leaf} = {text} {k.unit}" if k.unit else f"{k.leaf} = {text}")
            if shown:
                label = sec if i is None else f"{sec[:-2]}[{i}]"
                lines.append(f"{label:<11} " + ", ".join(shown))
    return lines


_PACKAGED_AIRFRAMES = ("antx",)


#: argparse ``type`` of an override by its key's type
_ARG_TYPES: dict[str, type] = {"float": float, "integer": int, "string": str}


def override_help(name: str) -> tuple[str, str]:
    """``(metavar, help)`` of the override ``name`` (:data:`OVERRIDES`), from its :class:`Key`:
    ``"control.law: \"hierarchical\" | \"geodesic\" (file default: required)"``, the key, its
    allowed values and unit, its default; the key's whole help is in :func:`keys_text`."""
    spec = _KEY_BY_NAME[OVERRIDES[name]]
    metavar = {"float": "X", "integer": "N"}.get(spec.type, name.upper())
    what = spec.range_str() if spec.choices or spec.lo is not None or spec.hi is not None else ""
    what = " ".join(x for x in (what, spec.unit) if x)
    return metavar, spec.name + (f": {what}" if what else "") + f" (file default: {spec.default_str()})"


def add_override_arguments(parser) -> None:
    """Add the override options of :data:`OVERRIDES` to an ``argparse`` parser.

    One option per override, ``--NAME`` (``_`` written ``-``), derived from the key it sets
    (:func:`override_help`): a boolean key is ``--NAME/--no-NAME``, a number is parsed as its
    type; every default is None (keep the file's value). Choices and ranges are not enforced
    here: :func:`load_flight` refuses a bad value with the usual one-line error.
    """
    import argparse

    g = parser.add_argument_group("overrides (applied to the flight file before validation)")
    for name, dotted in OVERRIDES.items():
        flag = "--" + name.replace("_", "-")
        metavar, text = override_help(name)
        if _KEY_BY_NAME[dotted].type == "boolean":
            g.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            g.add_argument(flag, type=_ARG_TYPES[_KEY_BY_NAME[dotted].type], metavar=metavar, help=text)


def overrides_from_args(args) -> dict[str, Any]:
    """The overrides given on the command line (options left at None are omitted)."""
    return {name: getattr(args, name) for name in OVERRIDES if getattr(args, name, None) is not None}


# ----------------------------------------------------------------------------- errors
class FlightFileError(KeyedFileError):
    """A refused flight file; ``str`` is one line ``"FILE: KEY: REASON"``
    (:class:`offboard.files.userfile.KeyedFileError`, the shape of every user file's error).

    Attributes
    ----------
    path : str
        The flight file.
    key : str
        Dotted key (``"control.hierarchical.K_r"``, ``"trajectory.steps[1].t"``), ``"file"``
        for the file as a whole, ``"--law"`` ... for a bad override.
    reason : str
    """

    def __init__(self, path: str | Path, key: str, reason: str):
        super().__init__(path, key, reason)
        self.path = self.file


# ----------------------------------------------------------------------------- URL
# The one URL grammar, LinkUrl and parse_url, is offboard.link.linkurl's (MAVSDK's URL forms).


# ----------------------------------------------------------------------------- dataclasses
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class FlightSection:
    """``[flight]``; ``airframe`` is the name or the resolved absolute path."""

    name: str
    description: str
    airframe: str
    duration: float
    settle_time: float


@dataclass(frozen=True)
class LinkConfig:
    """``[link]``."""

    url: str
    transport: str
    target_system: int
    source_system: int
    telemetry_hz: float
    #: resolved absolute path of the signing key file, or None (no signing)
    signing_key: str | None = None
    #: "px4" (the vehicle's estimate) or "mocap" (link.mocap_url's poses, offboard.flight.mocap)
    position_source: str = "px4"
    mocap_url: str = "udpin://0.0.0.0:14600"

    @property
    def parsed(self) -> LinkUrl:
        return parse_url(self.url)


@dataclass(frozen=True)
class CommandFilterConfig:
    """``[control.command_filter]`` of Eq. (2.37): ``omega_n`` rad/s, ``xi``."""

    omega_n: float
    xi: float


@dataclass(frozen=True)
class HierarchicalConfig:
    """``[control.hierarchical]`` (Prop. 2.2, (3.28)).

    Attributes
    ----------
    K_r : tuple
        3 floats (diagonal) or 3 rows of 3 (symmetric matrix), 1/s; always set after validation.
    K_bar : tuple or None
        The linearized gain ``(tr(K_r) I - K_r)/2`` as 3 floats when ``K_r`` is diagonal, else
        the 3x3 matrix, 1/s.
    source : str
        Where ``K_r`` came from: ``"K_r"``, ``"K_bar"`` or ``"gains file"``.
    """

    K_r: tuple
    K_bar: tuple
    source: str = field(default="K_r", compare=False)

    @property
    def K_r_matrix(self) -> np.ndarray:
        K = np.asarray(self.K_r, dtype=float)
        return np.diag(K) if K.shape == (3,) else K


@dataclass(frozen=True)
class GeodesicConfig:
    """``[control.geodesic]`` of Eqs. (4.20)-(4.21), (6.4)."""

    k2: float
    k_max: float
    k_min: float
    n: int
    feedforward_mask: tuple[int, int, int]


@dataclass(frozen=True)
class InnerConfig:
    """``[control.inner]``: the rate PID (2.36) per axis (roll, pitch, yaw)."""

    Kp: Vec3
    Ki: Vec3
    Kd: Vec3
    N: Vec3
    i_limit: float
    anti_windup: str


@dataclass(frozen=True)
class PositionConfig:
    """``[control.position]``: the position controller (2.16)-(2.17)."""

    kp: Vec3
    kd: Vec3
    ki: Vec3
    i_limit: float
    tilt_max_deg: float
    thrust_max: float
    yaw_mode: str
    drag_compensation: bool = True
    anti_windup: str = "px4"
    i_speed: float = 0.3
    vel_max_xy: float = 0.0
    vel_max_up: float = 0.0
    vel_max_down: float = 0.0

    @property
    def tilt_max(self) -> float:
        """``tilt_max_deg`` in rad."""
        return math.radians(self.tilt_max_deg)


@dataclass(frozen=True)
class ControlConfig:
    """``[control]`` and its sub-tables."""

    rate_hz: float
    setpoint_mode: str
    law: str
    feedforward: bool
    attitude_rule: str
    gains: str | None = field(compare=False)
    command_filter: CommandFilterConfig
    hierarchical: HierarchicalConfig | None
    geodesic: GeodesicConfig
    inner: InnerConfig
    position: PositionConfig

    @property
    def dt(self) -> float:
        """Control period ``1 / rate_hz``, s."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class StepConfig:
    """One ``[[trajectory.steps]]``, resolved: from ``t`` (s) the setpoint is ``position`` (NED m)
    with yaw ``yaw_deg`` (an absent key keeps the previous value)."""

    t: float
    position: Vec3
    yaw_deg: float


@dataclass(frozen=True)
class CircleConfig:
    """``[trajectory.circle]``."""

    center: Vec3
    radius: float
    omega: float
    yaw_deg: float = 0.0
    phase_deg: float = 0.0
    spinup: float = 0.0

    def first_point(self) -> Vec3:
        """The circle's point at ``t = 0``: ``center + radius (cos phase, sin phase, 0)``."""
        ph = math.radians(self.phase_deg)
        c = self.center
        return (c[0] + self.radius * math.cos(ph), c[1] + self.radius * math.sin(ph), c[2])


@dataclass(frozen=True)
class WaypointConfig:
    """One ``[[trajectory.waypoints]]``, resolved: the spline passes ``position`` (NED m) with
    yaw ``yaw_deg`` at ``t`` (s after the experiment start; computed from the speed when the
    file gave none)."""

    t: float
    position: Vec3
    yaw_deg: float


@dataclass(frozen=True)
class LemniscateConfig:
    """``[trajectory.lemniscate]`` (Gerono), resolved (``half_width`` always set)."""

    center: Vec3
    half_length: float
    half_width: float
    omega: float
    yaw_deg: float = 0.0
    heading_deg: float = 0.0
    spinup: float = 0.0


@dataclass(frozen=True)
class CsvConfig:
    """``[trajectory.csv]``: the resolved file and its samples (t from 0, s; p NED m; yaw rad;
    v m/s, a m/s^2, yaw_rate rad/s or None). Only the file is compared."""

    file: str
    t: Any = field(default=None, compare=False, repr=False)
    p: Any = field(default=None, compare=False, repr=False)
    yaw: Any = field(default=None, compare=False, repr=False)
    v: Any = field(default=None, compare=False, repr=False)
    a: Any = field(default=None, compare=False, repr=False)
    yaw_rate: Any = field(default=None, compare=False, repr=False)
    columns: tuple[str, ...] = field(default=(), compare=False)

    @property
    def rows(self) -> int:
        return 0 if self.t is None else len(self.t)


@dataclass(frozen=True)
class TrajectoryConfig:
    """``[trajectory]``."""

    kind: str
    start: Vec3
    start_yaw_deg: float
    takeoff_speed: float
    smoothing: float
    yaw_smoothing: float
    steps: tuple[StepConfig, ...] = ()
    circle: CircleConfig | None = None
    waypoints: tuple[WaypointConfig, ...] = ()
    waypoint_speed: float = 0.5
    lemniscate: LemniscateConfig | None = None
    csv: CsvConfig | None = None

    @property
    def tracking_start(self) -> float:
        """Start of the tracking window of the metrics (6.2), s after the experiment start: the
        spin-up of a circle or a lemniscate, else 0."""
        if self.circle is not None:
            return self.circle.spinup
        if self.lemniscate is not None:
            return self.lemniscate.spinup
        return 0.0

    @property
    def has_feedforward(self) -> bool:
        """The trajectory gives a v_d / a_d (circle, waypoints, csv, lemniscate, smoothed steps)."""
        return self.kind in ("circle", "waypoints", "csv", "lemniscate") or (
            self.kind == "steps" and self.smoothing > 0.0)


@dataclass(frozen=True)
class SafetyConfig:
    """``[safety]``."""

    max_tilt_deg: float
    max_rate_deg_s: float
    telemetry_timeout: float
    geofence_min: Vec3
    geofence_max: Vec3
    on_breach: str
    on_interrupt: str
    sensor_check: str = "auto"

    @property
    def max_tilt(self) -> float:
        return math.radians(self.max_tilt_deg)

    @property
    def max_rate(self) -> float:
        return math.radians(self.max_rate_deg_s)


@dataclass(frozen=True)
class MockConfig:
    """``[mock]`` (used only with ``--mock``)."""

    saturation: float
    integrator: str
    seed: int
    noise: bool
    speed: float
    lockstep: bool


@dataclass(frozen=True)
class ExcitationConfig:
    """``[excitation]``: the designed signal added in the EXPERIMENT phase (issue 18).

    Attributes
    ----------
    axis, signal, amplitude, clock_period, bits, seed, f_lo, f_hi, period, unit, start, duration
        The keys (see :data:`KEYS`); ``period`` and ``duration`` resolved (never None).
    dt : float
        The control period 1 / control.rate_hz, s: the signal's sample period.
    values : ndarray
        The signal, one sample per control step from ``start`` (zero-order hold), in the unit
        of the excited channel (rad/s in body-rate mode, normalized torque in torque mode).
    """

    axis: str
    signal: str
    amplitude: float
    clock_period: float
    bits: int
    seed: int
    f_lo: float
    f_hi: float
    period: float
    unit: float
    start: float
    duration: float
    dt: float = field(compare=False, default=0.0)
    values: Any = field(default=None, compare=False, repr=False)

    @property
    def index(self) -> int:
        """0, 1, 2: the excited component of the body-rate / torque vector (FRD)."""
        return EXCITATION_AXES.index(self.axis)

    def at(self, te: float) -> float:
        """The signal at experiment time ``te`` (s since the experiment's t = 0); 0 outside.

        The sample is ``values[k]``, ``k = round((te - start) / dt)``: the experiment's clock,
        not a count of steps, so a lost telemetry sample does not shift the signal.
        """
        k = round((te - self.start) / self.dt)
        v = self.values
        return float(v[k]) if 0 <= k < v.shape[0] else 0.0

    def to_dict(self) -> dict:
        """The ``[excitation]`` keys with their resolved values (:data:`KEYS` order)."""
        return _written(self, "excitation", self)


@dataclass(frozen=True)
class FlightConfig:
    """A validated flight file.

    Attributes
    ----------
    path : str
        The flight file read (not compared: two files giving the same flight are equal).
    flight, link, control, trajectory, safety, mock
        The sections.
    overrides : dict
        The overrides applied, dotted key -> value (as given on the command line).
    warnings : tuple of str
        One short line each, ``"FILE: KEY: warning: ..."`` (e.g. Prop. 2.2's distinct
        eigenvalues); the long form of a shortened one is in :attr:`warning_details`.
    gains_path : str or None
        Absolute path of the gains file applied, if any.
    airframe : Airframe
        The loaded airframe (``offboard.vehicles.airframe.Airframe``); not compared.
    """

    path: str = field(compare=False)
    flight: FlightSection
    link: LinkConfig
    control: ControlConfig
    trajectory: TrajectoryConfig
    safety: SafetyConfig
    mock: MockConfig
    overrides: dict = field(default_factory=dict, compare=False)
    warnings: tuple[str, ...] = field(default=(), compare=False)
    gains_path: str | None = field(default=None, compare=False)
    airframe: Any = field(default=None, compare=False, repr=False)
    #: the long form of each shortened warning (written to the flight log, not printed)
    warning_details: tuple[str, ...] = field(default=(), compare=False)
    #: ``[excitation]``, None when the flight has none
    excitation: ExcitationConfig | None = None

    @property
    def name(self) -> str:
        return self.flight.name

    def to_dict(self) -> dict:
        """Every key with its resolved value, nested as the file (TOML-serializable).

        Derived from :data:`KEYS` (:func:`_written`): every field of the sections' dataclasses
        that is a key, in the dataclasses' field order; a key declared ``written=False`` is left
        out: ``control.gains`` once its values are inlined (``K_r`` and the inner gains, so the
        result does not depend on the gains file still existing), ``K_bar`` (resolved into
        ``K_r``), a waypoint's ``speed`` (resolved into its ``t``).
        """
        return _written(self, "", self)

    def to_toml(self) -> str:
        """The file as flown: every key resolved, overrides and the gains file applied.

        :func:`load_flight` of the text gives an equal :class:`FlightConfig` (with an empty
        ``overrides``). Written by the one TOML writer, :func:`offboard.files.userfile.dump_toml`.
        """
        head = [f"Flight file as flown, written by offboard from {self.path}."]
        if self.overrides:
            head.append("Overrides applied: " + ", ".join(
                f"{k} = {toml_value(v)}" for k, v in self.overrides.items()))
        if self.gains_path:
            head.append(f"Gains file applied (values inlined below): {self.gains_path}")
        return dump_toml(self.to_dict(), header=head)

    def summary(self) -> str:
        """A few lines: law, gains, rates, trajectory (what ``offboard check`` prints), derived
        from :data:`KEYS`: the lines of :data:`DIGEST`, then every key declared ``digest=True``
        that the digest does not place (by table), then the overrides."""
        lines = [text for line in DIGEST for text in _render_line(line, self)]
        lines += _digest_rest(self)
        lines += _render_line(_DIGEST_OVERRIDES, self)
        return "\n".join(lines)


def section_classes() -> dict[str, type]:
    """Table of :data:`SECTIONS` -> the dataclass it is read into, walked from the annotations of
    :class:`FlightConfig` (``"control.command_filter"`` -> :class:`CommandFilterConfig`,
    ``"trajectory.steps[]"`` -> :class:`StepConfig`): the map by which the dataclasses, the
    reading (:meth:`_Reader.section`) and the file as flown (:func:`_written`) meet the keys."""
    import typing

    out: dict[str, type] = {}

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            name = f"{prefix}.{f.name}" if prefix else f.name
            for arg in (hints[f.name], *typing.get_args(hints[f.name])):
                sec = name if name in SECTIONS else f"{name}[]"
                if isinstance(arg, type) and dataclasses.is_dataclass(arg) and sec in SECTIONS:
                    out[sec] = arg
                    walk(arg, sec)

    walk(FlightConfig, "")
    return out


def _fmt(v) -> str:
    if v is None:
        return "-"
    a = np.asarray(v, dtype=float)
    return np.array2string(a, separator=", ", formatter={"float_kind": lambda x: f"{x:g}"}).replace("\n", "")


def _plain(v, kind: type = float):
    """Nested tuples -> nested lists of ``kind`` (for TOML)."""
    if isinstance(v, (tuple, list)):
        return [_plain(x, kind) for x in v]
    return kind(v)


def _dotted_get(root: Any, dotted: str) -> Any:
    """``_dotted_get(cfg, "link.position_source") == cfg.link.position_source``."""
    for part in dotted.split("."):
        root = getattr(root, part)
    return root


def _written(obj: Any, prefix: str, root: Any) -> dict:
    """The TOML table of a section's dataclass, derived from :data:`KEYS` and :data:`SECTIONS`.

    Every field of ``obj`` (in field order) that is a key ``prefix.field`` is written unless
    its :class:`Key` says ``written=False`` or its ``written_when`` condition (read from
    ``root``, the :class:`FlightConfig`) does not hold, or its value is None; vectors and
    matrices as lists of floats (integers for ``integer[3]``). A field that is a table of
    :data:`SECTIONS` is written as a sub-table (None: left out), a tuple of dataclasses of an
    array of tables as that array (empty: left out). Other fields (``source``, the CSV's
    samples, the excitation's signal) are not keys and are not written.
    """
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        name = f"{prefix}.{f.name}" if prefix else f.name
        v = getattr(obj, f.name)
        spec = _KEY_BY_NAME.get(name)
        if spec is not None:
            if not spec.written or v is None:
                continue
            if spec.written_when is not None and _dotted_get(root, spec.written_when[0]) != spec.written_when[1]:
                continue
            if isinstance(v, tuple):
                v = _plain(v, int if spec.type == "integer[3]" else float)
            out[f.name] = v
        elif name in SECTIONS and dataclasses.is_dataclass(v):
            out[f.name] = _written(v, name, root)
        elif f"{name}[]" in SECTIONS and v:
            out[f.name] = [_written(x, f"{name}[]", root) for x in v]
    return out


# ----------------------------------------------------------------------------- TOML writing
def to_toml(data: Mapping[str, Any]) -> str:
    """Serialize a nested dict as TOML: :func:`offboard.files.userfile.dump_toml` (the one writer)."""
    return dump_toml(data)


# ----------------------------------------------------------------------------- docs
def keys_text(width: int = 100) -> str:
    """The key table as plain text (for ``--help`` epilogs): one block per key."""
    import textwrap

    lines = ["Flight file keys (TOML; SI units, degrees only in keys ending _deg):", ""]
    section = None
    for k in KEYS:
        sec, leaf = k.name.rsplit(".", 1)
        if sec != section:
            section = sec
            lines.append(f"[[{sec[:-2]}]]" if sec.endswith("[]") else f"[{sec}]")
        head = f"  {leaf} ({k.type}"
        head += f", {k.unit})" if k.unit else ")"
        head += "  REQUIRED" if k.required else f"  default: {k.default_str()}"
        rng = k.range_str()
        if rng:
            head += f"; allowed: {rng}"
        lines.append(head)
        lines.extend(textwrap.wrap(k.help, width=width, initial_indent="      ",
                                   subsequent_indent="      "))
    return "\n".join(lines)


def keys_markdown() -> str:
    """The key table as a markdown table (for ``docs/flight_schema.md``)."""
    rows = ["| key | type | default | unit | allowed | meaning |", "|---|---|---|---|---|---|"]
    for k in KEYS:
        shown = k.default_text or ("**required**" if k.required else f"`{k.default_str()}`")
        cells = [f"`{k.name}`", k.type, shown,
                 k.unit, k.range_str(), k.help]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows)


# ----------------------------------------------------------------------------- reading
class _Reader:
    """Typed access to the raw dict with errors naming the file and the key."""

    def __init__(self, path: str, origin: dict[str, str]):
        self.path = path
        self.origin = origin  # dotted key -> " (from --law)" etc.

    def err(self, key: str, reason: str) -> FlightFileError:
        return FlightFileError(self.path, key, reason + self.origin.get(_generic(key), ""))

    # -- leaf conversion by the key's declared type
    def value(self, table: Mapping[str, Any], key_name: str, shown: str | None = None):
        """Read the key ``key_name`` (dotted) from its ``table`` per its :class:`Key`: type, range,
        choices; the default if absent. ``shown`` names it in an error (``trajectory.steps[2].t``)."""
        spec = _KEY_BY_NAME[key_name]
        leaf = spec.leaf
        shown = shown or key_name
        if leaf not in table:
            if spec.required:
                raise self.err(shown, "missing required key")
            return spec.default
        raw = table[leaf]
        v = self._convert(spec, raw, shown)
        self._check_range(spec, v, shown)
        return v

    def section(self, data: Mapping[str, Any] | None, name: str, table: Mapping[str, Any] | None = None,
                shown: str | None = None) -> dict[str, Any]:
        """Every key of the table ``name`` (``"control.position"``, ``"trajectory.steps[]"``) read by
        :meth:`value`, in :data:`KEYS` order, by leaf: the keyword arguments of its dataclass.

        ``table`` is the table itself (an item of an array of tables), else it is looked up in
        ``data``; ``shown`` is the table's name in errors (``"trajectory.steps[2]"``).
        """
        t = _table(data or {}, name) if table is None else table
        pre = name if shown is None else shown
        return {k.leaf: self.value(t, k.name, f"{pre}.{k.leaf}") for k in _SECTION_KEYS[name]}

    def _convert(self, spec: Key, raw: Any, shown: str):
        t = spec.type
        if t == "string":
            if not isinstance(raw, str):
                raise self.err(shown, f"expected a string, got {_describe(raw)}")
            if spec.max_len is not None and len(raw) > spec.max_len:
                raise self.err(shown, f"{len(raw)} characters, more than the {spec.max_len} allowed")
            bad = next((i for i, ch in enumerate(raw) if ch not in "\t\n"
                        and (ord(ch) < 32 or 127 <= ord(ch) < 160)), None)
            if bad is not None:
                raise self.err(shown, f"control character U+{ord(raw[bad]):04X} at position {bad}")
            if spec.choices and raw not in spec.choices:
                what = shown.rsplit(".", 1)[-1]
                sugg = difflib.get_close_matches(raw, spec.choices, n=1)
                hint = f"; did you mean {sugg[0]!r}?" if sugg else ""
                raise self.err(shown, f"unknown {what} {raw!r} (expected one of: "
                                      f"{', '.join(spec.choices)}){hint}")
            return raw
        if t == "boolean":
            if not isinstance(raw, bool):
                raise self.err(shown, f"expected true or false, got {_describe(raw)}")
            return raw
        if t == "float":
            return self._number(raw, shown, integer=False)
        if t == "integer":
            return self._number(raw, shown, integer=True)
        if t in ("float[3]", "integer[3]"):
            return self._vector(raw, shown, integer=(t == "integer[3]"))
        if t == "float[3] | float[3][3]":
            if isinstance(raw, list) and raw and all(isinstance(r, list) for r in raw):
                if len(raw) != 3:
                    raise self.err(shown, f"expected 3 numbers or a 3x3 matrix, got {len(raw)} rows")
                return tuple(self._vector(r, f"{shown}[{i}]", integer=False) for i, r in enumerate(raw))
            return self._vector(raw, shown, integer=False)
        raise AssertionError(t)  # pragma: no cover - the table only uses the types above

    def _number(self, raw: Any, shown: str, integer: bool):
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            want = "an integer" if integer else "a number"
            raise self.err(shown, f"expected {want}, got {_describe(raw)}")
        if not math.isfinite(raw):
            raise self.err(shown, f"must be finite, got {raw!r}")
        if integer:
            if float(raw) != int(raw):
                raise self.err(shown, f"expected an integer, got {raw!r}")
            return int(raw)
        return float(raw)

    def _vector(self, raw: Any, shown: str, integer: bool):
        if not isinstance(raw, list) or len(raw) != 3:
            n = f"{len(raw)} values" if isinstance(raw, list) else _describe(raw)
            raise self.err(shown, f"expected a list of 3 {'integers' if integer else 'numbers'}, got {n}")
        return tuple(self._number(x, f"{shown}[{i}]", integer) for i, x in enumerate(raw))

    def _check_range(self, spec: Key, v: Any, shown: str) -> None:
        if spec.lo is None and spec.hi is None:
            return
        if isinstance(v, tuple):  # name the element: "control.position.kp[0]"
            flat = [(f"{shown}[{i}]" + (f"[{j}]" if isinstance(row, tuple) else ""), x)
                    for i, row in enumerate(v)
                    for j, x in enumerate(row if isinstance(row, tuple) else (row,))]
        else:
            flat = [(shown, v)]
        for where, x in flat:
            bad = ((spec.lo is not None and (x < spec.lo or (spec.lo_open and x == spec.lo)))
                   or (spec.hi is not None and (x > spec.hi or (spec.hi_open and x == spec.hi))))
            if bad:
                unit = f" {spec.unit}" if spec.unit else ""
                raise self.err(where, f"value {x:g}{unit} out of range {spec.range_str()}")


def _generic(key: str) -> str:
    return re.sub(r"\[\d+\]", "[]", key)


def _describe(v: Any) -> str:
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, str):
        return f"string {v!r}"
    if isinstance(v, (int, float)):
        return f"{type(v).__name__} {v!r}"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def _check_unknown(data: Mapping[str, Any], path: str) -> None:
    """Refuse every key and table that is not in :data:`KEYS` / :data:`SECTIONS`."""

    def walk(table: Mapping[str, Any], prefix: str, shown_prefix: str) -> None:
        for k, v in table.items():
            name = f"{prefix}{k}"
            shown = f"{shown_prefix}{k}"
            if name in SECTIONS:
                if not isinstance(v, Mapping):
                    raise FlightFileError(path, shown, f"expected a table [{name}], got {_describe(v)}")
                walk(v, name + ".", shown + ".")
            elif f"{name}[]" in SECTIONS:
                if not isinstance(v, list) or not all(isinstance(x, Mapping) for x in v):
                    raise FlightFileError(path, shown, f"expected an array of tables [[{name}]], "
                                                       f"got {_describe(v)}")
                for i, item in enumerate(v):
                    walk(item, f"{name}[].", f"{shown}[{i}].")
            elif name in _KEY_BY_NAME:
                if isinstance(v, Mapping):
                    raise FlightFileError(path, shown, "expected a value, got a table")
            else:
                options = [n[len(prefix):].split(".")[0] for n in list(_KEY_BY_NAME) + list(SECTIONS)
                           if n.startswith(prefix)]
                options = sorted({o.replace("[]", "") for o in options})
                sugg = difflib.get_close_matches(k, options, n=1, cutoff=0.6)
                hint = f" (did you mean {sugg[0]!r}?)" if sugg else ""
                where = f"[{prefix[:-1].replace('[]', '')}]" if prefix else "the top level"
                raise FlightFileError(path, shown, f"unknown key in {where}{hint}")

    walk(data, "", "")


def _table(data: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    t = data
    for part in name.split("."):
        t = t.get(part, {}) if isinstance(t, Mapping) else {}
    return t


def _set_dotted(data: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    t = data
    for part in parts[:-1]:
        nxt = t.get(part)
        if not isinstance(nxt, dict):
            nxt = {}
            t[part] = nxt
        t = nxt
    t[parts[-1]] = value


def _resolve_file(value: str, base_dir: Path | None) -> Path | None:
    """A relative path from the flight file's folder, then from the current folder.

    Anything that exists counts (a directory, a device, a FIFO too): the file's reader
    (:mod:`offboard.files.userfile`) then says what is wrong with it rather than "not found"."""
    from offboard.files.userfile import existing

    p = Path(value).expanduser()
    if p.is_absolute():
        return p if existing(p) else None
    for base in ([base_dir] if base_dir is not None else []) + [Path.cwd()]:
        q = (base / p)
        if existing(q):
            return q.resolve()
    return None


# ----------------------------------------------------------------------------- gains file
def load_gains(path: str | Path) -> dict[str, Any]:
    """Read a gains file written by ``offboard tune``.

    The file is read and validated by :func:`read_gains_file` (the rules of
    :func:`offboard.tuning.gains.read_gains`, without its module: tables ``[roll]``, ``[pitch]``,
    ``[yaw]``, each with ``Kp``, ``Ki``, ``Kd``,
    ``N`` (rate PID (2.36)), ``K_bar`` and ``K_r`` (outer loop, Tables 6.3-6.4); other keys and
    tables are tuning metadata). Here ``K_r`` is also checked against ``K_bar``.

    Returns
    -------
    dict
        ``Kp, Ki, Kd, N, K_r``: 3-tuples over (roll, pitch, yaw).

    Raises
    ------
    FlightFileError
        Naming the gains file and the key: missing file, TOML syntax, missing table or key,
        wrong type or value, ``K_r`` not equal to ``tr(K_bar) I - 2 K_bar`` (section 3.2.2).
    """
    src = str(path)
    doc = read_gains_file(path)
    axes = ("roll", "pitch", "yaw")
    out: dict[str, Any] = {k: tuple(float(doc[a][k]) for a in axes) for k in ("Kp", "Ki", "Kd", "N")}
    K_r = tuple(float(doc[a]["K_r"]) for a in axes)
    K_bar = tuple(float(doc[a]["K_bar"]) for a in axes)
    from_bar = tuple(float(x) for x in _kbar_to_kr(K_bar))
    if not np.allclose(K_r, from_bar, rtol=1e-6, atol=1e-9):
        raise FlightFileError(src, "K_r", f"K_r {list(K_r)} disagrees with K_bar {list(K_bar)} "
                                          f"(which gives K_r = tr(K_bar) - 2 K_bar = {list(from_bar)})")
    out["K_r"] = K_r
    return out


def read_gains_file(path: str | Path) -> dict[str, Any]:
    """The TOML document of a gains file from ``offboard tune``, validated, without importing
    the tuning stack (python-control, scipy.signal: seconds and ~100 MB; issue 17).

    Returns
    -------
    dict
        ``doc["roll"]["Kp"]``, ..., ``doc.get("px4", {})`` (PX4 parameter -> number).

    Raises
    ------
    FlightFileError
        Naming the file, the key (``file`` for the file itself) and the reason: not found, not
        TOML, a missing axis table, a gain that is missing, not a number, not finite or out of
        range, a ``[px4]`` value that is not a finite number.
    """
    src = str(path)

    def refuse(key: str, reason: str) -> FlightFileError:
        return FlightFileError(src, key, f"gains file refused: {reason}")

    doc = load_toml(src, "gains", lambda f, key, reason: refuse(key, reason), key="file")
    return check_gains(doc, refuse)  # the rules of offboard.tuning.gains.read_gains (offboard.files.gainsfile)


def _kbar_to_kr(K_bar):
    from offboard.control.outer_loop import kbar_to_kr

    return kbar_to_kr(np.asarray(K_bar, dtype=float))


def _kr_to_kbar(K_r):
    from offboard.control.outer_loop import kr_to_kbar

    return kr_to_kbar(np.asarray(K_r, dtype=float))


def _as_tuple(a) -> tuple:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        return tuple(float(x) for x in a)
    return tuple(tuple(float(x) for x in row) for row in a)


# ----------------------------------------------------------------------------- loading
def load_flight(path: str | Path, overrides: Mapping[str, Any] | None = None, *,
                load_airframe: bool = True) -> FlightConfig:
    """Read, override and validate a flight file.

    Parameters
    ----------
    path : path
        The TOML flight file.
    overrides : mapping, optional
        Command-line overrides by name (:data:`OVERRIDES`: ``law``, ``feedforward``,
        ``transport``, ``saturation``, ``gains``, ``url``, ``seed``, ``speed``, ``lockstep``)
        or by dotted key; ``None`` values are ignored (an option not given). Applied before
        validation, so an override is checked like the file's own value. A relative
        ``gains`` override is taken from the current folder.
    load_airframe : bool
        Load and validate the airframe (``offboard.vehicles.airframe.load_airframe``); False
        only checks that the file exists (faster, for documentation tools).

    Returns
    -------
    FlightConfig

    Raises
    ------
    FlightFileError
        ``"FILE: KEY: REASON"`` for every refused file (see the module docstring).
    """
    src = str(path)
    data = load_toml(src, "flight", FlightFileError, key="file", not_found="flight file not found")
    return flight_from_dict(data, source=src, base_dir=Path(path).resolve().parent,
                            overrides=overrides, load_airframe=load_airframe)


def flight_from_dict(data: Mapping[str, Any], source: str = "<dict>", base_dir: str | Path | None = None,
                     overrides: Mapping[str, Any] | None = None, *,
                     load_airframe: bool = True) -> FlightConfig:
    """Validate a flight description already parsed from TOML (see :func:`load_flight`)."""
    data = _deepcopy(data)
    base = Path(base_dir) if base_dir is not None else None
    origin: dict[str, str] = {}
    applied: dict[str, Any] = {}
    for name, value in (overrides or {}).items():
        if value is None:
            continue
        dotted = OVERRIDES.get(name, name)
        if dotted not in _KEY_BY_NAME or "[]" in dotted:
            raise FlightFileError(source, f"--{name}", "unknown override (expected one of: "
                                  + ", ".join(OVERRIDES) + ")")
        if dotted == "control.gains" and isinstance(value, (str, Path)):
            value = str(Path(value).expanduser().resolve())
        elif isinstance(value, Path):
            value = str(value)
        _set_dotted(data, dotted, value)
        applied[dotted] = value
        flag = next((k for k, v in OVERRIDES.items() if v == dotted), dotted)
        origin[dotted] = f" (from --{flag.replace('_', '-')})"
    _check_unknown(data, source)
    r = _Reader(source, origin)
    warnings: list[str] = []
    warning_details: list[str] = []  # the long form of a shortened warning (for the flight log)

    # [flight]
    flight = FlightSection(**r.section(data, "flight"))
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]*", flight.name):
        raise r.err("flight.name", f"{flight.name!r} is not a folder name (use letters, digits, '-', '_', '.', "
                                   "starting with a letter or a digit)")
    airframe_value = flight.airframe

    # [control]
    cv = r.section(data, "control")
    rate_hz, law, gains_value = cv["rate_hz"], cv["law"], cv["gains"]
    if flight.duration < 1.0 / rate_hz:
        raise r.err("flight.duration", f"{flight.duration:g} s is shorter than one control period "
                                       f"(1/control.rate_hz = {1.0 / rate_hz:g} s)")
    command_filter = CommandFilterConfig(**r.section(data, "control.command_filter"))
    gains = None
    gains_path = None
    if gains_value is not None:
        gp = _resolve_file(gains_value, base)
        if gp is None:
            raise r.err("control.gains", f"gains file {gains_value!r} not found"
                        + (f" (looked in {base} and {Path.cwd()})" if not Path(gains_value).is_absolute() else ""))
        gains_path = str(gp)
        gains = load_gains(gp)

    # inner loop
    inner_vals = r.section(data, "control.inner")
    if gains is not None:
        it = _table(data, "control.inner")
        overridden = [k for k in ("Kp", "Ki", "Kd", "N") if k in it]
        if overridden:
            warnings.append(f"{source}: control.inner: {', '.join(overridden)} replaced by the gains "
                            f"file {gains_path}")
        inner_vals.update({k: gains[k] for k in ("Kp", "Ki", "Kd", "N")})
    inner = InnerConfig(**inner_vals)

    # hierarchical
    hv = r.section(data, "control.hierarchical")
    K_r, K_bar = hv["K_r"], hv["K_bar"]
    hierarchical = None
    key_kr = "control.hierarchical.K_r"
    if K_r is not None and K_bar is not None:
        raise r.err("control.hierarchical", "give either K_r or K_bar, not both")
    if gains is not None:
        if K_r is not None or K_bar is not None:
            warnings.append(f"{source}: control.hierarchical: "
                            f"{'K_r' if K_r is not None else 'K_bar'} replaced by the gains file {gains_path}")
        K_r, K_bar, src_kr = gains["K_r"], None, "gains file"
        key_kr = "control.gains"
    elif K_r is not None:
        src_kr = "K_r"
    elif K_bar is not None:
        src_kr = "K_bar"
        K_r = _as_tuple(_kbar_to_kr(K_bar))
        key_kr = "control.hierarchical.K_bar"
    else:
        src_kr = ""
    if K_r is None:
        if law == "hierarchical":
            raise r.err("control.hierarchical", "missing K_r or K_bar (exactly one is required for "
                                                "the hierarchical law)")
    else:
        from offboard.control.outer_loop import check_prop22

        K_r_arr = np.asarray(K_r, dtype=float)
        if not np.all(np.abs(K_r_arr) < 1e300):  # eigvalsh does not converge on ~1e308 entries
            raise r.err(key_kr, f"entries must be below 1e300 in magnitude (the commanded rate is "
                                f"K_bar's eigenvalue times the attitude error; see the physical limits), "
                                f"got {_fmt(K_r)}")
        try:
            chk = check_prop22(K_r_arr)
        except np.linalg.LinAlgError as exc:  # pragma: no cover - guarded by the bound above
            raise r.err(key_kr, f"cannot check Proposition 2.2: {exc}") from None
        if chk.errors:
            raise r.err(key_kr, f"violates Proposition 2.2: {'; '.join(chk.errors)}"
                        + (f" (K_r = {_fmt(K_r)})" if key_kr != "control.hierarchical.K_r" else ""))
        if law == "hierarchical":  # (a geodesic flight does not use K_r: no noise)
            for w in chk.warnings:
                short, detail = _short_warning(w)
                warnings.append(f"{source}: {key_kr}: warning: {short}")
                if detail:
                    warning_details.append(f"{source}: {key_kr}: warning: {w}")
        hierarchical = HierarchicalConfig(K_r=tuple(K_r), K_bar=_as_tuple(_kr_to_kbar(K_r)), source=src_kr)

    geodesic = GeodesicConfig(**r.section(data, "control.geodesic"))
    if geodesic.k_min > geodesic.k_max:
        raise r.err("control.geodesic.k_min", f"{geodesic.k_min:g} exceeds k_max = {geodesic.k_max:g} "
                                              "(k(Psi) of (4.21) must decrease with the angle)")

    position = PositionConfig(**r.section(data, "control.position"))
    control = ControlConfig(
        **{**cv, "gains": gains_path},
        command_filter=command_filter,
        hierarchical=hierarchical,
        geodesic=geodesic,
        inner=inner,
        position=position,
    )

    # [link]
    lv = r.section(data, "link")
    url, telemetry_hz, key_value = lv["url"], lv["telemetry_hz"], lv["signing_key"]
    try:
        parsed = parse_url(url)
    except ValueError as exc:
        raise r.err("link.url", str(exc)) from None
    if parsed.scheme != "serial" and parsed.port == 0:  # the grammar lets a listener bind port 0
        raise r.err("link.url", f"port 0 outside 1..65535 in {url!r} (the vehicle could not find a "
                                "link on a port the kernel picks)")
    link = LinkConfig(**{**lv, "telemetry_hz": float(rate_hz if telemetry_hz is None else telemetry_hz),
                         "signing_key": None})
    try:
        mocap_url = parse_url(link.mocap_url)
    except ValueError as exc:
        raise r.err("link.mocap_url", str(exc)) from None
    if mocap_url.scheme != "udpin" or mocap_url.port == 0:
        raise r.err("link.mocap_url", f"{link.mocap_url!r}: expected udpin://HOST:PORT with a port in 1..65535 "
                                      "(the motion-capture bridge sends there)")
    if link.position_source == "mocap" and parsed.scheme in ("udpin", "udpout") and parsed.port == mocap_url.port:
        raise r.err("link.mocap_url", f"port {mocap_url.port} is link.url's: the poses need a port of their own")
    if key_value is not None:
        from offboard.link.signing import KeyFileError, key_file_warnings, load_key

        key_path = _resolve_file(key_value, base)
        if key_path is None:
            raise r.err("link.signing_key", f"key file {key_value!r} not found")
        try:
            load_key(key_path)
        except KeyFileError as exc:
            raise r.err("link.signing_key", str(exc)) from None
        warnings.extend(f"{source}: link.signing_key: warning: {w}" for w in key_file_warnings(key_path))
        if link.transport != "pymavlink":
            raise r.err("link.signing_key", "MAVSDK v4 cannot sign MAVLink 2 messages; use "
                                            'link.transport = "pymavlink"')
        link = dataclasses.replace(link, signing_key=str(key_path))
    if link.target_system == link.source_system:
        raise r.err("link.source_system", f"equals link.target_system ({link.target_system}); our "
                                          "system id must differ from the vehicle's")

    # [safety]
    safety = SafetyConfig(**r.section(data, "safety"))
    for i, axis in enumerate("xyz"):
        if not safety.geofence_min[i] < safety.geofence_max[i]:
            raise r.err("safety.geofence_max", f"{axis}: max {safety.geofence_max[i]:g} m is not above "
                                               f"min {safety.geofence_min[i]:g} m")
    if safety.max_tilt_deg <= position.tilt_max_deg:
        raise r.err("safety.max_tilt_deg", f"{safety.max_tilt_deg:g} deg does not exceed "
                                           f"control.position.tilt_max_deg = {position.tilt_max_deg:g} deg "
                                           "(the controller's own tilt would abort the flight)")
    if safety.telemetry_timeout < 2.0 / link.telemetry_hz:
        raise r.err("safety.telemetry_timeout", f"{safety.telemetry_timeout:g} s is shorter than two "
                                                f"telemetry periods at {link.telemetry_hz:g} Hz")

    # [trajectory]
    trajectory = _trajectory(data, r, flight, safety, 1.0 / rate_hz, base)
    _check_physical_limits(r, flight, control, trajectory)

    # [mock]
    mock = MockConfig(**r.section(data, "mock"))

    # airframe
    airframe = None
    if airframe_value in _PACKAGED_AIRFRAMES:
        af_path = None
    else:
        af_path = _resolve_file(airframe_value, base)
        if af_path is None:
            raise r.err("flight.airframe", f"airframe {airframe_value!r} not found (a packaged name: "
                        f"{', '.join(_PACKAGED_AIRFRAMES)}, or a path to an airframe TOML)")
        flight = dataclasses.replace(flight, airframe=str(af_path))
    if load_airframe:
        from offboard.vehicles.airframe import AirframeError
        from offboard.vehicles.airframe import load_airframe as _load_airframe

        try:
            airframe = _load_airframe(af_path)
        except AirframeError as exc:
            raise r.err("flight.airframe", f"airframe refused: {exc}") from None
        if control.setpoint_mode == "torque":
            _check_inner_loop(r, control, airframe)

    if trajectory.kind in ("waypoints", "csv", "lemniscate"):
        _check_envelope(r, flight, control, safety, trajectory, airframe)

    excitation = _excitation(data, r, flight, control, safety)

    return FlightConfig(
        path=source, flight=flight, link=link, control=control, trajectory=trajectory,
        safety=safety, mock=mock, overrides=applied, warnings=tuple(warnings),
        gains_path=gains_path, airframe=airframe, warning_details=tuple(warning_details),
        excitation=excitation,
    )


def _excitation(data: Mapping[str, Any], r: _Reader, flight: FlightSection, control: ControlConfig,
                safety: SafetyConfig) -> ExcitationConfig | None:
    """``[excitation]`` read, validated and its signal built (:mod:`offboard.ident.signals`)."""
    if "excitation" not in data:
        return None
    v = r.section(data, "excitation")
    dt = 1.0 / control.rate_hz
    eps = 1e-9
    T = flight.duration
    if v["start"] >= T:
        raise r.err("excitation.start", f"{v['start']:g} s is not before the end of the experiment "
                                        f"(flight.duration = {T:g} s)")
    if v["duration"] is None:
        v["duration"] = T - v["start"]
    elif v["start"] + v["duration"] > T + eps:
        raise r.err("excitation.duration", f"start + duration = {v['start'] + v['duration']:g} s runs past "
                                           f"the experiment (flight.duration = {T:g} s)")
    if v["duration"] < dt - eps:
        raise r.err("excitation.duration", f"{v['duration']:g} s is shorter than one control period "
                                           f"({dt:g} s)")
    A = v["amplitude"]
    if control.setpoint_mode == "torque":
        if A > EXCITATION_MAX_TORQUE:
            raise r.err("excitation.amplitude", f"{A:g} (normalized torque, torque mode) exceeds "
                                                f"{EXCITATION_MAX_TORQUE:g}")
    elif A > safety.max_rate / 4.0:
        raise r.err("excitation.amplitude", f"{A:g} rad/s exceeds safety.max_rate_deg_s / 4 = "
                                            f"{safety.max_rate / 4.0:.4g} rad/s (body_rate mode)")
    from offboard.ident import signals

    sig = v["signal"]
    if sig == "prbs":
        m = v["clock_period"] / dt
        if m < 1.0 - 1e-6 or abs(m - round(m)) > 1e-6:
            raise r.err("excitation.clock_period", f"{v['clock_period']:g} s is not a whole number (>= 1) "
                                                   f"of control periods ({dt:g} s)")
        values = signals.prbs(v["duration"], dt, v["clock_period"], A, bits=v["bits"], seed=v["seed"])
    elif sig == "multisine":
        nyq = 0.5 * control.rate_hz
        if v["f_hi"] >= nyq:
            raise r.err("excitation.f_hi", f"{v['f_hi']:g} Hz is not below the Nyquist frequency of the "
                                           f"control rate ({nyq:g} Hz)")
        if v["f_lo"] > v["f_hi"]:
            raise r.err("excitation.f_lo", f"{v['f_lo']:g} Hz exceeds excitation.f_hi = {v['f_hi']:g} Hz")
        if v["period"] is None:
            v["period"] = v["duration"]
        elif v["period"] > v["duration"] + eps:
            raise r.err("excitation.period", f"{v['period']:g} s is longer than excitation.duration = "
                                             f"{v['duration']:g} s")
        lines = math.floor(v["f_hi"] * v["period"] + 1e-9) - max(1, math.ceil(v["f_lo"] * v["period"] - 1e-9)) + 1
        n = int(round(v["duration"] / dt))
        if lines * n > EXCITATION_MAX_WORK:
            raise r.err("excitation.f_hi", f"{lines} lines over {n} samples ({lines * n:.3g} cosines) exceed "
                                           f"{EXCITATION_MAX_WORK:.0e}: narrow the band or shorten the period")
        try:
            values = signals.multisine(v["duration"], dt, v["f_lo"], v["f_hi"], A, period=v["period"])
        except ValueError as exc:
            raise r.err("excitation.period", str(exc)) from None
    else:
        m = v["unit"] / dt
        if m < 1.0 - 1e-6 or abs(m - round(m)) > 1e-6:
            raise r.err("excitation.unit", f"{v['unit']:g} s is not a whole number (>= 1) of control "
                                           f"periods ({dt:g} s)")
        if 7.0 * v["unit"] > v["duration"] + eps:
            raise r.err("excitation.unit", f"the 3-2-1-1 lasts 7 units = {7.0 * v['unit']:g} s, longer "
                                           f"than excitation.duration = {v['duration']:g} s")
        n = int(round(v["duration"] / dt))
        values = signals.doublet_3211(dt, v["unit"], A)
        values = np.concatenate([values, np.zeros(max(0, n - values.shape[0]))])[:n]
    if v["period"] is None:
        v["period"] = v["duration"]
    values = np.asarray(values, dtype=float)
    values.setflags(write=False)
    return ExcitationConfig(**v, dt=dt, values=values)


def _short_warning(w: str) -> tuple[str, bool]:
    """A warning of :func:`offboard.control.outer_loop.check_prop22` as one short line, and
    whether it was shortened (the long form then goes to the flight log).

    Table 6.4's ``K_r = (3, 3, 17)`` opens every hierarchical flight with Proposition 2.2's
    distinct-eigenvalue warning: 300 characters before anything flew (issue 15)."""
    if w.startswith("K_r eigenvalues are not distinct"):
        m = re.search(r"\(\[([^\]]*)\]\)", w)
        eig = ", ".join(f"{float(x):g}" for x in m.group(1).split()) if m else "?"
        return f"equal eigenvalues [{eig}] (Prop. 2.2 only warns; see the log)", True
    return w, False


def _trajectory(data: Mapping[str, Any], r: _Reader, flight: FlightSection,
                safety: SafetyConfig, dt: float, base: Path | None = None) -> TrajectoryConfig:
    t = _table(data, "trajectory")
    tv = r.section(data, "trajectory")
    kind, start, start_yaw = tv["kind"], tv["start"], tv["start_yaw_deg"]
    steps_raw = t.get("steps", [])
    circle = None
    if kind == "circle":
        if "circle" not in t:
            raise r.err("trajectory.circle", "missing table [trajectory.circle] (kind = \"circle\")")
        circle = CircleConfig(**r.section(data, "trajectory.circle"))
        if circle.omega == 0.0:
            raise r.err("trajectory.circle.omega", "must not be 0 (use kind = \"hover\")")
        first = circle.first_point()
        if start is None:
            start = first
        elif math.dist(start, first) > 0.01:
            raise r.err("trajectory.start", f"{_fmt(start)} is not the circle's first point "
                                            f"{_fmt(first)} (centre + radius (cos phase, sin phase, 0))")
        if "start_yaw_deg" not in t:
            start_yaw = circle.yaw_deg
        if circle.spinup >= flight.duration:
            raise r.err("trajectory.circle.spinup", f"{circle.spinup:g} s is not shorter than "
                                                    f"flight.duration = {flight.duration:g} s")
        if steps_raw:
            raise r.err("trajectory.steps", "steps are only used with kind = \"steps\"")
    else:
        if "circle" in t:
            raise r.err("trajectory.circle", f"[trajectory.circle] is only used with kind = \"circle\" "
                                             f"(kind = {kind!r})")
    for sub in ("lemniscate", "csv", "waypoints"):
        if sub in t and kind != sub:
            what = "[[trajectory.waypoints]]" if sub == "waypoints" else f"[trajectory.{sub}]"
            raise r.err(f"trajectory.{sub}", f"{what} is only used with kind = \"{sub}\" (kind = {kind!r})")
    lemniscate = None
    csv = None
    first = None
    if kind == "lemniscate":
        if "lemniscate" not in t:
            raise r.err("trajectory.lemniscate", "missing table [trajectory.lemniscate] (kind = \"lemniscate\")")
        vals = r.section(data, "trajectory.lemniscate")
        if vals["half_width"] is None:
            vals["half_width"] = vals["half_length"] / 2.0
        lemniscate = LemniscateConfig(**vals)
        if lemniscate.omega == 0.0:
            raise r.err("trajectory.lemniscate.omega", "must not be 0 (use kind = \"hover\")")
        if lemniscate.spinup >= flight.duration:
            raise r.err("trajectory.lemniscate.spinup", f"{lemniscate.spinup:g} s is not shorter than "
                                                        f"flight.duration = {flight.duration:g} s")
        first, first_key = lemniscate.center, "the lemniscate's first point (its centre)"
        if "start_yaw_deg" not in t:
            start_yaw = lemniscate.yaw_deg
    elif kind == "csv":
        if "csv" not in t:
            raise r.err("trajectory.csv", "missing table [trajectory.csv] (kind = \"csv\")")
        csv = _read_trajectory_csv(r, r.section(data, "trajectory.csv")["file"], base, start_yaw)
        first, first_key = tuple(float(x) for x in csv.p[0]), "the CSV's first row"
        if "start_yaw_deg" not in t:
            start_yaw = math.degrees(float(csv.yaw[0]))
        elif abs(math.degrees(float(csv.yaw[0])) - start_yaw) > 0.5 and ("yaw" in csv.columns
                                                                          or "yaw_deg" in csv.columns):
            raise r.err("trajectory.start_yaw_deg", f"{start_yaw:g} deg is not the CSV's first yaw "
                                                    f"{math.degrees(float(csv.yaw[0])):.4g} deg")
        t_end = float(csv.t[-1])
        if t_end < flight.duration:
            try:
                gen_end = _csv_end_speed(csv)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                raise r.err("trajectory.csv.file", f"{csv.file}: cannot interpolate the samples: {exc}") from None
            if gen_end > 0.1:
                raise r.err("trajectory.csv.file", f"{csv.file}: ends at t = {t_end:g} s, before flight.duration "
                                                   f"= {flight.duration:g} s, moving at {gen_end:.3g} m/s (the last "
                                                   "point is held after it: end the file at rest, below 0.1 m/s, or "
                                                   "shorten flight.duration)")
    if first is not None:
        if start is None:
            start = first
        elif math.dist(start, first) > 0.01:
            raise r.err("trajectory.start", f"{_fmt(start)} is not {first_key} {_fmt(first)}")
    if start is None:
        raise r.err("trajectory.start", "missing required key")
    waypoints: list[WaypointConfig] = []
    waypoint_speed = tv["waypoint_speed"]
    if kind == "waypoints":
        raw = t.get("waypoints", [])
        if not raw:
            raise r.err("trajectory.waypoints", "kind = \"waypoints\" needs at least one [[trajectory.waypoints]]")
        if len(raw) > MAX_WAYPOINTS:
            raise r.err("trajectory.waypoints", f"{len(raw)} waypoints, more than the {MAX_WAYPOINTS} allowed "
                                                "(one dense linear system of 6 unknowns per waypoint)")
        pos, yaw, t_prev = tuple(start), start_yaw, 0.0
        for i, wt in enumerate(raw):
            pre = f"trajectory.waypoints[{i}]"
            wv = r.section(None, "trajectory.waypoints[]", wt, pre)
            tw, sp, pw, yw = wv["t"], wv["speed"], wv["position"], wv["yaw_deg"]
            if pw is None and yw is None:
                raise r.err(pre, "a waypoint needs position and/or yaw_deg")
            if tw is not None and sp is not None:
                raise r.err(f"{pre}.speed", "give t or speed, not both")
            new_pos = pos if pw is None else tuple(pw)
            new_yaw = yaw if yw is None else yw
            if tw is None:
                from offboard.flight.trajectory import waypoint_times

                if math.dist(pos, new_pos) == 0.0 and new_yaw == yaw:
                    raise r.err(pre, "the same position and yaw as the previous point: give t to hold there")
                tw = waypoint_times(pos, yaw, [(None, new_pos, new_yaw, sp or waypoint_speed)])[0] + t_prev
                shown_t = f"{tw:g} s (from the speed)"
            else:
                shown_t = f"{tw:g} s"
            if tw - t_prev < dt * (1.0 - 1e-9):
                raise r.err(f"{pre}.t", f"{shown_t} is not at least one control period ({dt:g} s) after the "
                                        f"previous point ({t_prev:g} s)")
            if tw > flight.duration + 1e-9:
                raise r.err(f"{pre}.t", f"{shown_t} is after the end of the experiment (flight.duration = "
                                        f"{flight.duration:g} s)")
            waypoints.append(WaypointConfig(t=float(tw), position=new_pos, yaw_deg=float(new_yaw)))
            pos, yaw, t_prev = new_pos, new_yaw, float(tw)
    steps: list[StepConfig] = []
    if kind == "steps":
        if not steps_raw:
            raise r.err("trajectory.steps", "kind = \"steps\" needs at least one [[trajectory.steps]]")
        if len(steps_raw) > MAX_STEPS:
            raise r.err("trajectory.steps", f"{len(steps_raw)} steps, more than the {MAX_STEPS} allowed "
                                            "(one summary line each)")
        pos, yaw, t_prev = start, start_yaw, -math.inf
        for i, st in enumerate(steps_raw):
            pre = f"trajectory.steps[{i}]"
            sv = r.section(None, "trajectory.steps[]", st, pre)
            ts, p, y = sv["t"], sv["position"], sv["yaw_deg"]
            if ts <= t_prev:
                raise r.err(f"{pre}.t", f"{ts:g} s is not after the previous step ({t_prev:g} s)")
            if ts - t_prev < dt * (1.0 - 1e-9):
                raise r.err(f"{pre}.t", f"{ts:g} s is {ts - t_prev:g} s after the previous step, less than "
                                        f"one control period (1/control.rate_hz = {dt:g} s)")
            if ts >= flight.duration:
                raise r.err(f"{pre}.t", f"{ts:g} s is not before the end of the experiment "
                                        f"(flight.duration = {flight.duration:g} s)")
            if p is None and y is None:
                raise r.err(pre, "a step needs position and/or yaw_deg")
            pos = pos if p is None else p
            yaw = yaw if y is None else y
            steps.append(StepConfig(t=ts, position=tuple(pos), yaw_deg=yaw))
            t_prev = ts
    elif steps_raw:
        raise r.err("trajectory.steps", f"steps are only used with kind = \"steps\" (kind = {kind!r})")
    traj = TrajectoryConfig(
        kind=kind, start=tuple(start), start_yaw_deg=start_yaw,
        takeoff_speed=tv["takeoff_speed"], smoothing=tv["smoothing"], yaw_smoothing=tv["yaw_smoothing"],
        steps=tuple(steps), circle=circle, waypoints=tuple(waypoints), waypoint_speed=waypoint_speed,
        lemniscate=lemniscate, csv=csv,
    )
    # every setpoint inside the geofence and above the ground (NED: z < 0)
    points: list[tuple[str, Vec3]] = [("trajectory.start", traj.start)]
    points += [(f"trajectory.steps[{i}].position", st.position) for i, st in enumerate(steps)]
    points += [(f"trajectory.waypoints[{i}].position", w.position) for i, w in enumerate(waypoints)]
    if circle is not None:
        c = circle.center
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            points.append(("trajectory.circle", (c[0] + sx * circle.radius, c[1] + sy * circle.radius, c[2])))
    for key, p in points:
        for i, axis in enumerate("xyz"):
            if not safety.geofence_min[i] <= p[i] <= safety.geofence_max[i]:
                raise r.err(key, f"{axis} = {p[i]:g} m is outside the geofence "
                                 f"[{safety.geofence_min[i]:g}, {safety.geofence_max[i]:g}] m")
        if p[2] > -0.1:
            raise r.err(key, f"z = {p[2]:g} m is not above the ground (NED: z < -0.1 m is at least "
                             "10 cm up)")
    return traj


def _read_trajectory_csv(r: _Reader, value: str, base: Path | None, start_yaw_deg: float) -> CsvConfig:
    """Read and validate the CSV of ``trajectory.csv.file`` (see the key's help); every refusal is
    ``FLIGHT: trajectory.csv.file: CSV: line N: reason``."""
    from offboard.files.userfile import UserFileError, read_text

    key = "trajectory.csv.file"
    path = _resolve_file(value, base)
    if path is None:
        raise r.err(key, f"CSV {value!r} not found" + (f" (looked in {base} and {Path.cwd()})"
                                                      if base is not None and not Path(value).is_absolute() else ""))
    try:
        text = read_text(path, "trajectory CSV", limit=CSV_MAX_BYTES)
    except UserFileError as exc:
        raise r.err(key, f"{path}: {exc.reason}") from None

    def bad(line: int | None, why: str) -> FlightFileError:
        return r.err(key, f"{path}: " + (f"line {line}: " if line else "") + why)

    header = None
    rows: list[list[float]] = []
    for ln, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip() for c in s.split(",")]
        if header is None:
            header = cells
            unknown = [c for c in header if c not in CSV_COLUMNS]
            if unknown:
                sugg = difflib.get_close_matches(unknown[0], CSV_COLUMNS, n=1)
                raise bad(ln, f"unknown column {unknown[0]!r} (expected a header naming columns of: "
                              f"{', '.join(CSV_COLUMNS)})" + (f"; did you mean {sugg[0]!r}?" if sugg else ""))
            dup = next((c for c in header if header.count(c) > 1), None)
            if dup:
                raise bad(ln, f"column {dup!r} appears twice")
            missing = [c for c in ("t", "x", "y", "z") if c not in header]
            if missing:
                raise bad(ln, f"missing column {missing[0]!r} (t, x, y, z are required)")
            if "yaw" in header and "yaw_deg" in header:
                raise bad(ln, "give yaw (rad) or yaw_deg, not both")
            vel = [c for c in ("vx", "vy", "vz", "ax", "ay", "az") if c in header]
            if vel and len(vel) != 6:
                miss = [c for c in ("vx", "vy", "vz", "ax", "ay", "az") if c not in header]
                raise bad(ln, f"columns {', '.join(vel)} without {', '.join(miss)} (the feedforward needs "
                              "vx, vy, vz and ax, ay, az together, or none)")
            continue
        if len(cells) != len(header):
            raise bad(ln, f"{len(cells)} values, the header has {len(header)} columns")
        row = []
        for name, c in zip(header, cells):
            try:
                v = float(c)
            except ValueError:
                raise bad(ln, f"{name}: {c[:40]!r} is not a number") from None
            if not math.isfinite(v):
                raise bad(ln, f"{name}: must be finite, got {c[:40]!r}")
            if abs(v) > CSV_MAX_ABS:
                raise bad(ln, f"{name}: {v:g} is beyond +-{CSV_MAX_ABS:g} (no hall is that large)")
            row.append(v)
        rows.append(row)
        if len(rows) > CSV_MAX_ROWS:
            raise bad(ln, f"more than the {CSV_MAX_ROWS} rows allowed")
    if header is None:
        raise bad(None, "empty (expected a header line naming the columns, then rows)")
    if len(rows) < 2:
        raise bad(None, f"{len(rows)} data row(s); at least 2 are needed")
    a = np.array(rows, dtype=float)
    col = {n: a[:, i] for i, n in enumerate(header)}
    t = col["t"] - col["t"][0]
    dts = np.diff(t)
    if np.any(dts <= 0.0):
        i = int(np.flatnonzero(dts <= 0.0)[0])
        raise bad(None, f"t is not strictly increasing: row {i + 2} (t = {col['t'][i + 1]:g} s) is not after "
                        f"row {i + 1} (t = {col['t'][i]:g} s)")
    if np.any(dts < 1e-4):
        i = int(np.flatnonzero(dts < 1e-4)[0])
        raise bad(None, f"rows {i + 1} and {i + 2} are {dts[i]:.3g} s apart, less than 0.1 ms")
    if t[-1] > 3600.0:
        raise bad(None, f"spans {t[-1]:g} s, more than 1 h")
    p = np.column_stack([col["x"], col["y"], col["z"]])
    if "yaw" in col:
        yaw = col["yaw"]
    elif "yaw_deg" in col:
        yaw = np.radians(col["yaw_deg"])
    else:
        yaw = np.full(t.size, math.radians(start_yaw_deg))
    if np.any(np.abs(yaw) > 4.0 * math.pi):
        raise bad(None, "a yaw beyond +-720 deg (the yaw is absolute, not wrapped)")
    v = acc = None
    if "vx" in col:
        v = np.column_stack([col["vx"], col["vy"], col["vz"]])
        acc = np.column_stack([col["ax"], col["ay"], col["az"]])
    yr = col.get("yaw_rate")
    for arr in (v, acc, yr):
        if arr is not None:
            arr.flags.writeable = False
    for arr in (t, p, yaw):
        arr.flags.writeable = False
    return CsvConfig(file=str(path), t=t, p=p, yaw=yaw, v=v, a=acc, yaw_rate=yr, columns=tuple(header))


def _csv_end_speed(csv: CsvConfig) -> float:
    """Speed of the CSV's interpolant at its last row, m/s."""
    from offboard.flight.trajectory import CsvTrajectory

    with np.errstate(all="ignore"):
        gen = CsvTrajectory(csv.t, csv.p, csv.yaw, csv.v, csv.a, csv.yaw_rate)
        return float(np.linalg.norm(gen.poly.evaluate(float(csv.t[-1]) - 1e-9)[1][:3]))


def _check_envelope(r: _Reader, flight: FlightSection, control: ControlConfig, safety: SafetyConfig,
                    trajectory: TrajectoryConfig, airframe) -> None:
    """Sample the experiment's setpoints every :data:`ENVELOPE_DT` s (at most
    :data:`ENVELOPE_MAX_SAMPLES`) and refuse the first that leaves the envelope: outside the
    geofence, not 10 cm above the ground, a tilt of the feedforward thrust ``g e3 - a_d``
    beyond ``control.position.tilt_max_deg``, or (airframe known) a thrust ``m |g e3 - a_d|``
    beyond ``thrust_max 4 T_max`` (the position loop's own limits, (2.16)-(2.17): a setpoint
    beyond them is not tracked, it saturates)."""
    from offboard.flight.trajectory import make_trajectory

    try:
        with np.errstate(all="ignore"):
            gen = make_trajectory(trajectory)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise r.err(f"trajectory.{trajectory.kind}", f"cannot build the trajectory: {exc}") from None
    key = {"csv": "trajectory.csv.file", "lemniscate": "trajectory.lemniscate"}.get(trajectory.kind)
    times = [w.t for w in trajectory.waypoints]
    n = int(min(ENVELOPE_MAX_SAMPLES, math.ceil(flight.duration / ENVELOPE_DT))) + 1
    g = 9.80665
    tilt_max = control.position.tilt_max_deg
    f_max = None
    if airframe is not None:
        f_max = control.position.thrust_max * 4.0 * float(airframe.T_max) / float(airframe.mass)
    pre = f"{trajectory.csv.file}: " if trajectory.csv is not None else ""
    for ts in np.linspace(0.0, flight.duration, n):
        ts = float(ts)
        with np.errstate(all="ignore"):
            sp = gen(ts)
        where = key
        if where is None:  # waypoints: the leg being flown
            k = min(bisect_left(times, ts), len(times) - 1)
            where = f"trajectory.waypoints[{k}]"
        p, a = sp.p_d, sp.a_d
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(a)) and np.all(np.isfinite(sp.v_d))):
            raise r.err(where, pre + f"the setpoint at t = {ts:.2f} s is not finite")
        for i, axis in enumerate("xyz"):
            if not safety.geofence_min[i] <= p[i] <= safety.geofence_max[i]:
                raise r.err(where, pre + f"at t = {ts:.2f} s the trajectory passes {axis} = {p[i]:.3g} m, outside the "
                                   f"geofence [{safety.geofence_min[i]:g}, {safety.geofence_max[i]:g}] m")
        if p[2] > -0.1:
            raise r.err(where, pre + f"at t = {ts:.2f} s the trajectory passes z = {p[2]:.3g} m, not above the ground "
                               "(NED: z < -0.1 m)")
        fz = g - float(a[2])
        fxy = math.hypot(float(a[0]), float(a[1]))
        tilt = math.degrees(math.atan2(fxy, fz))
        if tilt > tilt_max:
            raise r.err(where, pre + f"at t = {ts:.2f} s the trajectory asks |a_xy| = {fxy:.3g} m/s^2 with a_z = "
                               f"{float(a[2]):.3g} m/s^2, a tilt of {tilt:.3g} deg, above "
                               f"control.position.tilt_max_deg = {tilt_max:g} deg (slow it down)")
        if f_max is not None and math.hypot(fxy, fz) > f_max:
            raise r.err(where, pre + f"at t = {ts:.2f} s the trajectory asks a thrust of {math.hypot(fxy, fz):.3g} "
                               f"m/s^2 per kg, above control.position.thrust_max x 4 T_max / m = {f_max:.3g} "
                               "m/s^2 (slow it down)")


def _check_physical_limits(r: _Reader, flight: FlightSection, control: ControlConfig,
                           trajectory: TrajectoryConfig) -> None:
    """Refuse values that pass their key's range but mean nothing physically (see the keys' help).

    Each bound is derived from the control period ``h = 1/control.rate_hz``, the gyro's range
    (:data:`GYRO_RANGE_DEG_S`) or the cascade structure of the law (position loop slower than
    the attitude loop it commands); only the law that flies is checked against its bounds.
    """
    h = control.dt
    rate_hz = control.rate_hz
    # durations: 0 or at least one control period (flight.duration: checked with control.rate_hz)
    for key, v in (("trajectory.smoothing", trajectory.smoothing),
                   ("trajectory.yaw_smoothing", trajectory.yaw_smoothing),
                   ("trajectory.circle.spinup", trajectory.circle.spinup if trajectory.circle else 0.0)):
        if 0.0 < v < h:
            raise r.err(key, f"{v:g} s is neither 0 nor at least one control period "
                             f"(1/control.rate_hz = {h:g} s)")
    # command filter (2.37): time constant within the experiment, below the Nyquist frequency
    cf = control.command_filter
    key = "control.command_filter.omega_n"
    tau_f = 1.0 / (cf.xi * cf.omega_n) if cf.xi * cf.omega_n > 0.0 else math.inf
    if tau_f > flight.duration:
        raise r.err(key, f"{cf.omega_n:g} rad/s gives the filter a time constant 1/(xi omega_n) = "
                         f"{tau_f:.3g} s, longer than the experiment (flight.duration = "
                         f"{flight.duration:g} s): its w_d would stay ~0")
    nyquist = math.pi * rate_hz
    if cf.omega_n > nyquist:
        raise r.err(key, f"{cf.omega_n:g} rad/s is above the Nyquist frequency of the control rate "
                         f"(pi control.rate_hz = {nyquist:.4g} rad/s)")
    # attitude loop: the largest rate the feedback commands, and its tilt bandwidth
    w_gyro = math.radians(GYRO_RANGE_DEG_S)
    w_sampled = MAX_OMEGA_H * rate_hz
    w_max = min(w_gyro, w_sampled)
    why = (f"the gyro's range {GYRO_RANGE_DEG_S:g} deg/s = {w_gyro:.1f} rad/s" if w_gyro <= w_sampled
           else f"{MAX_OMEGA_H:g} control.rate_hz = {w_sampled:g} 1/s (omega h <= {MAX_OMEGA_H:g})")
    if control.law == "hierarchical" and control.hierarchical is not None:
        K_bar = np.asarray(_kr_to_kbar(control.hierarchical.K_r_matrix), dtype=float)
        K_bar = np.diag(K_bar) if K_bar.ndim == 1 else K_bar
        lam = float(np.max(np.linalg.eigvalsh((K_bar + K_bar.T) / 2)))
        key = {"K_bar": "control.hierarchical.K_bar", "gains file": "control.gains"}.get(
            control.hierarchical.source, "control.hierarchical.K_r")
        if lam > w_max:
            raise r.err(key, f"largest K_bar eigenvalue {lam:.4g} 1/s: the feedback would command up to "
                             f"{lam:.4g} rad/s (at a 90 deg error), above {why}")
        w_att = float(np.min(np.linalg.eigvalsh((K_bar[:2, :2] + K_bar[:2, :2].T) / 2)))
        att_txt = f"the tilt gain of K_bar (smaller roll / pitch eigenvalue) {w_att:.4g} 1/s"
    else:
        g = control.geodesic
        w_geo = math.hypot(g.k2, 2.0 * g.k_max)
        if w_geo > w_max:
            raise r.err("control.geodesic.k2", f"sqrt(k2^2 + 4 k_max^2) = {w_geo:.4g} rad/s, the largest rate "
                                               f"(4.20) commands, is above {why}")
        w_att = g.k2
        att_txt = f"the geodesic tilt gain k2 = {w_att:g} 1/s"
    # position loop (2.16) per axis: s^3 + kd s^2 + kp s + ki stable and slower than the attitude
    p = control.position
    for i, axis in enumerate("xyz"):
        kp, kd, ki = p.kp[i], p.kd[i], p.ki[i]
        if not kd * kp > ki:
            raise r.err(f"control.position.ki[{i}]", f"{axis}: ki = {ki:g} is not below kd kp = {kd * kp:g}: "
                                                     "the position loop s^3 + kd s^2 + kp s + ki is unstable "
                                                     "(Routh-Hurwitz)")
        # the closed loop of the form flown: "px4" is the PID with kp + c, c = (ki/kp)(kd - ki/kp)
        # (PositionController; its root at ki/kp is cancelled by the zero of kp s + ki)
        kp_eff = kp + ki / kp * (kd - ki / kp) if p.anti_windup == "px4" else kp
        fastest = float(np.max(np.abs(np.roots([1.0, kd, kp_eff, ki]))))
        if fastest >= w_att:
            raise r.err(f"control.position.kp[{i}]", f"{axis}: the position loop (kp {kp:g}, kd {kd:g}, ki {ki:g}) "
                                                     f"has a root at {fastest:.4g} rad/s, not slower than the "
                                                     f"attitude loop it commands ({att_txt})")


def _check_inner_loop(r: _Reader, control: ControlConfig, airframe) -> None:
    """Torque mode runs the rate PID (2.36) here, once per control step: its crossover and its
    derivative filter must be representable at the control rate (see the keys' help)."""
    rate_hz = control.rate_hz
    b = np.asarray(airframe.high_frequency_gain, dtype=float)
    src = "control.gains" if control.gains else "control.inner"
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        kp, n = control.inner.Kp[i], control.inner.N[i]
        if math.isfinite(b[i]) and b[i] * kp > MAX_OMEGA_H * rate_hz:
            raise r.err(f"{src}.Kp[{i}]" if src == "control.inner" else src,
                        f"{axis}: the rate loop's crossover b Kp = {b[i]:.4g} x {kp:g} = {b[i] * kp:.4g} rad/s "
                        f"(b = the plant's C B) is above {MAX_OMEGA_H:g} control.rate_hz = "
                        f"{MAX_OMEGA_H * rate_hz:g} 1/s (torque mode: the loop runs once per control step)")
        if n > math.pi * rate_hz:
            raise r.err(f"{src}.N[{i}]" if src == "control.inner" else src,
                        f"{axis}: derivative filter N = {n:g} rad/s is above the Nyquist frequency "
                        f"pi control.rate_hz = {math.pi * rate_hz:.4g} rad/s (torque mode)")


def _deepcopy(v):
    if isinstance(v, Mapping):
        return {k: _deepcopy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_deepcopy(x) for x in v]
    return v
