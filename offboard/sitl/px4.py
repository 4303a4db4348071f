"""Start and stop a genuine PX4 SITL (SIH) build for a flight: :class:`PX4SITL`.

The project only *starts* a PX4 the user has built as PX4's documentation describes
(``make px4_sitl_default`` in PX4-Autopilot gives ``build/px4_sitl_default`` with ``bin/px4``
and ``etc/``); it never builds, copies or ships PX4. One instance ``N`` is started as PX4's own
``sitl_multiple_run.sh`` does::

    cd WORKDIR; PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx PX4_PARAM_<NAME>=<value> ... \\
        BUILD/bin/px4 -d -i N -w WORKDIR/rootfs BUILD/etc

(``ROMFS/px4fmu_common/init.d-posix/rcS``: the airframe 10040_sihsim_quadx, then every
``PX4_PARAM_<NAME>`` of the environment is ``param set``, so these override the airframe's
defaults; ``PX4_SIM_SPEED_FACTOR=K`` runs K x real time and scales COM_OF_LOSS_T, COM_DL_LOSS_T,
COM_RC_LOSS_T and COM_OBC_LOSS_T by K). Instance N: the onboard (offboard API) link is PX4's
UDP port 14580+N and sends to 127.0.0.1:14540+N (14549 for N > 9), the GCS link is port
18570+N and sends to 127.0.0.1:**14550 for every instance** (``px4-rc.mavlink`` starts it
without ``-o``: mavlink_main.cpp's default remote port), until a ground tool speaks to
18570+N first (then it answers that tool); MAV_SYS_ID = N + 1 (rcS). PX4 latches a
link's partner on the first datagram it hears, so the launcher waits for the first HEARTBEAT
*on* 127.0.0.1:14540+N (listening on 0.0.0.0:14540+N, the port a flight client then uses) and
asks for AUTOPILOT_VERSION from that same port.

Airframe -> SIH (``src/modules/simulation/simulator_sih/sih.cpp``, ``sih_params.c``): SIH is a
rigid body ``J w' = M_t + M_a - w x J w`` with the quad X mixer
``T = -T_MAX sum u_i``, ``M_x = L_ROLL T_MAX (-u0 + u1 + u2 - u3)``,
``M_y = L_PITCH T_MAX (u0 - u1 + u2 - u3)``, ``M_z = Q_MAX (u0 + u1 - u2 - u3)``, rotor lag
``u' = (u_sp - u) / T_TAU`` (explicit Euler at the SIH rate, 250 Hz), angular damping
``M_a = -KDW w`` (body) and linear drag ``F_a = -KDV v`` (world). :func:`sih_params` maps:

========================  ===========================================================
SIH_MASS                  ``body.mass`` (kg)
SIH_IXX, SIH_IYY, SIH_IZZ  the inertia the identified plant implies,
                          ``J = torque_unit / (C B)`` (kg m^2, ``Airframe.implied_inertia``)
SIH_T_MAX                 ``rotors.T_max`` (N per rotor)
SIH_Q_MAX                 ``rotors.k_yaw * rotors.T_max`` (N m per rotor at full thrust)
SIH_L_ROLL, SIH_L_PITCH   ``body.arm / sqrt 2`` (m: X frame, rotor offset from each axis)
SIH_KDW                   the plant pole times J, ``a J`` of ``b / (s + a)`` (N m s/rad),
                          roll/pitch value (SIH has one damper for the three axes)
SIH_KDV                   mean horizontal ``drag.C_p`` (N s/m; SIH has one coefficient)
SIH_T_TAU                 ``rotors.tau`` (s), at least one SIH step (0.004 s: the Euler
                          update is unstable for dt / T_TAU > 2)
MPC_THR_HOVER             ``m g / (4 T_max)`` (PX4's failsafe Land / Hold and land detector)
CA_ROTOR*_PX/PY/KM        the X geometry ``+-arm / sqrt 2`` and ``+-k_yaw`` in the rotor
                          order of 10040_sihsim_quadx (PX4's allocation normalises them)
========================  ===========================================================

What SIH cannot represent: the identified per-axis plant itself (SIH is a rigid body: only a
first-order ``b / (s + a)`` per axis with one common damping, and the yaw pole equals the
roll pole only if KDW / J agree; a higher-order or discrete PBSID model is reduced to its
``C B`` and the roll pole); the saturation setting ``rotors.saturation`` (SIH's rotors always
reach T_MAX; a lower SIH_T_MAX would change the hover throttle too, not clip); body drag
``c_a`` (quadratic) and the anisotropic / vertical rotor drag (one linear KDV in the world
frame); the transport delay; the mock's sensor-noise model (SIH has PX4's own simulated
sensors and EKF2); the ANT-X rate integrator (PX4's rate controller has its own anti-windup:
the flight file's ``integrator = "antx"`` is a mock setting); the mock's normalised torque
(PX4's allocator normalises its own: :func:`px4_torque_unit`, 1.58 x / 2.24 x the mock's for the
ANT-X; :func:`px4_unit_rate_params` converts the gains). The parameters the flight sets
are checked against the build's ``parameters.json`` (existence, min / max): an unknown
``--px4-param`` name is refused, a mapped value outside PX4's range is flown and warned about.

A killed ``offboard fly`` leaves no PX4 running: PX4 is started with ``prctl(PR_SET_PDEATHSIG,
SIGKILL)`` in its ``preexec_fn`` (the kernel kills it the moment its parent dies, even by
SIGKILL, which no handler of ours would see; PX4 has no ``--parent-pid`` as the mock has), in
its own session (a Ctrl-C in the terminal reaches the client only, which then lands through the
still running PX4), and its work folder ``$TMPDIR/offboard-px4-<owner pid>-XXXX`` (rootfs,
parameters, dataman, console) is removed by :meth:`PX4SITL.stop`; one left by a killed owner is
removed, and a PX4 still running from it killed, by :func:`clean_stale_px4_dirs` at the next
start (in case the death signal could not be set, e.g. not Linux).
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from offboard.sitl.process import pid_alive as _pid_alive
from offboard.sitl.process import signal_group_and_wait as _signal_group_and_wait

__all__ = ["PX4SITL", "PX4SITLError", "validate_build_dir", "sih_params", "rate_params", "parse_param_arg",
           "param_metadata", "check_params", "clean_stale_px4_dirs", "build_git_version", "decode_sw_version",
           "PX4_DIR_PREFIX", "SIH_MIN_T_TAU", "API_PORT_BASE", "GCS_PORT_BASE", "px4_torque_unit",
           "px4_unit_rate_params"]

#: prefix of a PX4 work folder in the temporary directory (``<prefix><owner pid>-XXXX``)
PX4_DIR_PREFIX = "offboard-px4-"
#: one SIH step at its default 250 Hz (``simulator_sih`` "Simulation loop with 250 Hz"), s
SIH_MIN_T_TAU = 0.004
#: PX4 SITL's onboard link sends to 14540 + N; the GCS link to 14550, whatever N (px4-rc.mavlink)
API_PORT_BASE = 14540
GCS_PORT_BASE = 14550
#: PX4's own UDP ports of instance N (onboard link, GCS link)
PX4_ONBOARD_LOCAL_BASE = 14580
PX4_GCS_LOCAL_BASE = 18570

_PR_SET_PDEATHSIG = 1


class PX4SITLError(Exception):
    """A PX4 SITL that cannot be started (one line: what and why)."""


# ----------------------------------------------------------------------------- build folder
def validate_build_dir(build_dir) -> Path:
    """The absolute PX4 SITL build folder, or :class:`PX4SITLError` with one line.

    A build has ``bin/px4`` (executable) and ``etc/init.d-posix/rcS`` (PX4's ``make
    px4_sitl_default`` gives ``build/px4_sitl_default``). ``etc`` must be passed to PX4 as an
    absolute path, so the folder is resolved here.
    """
    if build_dir is None or str(build_dir).strip() == "":
        raise PX4SITLError("--px4-sitl: no PX4 SITL build folder given (PX4-Autopilot/build/px4_sitl_default)")
    p = Path(os.path.expanduser(str(build_dir)))
    try:
        p = p.resolve()
    except (OSError, RuntimeError):
        pass
    if not p.is_dir():
        raise PX4SITLError(f"--px4-sitl {build_dir}: not a folder (expected a PX4 SITL build, "
                           "PX4-Autopilot/build/px4_sitl_default)")
    px4 = p / "bin" / "px4"
    if not px4.is_file() or not os.access(px4, os.X_OK):
        raise PX4SITLError(f"--px4-sitl {build_dir}: no executable bin/px4 (not a PX4 SITL build: run "
                           "`make px4_sitl_default` in PX4-Autopilot and give build/px4_sitl_default)")
    if not (p / "etc" / "init.d-posix" / "rcS").is_file():
        raise PX4SITLError(f"--px4-sitl {build_dir}: no etc/init.d-posix/rcS (not a PX4 SITL build)")
    return p


def build_git_version(build_dir) -> dict:
    """The build's git version from ``src/lib/version/build_git_version.h`` (empty if absent).

    Keys ``git_hash`` (40 hex), ``git_tag``, ``git_branch`` where found."""
    out: dict = {}
    try:
        text = (Path(build_dir) / "src" / "lib" / "version" / "build_git_version.h").read_text(
            encoding="utf-8", errors="replace")
    except OSError:
        return out
    for key, macro in (("git_hash", "PX4_GIT_VERSION_STR"), ("git_tag", "PX4_GIT_TAG_STR"),
                       ("git_branch", "PX4_GIT_BRANCH_NAME")):
        m = re.search(rf'#define\s+{macro}\s+"([^"]*)"', text)
        if m:
            out[key] = m.group(1)
    return out


def decode_sw_version(v: int) -> str:
    """AUTOPILOT_VERSION.flight_sw_version (``major << 24 | minor << 16 | patch << 8 | type``,
    ``src/lib/version/version.c``) as ``"1.16.0"`` with the type appended unless release (255):
    0 dev, 64 alpha, 128 beta, 192 rc."""
    v = int(v) & 0xFFFFFFFF
    major, minor, patch, typ = v >> 24, (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF
    s = f"{major}.{minor}.{patch}"
    names = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: ""}
    t = names.get(typ, f"type{typ}")
    return s + (f"-{t}" if t else "")


# ----------------------------------------------------------------------------- parameters
def param_metadata(build_dir) -> dict:
    """``name -> {type, min, max, default}`` from the build's ``parameters.json`` ({} if absent)."""
    try:
        doc = json.loads((Path(build_dir) / "parameters.json").read_text(encoding="utf-8"))
        return {p["name"]: p for p in doc.get("parameters", []) if isinstance(p, dict) and "name" in p}
    except (OSError, ValueError, TypeError, KeyError):
        return {}


