"""PX4's commander, reduced to what MAVLink clients observe: modes, arming, failsafes.

A pure state machine (no sockets, no clock: every call takes the simulation time ``t`` in
seconds), after PX4 ``src/modules/commander`` (v1.14 and later):

* **User intention and navigation state.** A mode command changes the *user-intended*
  mode (``UserModeIntention::change``); the *navigation state* the vehicle flies (and the
  HEARTBEAT reports) is the intention unless a failsafe overrides it
  (``Failsafe::checkModeFallback`` and the fall-through of
  ``FailsafeBase::getSelectedAction``: Position -> Altitude -> Stabilized -> Hold ->
  Return -> Land -> Descend -> Termination, taking the first mode that can run). The
  override ends when its condition ends (PX4's default ``WhenConditionClears``): a vehicle
  that lost its offboard stream returns to OFFBOARD when setpoints come back, as PX4 does.
* **Mode changes** (``MAV_CMD_DO_SET_MODE``, ``SET_MODE``, ``NAV_TAKEOFF``, ``NAV_LAND``,
  ``DO_REPOSITION`` with the mode-switch flag: Hold at the given position):
  accepted (``MAV_RESULT_ACCEPTED``) when the mode can run or the vehicle is disarmed;
  otherwise ``TEMPORARILY_REJECTED``. OFFBOARD is refused without a setpoint stream newer
  than ``COM_OF_LOSS_T`` even while disarmed (DESIGN.md; PX4 accepts it disarmed and then
  flies the fallback). Unknown custom main modes are ACCEPTED without effect, unknown AUTO
  sub-modes are refused, as PX4 does. Return (``DO_SET_MODE`` AUTO/RTL or
  ``MAV_CMD_NAV_RETURN_TO_LAUNCH``) runs with a global position (not with ``SIM_GPS_FAIL``),
  as PX4's; the navigator part is :meth:`mock_fcu.px4_autopilot.SimulatedPX4._rtl_start`.
  Modes the mock does not fly (Mission: no mission; Follow, Precision land) are refused
  like modes that cannot run.
* **Arming** (``MAV_CMD_COMPONENT_ARM_DISARM``): the preflight checks always run for a
  command that came over MAVLink, even with the 21196 force code (PX4 ``arm(reason,
  cmd.from_external || !forced)``); a failure answers ``TEMPORARILY_REJECTED`` (PX4's result
  for ``TRANSITION_DENIED``) with a critical STATUSTEXT saying why. A preflight failure can
  be injected with the parameter ``SIM_FAIL_ARM``. Disarming needs ``landed`` or
  ``maybe_landed`` unless forced (21196): "Disarming denied: not landed".
* **Offboard loss**: in OFFBOARD, no setpoint for more than ``COM_OF_LOSS_T`` -> the action
  ``COM_OBL_RC_ACT`` (0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold,
  6 Terminate, 7 Disarm), through the fall-through above (Hold and Return cannot run
  without GPS, so they fall through to Land). The three manual actions (0-2) need
  manual control (a joystick's MANUAL_CONTROL or an RC_CHANNELS_OVERRIDE, see
  :meth:`Commander.set_manual_control`): as PX4 (``Failsafe::checkModeFallback``: with
  ``manual_control_signal_lost`` the action of ``NAV_RCL_ACT`` is taken instead) without it
  they become ``NAV_RCL_ACT``'s (default 2 Return; genuine PX4 SITL SIH without RC,
  ``COM_OBL_RC_ACT`` 0, was seen to switch to Return about 1.2-1.8 s after the last
  setpoint, climb to the return altitude, fly home and land).
* **Manual control** (``HealthAndArmingChecks/checks/modeCheck.cpp``, ``rcAndDataLinkCheck``):
  without it (``manual_control_signal_lost``) the modes that need it (Manual, Stabilized,
  Acro, Altitude, Position: ``mode_requirements.cpp``) can neither run nor arm ("Arming
  denied: Resolve system health failures first"); with it, arming in Altitude / Position
  needs the throttle stick at most 0.2 above centre ("Arming denied: throttle above
  center") and in Manual / Stabilized / Acro below -0.8 ("Arming denied: high throttle")
  (``Commander::arm``). Manual control lost while armed, if it was there at arming
  (``Failsafe::checkStateAndMode``: ``_manual_control_lost_at_arming``) and
  ``COM_RC_IN_MODE`` is not 4: the action of ``NAV_RCL_ACT`` (1 Hold, 2 Return, 3 Land,
  5 Terminate, 6 Disarm; 0 none), held until the user changes the mode or disarms
  (``ClearCondition::OnModeChangeOrDisarm``), after a "delayed Hold" of ``COM_FAIL_ACT_T``
  s (default 5; not before Hold, Terminate, Disarm): genuine PX4 SITL said "Failsafe
  activated: entering Hold for 5 seconds", then "Failsafe activated" and returned.
* **Geofence breach** (:meth:`Commander.set_geofence_breached`, the navigator's check in
  :mod:`mock_fcu.geofence`): ``GF_ACTION`` 2 Hold, 3 Return, 4 Terminate, 5 Land in every
  mode, OFFBOARD included (``Failsafe::fromGfActParam``), held until a mode change or disarm;
  genuine PX4 SITL flying OFFBOARD out of an inclusion circle switched to Hold.
* **Auto-disarm**: ``COM_DISARM_LAND`` s after landing once the vehicle has taken off;
  ``COM_DISARM_PRFLT`` s after arming if it never took off (``Commander::checkForAutoDisarm``).
* **HEARTBEAT fields**: ``base_mode`` = CUSTOM_MODE_ENABLED, SAFETY_ARMED when armed, and the
  flags PX4 derives from ``vehicle_control_mode`` (MANUAL_INPUT, STABILIZE, GUIDED, AUTO);
  ``custom_mode = main << 16 | sub << 24``; ``system_status`` STANDBY / ACTIVE / CRITICAL
  (armed in a failsafe) / FLIGHT_TERMINATION (``streams/HEARTBEAT.hpp``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Mapping

__all__ = [
    "NavState",
    "MavResult",
    "Severity",
    "MODE_NAMES",
    "PX4_CUSTOM_MODE",
    "Event",
    "Commander",
    "custom_mode_of",
    "nav_state_of_custom_mode",
]


class NavState(IntEnum):
    """PX4 ``vehicle_status.nav_state`` values of the modes the mock knows."""

    MANUAL = 0
    ALTCTL = 1
    POSCTL = 2
    AUTO_MISSION = 3
    AUTO_LOITER = 4
    AUTO_RTL = 5
    ACRO = 10
    DESCEND = 12
    TERMINATION = 13
    OFFBOARD = 14
    STAB = 15
    AUTO_FOLLOW_TARGET = 19
    AUTO_PRECLAND = 20
    AUTO_TAKEOFF = 17
    AUTO_LAND = 18


class MavResult(IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(IntEnum):
    """MAV_SEVERITY of a STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


