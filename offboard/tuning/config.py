"""Tuning files: parsing and validation (thesis section 3.2.2 and Table 6.1 as data).

A tuning file (TOML) names the airframe whose plants are tuned and, per axis, the weights of
the mixed-sensitivity problem (3.77)-(3.79), the bounds of the free gains of the rate PID
(2.36) and the outer-loop gain ``K_bar`` (Table 6.3)::

    airframe = "default"                 # or a path to an airframe file, relative to this file

    [design]                             # optional
    extra_delay = 0.0                    # s, added to the airframe's delay (e.g. Ts/2 of a ZOH)
    pade_order = 3                       # Pade order for the delay

    [synthesis]                          # optional
    starts = 10                          # multi-start count
    seed = 0
    grid = [1e-4, 1e4, 40]               # w_min, w_max (rad/s), points per decade
    stability_margin = 1e-3              # 1/s, closed-loop poles Re < -margin
    maxiter = 200                        # SLSQP iterations per solve
    objective = "minimax"                # "minimax" (3.78)-(3.79) or "stacked"
    separation = 10.0                    # Prop. 3.3: inner bandwidth >= separation x K_bar

    [roll]                               # and [pitch], [yaw]
    W_S = {dc = 1e-4, freq = 21.0, mag = 1.0, hf = 1.7}     # makeweight, Table 6.1
    W_R = {max = 0.06}                   # or {dc, freq, mag, hf}; omit for no effort bound
    Kp = [1e-3, 1.0]                     # [lo, hi] bounds of a free gain, or a number (fixed)
    Ki = [1e-3, 5.0]
    Kd = [1e-6, 0.02]                    # 0 (fixed) removes the D term
    N  = 108.76                          # rad/s
    K_bar = 10.0                         # 1/s, or "rule": inner bandwidth / separation

Any error is a :class:`TuningError` whose one-line message names the file, the key and the
reason, e.g. ``tuning/antx.toml: roll.W_S.hf: must be > mag (got 0.5 <= 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offboard.files.userfile import KeyedFileError, KeyedReader, load_toml
from offboard.tuning.weights import flat_weight, makeweight

__all__ = ["AXES", "TuningError", "AxisSpec", "TuningConfig", "load_tuning", "tuning_from_dict",
           "weight_from_spec"]

AXES = ("roll", "pitch", "yaw")
GAINS = ("Kp", "Ki", "Kd", "N")
_TOP = {"airframe", "design", "synthesis", "description", *AXES}
_DESIGN = {"extra_delay", "pade_order"}
_SYNTH = {"starts", "seed", "grid", "stability_margin", "maxiter", "objective", "separation"}
_AXIS = {"W_S", "W_R", "K_bar", *GAINS}


class TuningError(KeyedFileError):
    """A refused tuning file: ``"<file>: <key>: <reason>"``, one line
    (:class:`offboard.files.userfile.KeyedFileError`)."""


@dataclass(frozen=True)
class AxisSpec:
    """One axis of a tuning file.

    Attributes
    ----------
    W_S : dict
        ``{dc, freq, mag, hf}`` of the sensitivity bound (makeweight).
    W_R : dict or None
        ``{max}`` (flat bound) or ``{dc, freq, mag, hf}``; None: no control-effort bound.
    bounds : dict
        ``gain -> (lo, hi)``, ``lo == hi`` for a fixed gain.
    K_bar : float or str
        Outer-loop gain (1/s) or ``"rule"``.
    """

    W_S: dict
    W_R: dict | None
    bounds: dict
    K_bar: float | str


@dataclass(frozen=True)
class TuningConfig:
    """A validated tuning file.

    Attributes
    ----------
    source : str
        The file (for messages).
    airframe_path : Path or None
        None: the packaged default airframe.
    extra_delay : float
        s.
    pade_order : int
    starts, seed, maxiter : int
    grid : tuple
        ``(w_min, w_max, points_per_decade)``.
    stability_margin : float
        1/s.
    objective : str
    separation : float
        Prop. 3.3 factor.
    axes : dict
        ``axis -> AxisSpec``.
    """

    source: str
    airframe_path: Path | None
    extra_delay: float = 0.0
    pade_order: int = 3
    starts: int = 10
    seed: int = 0
    grid: tuple = (1e-4, 1e4, 40)
    stability_margin: float = 1e-3
    maxiter: int = 200
    objective: str = "minimax"
    separation: float = 10.0
    axes: dict = field(default_factory=dict)

    def load_airframe(self):
        """The airframe (``offboard.vehicles.airframe.load_airframe``); errors as TuningError."""
        from offboard.vehicles.airframe import AirframeError, load_airframe

        try:
            return load_airframe(self.airframe_path)
        except AirframeError as exc:
            raise TuningError(self.source, "airframe", str(exc)) from None

    def problems(self, airframe=None) -> dict:
        """The per-axis :class:`offboard.tuning.synthesis.AxisProblem` of this file.

        The design plant of each axis is the airframe's identified model in series with its
        rotor lag and a Pade approximation of ``airframe.delay + extra_delay``
        (:func:`offboard.tuning.loops.design_plant`).
        """
        from offboard.tuning.loops import design_plant
        from offboard.tuning.synthesis import AxisProblem

        af = self.load_airframe() if airframe is None else airframe
        delay = float(af.delay) + self.extra_delay
        out = {}
        for axis in AXES:
            spec = self.axes[axis]
            plant = design_plant(af.plants.matrices(axis), af.rotor_tau, delay, self.pade_order)
            if float(plant.D[0, 0]) != 0.0:
                raise TuningError(self.source, "airframe",
                                  f"the {axis} design plant has a direct feedthrough; the rate PID "
                                  "tuning needs a strictly proper plant (add a rotor lag)")
            out[axis] = AxisProblem(
                name=axis, plant=plant,
                W_S=weight_from_spec(spec.W_S),
                W_R=None if spec.W_R is None else weight_from_spec(spec.W_R),
                bounds=dict(spec.bounds), grid=self.grid,
                stability_margin=self.stability_margin, objective=self.objective)
        return out


def weight_from_spec(spec: dict):
    """Weight of a validated spec: ``{max}`` -> flat, ``{dc, freq, mag, hf}`` -> makeweight."""
    if "max" in spec:
        return flat_weight(spec["max"])
    return makeweight(spec["dc"], spec["freq"], spec["mag"], spec["hf"])


class _Reader(KeyedReader):
    """Typed access to a parsed tuning file (:class:`offboard.files.userfile.KeyedReader`)."""

    error = TuningError
    missing_table = "missing table"

    def number(self, value: Any, key: str, lo: float | None = None, lo_open: bool = True,
               hi: float | None = None) -> float:
        v = self.finite(value, key)
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise self.err(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        if hi is not None and v > hi:
            raise self.err(key, f"must be <= {hi:g}, got {v:g}")
        return v

    def integer(self, value: Any, key: str, lo: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.err(key, f"must be an integer, got {type(value).__name__} {value!r}")
        if value < lo:
            raise self.err(key, f"must be >= {lo}, got {value}")
        return int(value)


def _weight_spec(r: _Reader, value: Any, key: str) -> dict:
    if not isinstance(value, dict):
        raise r.err(key, "must be an inline table {dc, freq, mag, hf} or {max}")
    if "max" in value:
        r.unknown(value, {"max"}, f"{key}.")
        return {"max": r.number(value["max"], f"{key}.max", lo=0.0)}
    need = ("dc", "freq", "mag", "hf")
    r.unknown(value, set(need), f"{key}.")
    for k in need:
        if k not in value:
            raise r.err(f"{key}.{k}", "missing key (a makeweight needs dc, freq, mag, hf; or give {max})")
    spec = {k: r.number(value[k], f"{key}.{k}", lo=0.0) for k in need}
    dc, mag, hf = spec["dc"], spec["mag"], spec["hf"]
    if dc < hf and not dc < mag < hf:
        k = "mag" if mag <= dc else "hf"
        raise r.err(f"{key}.{k}", f"must satisfy dc < mag < hf for a first-order weight "
                                  f"(got dc={dc:g}, mag={mag:g}, hf={hf:g})")
    if dc > hf and not dc > mag > hf:
        raise r.err(f"{key}.mag", f"must lie strictly between dc and hf (got dc={dc:g}, mag={mag:g}, hf={hf:g})")
    if dc == hf:
        raise r.err(f"{key}.hf", f"must differ from dc (got {hf:g})")
    return spec


def _bounds(r: _Reader, value: Any, key: str) -> tuple[float, float]:
    if isinstance(value, list):
        if len(value) != 2:
            raise r.err(key, f"bounds must be [lo, hi], got {len(value)} numbers")
        lo = r.number(value[0], f"{key}[0]", lo=0.0, lo_open=False)
        hi = r.number(value[1], f"{key}[1]", lo=0.0, lo_open=False)
        if hi < lo:
            raise r.err(key, f"hi must be >= lo, got [{lo:g}, {hi:g}]")
        return lo, hi
    v = r.number(value, key, lo=0.0, lo_open=False)
    return v, v


def tuning_from_dict(data: dict, source: str = "<dict>", base_dir: str | Path | None = None) -> TuningConfig:
    """Validate a parsed tuning table (layout in the module docstring).

    Parameters
    ----------
    data : dict
    source : str
        Name used in error messages.
    base_dir : path, optional
        Directory against which a relative airframe path is resolved.

    Raises
    ------
    TuningError
    """
    r = _Reader(source)
    if not isinstance(data, dict):
        raise r.err("<top>", "must be a table")
    r.unknown(data, _TOP, "")
    af = data.get("airframe", "default")
    if not isinstance(af, str) or not af:
        raise r.err("airframe", f"must be a path or \"default\", got {af!r}")
    af_path = None
    if af != "default":
        af_path = Path(af)
        if not af_path.is_absolute() and base_dir is not None:
            af_path = Path(base_dir) / af_path
        if not af_path.is_file():
            raise r.err("airframe", f"file not found: {af_path}")
    design = r.table(data, "design", "design", required=False)
    r.unknown(design, _DESIGN, "design.")
    synth = r.table(data, "synthesis", "synthesis", required=False)
    r.unknown(synth, _SYNTH, "synthesis.")
    kw: dict[str, Any] = {}
    if "extra_delay" in design:
        kw["extra_delay"] = r.number(design["extra_delay"], "design.extra_delay", lo=0.0, lo_open=False)
    if "pade_order" in design:
        kw["pade_order"] = r.integer(design["pade_order"], "design.pade_order", 1)
    for k in ("starts", "maxiter"):
        if k in synth:
            kw[k] = r.integer(synth[k], f"synthesis.{k}", 1)
    if "seed" in synth:
        kw["seed"] = r.integer(synth["seed"], "synthesis.seed", 0)
    if "stability_margin" in synth:
        kw["stability_margin"] = r.number(synth["stability_margin"], "synthesis.stability_margin",
                                          lo=0.0, lo_open=False)
    if "separation" in synth:
        kw["separation"] = r.number(synth["separation"], "synthesis.separation", lo=0.0)
    if "objective" in synth:
        obj = synth["objective"]
        if obj not in ("minimax", "stacked"):
            raise r.err("synthesis.objective", f"must be \"minimax\" or \"stacked\", got {obj!r}")
        kw["objective"] = obj
    if "grid" in synth:
        g = synth["grid"]
        if not isinstance(g, list) or len(g) != 3:
            raise r.err("synthesis.grid", "must be [w_min, w_max, points_per_decade]")
        w0 = r.number(g[0], "synthesis.grid[0]", lo=0.0)
        w1 = r.number(g[1], "synthesis.grid[1]", lo=0.0)
        ppd = r.number(g[2], "synthesis.grid[2]", lo=0.0)
        if w1 <= w0:
            raise r.err("synthesis.grid", f"w_max must be > w_min, got [{w0:g}, {w1:g}]")
        if ppd < 10:
            raise r.err("synthesis.grid[2]", f"use at least 10 points per decade, got {ppd:g}")
        kw["grid"] = (w0, w1, ppd)
    axes = {}
    for axis in AXES:
        tbl = r.table(data, axis, axis)
        r.unknown(tbl, _AXIS, f"{axis}.")
        if "W_S" not in tbl:
            raise r.err(f"{axis}.W_S", "missing key (the sensitivity weight, Table 6.1)")
        W_S = _weight_spec(r, tbl["W_S"], f"{axis}.W_S")
        if "max" in W_S:
            raise r.err(f"{axis}.W_S", "must be a makeweight {dc, freq, mag, hf} (a flat bound is for W_R)")
        W_R = _weight_spec(r, tbl["W_R"], f"{axis}.W_R") if "W_R" in tbl else None
        bounds = {}
        for g in GAINS:
            if g not in tbl:
                raise r.err(f"{axis}.{g}", "missing key ([lo, hi] bounds or a fixed value)")
            bounds[g] = _bounds(r, tbl[g], f"{axis}.{g}")
            lo, hi = bounds[g]
            if hi > lo and lo <= 0.0:
                raise r.err(f"{axis}.{g}", f"a free gain needs lo > 0 (tuned in log scale), got [{lo:g}, {hi:g}]")
        for g in ("Kp", "Ki", "N"):
            if bounds[g][1] <= 0.0:
                raise r.err(f"{axis}.{g}", "must be > 0")
        if "K_bar" not in tbl:
            raise r.err(f"{axis}.K_bar", "missing key (outer-loop gain, 1/s, or \"rule\")")
        kb = tbl["K_bar"]
        if isinstance(kb, str):
            if kb != "rule":
                raise r.err(f"{axis}.K_bar", f"must be a number (1/s) or \"rule\", got {kb!r}")
        else:
            kb = r.number(kb, f"{axis}.K_bar", lo=0.0)
        axes[axis] = AxisSpec(W_S=W_S, W_R=W_R, bounds=bounds, K_bar=kb)
    return TuningConfig(source=source, airframe_path=af_path, axes=axes, **kw)


def load_tuning(path: str | Path) -> TuningConfig:
    """Read and validate a tuning file.

    Raises
    ------
    TuningError
        Naming the file, the key and the reason (missing file, TOML syntax, missing or unknown
        key, wrong type, out-of-range value, non-monotonic weight, ...).
    """
    p = Path(path)
    src = str(p)
    data = load_toml(src, "tuning", TuningError)  # a regular file of at most 1 MiB, UTF-8, TOML
    return tuning_from_dict(data, source=src, base_dir=p.parent)