def parse_param_arg(text: str) -> tuple[str, float | int]:
    """``"NAME=VALUE"`` (``--px4-param``) -> ``(NAME, number)``; ValueError with the reason."""
    if not isinstance(text, str) or "=" not in text:
        raise ValueError(f"--px4-param {text!r}: expected NAME=VALUE")
    name, value = (s.strip() for s in text.split("=", 1))
    if not re.fullmatch(r"[A-Z][A-Z0-9_]{0,15}", name):
        raise ValueError(f"--px4-param {text!r}: a PX4 parameter name is 1-16 characters A-Z, 0-9, _")
    try:
        num: float | int = int(value)
    except ValueError:
        try:
            num = float(value)
        except ValueError:
            raise ValueError(f"--px4-param {text!r}: the value must be a number") from None
    if isinstance(num, float) and not math.isfinite(num):
        raise ValueError(f"--px4-param {text!r}: the value must be finite")
    return name, num


def check_params(params: dict, meta: dict) -> list[str]:
    """Problems of ``params`` against the build's metadata, one line each (empty: all fine).

    An unknown name, a value below ``min`` / above ``max``, or a non-integer for an Int32."""
    out = []
    if not meta:
        return out
    for name, value in params.items():
        m = meta.get(name)
        if m is None:
            out.append(f"{name}: not a parameter of this PX4 build")
            continue
        if m.get("type") == "Int32" and float(value) != int(float(value)):
            out.append(f"{name} = {value!r}: PX4 takes an integer")
        lo, hi = m.get("min"), m.get("max")
        if lo is not None and float(value) < float(lo):
            out.append(f"{name} = {value:g}: below PX4's minimum {lo:g}")
        if hi is not None and float(value) > float(hi):
            out.append(f"{name} = {value:g}: above PX4's maximum {hi:g}")
    return out