#: Mode names as PX4 prints them.
MODE_NAMES = {
    NavState.MANUAL: "Manual", NavState.ALTCTL: "Altitude", NavState.POSCTL: "Position",
    NavState.AUTO_MISSION: "Mission", NavState.AUTO_LOITER: "Hold", NavState.AUTO_RTL: "Return",
    NavState.ACRO: "Acro", NavState.DESCEND: "Descend", NavState.TERMINATION: "Termination",
    NavState.OFFBOARD: "Offboard", NavState.STAB: "Stabilized",
    NavState.AUTO_FOLLOW_TARGET: "Follow Target", NavState.AUTO_PRECLAND: "Precision Land",
    NavState.AUTO_TAKEOFF: "Takeoff", NavState.AUTO_LAND: "Land",
}

# PX4 custom main modes and AUTO sub-modes (px4_custom_mode.h).
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6
SUB_FOLLOW_TARGET, SUB_PRECLAND = 8, 9

#: nav_state -> (custom main mode, custom sub mode), PX4 ``get_px4_custom_mode``.
PX4_CUSTOM_MODE = {
    NavState.MANUAL: (MAIN_MANUAL, 0), NavState.ALTCTL: (MAIN_ALTCTL, 0),
    NavState.POSCTL: (MAIN_POSCTL, 0), NavState.AUTO_MISSION: (MAIN_AUTO, SUB_MISSION),
    NavState.AUTO_LOITER: (MAIN_AUTO, SUB_LOITER), NavState.AUTO_RTL: (MAIN_AUTO, SUB_RTL),
    NavState.ACRO: (MAIN_ACRO, 0), NavState.DESCEND: (MAIN_AUTO, SUB_LAND),
    NavState.TERMINATION: (MAIN_MANUAL, 0), NavState.OFFBOARD: (MAIN_OFFBOARD, 0),
    NavState.STAB: (MAIN_STABILIZED, 0), NavState.AUTO_FOLLOW_TARGET: (MAIN_AUTO, SUB_FOLLOW_TARGET),
    NavState.AUTO_PRECLAND: (MAIN_AUTO, SUB_PRECLAND), NavState.AUTO_TAKEOFF: (MAIN_AUTO, SUB_TAKEOFF),
    NavState.AUTO_LAND: (MAIN_AUTO, SUB_LAND),
}

_AUTO_SUB = {SUB_LOITER: NavState.AUTO_LOITER, SUB_MISSION: NavState.AUTO_MISSION,
             SUB_RTL: NavState.AUTO_RTL, SUB_TAKEOFF: NavState.AUTO_TAKEOFF,
             SUB_LAND: NavState.AUTO_LAND, SUB_FOLLOW_TARGET: NavState.AUTO_FOLLOW_TARGET,
             SUB_PRECLAND: NavState.AUTO_PRECLAND}
_MAIN = {MAIN_MANUAL: NavState.MANUAL, MAIN_ALTCTL: NavState.ALTCTL, MAIN_POSCTL: NavState.POSCTL,
         MAIN_ACRO: NavState.ACRO, MAIN_STABILIZED: NavState.STAB, MAIN_OFFBOARD: NavState.OFFBOARD}

