"""One trial of a campaign: the dispersed airframe and the job an engine flies (pure, no I/O).

:func:`disperse_airframe` applies a trial's drawn dispersions (:func:`offboard.campaign.config.sample_trial`)
to the flight's airframe:

==================== ===============================================================================
plant_gain g         each axis plant's gain times g (``C`` scaled: Eq. (2.6)'s numerator)
inertia f            each axis plant's gain divided by f (a rigid body ``J w' = tau``: ``C B ~ 1/J``)
plant_pole f         each axis plant's poles times f (``A`` scaled; ``B``, ``C`` kept, so the
                     high-frequency gain ``C B`` is the same and the DC gain ``-C A^-1 B`` is 1/f)
delay d              ``airframe.delay + d`` (s; rounded to physics steps by Multirotor)
mass f               mass times f (translation and hover thrust; the normalized plant is kept)
rotor_tau f, T_max f rotor lag time constant, largest rotor thrust times f
saturation s         usable fraction of T_max, the vehicle's only (the mock's ``SIM_SAT``; the
                     controller keeps the flight's ``mock.saturation``)
wind_speed, _dir     ``[wind] mean`` = speed (cos dir, sin dir, 0) m/s NED, plus, with the campaign's
                     ``turbulence = "mil-f-8785c"``, Dryden gusts of the low-altitude model with
                     ``W20`` = the wind speed (:func:`offboard.vehicles.wind.low_altitude`)
sensor_noise f       the airframe's noise levels times f; noise on when f > 0
initial_yaw_deg y,   the vehicle rests at boot at ``(N, E, 0)`` m NED, level, heading ``y`` deg
initial_position     (:func:`mock_fcu.server.place_on_ground`, ``mock-fcu --initial-pose N,E,YAW``);
(N, E, 0)            the flight takes off from there
initial_roll_deg r,  and tilted: ``Rz(y) Ry(p) Rx(r)`` (PX4's ZYX Euler angles; a sloped or uneven
initial_pitch_deg p  pad), held by the ground until it lifts off (``--initial-pose N,E,YAW,ROLL,PITCH``)
link_latency l,      the setpoints reach the vehicle ``l +- j`` s later (uniform, vehicle time, whole
link_jitter j,       physics steps) and a fraction ``p`` is lost, the vehicle flying on with the last one
link_loss p          (:class:`offboard.link.netem.SetpointLink`, seeded by the trial's sim seed;
                     ``mock-fcu --setpoint-link``): the uplink only, telemetry is not delayed
==================== ===============================================================================

Both engines fly the NOMINAL airframe's controller (the flight file's airframe: mass, ``T_max``,
saturation, the law's model) against the dispersed vehicle (:func:`vehicle_setup`).

A dispersed airframe that cannot exist (e.g. too heavy to hover) is refused by
:class:`~offboard.vehicles.airframe.Airframe` itself: the trial is recorded as ``invalid``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from offboard.vehicles.airframe import AXES, Airframe, LinearPlant, NoiseSpec, WindSpec

__all__ = ["TrialJob", "disperse_airframe", "vehicle_setup"]


@dataclass(frozen=True)
class TrialJob:
    """What an engine needs to fly one run (trial x gain set); picklable (plain data).

    Attributes
    ----------
    trial : int
    gains : str
        Name of the gain set.
    gains_file : str or None
        Gains file of ``offboard tune`` (None: the flight's own gains).
    flight : str
        The flight file.
    airframe : dict
        The dispersed airframe (``Airframe.as_dict`` layout).
    noise : bool
        Sensor noise on.
    sim_seed : int
        Seed of the simulation (noise, turbulence): ``mock.seed``.
    timeout_s : float
        Wall-clock limit, s.
    workdir : str or None
        Folder of the run's files (mavlink engine); None: a temporary one.
    keep : bool
        Keep the run folder (``--replay``).
    vehicle_params : dict or None
        Mock FCU parameters of the dispersed vehicle (NAME -> value: ``SIM_SAT``), set after the
        flight's (:func:`vehicle_setup`).
    initial_pose : tuple or None
        ``(N, E, YAW_DEG)`` where the vehicle rests at boot, or ``(N, E, YAW_DEG, ROLL_DEG,
        PITCH_DEG)`` tilted (None: the origin, heading north, level).
    setpoint_link : tuple or None
        ``(latency_s, jitter_s, loss)`` of the setpoints in vehicle time (None: none).
    """

    trial: int
    gains: str
    gains_file: str | None
    flight: str
    airframe: dict
    noise: bool
    sim_seed: int
    timeout_s: float
    workdir: str | None = None
    keep: bool = False
    vehicle_params: dict | None = None
    initial_pose: tuple | None = None
    setpoint_link: tuple | None = None


def _scaled_plant(P: LinearPlant, gain: float, pole: float) -> LinearPlant:
    """The plant with its gain ``C B`` (and ``D``) times ``gain`` and its poles times ``pole``:
    a first-order ``b / (s + a)`` becomes ``gain b / (s + pole a)``."""
    return LinearPlant(np.asarray(P.A) * pole, np.asarray(P.B), np.asarray(P.C) * gain, np.asarray(P.D) * gain)


def _axis(value, i: int) -> float:
    return float(value[i]) if isinstance(value, (list, tuple)) else float(value)


def disperse_airframe(af: Airframe, dispersions: dict, turbulence: str = "none",
                      turbulence_height: float = 1.5) -> tuple[Airframe, bool]:
    """The airframe of a trial and whether its sensor noise is on.

    Parameters
    ----------
    af : Airframe
        The flight's nominal airframe.
    dispersions : dict
        ``{name: value}`` of :func:`offboard.campaign.config.sample_trial`.
    turbulence : {"none", "mil-f-8785c"}
    turbulence_height : float
        m, height of the low-altitude Dryden model.

    Raises
    ------
    AirframeError
        The dispersed airframe cannot exist (e.g. cannot hover).
    """
    d = dispersions
    plants = {}
    for i, a in enumerate(AXES):
        g = _axis(d.get("plant_gain", 1.0), i) / _axis(d.get("inertia", 1.0), i)
        plants[a] = _scaled_plant(af.plants.matrices(a), g, _axis(d.get("plant_pole", 1.0), i))
    changes = dict(plants=plants, delay=af.delay + float(d.get("delay", 0.0)),
                   mass=af.mass * float(d.get("mass", 1.0)), rotor_tau=af.rotor_tau * float(d.get("rotor_tau", 1.0)),
                   T_max=af.T_max * float(d.get("T_max", 1.0)),
                   saturation=float(d.get("saturation", af.saturation)))
    noise_on = False
    if "sensor_noise" in d:
        f = float(d["sensor_noise"])
        n = af.noise
        changes["noise"] = NoiseSpec(gyro=n.gyro * f, attitude=n.attitude * f, position=n.position * f,
                                     velocity=n.velocity * f, accel=n.accel * f)
        noise_on = f > 0.0
    if "wind_speed" in d or "wind_direction_deg" in d:
        s = float(d.get("wind_speed", 0.0))
        chi = math.radians(float(d.get("wind_direction_deg", 0.0)))
        mean = (s * math.cos(chi) + af.wind.mean[0], s * math.sin(chi) + af.wind.mean[1], af.wind.mean[2])
        wind = dataclasses.replace(af.wind, mean=mean)
        if turbulence == "mil-f-8785c" and s > 0.0:
            from offboard.vehicles.wind import low_altitude

            sigma, L = low_altitude(turbulence_height, s)
            wind = WindSpec(mean=mean, dryden_sigma=sigma, dryden_L=L, airspeed=max(s, 1.0), dt=af.wind.dt)
        changes["wind"] = wind
    return dataclasses.replace(af, **changes), noise_on


def vehicle_setup(dispersions: dict) -> tuple[dict, tuple | None, tuple | None]:
    """What a trial's dispersions set on the simulated vehicle beyond its airframe.

    Returns
    -------
    params : dict
        Mock FCU parameters: ``SIM_SAT`` = the dispersed ``saturation`` (the mock's saturation
        parameter is what limits the rotors; the airframe's own value is its default only).
    initial_pose : tuple or None
        ``(N, E, YAW_DEG)`` from ``initial_position`` (N, E; D is 0) and ``initial_yaw_deg``,
        ``(N, E, YAW_DEG, ROLL_DEG, PITCH_DEG)`` when ``initial_roll_deg`` or ``initial_pitch_deg``
        is dispersed too (0 for what is not); None when none is.
    setpoint_link : tuple or None
        ``(link_latency, link_jitter, link_loss)`` (0 for those not dispersed); None when none is.
    """
    d = dispersions
    params = {"SIM_SAT": float(d["saturation"])} if "saturation" in d else {}
    pose = None
    if any(k in d for k in ("initial_position", "initial_yaw_deg", "initial_roll_deg", "initial_pitch_deg")):
        pos = d.get("initial_position", (0.0, 0.0, 0.0))
        pose = (float(pos[0]), float(pos[1]), float(d.get("initial_yaw_deg", 0.0)))
        if "initial_roll_deg" in d or "initial_pitch_deg" in d:
            pose += (float(d.get("initial_roll_deg", 0.0)), float(d.get("initial_pitch_deg", 0.0)))
    link = None
    if any(k in d for k in ("link_latency", "link_jitter", "link_loss")):
        link = tuple(float(d.get(k, 0.0)) for k in ("link_latency", "link_jitter", "link_loss"))
    return params, pose, link