def _r(x: float) -> float:
    """A float rounded to 6 significant digits (PX4 stores float32)."""
    return float(f"{float(x):.6g}")


def sih_params(airframe) -> tuple[dict, list[str]]:
    """SIH (and allocation / hover) parameters for ``airframe``, and the notes on what is lost.

    Parameters
    ----------
    airframe : offboard.vehicles.airframe.Airframe

    Returns
    -------
    params : dict
        PX4 name -> value (see the module docstring's table).
    notes : list of str
        What SIH cannot represent of this airframe (one sentence each).
    """
    af = airframe
    d = af.arm / math.sqrt(2.0)
    p: dict = {"SIH_MASS": _r(af.mass), "SIH_T_MAX": _r(af.T_max), "SIH_Q_MAX": _r(af.k_yaw * af.T_max),
               "SIH_L_ROLL": _r(d), "SIH_L_PITCH": _r(d)}
    notes: list[str] = []
    J = af.implied_inertia
    poles = []
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        name = "SIH_I" + "XYZ"[i] * 2
        if math.isfinite(J[i]) and J[i] > 0.0:
            p[name] = _r(J[i])
        else:
            notes.append(f"plant.{axis}: no first-instant gain C B (relative degree > 1 or D != 0): "
                         f"{name} left at SIH's default")
        P = af.plants.matrices(axis)
        poles.append(-float(P.A[0, 0]) if P.A.shape == (1, 1) else math.nan)
        if P.A.shape != (1, 1):
            notes.append(f"plant.{axis}: a {P.A.shape[0]}-state identified model: SIH is a rigid body, only its "
                         "C B (inertia) is kept")
    # SIH's damper is one scalar: the roll axis's a J (pitch is the same on the ANT-X)
    a_roll = poles[0]
    if math.isfinite(a_roll) and a_roll >= 0.0 and "SIH_IXX" in p:
        p["SIH_KDW"] = _r(a_roll * p["SIH_IXX"])
        if math.isfinite(poles[2]) and "SIH_IZZ" in p:
            kdw_yaw = poles[2] * p["SIH_IZZ"]
            if abs(kdw_yaw - p["SIH_KDW"]) > 0.05 * p["SIH_KDW"]:
                notes.append(f"yaw damping a_yaw J_z = {kdw_yaw:.3g} N m s/rad differs from roll's "
                             f"{p['SIH_KDW']:.3g}: SIH has one SIH_KDW for the three axes (roll's is used), so "
                             f"SIH's yaw pole is {p['SIH_KDW'] / p['SIH_IZZ']:.3g} 1/s, not {poles[2]:.3g}")
    else:
        notes.append("roll plant has no first-order pole: SIH_KDW left at SIH's default")
    p["SIH_KDV"] = _r(0.5 * (af.C_p[0] + af.C_p[1]))
    if af.C_p[2] != af.C_p[0] or af.C_p[0] != af.C_p[1]:
        notes.append(f"rotor drag C_p = {list(map(float, af.C_p))} N s/m per body axis: SIH has one linear drag "
                     f"SIH_KDV = {p['SIH_KDV']:g} in the world frame")
    if af.c_a > 0.0:
        notes.append(f"body drag c_a = {af.c_a:g} N s^2/m^2 (quadratic) is not in SIH")
    tau = float(af.rotor_tau)
    if tau < SIH_MIN_T_TAU:
        notes.append(f"rotors.tau = {tau:g} s is below one SIH step: SIH_T_TAU = {SIH_MIN_T_TAU:g} s")
        tau = SIH_MIN_T_TAU
    p["SIH_T_TAU"] = _r(tau)
    if af.saturation < 1.0:
        notes.append(f"rotors.saturation = {af.saturation:g}: SIH's rotors always reach SIH_T_MAX (not represented)")
    if af.delay > 0.0:
        notes.append(f"plant.delay = {af.delay:g} s: no transport delay in SIH")
    hover = af.hover_thrust_norm
    p["MPC_THR_HOVER"] = _r(min(max(hover, 0.1), 0.8))
    if not 0.1 <= hover <= 0.8:
        notes.append(f"hover thrust {hover:.3f} is outside PX4's MPC_THR_HOVER range [0.1, 0.8]: set to "
                     f"{p['MPC_THR_HOVER']:g}")
    # the allocation's geometry, in 10040_sihsim_quadx's rotor order (front right, rear left,
    # front left, rear right; KM positive for 0, 1). The allocation normalises the effectiveness,
    # so only the ratios matter; they are the ANT-X's here rather than the airframe's unit square.
    for i, (sx, sy, sk) in enumerate(((1, 1, 1), (-1, -1, 1), (1, -1, -1), (-1, 1, -1))):
        p[f"CA_ROTOR{i}_PX"] = _r(sx * d)
        p[f"CA_ROTOR{i}_PY"] = _r(sy * d)
        p[f"CA_ROTOR{i}_KM"] = _r(sk * af.k_yaw)
    notes.append("the identified per-axis plant is not flown: SIH integrates a rigid body with these "
                 "constants and PX4's own sensors, EKF2 and rate controller (its anti-windup, not the ANT-X's)")
    return p, notes