# MAV_MODE_FLAG
FLAG_CUSTOM = 1
FLAG_GUIDED = 8
FLAG_STABILIZE = 16
FLAG_MANUAL_INPUT = 64
FLAG_AUTO = 4
FLAG_ARMED = 128

# MAV_STATE
STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL, STATE_TERMINATION = 3, 4, 5, 8

# MAV_CMD numbers handled here
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_DO_SET_HOME = 179
CMD_DO_FLIGHTTERMINATION = 185
CMD_DO_REPOSITION = 192
CMD_MISSION_START = 300
CMD_COMPONENT_ARM_DISARM = 400

FORCE_MAGIC = 21196

#: Largest |altitude| (m) of a home position: HOME_POSITION carries it in int32 millimetres.
HOME_ALT_LIMIT = 2.0e6

# Modes the mock flies; the others are refused as "cannot run".
_NOT_FLOWN = {NavState.AUTO_MISSION, NavState.AUTO_FOLLOW_TARGET, NavState.AUTO_PRECLAND}
_PREVENTS_ARMING = {NavState.AUTO_LAND, NavState.DESCEND, NavState.TERMINATION,
                    NavState.AUTO_RTL, NavState.AUTO_FOLLOW_TARGET, NavState.AUTO_PRECLAND}
# Failsafe fall-through order (FailsafeBase::getSelectedAction).
_CHAIN = (NavState.POSCTL, NavState.ALTCTL, NavState.STAB, NavState.AUTO_LOITER,
          NavState.AUTO_RTL, NavState.AUTO_LAND, NavState.DESCEND, NavState.TERMINATION)
# COM_OBL_RC_ACT -> the mode its action selects (7 Disarm handled apart).
_OBL_MODE = {0: NavState.POSCTL, 1: NavState.ALTCTL, 2: NavState.STAB, 3: NavState.AUTO_RTL,
             4: NavState.AUTO_LAND, 5: NavState.AUTO_LOITER, 6: NavState.TERMINATION}
# Modes that need manual control (mode_requirements.cpp: mode_req_manual_control).
MANUAL_MODES = frozenset((NavState.MANUAL, NavState.STAB, NavState.ACRO, NavState.ALTCTL, NavState.POSCTL))
_RCL_CAUSE, _RCL_DELAY_CAUSE = "Manual control lost", "Manual control lost (Hold first)"
_GF_CAUSE, _GF_DELAY_CAUSE = "Geofence breached", "Geofence breached (Hold first)"
#: the failsafes PX4 announces as "Failsafe activated" (FailsafeBase::notifyUser), no "Mode:" text
_NOTIFY_CAUSES = {_RCL_CAUSE: _RCL_DELAY_CAUSE, _GF_CAUSE: _GF_DELAY_CAUSE}
_DELAY_CAUSES = frozenset(_NOTIFY_CAUSES.values())
# GF_ACTION -> the mode of its action (Failsafe::fromGfActParam: 2 Hold, 3 Return, 4 Terminate,
# 5 Land; 0 None and 1 Warning take none)
_GF_MODE = {2: NavState.AUTO_LOITER, 3: NavState.AUTO_RTL, 4: NavState.TERMINATION, 5: NavState.AUTO_LAND}
# COM_OBL_RC_ACT actions that need RC (Position, Altitude, Stabilized: FallbackPosCtrl / AltCtrl / Stab).
_OBL_MANUAL = (0, 1, 2)
# NAV_RCL_ACT -> the COM_OBL_RC_ACT value of the same action (Failsafe::fromNavDllOrRclActParam:
# 0 Disabled = no action, then "last, check can_run for intended mode" gives Return; 1 Hold,
# 2 Return, 3 Land, 5 Terminate, 6 Disarm).
_RCL_TO_OBL = {0: 3, 1: 5, 2: 3, 3: 4, 5: 6, 6: 7}
_FAIL_ARM_TEXT = {1: "Preflight Fail: Gyro Sensor 0 missing",
                  2: "Preflight Fail: Accel Sensor 0 missing",
                  3: "Preflight Fail: Compass Sensor 0 missing",
                  4: "Preflight Fail: Low battery"}


def _lround(x: float) -> int:
    """C ``lroundf``: halves away from zero (Python's round() goes to even)."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def custom_mode_of(nav: NavState) -> int:
    """HEARTBEAT ``custom_mode`` of a navigation state: ``main << 16 | sub << 24``."""
    main, sub = PX4_CUSTOM_MODE[nav]
    return (main << 16) | (sub << 24)


def nav_state_of_custom_mode(custom_mode: int) -> NavState | None:
    """Inverse of :func:`custom_mode_of` (None for an unknown pair); DESCEND reads as LAND."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == MAIN_AUTO:
        return _AUTO_SUB.get(sub)
    return _MAIN.get(main)


