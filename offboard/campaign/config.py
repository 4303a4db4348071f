"""The campaign file (TOML): the flight, the gain sets, the seeded dispersions; validation and sampling.

Layout (``campaigns/antx_robustness.toml`` is the shipped example)::

    [campaign]
    name = "antx_robustness"          # optional, default the file's stem
    flight = "../flights/yaw30.toml"  # the flight file flown by every trial (relative to this file)
    seed = 2026                       # campaign seed: trial i's draws come from (seed, i) alone
    trials = 500                      # vehicles drawn (each flown with every gain set)
    engine = "inproc"                 # "inproc" (one process, no sockets) | "mavlink" (mock FCU + offboard fly)
    timeout_s = 300.0                 # wall-clock limit of one run, s
    metrics = ["yaw_overshoot_pct", "position_steps[0].settled_after_s"]   # summary.json keys / paths
                                      # (numbers; the first ranks the worst trials)
    worst = 5                         # worst trials listed per gain set
    turbulence = "mil-f-8785c"        # "none" | "mil-f-8785c": Dryden gusts with W20 = the wind speed
    turbulence_height = 1.5           # m, height of the low-altitude Dryden scales (>= 10 ft is used)

    [[gains]]                         # one or more gain sets, all flown on the same vehicles
    name = "thesis"                   # the flight's own gains (no file: Table 6.2 from the airframe)
    [[gains]]
    name = "tune"
    file = "gains/tune.toml"          # a gains file of `offboard tune` (relative to this file)

    [dispersions.plant_gain]          # one table per dispersed quantity (names in DISPERSIONS)
    dist = "uniform"                  # uniform(low, high) | normal(mean, std[, low, high]: clipped)
    low = 0.7                         # | loguniform(low, high) | choice(values[, weights]) | constant(value)
    high = 1.3
    per_axis = true                   # roll, pitch, yaw drawn independently (per-axis quantities only)
                                      # a per-axis table's numbers may be lists of three, one per axis:
                                      # [dispersions.initial_position] low = [-1, -1, 0], high = [1, 1, 0]
                                      # the initial attitude: initial_yaw_deg (heading), initial_roll_deg and
                                      # initial_pitch_deg (the vehicle rests tilted, up to 30 deg, on a slope)

A bad file is refused with :class:`CampaignError`, one line ``"FILE: KEY: REASON"`` like a flight
file's (:class:`offboard.flight.config.FlightFileError`), and nothing is flown.

Seeding: trial ``i``'s generator for dispersion ``d`` is ``numpy.random.SeedSequence(seed,
spawn_key=(i, k_d))`` with ``k_d`` the index of ``d`` in :data:`DISPERSIONS` (the ``i``-th child of
``SeedSequence(seed).spawn(...)`` spawned again), so a trial is reproduced alone from ``(seed, i)``
and adding or removing a dispersion does not change the draws of the others; the seed of the
trial's simulation noise and turbulence is ``SeedSequence(seed, spawn_key=(i, SIM_KEY))``.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.files.userfile import KeyedFileError, load_toml

__all__ = ["CampaignError", "Distribution", "Campaign", "GainSet", "DISPERSIONS", "ENGINES",
           "load_campaign", "campaign_from_dict", "sample_trial", "trial_seed", "SIM_KEY"]

ENGINES = ("inproc", "mavlink")
TURBULENCE = ("none", "mil-f-8785c")

#: Dispersed quantities: name -> (unit / meaning, per-axis allowed, valid range of a drawn value).
#: The ORDER is part of the seeding (spawn key); append new names at the end only.
DISPERSIONS: dict[str, tuple[str, bool, tuple[float, float]]] = {
    "plant_gain": ("factor on each axis plant's gain (C scaled)", True, (1e-3, 1e3)),
    "plant_pole": ("factor on each axis plant's poles (A scaled, high-frequency gain kept)", True, (1e-3, 1e3)),
    "delay": ("s, input delay added to the airframe's", False, (0.0, 0.5)),
    "mass": ("factor on the mass", False, (0.1, 10.0)),
    "inertia": ("factor on each axis inertia (plant gain divided by it)", True, (1e-2, 1e2)),
    "rotor_tau": ("factor on the rotor lag time constant", False, (0.0, 100.0)),
    "T_max": ("factor on the rotor T_max", False, (0.1, 10.0)),
    "saturation": ("usable fraction of T_max, in (0, 1]", False, (1e-3, 1.0)),
    "link_latency": ("s, one-way link latency", False, (0.0, 1.0)),
    "link_jitter": ("s, link latency jitter", False, (0.0, 1.0)),
    "link_loss": ("fraction of lost messages", False, (0.0, 1.0)),
    "wind_speed": ("m/s, constant horizontal wind", False, (0.0, 50.0)),
    "wind_direction_deg": ("deg, where the wind blows to, from north, clockwise", False, (-720.0, 720.0)),
    "sensor_noise": ("factor on the airframe's noise levels (noise on when > 0)", False, (0.0, 100.0)),
    "initial_yaw_deg": ("deg, initial heading (at rest on the ground)", False, (-360.0, 360.0)),
    "initial_position": ("m, initial position on the ground per axis (N, E, D: D must be 0)", True, (-100.0, 100.0)),
    "initial_roll_deg": ("deg, initial roll at rest (a sloped or uneven pad; ZYX Euler angles)", False, (-30.0, 30.0)),
    "initial_pitch_deg": ("deg, initial pitch at rest (a sloped or uneven pad; ZYX Euler angles)", False,
                          (-30.0, 30.0)),
}
#: Spawn key of the trial's simulation seed (noise, turbulence), after every dispersion's.
SIM_KEY = 1000

_DISTS = {"uniform": ({"low", "high"}, set()), "loguniform": ({"low", "high"}, set()),
          "normal": ({"mean", "std"}, {"low", "high"}), "choice": ({"values"}, {"weights"}),
          "constant": ({"value"}, set())}


class CampaignError(KeyedFileError):
    """A refused campaign file; ``str`` is one line ``"FILE: KEY: REASON"``
    (:class:`offboard.files.userfile.KeyedFileError`, the shape of every user file's error; ``path`` is
    its ``file``)."""

    def __init__(self, path: str | Path, key: str, reason: str):
        super().__init__(path, key, reason)
        self.path = self.file


@dataclass(frozen=True)
class Distribution:
    """A seeded distribution of one dispersed quantity.

    Attributes
    ----------
    name : str
        Key of :data:`DISPERSIONS`.
    dist : str
        ``uniform``, ``loguniform``, ``normal`` (clipped to ``[low, high]`` when given),
        ``choice`` or ``constant``.
    args : dict
        Its parameters (with ``per_axis``, a number may be a list of three: one per axis).
    per_axis : bool
        Three independent draws (roll, pitch, yaw / N, E, D) instead of one.
    """

    name: str
    dist: str
    args: dict
    per_axis: bool = False

    def draw(self, rng: np.random.Generator):
        """One value (a float, or a list of three with ``per_axis``) from ``rng``."""
        n = 3 if self.per_axis else 1
        d = self.dist
        # lists of three (one number per axis) draw the same variates as one number would
        a = {k: (np.asarray(v, dtype=float) if isinstance(v, list) and k != "values" and k != "weights" else v)
             for k, v in self.args.items()}
        if d == "uniform":
            x = rng.uniform(a["low"], a["high"], n)
        elif d == "loguniform":
            x = np.exp(rng.uniform(np.log(a["low"]), np.log(a["high"]), n))
        elif d == "normal":
            x = rng.normal(a["mean"], a["std"], n)
            x = np.clip(x, a.get("low", -np.inf), a.get("high", np.inf))
        elif d == "choice":
            w = a.get("weights")
            p = None if w is None else np.asarray(w, dtype=float) / float(np.sum(w))
            x = np.asarray(a["values"], dtype=float)[rng.choice(len(a["values"]), n, p=p)]
        else:
            x = np.broadcast_to(np.asarray(a["value"], dtype=float), (n,))
        out = [float(v) for v in x]
        return out if self.per_axis else out[0]

    def bounds(self, axis: int | None = None) -> tuple[float, float]:
        """The smallest and largest value it can give (normal without bounds: +-6 std), on one
        axis (0, 1, 2) or, with None, over all."""
        if axis is None:
            if not any(isinstance(v, list) for k, v in self.args.items() if k not in ("values", "weights")):
                return self.bounds(0)
            b = [self.bounds(i) for i in range(3)]
            return min(lo for lo, _ in b), max(hi for _, hi in b)
        a = {k: (v[axis] if isinstance(v, list) and k not in ("values", "weights") else v)
             for k, v in self.args.items()}
        d = self.dist
        if d in ("uniform", "loguniform"):
            return float(a["low"]), float(a["high"])
        if d == "normal":
            return (float(a.get("low", a["mean"] - 6.0 * a["std"])), float(a.get("high", a["mean"] + 6.0 * a["std"])))
        if d == "choice":
            return float(min(a["values"])), float(max(a["values"]))
        return float(a["value"]), float(a["value"])


@dataclass(frozen=True)
class GainSet:
    """One gain set: a name and a gains file of ``offboard tune`` (None: the flight's own gains)."""

    name: str
    file: str | None = None


@dataclass(frozen=True)
class Campaign:
    """A validated campaign file (see the module docstring for the keys)."""

    path: str
    name: str
    flight: str
    seed: int
    trials: int
    engine: str
    timeout_s: float
    metrics: tuple[str, ...]
    worst: int
    turbulence: str
    turbulence_height: float
    gains: tuple[GainSet, ...]
    dispersions: dict[str, Distribution] = field(default_factory=dict)
    digest: str = ""

    def to_dict(self) -> dict:
        """Plain data (for campaign.json)."""
        return {"path": self.path, "name": self.name, "flight": self.flight, "seed": self.seed,
                "trials": self.trials, "engine": self.engine, "timeout_s": self.timeout_s,
                "metrics": list(self.metrics), "worst": self.worst, "turbulence": self.turbulence,
                "turbulence_height": self.turbulence_height,
                "gains": [{"name": g.name, "file": g.file} for g in self.gains],
                "dispersions": {k: {"dist": d.dist, **d.args, "per_axis": d.per_axis}
                                for k, d in self.dispersions.items()},
                "digest": self.digest}


#: summary.json metrics reported when the file names none.
DEFAULT_METRICS = ("yaw_overshoot_pct", "pos_err_rms_cm", "pos_err_mean_cm", "max_abs_x_cm", "max_abs_y_cm",
                   "max_abs_z_cm", "rotor_saturation_fraction")

_CAMPAIGN_KEYS = {"name", "flight", "seed", "trials", "engine", "timeout_s", "metrics", "worst", "turbulence",
                  "turbulence_height"}


def _num(src, key, v, lo=None, hi=None, integer=False, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise CampaignError(src, key, f"must be {'an integer' if integer else 'a number'}, got "
                                      f"{type(v).__name__} {v!r}")
    if not math.isfinite(v):
        raise CampaignError(src, key, f"must be finite, got {v}")
    if positive and v <= 0:
        raise CampaignError(src, key, f"must be > 0, got {v}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise CampaignError(src, key, f"must be in [{lo:g}, {hi:g}], got {v}")
    return v


def _str(src, key, v, choices=None) -> str:
    if not isinstance(v, str):
        raise CampaignError(src, key, f"must be a string, got {type(v).__name__} {v!r}")
    if choices is not None and v not in choices:
        raise CampaignError(src, key, f"must be one of {', '.join(choices)}, got {v!r}")
    return v


def _unknown(src, table, allowed, prefix) -> None:
    for k in table:
        if k not in allowed:
            raise CampaignError(src, f"{prefix}{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _distribution(src: str, name: str, t: Any) -> Distribution:
    key = f"dispersions.{name}"
    if name not in DISPERSIONS:
        raise CampaignError(src, key, f"unknown dispersion (known: {', '.join(DISPERSIONS)})")
    if not isinstance(t, dict):
        raise CampaignError(src, key, f"must be a table (dist = ..., ...), got {type(t).__name__}")
    if "dist" not in t:
        raise CampaignError(src, f"{key}.dist", f"missing key ({' | '.join(_DISTS)})")
    dist = _str(src, f"{key}.dist", t["dist"], tuple(_DISTS))
    need, optional = _DISTS[dist]
    _unknown(src, t, need | optional | {"dist", "per_axis"}, f"{key}.")
    for k in sorted(need):
        if k not in t:
            raise CampaignError(src, f"{key}.{k}",
                                f"missing key (a {dist} distribution needs {', '.join(sorted(need))})")
    unit, axis_ok, (vlo, vhi) = DISPERSIONS[name]
    per_axis = t.get("per_axis", False)
    if not isinstance(per_axis, bool):
        raise CampaignError(src, f"{key}.per_axis", f"must be true or false, got {per_axis!r}")
    if per_axis and not axis_ok:
        raise CampaignError(src, f"{key}.per_axis", f"{name} is one number, not per axis")
    if name == "initial_position" and not per_axis:
        raise CampaignError(src, f"{key}.per_axis", "initial_position is per axis: set per_axis = true")
    args: dict[str, Any] = {}
    if dist == "choice":
        vals = t["values"]
        if not isinstance(vals, list) or not vals:
            raise CampaignError(src, f"{key}.values", f"must be a non-empty list of numbers, got {vals!r}")
        args["values"] = [_num(src, f"{key}.values[{i}]", v) for i, v in enumerate(vals)]
        if "weights" in t:
            w = t["weights"]
            if not isinstance(w, list) or len(w) != len(vals):
                raise CampaignError(src, f"{key}.weights", f"must be {len(vals)} numbers (one per value)")
            args["weights"] = [_num(src, f"{key}.weights[{i}]", v, lo=0.0, hi=1e300) for i, v in enumerate(w)]
            if sum(args["weights"]) <= 0.0:
                raise CampaignError(src, f"{key}.weights", "must not all be 0")
    else:
        for k in sorted(need | (optional & set(t))):
            v = t[k]
            if isinstance(v, list):
                if not per_axis:
                    raise CampaignError(src, f"{key}.{k}", "a list (one number per axis) needs per_axis = true")
                if len(v) != 3:
                    raise CampaignError(src, f"{key}.{k}", f"must be a number or 3 numbers (one per axis), "
                                                          f"got {len(v)}")
                args[k] = [float(_num(src, f"{key}.{k}[{i}]", x)) for i, x in enumerate(v)]
            else:
                args[k] = float(_num(src, f"{key}.{k}", v))

    def ax(k, i):
        v = args[k]
        return v[i] if isinstance(v, list) else v

    for i in range(3):
        sfx = f" (axis {i})" if any(isinstance(v, list) for v in args.values()) else ""
        if dist in ("uniform", "loguniform") and not ax("low", i) <= ax("high", i):
            raise CampaignError(src, f"{key}.high", f"must be >= low ({ax('low', i):g}), got {ax('high', i):g}{sfx}")
        if dist == "loguniform" and ax("low", i) <= 0.0:
            raise CampaignError(src, f"{key}.low",
                                f"must be > 0 for a loguniform distribution, got {ax('low', i):g}{sfx}")
        if dist == "normal":
            if ax("std", i) < 0.0:
                raise CampaignError(src, f"{key}.std", f"must be >= 0, got {ax('std', i):g}{sfx}")
            if "low" in args and "high" in args and ax("low", i) > ax("high", i):
                raise CampaignError(src, f"{key}.high", f"must be >= low ({ax('low', i):g}){sfx}")
    if dist == "normal":
        if not ("low" in args and "high" in args) and (vlo > -1e6 or vhi < 1e6):
            raise CampaignError(src, f"{key}.low", f"a normal {name} needs low and high (its values must stay in "
                                                   f"[{vlo:g}, {vhi:g}]: {unit})")
    d = Distribution(name, dist, args, per_axis)
    lo, hi = d.bounds()
    if lo < vlo or hi > vhi:
        raise CampaignError(src, key, f"values from {lo:g} to {hi:g} leave the valid range [{vlo:g}, {vhi:g}] "
                                      f"({unit})")
    if name == "initial_position" and d.bounds(2) != (0.0, 0.0):
        raise CampaignError(src, key, "the vehicle starts at rest on the ground: D (the third axis) must be 0, e.g. "
                                      "low = [-1.0, -1.0, 0.0], high = [1.0, 1.0, 0.0]")
    return d


def campaign_from_dict(data: dict, source: str = "<dict>", base_dir: str | Path | None = None,
                       check_files: bool = True) -> Campaign:
    """Validate a parsed campaign file; relative paths are taken from ``base_dir``.

    Raises
    ------
    CampaignError
        ``"FILE: KEY: REASON"``.
    """
    src = source
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    if not isinstance(data, dict):
        raise CampaignError(src, "file", "must be a TOML table")
    _unknown(src, data, {"campaign", "gains", "dispersions"}, "")
    c = data.get("campaign")
    if not isinstance(c, dict):
        raise CampaignError(src, "campaign", "missing table [campaign]" if c is None else "must be a table")
    _unknown(src, c, _CAMPAIGN_KEYS, "campaign.")
    for k in ("flight", "seed", "trials"):
        if k not in c:
            raise CampaignError(src, f"campaign.{k}", "missing key")
    flight = base / _str(src, "campaign.flight", c["flight"])
    if check_files and not flight.is_file():
        raise CampaignError(src, "campaign.flight", f"flight file not found: {flight}")
    seed = int(_num(src, "campaign.seed", c["seed"], lo=0, hi=2 ** 63 - 1, integer=True))
    trials = int(_num(src, "campaign.trials", c["trials"], lo=1, hi=10_000_000, integer=True))
    engine = _str(src, "campaign.engine", c.get("engine", "inproc"), ENGINES)
    timeout = float(_num(src, "campaign.timeout_s", c.get("timeout_s", 300.0), positive=True, lo=0, hi=86400.0))
    metrics = c.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not metrics:
        raise CampaignError(src, "campaign.metrics", f"must be a non-empty list of summary.json keys, got {metrics!r}")
    metrics = tuple(_str(src, f"campaign.metrics[{i}]", m) for i, m in enumerate(metrics))
    for i, m in enumerate(metrics):
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\[\d+\])?(\.[A-Za-z_][A-Za-z0-9_]*(\[\d+\])?)*", m):
            raise CampaignError(src, f"campaign.metrics[{i}]", f"a summary.json key or path such as "
                                                               f"position_steps[0].settled_after_s, got {m!r}")
    if len(set(metrics)) != len(metrics):
        raise CampaignError(src, "campaign.metrics", "names a metric twice")
    worst = int(_num(src, "campaign.worst", c.get("worst", 5), lo=0, hi=1000, integer=True))
    turbulence = _str(src, "campaign.turbulence", c.get("turbulence", "none"), TURBULENCE)
    t_height = float(_num(src, "campaign.turbulence_height", c.get("turbulence_height", 1.5), positive=True,
                          lo=0, hi=300.0))

    g = data.get("gains")
    if g is None:
        raise CampaignError(src, "gains", "missing: at least one [[gains]] table (name = ..., file = ...)")
    if not isinstance(g, list) or not g:
        raise CampaignError(src, "gains", "must be an array of tables [[gains]]")
    gains = []
    for i, t in enumerate(g):
        key = f"gains[{i}]"
        if not isinstance(t, dict):
            raise CampaignError(src, key, "must be a table (name = ..., file = ...)")
        _unknown(src, t, {"name", "file"}, f"{key}.")
        if "name" not in t:
            raise CampaignError(src, f"{key}.name", "missing key")
        name = _str(src, f"{key}.name", t["name"])
        if not name or not all(ch.isalnum() or ch in "_-." for ch in name) or len(name) > 64:
            raise CampaignError(src, f"{key}.name", f"1-64 characters of letters, digits, _ - . ; got {name!r}")
        if any(x.name == name for x in gains):
            raise CampaignError(src, f"{key}.name", f"gain set {name!r} given twice")
        file = None
        if "file" in t:
            fp = base / _str(src, f"{key}.file", t["file"])
            if check_files:
                from offboard.tuning.gains import GainsError, read_gains

                try:
                    read_gains(fp)
                except GainsError as exc:
                    raise CampaignError(src, f"{key}.file", f"gains file refused: {exc}") from None
            file = str(fp.resolve())
        gains.append(GainSet(name, file))

    disp = data.get("dispersions", {})
    if not isinstance(disp, dict):
        raise CampaignError(src, "dispersions", "must be a table of tables")
    dispersions = {name: _distribution(src, name, t) for name, t in disp.items()}
    # what the runs depend on (not how many are flown nor where): the resume check
    same = _plain({k: v for k, v in data.items() if k != "campaign"})
    same["campaign"] = {k: v for k, v in c.items() if k not in ("trials", "engine", "timeout_s")}
    same["flight_file"] = str(flight.resolve())
    digest = hashlib.sha256(repr(_plain(same)).encode()).hexdigest()[:16]
    return Campaign(path=src, name=_str(src, "campaign.name", c.get("name", Path(src).stem)),
                    flight=str(flight.resolve()), seed=seed, trials=trials, engine=engine, timeout_s=timeout,
                    metrics=metrics, worst=worst, turbulence=turbulence, turbulence_height=t_height,
                    gains=tuple(gains), dispersions=dispersions, digest=digest)


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in sorted(v.items())}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def load_campaign(path: str | Path, overrides: dict | None = None) -> Campaign:
    """Read and validate a campaign file (the one TOML loader, :func:`offboard.files.userfile.load_toml`).

    ``overrides`` (e.g. ``{"trials": 20, "engine": "mavlink"}``) replace ``[campaign]`` keys before
    validation, so they are checked like the file's own values.
    """
    src = str(path)
    data = load_toml(src, "campaign", CampaignError, key="file", not_found="campaign file not found")
    if overrides and isinstance(data.get("campaign"), dict):
        data["campaign"].update({k: v for k, v in overrides.items() if v is not None})
    return campaign_from_dict(data, source=src, base_dir=Path(path).resolve().parent)


def trial_seed(seed: int, trial: int, key: int) -> np.random.SeedSequence:
    """``SeedSequence(seed, spawn_key=(trial, key))``: the ``key``-th child of trial ``trial``'s child."""
    return np.random.SeedSequence(seed, spawn_key=(int(trial), int(key)))


def sample_trial(campaign: Campaign, trial: int) -> dict:
    """The dispersions of trial ``trial`` (from ``(campaign.seed, trial)`` alone) and its sim seed.

    Returns
    -------
    dict
        ``{"trial": i, "sim_seed": int, "dispersions": {name: value}}`` (values float or 3 floats).
    """
    order = list(DISPERSIONS)
    out = {}
    for name, d in campaign.dispersions.items():
        out[name] = d.draw(np.random.default_rng(trial_seed(campaign.seed, trial, order.index(name))))
    sim = int(trial_seed(campaign.seed, trial, SIM_KEY).generate_state(1)[0])
    return {"trial": int(trial), "sim_seed": sim, "dispersions": dict(sorted(out.items()))}