#: PX4 rate-controller parameters an airframe's [params] / a gains file's [px4] may hold
_RATE_PARAM = re.compile(r"^(MC_(ROLL|PITCH|YAW)RATE_(P|I|D|K|FF)|MC_(RR|PR|YR)_INT_LIM|IMU_DGYRO_CUTOFF|"
                         r"IMU_GYRO_CUTOFF|MC_YAW_TQ_CUTOFF)$")


def rate_params(airframe, gains: dict | None = None) -> dict:
    """The flight's rate gains as PX4 parameters: the airframe's ``[params]`` rate-controller
    defaults (Table 6.2), overridden by a gains file's ``[px4]`` table (``--gains``)."""
    out = {k: v for k, v in sorted(airframe.params.items()) if _RATE_PARAM.match(k)}
    for k, v in sorted((gains or {}).items()):
        out[k] = v
    return out


def px4_torque_unit(airframe) -> tuple[float, float, float]:
    """N m of one unit of PX4's normalised torque setpoint on SIH with :func:`sih_params`'s
    geometry: roll / pitch ``2 sqrt2 d T_max``, yaw ``4 k_yaw T_max`` (``d = arm / sqrt 2``).

    PX4's ControlAllocationPseudoInverse (``normalizeControlAllocationMatrix``) divides the
    roll / pitch columns of the mix by ``sqrt(|col|^2 / (n / 2))`` (4 rotors: each rotor
    +-1/sqrt2 per unit) and the yaw column by its largest entry (each rotor +-1); SIH turns
    ``u`` into ``L_ROLL T_MAX u`` and ``Q_MAX u`` (``sih.cpp``). The mock's unit is the
    airframe's ``torque_unit`` (``4 d T_h``, ``4 k_yaw T_h``, ``T_h = m g / 4``): for the ANT-X
    (hover at 44.7 % of T_max) PX4's unit is 1.58 x (roll / pitch) and 2.24 x (yaw) the mock's,
    so the same MC_*RATE_P is a 1.58 / 2.24 x stiffer rate loop on PX4 SITL."""
    d = airframe.arm / math.sqrt(2.0)
    rp = 4.0 * d * airframe.T_max / math.sqrt(2.0)
    return (rp, rp, 4.0 * airframe.k_yaw * airframe.T_max)


#: the rate-controller parameters that are torque per rate (scaled by px4_unit_rate_params)
_TORQUE_PARAMS = {ax: (f"MC_{name}RATE_P", f"MC_{name}RATE_I", f"MC_{name}RATE_D", f"MC_{name}RATE_FF",
                       f"MC_{lim}_INT_LIM")
                  for ax, name, lim in ((0, "ROLL", "RR"), (1, "PITCH", "PR"), (2, "YAW", "YR"))}