@dataclass(frozen=True)
class Event:
    """Something the rest of the mock must act on.

    Attributes
    ----------
    kind : str
        ``"armed"``, ``"disarmed"``, ``"mode"`` (navigation state changed), ``"home"``
        (set home: ``data`` is None for the current position or ``(lat, lon, alt)``),
        ``"takeoff"`` (``data``: requested altitude AMSL in m, or NaN for MIS_TAKEOFF_ALT),
        ``"reposition"`` (``data``: (lat deg, lon deg, alt AMSL m, yaw rad (param4, as PX4 takes it), speed m/s), NaN
        where unchanged; MAV_CMD_DO_REPOSITION).
    t : float
        Simulation time, s.
    data : object
        ``"mode"``: ``(old NavState, new NavState)``; ``"disarmed"``: the reason string.
    """

    kind: str
    t: float
    data: object = None


class Commander:
    """Mode / arming / failsafe state machine of the mock (after PX4's commander).

    Parameters
    ----------
    params : mapping
        Parameter values by PX4 name (a :class:`mock_fcu.params.ParamStore` or a dict),
        read at every call: ``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT``, ``COM_DISARM_LAND``,
        ``COM_DISARM_PRFLT``, ``SIM_FAIL_ARM``, ``SIM_GPS_FAIL``.
    t : float
        Start time, s.
    initial_mode : NavState
        Boot mode. PX4 without RC boots into Hold (``Commander::manualControlLossModeSwitch``).

    Notes
    -----
    Feed it with :meth:`offboard_setpoint` for every offboard setpoint, :meth:`command` /
    :meth:`set_mode` for commands, :meth:`takeoff_complete` when the takeoff reached its
    altitude, and :meth:`update` every control cycle with the land detector's output. Read
    :attr:`nav_state`, :attr:`armed`, :meth:`heartbeat`, and drain :meth:`pop_events` and
    :meth:`pop_statustexts`.
    """

    def __init__(self, params: Mapping[str, float], t: float = 0.0,
                 initial_mode: NavState = NavState.AUTO_LOITER):
        self.params = params
        self.armed = False
        self.user_intended = NavState(initial_mode)
        self._after_disarm = NavState(initial_mode)
        self.nav_state = NavState(initial_mode)
        self.failsafe = False
        self.failsafe_cause = ""
        self.landed = True
        self.maybe_landed = True
        self.have_taken_off = False
        self.armed_time = math.nan
        self._landed_since = t
        self._last_setpoint_t = -math.inf
        self.offboard_kind = "body_rate"
        #: a valid manual control input (joystick / RC) now, and its throttle stick (-1..1)
        self.manual_control_ok = False
        self.manual_throttle = 0.0
        self._manual_lost_at_arming = True
        self._rc_loss_latched = False
        self._rc_loss_since = -math.inf
        self._rc_lost_prev = False
        self._rc_text = ""
        self._gf_prev = False
        self._gf_latched = False
        self._gf_since = -math.inf
        self._events: list[Event] = []
        self._texts: list[tuple[int, str]] = []
        self._resolve(t, announce=False)

    # ------------------------------------------------------------------ inputs
    def offboard_setpoint(self, t: float, kind: str = "body_rate") -> None:
        """An offboard setpoint arrived (``"body_rate"``, ``"attitude"``, ``"actuator"``,
        ``"position"``, ``"velocity"`` or ``"acceleration"``).

        PX4 refreshes its offboard signal on every SET_ATTITUDE_TARGET /
        SET_POSITION_TARGET_* (and, <= 1.13, SET_ACTUATOR_CONTROL_TARGET), in any mode.
        """
        self._last_setpoint_t = t
        self.offboard_kind = kind
        if self.user_intended == NavState.OFFBOARD and self.nav_state != NavState.OFFBOARD:
            self._resolve(t)

    def set_manual_control(self, t: float, ok: bool, throttle: float = 0.0) -> None:
        """The manual control state this cycle (PX4 ``manual_control_setpoint.valid`` from
        the ManualControlSelector) and its throttle stick, -1..1."""
        self.manual_control_ok = bool(ok)
        self.manual_throttle = float(throttle) if math.isfinite(throttle) else 0.0
        if self.manual_control_ok or not self.armed:
            # Failsafe::updateArmingState / checkStateAndMode: lost at arming -> optional
            # until it is regained; while disarmed it follows the signal
            self._manual_lost_at_arming = not self.manual_control_ok

    def set_geofence_breached(self, t: float, breached: bool) -> None:
        """The navigator's geofence result (PX4 ``geofence_result``: any flag set), every check.

        As PX4's commander (``geofenceCheck.cpp``: ``failsafe_flags.geofence_breached``, and
        ``Failsafe::fromGfActParam``): a breach while armed with ``GF_ACTION`` 2-5 starts the
        action (Hold, Return, Terminate, Land), taken on the transition and held until a mode
        change or disarm (``ClearCondition::OnModeChangeOrDisarm``; Terminate: never), Return and
        Land after a "delayed Hold" of ``COM_FAIL_ACT_T`` s; the critical text "Geofence:
        approaching or outside geofence" (``GF_ACTION`` 1 Warning: the text alone).
        """
        act = int(self.params["GF_ACTION"])
        breached = bool(breached) and self.armed and act != 0
        if breached and not self._gf_prev:
            self._texts.append((Severity.CRITICAL, "Geofence: approaching or outside geofence"))
            if act in _GF_MODE:
                self._gf_latched, self._gf_since = True, t
        self._gf_prev = breached
        if not self.armed:
            self._gf_latched = False
        self._resolve(t)

    def offboard_signal_ok(self, t: float) -> bool:
        """True while the last offboard setpoint is at most ``COM_OF_LOSS_T`` old."""
        # (+1e-9: times are on the physics step grid, so the comparison does not depend on
        # the rounding of two absolute times)
        return (t - self._last_setpoint_t) <= float(self.params["COM_OF_LOSS_T"]) + 1e-9

    @property
    def last_setpoint_time(self) -> float:
        """Time of the last offboard setpoint, s (-inf: none yet)."""
        return self._last_setpoint_t

    # ------------------------------------------------------------------ mode logic
    def _gps_ok(self) -> bool:
        return int(self.params["SIM_GPS_FAIL"]) == 0

    def can_run(self, nav: NavState, t: float) -> bool:
        """PX4 ``FailsafeBase::modeCanRun`` with the mock's sensors (local position always valid)."""
        if nav in _NOT_FLOWN:
            return False
        if nav == NavState.OFFBOARD:
            return self.offboard_signal_ok(t)
        if nav in (NavState.AUTO_LOITER, NavState.AUTO_RTL):
            return self._gps_ok()  # multicopter Hold and Return need global position (and home)
        if nav in MANUAL_MODES:
            return self.manual_control_ok  # modeCheck: clearCanRunBits(mode_req_manual_control)
        return True

    def _rc_loss(self, t: float) -> bool:
        """The manual-control-loss failsafe is active: added when the condition becomes true
        (``FailsafeBase::checkFailsafe`` acts on the transition), then held until a mode
        change or disarm removes it (``OnModeChangeOrDisarm``), even if the signal returns."""
        if not self.armed:
            self._rc_loss_latched = False
            self._rc_lost_prev = False
            return False
        lost = not self.manual_control_ok and not self._manual_lost_at_arming \
            and int(self.params["COM_RC_IN_MODE"]) != 4 and int(self.params["NAV_RCL_ACT"]) != 0
        if lost and not self._rc_lost_prev:
            self._rc_loss_since = t
            self._rc_loss_latched = True
        self._rc_lost_prev = lost
        return self._rc_loss_latched

    def _fallback(self, t: float) -> tuple[NavState, str, bool]:
        """``(nav_state, cause, disarm)`` for the current intention (checkModeFallback)."""
        intended = self.user_intended
        if not self.armed:
            # FailsafeBase::getSelectedAction: no action while disarmed, so the mode is the
            # intention (genuine PX4 SITL, disarmed by landing after an offboard-loss Return,
            # went back to OFFBOARD in its heartbeat)
            return intended, "", False
        start: NavState | None = None
        cause = ""
        if intended == NavState.OFFBOARD and not self.offboard_signal_ok(t):
            act = int(self.params["COM_OBL_RC_ACT"])
            cause = "No offboard signal"
            if act in _OBL_MANUAL and not self.manual_control_ok:
                # PX4 Failsafe::checkModeFallback: a manual-mode action without RC
                # (manual_control_signal_lost) takes NAV_RCL_ACT's action instead; genuine
                # PX4 SITL SIH (no RC) with the default 0 returns (RTL)
                act = _RCL_TO_OBL.get(int(self.params["NAV_RCL_ACT"]), 3)
            if act == 7:
                return intended, cause, True
            start = _OBL_MODE.get(act, NavState.POSCTL)
        elif self._rc_loss(t):
            act = _RCL_TO_OBL.get(int(self.params["NAV_RCL_ACT"]), 3)
            cause = _RCL_CAUSE
            if act == 7:
                return intended, cause, True
            start = _OBL_MODE.get(act, NavState.AUTO_RTL)
            delay = float(self.params["COM_FAIL_ACT_T"])
            if delay > 0.1 and act not in (5, 6) and self.can_run(NavState.AUTO_LOITER, t) \
                    and t - self._rc_loss_since < delay - 1e-9:
                # FailsafeBase::getSelectedAction: "delayed Hold" first (COM_FAIL_ACT_T)
                return NavState.AUTO_LOITER, _RCL_DELAY_CAUSE, False
        elif self._gf_latched:
            act = int(self.params["GF_ACTION"])
            start, cause = _GF_MODE.get(act), _GF_CAUSE
            if start is None:  # GF_ACTION changed to 0 / 1 while breached: no action
                return intended, "", False
            delay = float(self.params["COM_FAIL_ACT_T"])
            if delay > 0.1 and act in (3, 5) and self.can_run(NavState.AUTO_LOITER, t) \
                    and t - self._gf_since < delay - 1e-9:
                return NavState.AUTO_LOITER, _GF_DELAY_CAUSE, False
        elif not self.can_run(intended, t):
            start = NavState.AUTO_RTL  # "last, check can_run for intended mode"
            cause = f"{MODE_NAMES[intended]} mode not available"
        if start is None:
            return intended, "", False
        for nav in _CHAIN[_CHAIN.index(start):]:
            if nav == NavState.TERMINATION or self.can_run(nav, t):
                return nav, cause, False
        return NavState.TERMINATION, cause, False  # pragma: no cover - TERMINATION always runs

    def _resolve(self, t: float, announce: bool = True) -> None:
        old = self.nav_state
        if old == NavState.TERMINATION:
            return  # PX4 never leaves termination
        nav, cause, disarm = self._fallback(t)
        was_failsafe = self.failsafe
        self.failsafe = bool(cause)
        self.failsafe_cause = cause
        if disarm and self.armed:
            if announce:
                self._texts.append((Severity.CRITICAL, f"Failsafe activated: {cause}, disarming"))
            self._do_disarm(t, "failsafe")
            return
        self.nav_state = nav
        if cause in _NOTIFY_CAUSES or cause in _DELAY_CAUSES:
            # PX4's texts of these failsafes (FailsafeBase::notifyUser), no "Mode:" text
            if announce and cause != self._rc_text:
                delay = float(self.params["COM_FAIL_ACT_T"])
                self._texts.append((Severity.CRITICAL, "Failsafe activated" if cause in _NOTIFY_CAUSES
                                    else f"Failsafe activated: entering Hold for {int(delay + 0.5)} seconds"))
            self._rc_text = cause
            if nav != old:
                self._events.append(Event("mode", t, (old, nav)))
            return
        self._rc_text = ""
        if announce and self.failsafe and (not was_failsafe or nav != old):
            self._texts.append((Severity.CRITICAL,
                                f"Failsafe activated: {cause}, switching to {MODE_NAMES[nav]}"))
        elif announce and was_failsafe and not self.failsafe:
            self._texts.append((Severity.INFO, "Failsafe cleared"))
        if nav != old:
            self._events.append(Event("mode", t, (old, nav)))
            if announce:
                self._texts.append((Severity.INFO, f"Mode: {MODE_NAMES[nav]}"))

    def _change(self, t: float, nav: NavState) -> bool:
        """UserModeIntention::change: True if the intention changed."""
        if self.nav_state == NavState.TERMINATION:
            return False
        if nav in _NOT_FLOWN:
            return False
        if nav == NavState.OFFBOARD and not self.offboard_signal_ok(t):
            return False
        if self.armed and not self.can_run(nav, t):
            return False
        self.user_intended = nav
        self._rc_loss_latched = False  # ClearCondition::OnModeChangeOrDisarm
        if int(self.params["GF_ACTION"]) != 4:
            self._gf_latched = False  # (Terminate: ClearCondition::Never)
        # UserModeIntention::change: neither a mode that prevents arming nor Takeoff
        # (isTakeOffIntended) is the mode after a disarm; termination is
        if (nav not in _PREVENTS_ARMING and nav != NavState.AUTO_TAKEOFF) or nav == NavState.TERMINATION:
            self._after_disarm = nav
        self._resolve(t)
        return True

    def _reject(self, nav: NavState) -> MavResult:
        self._texts.append((Severity.CRITICAL,
                            f"Switching to {MODE_NAMES[nav]} is currently not possible"))
        return MavResult.TEMPORARILY_REJECTED

    def set_mode(self, t: float, base_mode: int, main_mode: int, sub_mode: int) -> MavResult:
        """``MAV_CMD_DO_SET_MODE`` (param1 base_mode, param2 main, param3 sub) / ``SET_MODE``."""
        base_mode, main_mode, sub_mode = int(base_mode), int(main_mode), int(sub_mode)
        desired: NavState | None = None
        if base_mode & FLAG_CUSTOM:
            if main_mode == MAIN_AUTO:
                if sub_mode == 0:
                    desired = NavState.AUTO_MISSION
                elif sub_mode in _AUTO_SUB:
                    desired = _AUTO_SUB[sub_mode]
                else:
                    self._texts.append((Severity.CRITICAL, "Unsupported auto mode"))
                    return MavResult.TEMPORARILY_REJECTED
            else:
                desired = _MAIN.get(main_mode)
        elif base_mode & FLAG_AUTO:
            desired = NavState.AUTO_MISSION
        elif base_mode & FLAG_MANUAL_INPUT:
            if base_mode & FLAG_GUIDED:
                desired = NavState.POSCTL
            elif base_mode & FLAG_STABILIZE:
                desired = NavState.STAB
            else:
                desired = NavState.MANUAL
        if desired is None:
            return MavResult.ACCEPTED  # PX4: TRANSITION_NOT_CHANGED
        return MavResult.ACCEPTED if self._change(t, desired) else self._reject(desired)

    def takeoff(self, t: float, altitude_amsl: float = math.nan) -> MavResult:
        """``MAV_CMD_NAV_TAKEOFF`` (param7: altitude AMSL, NaN: ``MIS_TAKEOFF_ALT``)."""
        if self._change(t, NavState.AUTO_TAKEOFF):
            self._events.append(Event("takeoff", t, float(altitude_amsl)))
            return MavResult.ACCEPTED
        return self._reject(NavState.AUTO_TAKEOFF)

    def land(self, t: float) -> MavResult:
        """``MAV_CMD_NAV_LAND``: land at the current position."""
        if self._change(t, NavState.AUTO_LAND):
            self._texts.append((Severity.INFO, "Landing at current position"))
            return MavResult.ACCEPTED
        return self._reject(NavState.AUTO_LAND)

    def takeoff_complete(self, t: float) -> None:
        """Takeoff altitude reached: the navigator continues in Hold (AUTO_LOITER)."""
        if self.user_intended == NavState.AUTO_TAKEOFF:
            self.user_intended = NavState.AUTO_LOITER
            self._after_disarm = NavState.AUTO_LOITER
            self._resolve(t)

    # ------------------------------------------------------------------ arming
    def arming_failures(self, t: float) -> list[str]:
        """Reasons arming would be refused now (empty: armable). Used for SYS_STATUS too."""
        out = []
        fail = int(self.params["SIM_FAIL_ARM"])
        if fail:
            out.append(_FAIL_ARM_TEXT.get(fail, f"Preflight Fail: injected failure {fail}"))
        nav = self.nav_state
        if nav in _PREVENTS_ARMING:
            out.append(f"Arming denied: not possible in {MODE_NAMES[nav]} mode")
        elif nav in MANUAL_MODES and not self.manual_control_ok:
            out.append("Arming denied: Resolve system health failures first")
        elif not self.can_run(nav, t):
            out.append(f"Arming denied: {MODE_NAMES[nav]} mode not available")
        elif nav in (NavState.ALTCTL, NavState.POSCTL) and self.manual_throttle > 0.2:
            out.append("Arming denied: throttle above center")
        elif nav in (NavState.MANUAL, NavState.STAB, NavState.ACRO) and not self.manual_throttle < -0.8:
            out.append("Arming denied: high throttle")
        return out

    def arm(self, t: float, forced: bool = False, external: bool = True) -> MavResult:
        """Arm. Checks run when ``external or not forced`` (PX4: always for MAVLink commands)."""
        if self.armed:
            return MavResult.ACCEPTED
        if external or not forced:
            reasons = self.arming_failures(t)
            if reasons:
                for r in reasons:
                    self._texts.append((Severity.CRITICAL, r))
                return MavResult.TEMPORARILY_REJECTED
        self.armed = True
        self._manual_lost_at_arming = not self.manual_control_ok
        self.armed_time = t
        self.have_taken_off = False
        self._texts.append((Severity.INFO, "Armed by external command" if external
                            else "Armed by internal command"))
        self._events.append(Event("armed", t))
        self._resolve(t)
        return MavResult.ACCEPTED

    def disarm(self, t: float, forced: bool = False, reason: str = "external command") -> MavResult:
        """Disarm; refused in the air unless ``forced`` (21196)."""
        if not self.armed:
            return MavResult.ACCEPTED
        if not forced and not (self.landed or self.maybe_landed):
            self._texts.append((Severity.CRITICAL, "Disarming denied: not landed"))
            return MavResult.TEMPORARILY_REJECTED
        self._do_disarm(t, reason)
        return MavResult.ACCEPTED

    def _do_disarm(self, t: float, reason: str) -> None:
        self.armed = False
        self.armed_time = math.nan
        self.have_taken_off = False
        self.user_intended = self._after_disarm
        self._texts.append((Severity.INFO, f"Disarmed by {reason}"))
        self._events.append(Event("disarmed", t, reason))
        self._resolve(t)

    # ------------------------------------------------------------------ commands
    def command(self, t: float, command: int, params: tuple) -> MavResult:
        """A COMMAND_LONG / COMMAND_INT the commander handles; ``params`` = (p1, ..., p7).

        Unknown commands answer ``UNSUPPORTED`` (never silence).
        """
        p = tuple(float(x) for x in params) + (math.nan,) * (7 - len(params))
        if command == CMD_COMPONENT_ARM_DISARM:
            action = _lround(p[0]) if math.isfinite(p[0]) else -1
            forced = math.isfinite(p[1]) and _lround(p[1]) == FORCE_MAGIC
            if action == 1:
                return self.arm(t, forced)
            if action == 0:
                return self.disarm(t, forced)
            self._texts.append((Severity.CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}"))
            return MavResult.UNSUPPORTED
        if command == CMD_DO_SET_MODE:
            vals = [int(x) if math.isfinite(x) else 0 for x in p[:3]]
            return self.set_mode(t, *vals)
        if command == CMD_NAV_TAKEOFF:
            return self.takeoff(t, p[6])
        if command == CMD_NAV_LAND:
            return self.land(t)
        if command == CMD_DO_REPOSITION:
            flags = int(p[1]) if math.isfinite(p[1]) else 0
            if not flags & 1 or flags & ~1:
                return MavResult.UNSUPPORTED  # PX4: only "switch to Hold" is supported
            if not self._change(t, NavState.AUTO_LOITER):
                return self._reject(NavState.AUTO_LOITER)
            self._events.append(Event("reposition", t, (p[4], p[5], p[6], p[3], p[0])))
            return MavResult.ACCEPTED
        if command == CMD_NAV_RETURN_TO_LAUNCH:
            # Commander: VEHICLE_CMD_NAV_RETURN_TO_LAUNCH is a change of the user intention
            return MavResult.ACCEPTED if self._change(t, NavState.AUTO_RTL) else self._reject(NavState.AUTO_RTL)
        if command == CMD_MISSION_START:
            self._texts.append((Severity.CRITICAL, "Mission start denied! No valid mission"))
            return MavResult.DENIED
        if command == CMD_DO_FLIGHTTERMINATION:
            if p[0] > 0.5 and self.armed:
                return MavResult.ACCEPTED if self._change(t, NavState.TERMINATION) \
                    else MavResult.TEMPORARILY_REJECTED
            return MavResult.DENIED
        if command == CMD_DO_SET_HOME:
            if p[0] > 0.5:
                self._events.append(Event("home", t, None))
                return MavResult.ACCEPTED
            # PX4 (Commander, DO_SET_HOME): DENIED unless lat, lon and alt are finite. PX4 then
            # takes any finite value; the mock also denies a home its HOME_POSITION cannot
            # carry (|lat| > 90, |lon| > 180 deg, or an altitude outside the int32 millimetres
            # of the message: +-2147 km), instead of streaming garbage
            lat, lon, alt = p[4], p[5], p[6]
            if all(math.isfinite(x) for x in (lat, lon, alt)) and abs(lat) <= 90.0 \
                    and abs(lon) <= 180.0 and abs(alt) < HOME_ALT_LIMIT:
                self._events.append(Event("home", t, (lat, lon, alt)))
                return MavResult.ACCEPTED
            return MavResult.DENIED
        return MavResult.UNSUPPORTED

    # ------------------------------------------------------------------ periodic
    def update(self, t: float, landed: bool, maybe_landed: bool) -> None:
        """One commander cycle: failsafes, takeoff detection, auto-disarm.

        Parameters
        ----------
        t : float
            Simulation time, s.
        landed, maybe_landed : bool
            The land detector's states (PX4 ``vehicle_land_detected``).
        """
        if self.landed and not landed:
            self._landed_since = math.inf
        elif landed and not self.landed:
            self._landed_since = t
        self.landed = bool(landed)
        self.maybe_landed = bool(maybe_landed)
        if self.armed and not landed:
            self.have_taken_off = True
        self._resolve(t)
        if not self.armed:
            return
        if self.have_taken_off:
            delay = float(self.params["COM_DISARM_LAND"])
            if delay > 0.0 and self.landed and t - self._landed_since >= delay - 1e-9:
                self._do_disarm(t, "landing")
        else:
            delay = float(self.params["COM_DISARM_PRFLT"])
            if delay > 0.0 and t - self.armed_time >= delay - 1e-9:
                self._do_disarm(t, "auto preflight disarming")

    # ------------------------------------------------------------------ outputs
    def base_mode(self) -> int:
        """HEARTBEAT ``base_mode`` (flags from PX4's ``vehicle_control_mode``)."""
        nav = self.nav_state
        flags = FLAG_CUSTOM
        if self.armed:
            flags |= FLAG_ARMED
        if nav in (NavState.MANUAL, NavState.STAB, NavState.ALTCTL, NavState.POSCTL):
            flags |= FLAG_MANUAL_INPUT | FLAG_STABILIZE
        elif nav == NavState.ACRO:
            flags |= FLAG_MANUAL_INPUT
        elif nav in (NavState.AUTO_LOITER, NavState.AUTO_TAKEOFF, NavState.AUTO_LAND,
                     NavState.AUTO_MISSION, NavState.AUTO_RTL, NavState.DESCEND):
            flags |= FLAG_AUTO | FLAG_STABILIZE | FLAG_GUIDED
        elif nav == NavState.OFFBOARD and self.offboard_kind in ("attitude", "position", "velocity",
                                                                  "acceleration"):
            flags |= FLAG_STABILIZE  # PX4: attitude control enabled (not for rates / actuators)
        return flags

    def custom_mode(self) -> int:
        return custom_mode_of(self.nav_state)

    def system_status(self) -> int:
        """MAV_STATE: STANDBY disarmed, ACTIVE armed, CRITICAL armed in failsafe."""
        if self.nav_state == NavState.TERMINATION:
            return STATE_TERMINATION
        if not self.armed:
            return STATE_STANDBY
        return STATE_CRITICAL if self.failsafe else STATE_ACTIVE

    def heartbeat(self) -> tuple[int, int, int]:
        """``(base_mode, custom_mode, system_status)``."""
        return self.base_mode(), self.custom_mode(), self.system_status()

    def notify(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT from another part of the autopilot (the navigator's messages)."""
        self._texts.append((int(severity), str(text)))

    def pop_events(self) -> list[Event]:
        ev, self._events = self._events, []
        return ev

    @property
    def has_statustexts(self) -> bool:
        """True when :meth:`pop_statustexts` has something."""
        return bool(self._texts)

    def pop_statustexts(self) -> list[tuple[int, str]]:
        """``[(MAV_SEVERITY, text)]`` queued since the last call."""
        tx, self._texts = self._texts, []
        return tx