def px4_unit_rate_params(airframe, gains: dict | None = None) -> dict:
    """:func:`rate_params` converted from the mock's normalised torque to PX4's, so that PX4's
    rate controller on SIH gives the same torque in N m for the same rate error as the mock's:
    P, I, D, FF and the integrator limit of each axis times ``torque_unit / px4_torque_unit``
    (0.632 roll / pitch, 0.447 yaw for the ANT-X); K and the filter cutoffs unchanged (PX4's
    ``rate_control.cpp``: torque = K (P e + I - D dw) + FF w_sp, I clamped at +-INT_LIM)."""
    out = rate_params(airframe, gains)
    unit_px4 = px4_torque_unit(airframe)
    unit = [float(u) for u in airframe.torque_unit]
    for ax, names in _TORQUE_PARAMS.items():
        k = unit[ax] / unit_px4[ax]
        for n in names:
            if n in out:
                out[n] = _r(float(out[n]) * k)
    return out


# ----------------------------------------------------------------------------- processes
def _set_pdeathsig(parent: int):
    """preexec_fn: the child gets SIGKILL when its parent dies (Linux); exits if already orphaned."""
    def fn():
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)
    return fn


def clean_stale_px4_dirs(tmpdir=None) -> list[Path]:
    """Remove the PX4 work folders a killed ``offboard fly`` left behind; returns them.

    A folder ``offboard-px4-<owner>-XXXX`` is stale when its owner has exited. If the PX4 it
    names in ``px4.pid`` still runs *from that folder* (its command line names it), its process
    group is killed first (SIGKILL): without the death signal it would run on, unseen. "From
    that folder": its command line names the folder or its working directory is in it.
    """
    root = Path(tmpdir or tempfile.gettempdir())
    removed = []
    try:
        candidates = list(root.glob(PX4_DIR_PREFIX + "*"))
    except OSError:
        return removed
    for d in candidates:
        try:
            if not d.is_dir() or d.is_symlink() or d.stat().st_uid != os.getuid():
                continue
            owner = d.name[len(PX4_DIR_PREFIX):].split("-", 1)[0]
            if not owner.isdigit() or _pid_alive(owner):
                continue
            try:
                pid = int((d / "px4.pid").read_text(encoding="ascii").strip())
            except (OSError, ValueError):
                pid = None
            if pid is not None and _pid_alive(pid):
                try:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                except OSError:
                    cmd = ""
                try:  # PX4 runs in WORKDIR/rootfs (-w); its command line names WORKDIR too
                    cwd = os.readlink(f"/proc/{pid}/cwd")
                except OSError:
                    cwd = ""
                if str(d) in cmd or cwd == str(d) or cwd.startswith(str(d) + os.sep):
                    try:
                        os.killpg(pid, signal.SIGKILL)
                    except OSError:
                        pass
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
        except OSError:
            continue
    return removed


def _port_free(port: int, host: str = "0.0.0.0") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


_PARAM_SET_RE = re.compile(r"^\s*([A-Z][A-Z0-9_]*): curr: (\S+) -> new: (\S+)\s*$")
_PARAM_MISSING_RE = re.compile(r"Parameter (\S+) not found")


class PX4SITL:
    """One genuine PX4 SITL (SIH) instance, started and stopped by the project.

    Parameters
    ----------
    build_dir : path
        A PX4 SITL build (``PX4-Autopilot/build/px4_sitl_default``).
    instance : int
        PX4's ``-i N`` (0-99): 14540+N is where its onboard link sends (ours; 14549 for
        N > 9), 18570+N its GCS link's own port, MAV_SYS_ID N+1.
    speed : float
        ``PX4_SIM_SPEED_FACTOR`` (1 = real time).
    params : dict
        PX4 parameters set at start (``PX4_PARAM_<NAME>``), e.g. from :func:`sih_params`,
        :func:`rate_params` and ``--px4-param``.
    workdir : path, optional
        Work folder (created; removed by :meth:`stop`); default a new
        ``$TMPDIR/offboard-px4-<pid>-XXXX``.
    console_path : path, optional
        Where :meth:`stop` copies PX4's console output (the run folder's ``px4_console.log``);
        it is written in the work folder while PX4 runs.
    keep_ulog : bool
        False (default) sets ``SDLOG_BACKEND = 0`` unless ``params`` sets it: no logger, no
        ULog. (``SDLOG_MODE = -1`` does *not* stop it in this PX4: rc.logging starts the logger
        unless SDLOG_BACKEND is 0, and with SDLOG_MODE -1 it logs from arming to disarm, a
        7-17 MB ULog per flight, seen.) True: the ULogs PX4 wrote are copied next to
        ``console_path`` by :meth:`stop`.
    estimator : {"mocap", "gps"}
        ``"mocap"`` (default): EKF2 fuses a motion-capture system, as in the thesis's arena
        (:mod:`offboard.sitl.mocap`: SIH's ground truth with mm noise relayed as external
        vision by its own process, :data:`~offboard.sitl.mocap.EKF2_MOCAP_PARAMS` set unless
        ``params`` sets them); the relay's ground truth goes to ``truth.csv`` and its figures to
        ``mocap.json`` beside ``console_path``. ``"gps"``: PX4's SIH default, EKF2 on SIH's
        simulated GPS, barometer, magnetometer and range finder (its position wanders 0.05-0.2
        m/s with jumps of 12 cm: docs/px4_sitl.md).

    Raises
    ------
    PX4SITLError
        Not a PX4 SITL build, a bad instance or speed.
    """

    def __init__(self, build_dir, instance: int = 0, speed: float = 1.0, params: dict | None = None,
                 workdir=None, console_path=None, keep_ulog: bool = False, estimator: str = "mocap"):
        self.build_dir = validate_build_dir(build_dir)
        if estimator not in ("mocap", "gps"):
            raise PX4SITLError(f"--px4-estimator {estimator!r}: expected mocap or gps")
        self.estimator = estimator
        if isinstance(instance, bool) or not isinstance(instance, int) or not 0 <= instance <= 99:
            raise PX4SITLError(f"--px4-instance {instance!r}: expected an integer 0-99")
        try:
            speed = float(speed)
        except (TypeError, ValueError):
            raise PX4SITLError(f"--px4-speed {speed!r}: expected a number") from None
        if not math.isfinite(speed) or not 0.1 <= speed <= 50.0:
            raise PX4SITLError(f"--px4-speed {speed!r}: expected a speed factor in [0.1, 50]")
        self.instance = int(instance)
        self.speed = speed
        self.params = dict(params or {})
        self.keep_ulog = bool(keep_ulog)
        if not keep_ulog:
            self.params.setdefault("SDLOG_BACKEND", 0)
        #: the relay also sends the velocity: when EKF2_EV_CTRL (e.g. ``--px4-param EKF2_EV_CTRL=15``)
        #: asks EKF2 to fuse the vision velocity (bit 2)
        self.mocap_velocity = False
        if estimator == "mocap":
            from offboard.sitl.mocap import EKF2_MOCAP_PARAMS, EKF2_MOCAP_VELOCITY_PARAMS

            for name, value in EKF2_MOCAP_PARAMS.items():
                self.params.setdefault(name, value)
            try:
                self.mocap_velocity = bool(int(self.params["EKF2_EV_CTRL"]) & 4)
            except (TypeError, ValueError, OverflowError):
                self.mocap_velocity = False
            if self.mocap_velocity:
                for name, value in EKF2_MOCAP_VELOCITY_PARAMS.items():
                    self.params.setdefault(name, value)
        self.mocap_proc: subprocess.Popen | None = None
        self.mocap_stats: dict | None = None
        #: UDP port on 127.0.0.1 the relay also sends its poses to (the flight's link.mocap_url with
        #: link.position_source = "mocap": the companion receives the motion capture too); None: none
        self.mocap_forward: int | None = None
        self.api_port = API_PORT_BASE + self.instance if self.instance <= 9 else 14549
        #: where PX4's GCS link sends before a ground tool has spoken: 14550 for EVERY instance
        self.gcs_port = GCS_PORT_BASE
        #: PX4's own GCS-link port: a ground tool sends here first (udpout://127.0.0.1:18570+N)
        self.gcs_local_port = PX4_GCS_LOCAL_BASE + self.instance
        self.gcs_url = f"udpout://127.0.0.1:{self.gcs_local_port}"
        #: where PX4's SIH-display link sends (px4-rc.mavlink, sihsim): the motion-capture relay's port
        self.sih_display_port = 19410 + self.instance
        self.target_system = self.instance + 1
        self.url = f"udpin://0.0.0.0:{self.api_port}"
        self._own_workdir = workdir is None
        self.workdir = Path(workdir) if workdir is not None else None
        self.console_path = Path(console_path) if console_path is not None else None
        self.proc: subprocess.Popen | None = None
        self.argv: list[str] = []
        self.version: dict = {"build": build_git_version(self.build_dir)}
        self.t_heartbeat: float | None = None
        self.t_ready: float | None = None
        self._console_saved = False

    # ---- paths / command
    @property
    def console_log(self) -> Path:
        """PX4's console output while it runs (in the work folder)."""
        return self.workdir / "px4_console.log"

    def env(self) -> dict:
        """PX4's environment: SIH, the speed factor and every parameter as ``PX4_PARAM_<NAME>``."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}
        env["PX4_SIMULATOR"] = "sihsim"
        env["PX4_SIM_MODEL"] = "sihsim_quadx"
        if self.speed != 1.0:
            env["PX4_SIM_SPEED_FACTOR"] = f"{self.speed:g}"
        for name, value in self.params.items():
            env[f"PX4_PARAM_{name}"] = str(int(value)) if isinstance(value, int) else f"{float(value):.9g}"
        return env

    def command(self) -> list[str]:
        return [str(self.build_dir / "bin" / "px4"), "-d", "-i", str(self.instance), "-w",
                str(self.workdir / "rootfs"), str(self.build_dir / "etc")]

    # ---- start
    def start(self, timeout: float = 30.0, ready_timeout: float = 20.0) -> dict:
        """Start PX4, wait for its first HEARTBEAT on 14540+N, read AUTOPILOT_VERSION, and wait
        (at most ``ready_timeout`` s of wall time, not an error) for "Ready for takeoff".

        Returns :meth:`describe`. Raises :class:`PX4SITLError` (PX4 stopped again) when the
        ports are taken, PX4 exits, or no HEARTBEAT comes within ``timeout`` s, with the
        console's last lines.
        """
        clean_stale_px4_dirs()
        n = self.instance
        if not _port_free(self.api_port):
            raise PX4SITLError(f"UDP port {self.api_port} (PX4 instance {n}'s onboard link) is in use: another "
                               "client or PX4 instance? (--px4-instance)")
        # PX4's own ports of instance N (px4-rc.mavlink: onboard, GCS, payload, gimbal, SIH links)
        for port in (PX4_ONBOARD_LOCAL_BASE + n, PX4_GCS_LOCAL_BASE + n, 14280 + n, 13030 + n, 19450 + n):
            if not _port_free(port):
                raise PX4SITLError(f"UDP port {port} is in use: a PX4 instance {n} already runs? (--px4-instance)")
        if self.estimator == "mocap" and not _port_free(self.sih_display_port):
            raise PX4SITLError(f"UDP port {self.sih_display_port} (the motion-capture relay's, "
                               f"where PX4 instance {n}'s "
                               "SIH link sends) is in use: a SIH display or another relay? (--px4-instance, "
                               "--px4-estimator gps)")
        if self.workdir is None:
            self.workdir = Path(tempfile.mkdtemp(prefix=f"{PX4_DIR_PREFIX}{os.getpid()}-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.argv = self.command()
        out = open(self.console_log, "wb")
        t0 = time.monotonic()
        try:
            self.proc = subprocess.Popen(self.argv, cwd=str(self.workdir), env=self.env(), stdin=subprocess.DEVNULL,
                                         stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                         preexec_fn=_set_pdeathsig(os.getpid()))
        except OSError as exc:
            raise PX4SITLError(f"cannot start {self.argv[0]}: {exc.strerror or exc}") from None
        finally:
            out.close()
        (self.workdir / "px4.pid").write_text(str(self.proc.pid), encoding="ascii")
        try:
            self._wait_heartbeat(timeout, t0)
            if self.estimator == "mocap":
                self._start_mocap()
            self._wait_ready(ready_timeout, t0)
        except BaseException:
            self.stop()
            raise
        return self.describe()

    def _start_mocap(self) -> None:
        """Start the motion-capture relay (its own process, dies with us) on PX4's SIH-display
        link (19450+N -> 19410+N), so that the GCS link stays free for a ground station."""
        import sys

        argv = [sys.executable, "-m", "offboard.sitl.mocap", "--url", f"udpin:0.0.0.0:{self.sih_display_port}",
                "--system", str(self.target_system), "--stats", str(self.workdir / "mocap.json"),
                "--truth", str(self.workdir / "truth.csv"), "--speed", f"{self.speed:g}",
                "--parent-pid", str(os.getpid())]
        if self.mocap_velocity:
            argv.append("--velocity")
        if self.mocap_forward is not None:
            argv += ["--forward", f"127.0.0.1:{int(self.mocap_forward)}"]
        err = open(self.workdir / "mocap.err", "wb")
        try:
            self.mocap_proc = subprocess.Popen(argv, cwd=str(Path(__file__).resolve().parents[2]),
                                               stdin=subprocess.DEVNULL, stdout=err, stderr=subprocess.STDOUT,
                                               start_new_session=True)
        except OSError as exc:
            raise PX4SITLError(f"cannot start the motion-capture relay: {exc.strerror or exc}") from None
        finally:
            err.close()

    def _stop_mocap(self, timeout: float) -> None:
        p = self.mocap_proc
        if p is None:
            return
        if p.poll() is None:
            _signal_group_and_wait(p, signal.SIGTERM, timeout)
            _signal_group_and_wait(p, signal.SIGKILL, timeout)
        try:
            self.mocap_stats = json.loads((self.workdir / "mocap.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            self.mocap_stats = None

    def _wait_heartbeat(self, timeout: float, t0: float) -> None:
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(f"udpin:0.0.0.0:{self.api_port}", source_system=245,
                                          source_component=191, autoreconnect=False)
        try:
            t_end = t0 + timeout
            hb = None
            while time.monotonic() < t_end:
                if self.proc.poll() is not None:
                    raise PX4SITLError(f"PX4 SITL exited with code {self.proc.returncode} before its first "
                                       f"HEARTBEAT: {self.tail()}")
                msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
                if msg is not None and msg.get_srcSystem() == self.target_system and msg.get_srcComponent() == 1:
                    hb = msg
                    break
            if hb is None:
                raise PX4SITLError(f"no HEARTBEAT from PX4 SITL instance {self.instance} on UDP {self.api_port} "
                                   f"within {timeout:g} s: {self.tail()}")
            self.t_heartbeat = time.monotonic() - t0
            # AUTOPILOT_VERSION through MAV_CMD_REQUEST_MESSAGE (512), from the port the client uses
            for _ in range(5):
                conn.mav.command_long_send(self.target_system, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
                av = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=1.0)
                if av is not None:
                    self.version.update(self._decode_version(av))
                    break
        finally:
            conn.close()

    @staticmethod
    def _decode_version(av) -> dict:
        """AUTOPILOT_VERSION's firmware fields. PX4 copies its 64-bit git hash prefix into
        flight_custom_version little-endian (``mavlink_messages.cpp``): reversed, the bytes read as
        the hash; this build fills only the first 5 bytes (10 hex digits), the rest are zero."""
        raw = bytes(int(b) & 0xFF for b in av.flight_custom_version)
        h = raw[::-1].hex().rstrip("0")
        return {"flight_sw_version": int(av.flight_sw_version),
                "flight_sw_version_text": decode_sw_version(av.flight_sw_version),
                "flight_custom_version_hex": raw[::-1].hex(), "vehicle_git_hash_prefix": h}

    def _wait_ready(self, timeout: float, t0: float) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise PX4SITLError(f"PX4 SITL exited with code {self.proc.returncode}: {self.tail()}")
            try:
                if b"Ready for takeoff" in self.console_log.read_bytes():
                    self.t_ready = time.monotonic() - t0
                    return
            except OSError:
                pass
            time.sleep(0.1)

    # ---- information
    def console_text(self) -> str:
        for p in (self.console_log if self.workdir is not None else None, self.console_path):
            if p is None:
                continue
            try:
                return p.read_text(encoding="utf-8", errors="replace")
            except OSError:
                continue
        return ""

    def tail(self, n: int = 4) -> str:
        """The console's last ``n`` non-empty lines, on one line (ANSI colours removed)."""
        lines = [re.sub(r"\x1b\[[0-9;]*m", "", ln).strip() for ln in self.console_text().splitlines()]
        lines = [ln for ln in lines if ln]
        return " | ".join(lines[-n:]) if lines else "(no output)"

    def params_report(self) -> dict:
        """What the console says of the parameters: ``set`` (name -> new value as PX4 printed it)
        and ``not_found`` (names PX4 refused)."""
        set_, missing = {}, []
        for ln in self.console_text().splitlines():
            m = _PARAM_SET_RE.match(ln)
            if m:
                set_[m.group(1)] = m.group(3)
            m = _PARAM_MISSING_RE.search(ln)
            if m and m.group(1) in self.params:
                missing.append(m.group(1))
        return {"set": set_, "not_found": sorted(set(missing))}

    def describe(self) -> dict:
        """meta.json's ``vehicle`` record."""
        build = self.version.get("build", {})
        v = {"vehicle": "PX4 SITL (SIH)", "build_dir": str(self.build_dir), "instance": self.instance,
             "speed": self.speed, "url": self.url, "target_system": self.target_system,
             "version": self.version.get("flight_sw_version_text"), "git_hash": build.get("git_hash"),
             "git_tag": build.get("git_tag"), "git_branch": build.get("git_branch"),
             "vehicle_git_hash_prefix": self.version.get("vehicle_git_hash_prefix"),
             "flight_sw_version": self.version.get("flight_sw_version"),
             "params": dict(self.params), "argv": self.argv, "estimator": self.estimator,
             "pid": self.proc.pid if self.proc is not None else None,
             "heartbeat_after_s": None if self.t_heartbeat is None else round(self.t_heartbeat, 2),
             "ready_after_s": None if self.t_ready is None else round(self.t_ready, 2)}
        rep = self.params_report()
        v["params_not_found"] = rep["not_found"]
        return v

    # ---- stop
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGTERM to PX4's process group, SIGKILL after ``timeout`` s; copy the console to
        ``console_path``; remove the work folder (if ours). Returns PX4's exit code (idempotent)."""
        self._stop_mocap(timeout)
        p = self.proc
        code = None
        if p is not None:
            if p.poll() is None:
                _signal_group_and_wait(p, signal.SIGTERM, timeout)
            # the group too: anything PX4 left (its rcS shell, px4-* clients)
            _signal_group_and_wait(p, signal.SIGKILL, timeout)
            code = p.returncode
        if self.workdir is not None and self.console_path is not None and not self._console_saved:
            try:
                self.console_path.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(self.console_log, self.console_path)
                self._console_saved = True
            except OSError:
                pass
            for name in ("truth.csv", "mocap.json"):
                if (self.workdir / name).exists():
                    try:
                        shutil.copy(self.workdir / name, self.console_path.parent / name)
                    except OSError:
                        pass
            if self.keep_ulog:
                for ulg in sorted((self.workdir / "rootfs").glob("log/*/*.ulg")):
                    try:
                        shutil.copy(ulg, self.console_path.parent / ulg.name)
                    except OSError:
                        pass
        if self._own_workdir and self.workdir is not None and self.workdir.exists():
            if self.console_path is None or self._console_saved:
                shutil.rmtree(self.workdir, ignore_errors=True)
        return code

    def save_console(self, path) -> None:
        """Copy the console to ``path`` now (the run folder, once it exists) and from then on at stop."""
        self.console_path = Path(path)
        self._console_saved = False
        try:
            shutil.copy(self.console_log, self.console_path)
        except OSError:
            pass

    def __enter__(self):
        if self.proc is None:  # a with-block on a started instance only stops it at the end
            self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
