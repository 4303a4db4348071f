"""Airframe files: the default ANT-X values, plant forms (tf, ss, .mat), derived quantities, validation."""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import tomllib

import control
import numpy as np
import pytest
import scipy.io
import scipy.signal

from offboard.files.userfile import dump_toml  # the project's one TOML writer
from offboard.vehicles.airframe import (
    AirframeError,
    airframe_from_dict,
    default_airframe_path,
    load_airframe,
)

G0 = 9.80665


@pytest.fixture(scope="module")
def default_dict() -> dict:
    with open(default_airframe_path(), "rb") as fh:
        return tomllib.load(fh)


def write(tmp_path, data: dict, name: str = "af.toml"):
    p = tmp_path / name
    p.write_text(dump_toml(data))
    return p


# ---- the default airframe ---------------------------------------------------------------

def test_default_airframe_values_and_derived_quantities():
    af = load_airframe()
    assert (af.mass, af.arm, af.T_max, af.saturation, af.rotor_tau, af.k_yaw) == (0.31, 0.07, 1.7, 1.0, 0.025, 0.02)
    # Torque unit: roll/pitch 4 d T_h, yaw 4 k_yaw T_h, d = arm / sqrt 2, T_h = m g / 4.
    T_h = 0.31 * G0 / 4.0
    d = 0.07 / math.sqrt(2.0)
    assert af.hover_thrust == pytest.approx(T_h, rel=1e-15)
    assert af.hover_thrust_norm == pytest.approx(0.31 * G0 / (4 * 1.7), rel=1e-15)
    np.testing.assert_allclose(af.torque_unit, [4 * d * T_h, 4 * d * T_h, 4 * 0.02 * T_h], rtol=1e-14)
    # The plants are 450.71/(s+2.648) and 130/(s+2.648): pole, DC gain, high-frequency gain.
    for axis, k in (("roll", 450.71), ("pitch", 450.71), ("yaw", 130.0)):
        P = af.plants[axis]
        np.testing.assert_allclose(P.poles(), [-2.648], rtol=1e-12)
        assert float(control.dcgain(P)) == pytest.approx(k / 2.648, rel=1e-12)
    np.testing.assert_allclose(af.high_frequency_gain, [450.71, 450.71, 130.0], rtol=1e-12)
    # DESIGN.md: J_x = J_y = 3.34e-4 kg m^2, J_z = 4.7e-4 kg m^2.
    np.testing.assert_allclose(af.implied_inertia, [3.34e-4, 3.34e-4, 4.68e-4], rtol=2e-3)
    assert af.delay == 0.0 and af.integrator == "antx"


def test_default_rate_controller_is_table_6_2():
    g = load_airframe().rate_gains()
    np.testing.assert_allclose(g["Kp"], [0.046, 0.046, 0.077])
    np.testing.assert_allclose(g["Ki"], [0.038, 0.024, 0.32])
    np.testing.assert_allclose(g["Kd"], [1e-3, 1e-3, 1.5e-3])
    np.testing.assert_allclose(g["N"], [108.76, 104.67, 99.82])
    np.testing.assert_allclose(g["k"], 1.0)
    np.testing.assert_allclose(g["i_limit"], 0.3)
    assert g["anti_windup"] == "antx"
    # IMU_DGYRO_CUTOFF (Hz) is the roll N = 108.76 rad/s expressed in Hz.
    params = load_airframe().params
    assert 2 * math.pi * params["IMU_DGYRO_CUTOFF"] == pytest.approx(108.76, abs=0.01)
    for name in ("MC_ROLLRATE_P", "MC_PITCHRATE_I", "MC_YAWRATE_D", "MC_RR_INT_LIM", "MC_YAWRATE_FF"):
        assert name in params


def test_rate_gains_fall_back_to_px4_cutoff(default_dict, tmp_path):
    data = copy.deepcopy(default_dict)
    del data["rate_controller"]["derivative_filter_N"]
    data["params"]["IMU_DGYRO_CUTOFF"] = 20.0
    g = load_airframe(write(tmp_path, data)).rate_gains()
    np.testing.assert_allclose(g["N"], 2 * math.pi * 20.0)


def uncommented_values(text: str) -> list[str]:
    """Keys of the physical sections with neither a comment on their line nor one in the block above."""
    lines = text.splitlines()
    section, bad = "", []
    for i, line in enumerate(lines):
        s = line.strip()
        if s.startswith("["):
            section = s.strip("[]")
            continue
        m = re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*=", s)
        if not m or section in ("", "params") or section.startswith("rate_controller"):
            continue
        j = i - 1
        while j >= 0 and lines[j].strip() and not lines[j].strip().startswith(("#", "[")):
            j -= 1  # a previous key of the same commented group
        if "#" not in line and not (j >= 0 and lines[j].strip().startswith("#")):
            bad.append(f"{section}.{m.group(1)}")
    return bad


def test_every_assumed_value_of_antx_toml_is_commented():
    text = default_airframe_path().read_text()
    assert uncommented_values(text) == []
    assert text.count("ASSUMPTION") >= 10
    # the checker itself finds an uncommented value
    assert uncommented_values("[body]\nmass = 0.31  # kg\n\narm = 0.07\n") == ["body.arm"]


def test_as_dict_round_trips_through_a_file(tmp_path):
    af = load_airframe()
    back = load_airframe(write(tmp_path, af.as_dict()))
    for name in ("mass", "arm", "T_max", "saturation", "rotor_tau", "k_yaw", "c_a", "delay", "integrator", "g"):
        assert getattr(back, name) == getattr(af, name)
    np.testing.assert_array_equal(back.C_p, af.C_p)
    assert back.params == af.params and back.noise == af.noise
    for axis in ("roll", "pitch", "yaw"):
        _same_plant(back.plants[axis], af.plants[axis])


def test_replace_revalidates():
    af = load_airframe()
    with pytest.raises(AirframeError, match=r"rotors\.saturation.*\(0, 1\]"):
        dataclasses.replace(af, saturation=1.2)
    assert dataclasses.replace(af, rotor_tau=0.0).rotor_tau == 0.0


# ---- plant forms ------------------------------------------------------------------------

def _same_plant(P, Q, w=np.logspace(-2, 3, 40)):
    np.testing.assert_allclose(P(1j * w), Q(1j * w), rtol=1e-9)


def test_state_space_form_equals_transfer_function(default_dict, tmp_path):
    data = copy.deepcopy(default_dict)
    data["plant"]["roll"] = {"A": [[-2.648]], "B": [[2.0]], "C": [[450.71 / 2.0]], "D": [[0.0]]}
    data["plant"]["pitch"] = {"A": -2.648, "B": 1.0, "C": 450.71}  # scalars, D omitted
    af = load_airframe(write(tmp_path, data))
    ref = control.tf([450.71], [1.0, 2.648])
    _same_plant(af.plants["roll"], ref)
    _same_plant(af.plants["pitch"], ref)


def test_second_order_tf_and_implied_inertia(default_dict, tmp_path):
    data = copy.deepcopy(default_dict)
    # 450.71 * 40 / ((s + 2.648)(s + 40)): relative degree 2, C B = 0 -> no implied inertia.
    data["plant"]["roll"] = {"num": [450.71 * 40.0], "den": [1.0, 42.648, 2.648 * 40.0]}
    af = load_airframe(write(tmp_path, data))
    np.testing.assert_allclose(sorted(af.plants["roll"].poles().real), [-40.0, -2.648], rtol=1e-10)
    assert math.isnan(af.implied_inertia[0]) and np.all(np.isfinite(af.implied_inertia[1:]))


def test_mat_file_continuous_relative_path(default_dict, tmp_path, monkeypatch):
    sub = tmp_path / "frames"
    sub.mkdir()
    A = np.array([[0.0, 1.0], [-1200.0, -70.0]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[30.0 * 450.71, 450.71]])
    D = np.array([[0.0]])
    scipy.io.savemat(sub / "pbsid.mat", {"A_roll": A, "B_roll": B, "C_roll": C, "D_roll": D,
                                         "A": np.array([[-2.648]]), "B": np.array([[1.0]]),
                                         "C": np.array([[130.0]])})
    data = copy.deepcopy(default_dict)
    data["plant"]["roll"] = {"mat": "pbsid.mat", "A": "A_roll", "B": "B_roll", "C": "C_roll", "D": "D_roll"}
    data["plant"]["yaw"] = {"mat": "pbsid.mat"}  # default names A, B, C; no D in the file -> 0
    path = write(sub, data)
    monkeypatch.chdir(tmp_path)  # the .mat path is relative to the airframe file, not the cwd
    af = load_airframe(path)
    _same_plant(af.plants["roll"], control.ss(A, B, C, D))
    _same_plant(af.plants["yaw"], control.tf([130.0], [1.0, 2.648]))


def test_mat_file_discrete_pbsid_model_converted_to_continuous(default_dict, tmp_path):
    """A discrete-time (zoh) model with its sample time in the file gives back the continuous plant."""
    Ac = np.array([[0.0, 1.0], [-900.0, -45.0]])
    Bc = np.array([[0.0], [1.0]])
    Cc = np.array([[12000.0, 450.71]])
    Ts = 0.004
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((Ac, Bc, Cc, np.zeros((1, 1))), Ts, method="zoh")
    scipy.io.savemat(tmp_path / "id.mat", {"A": Ad, "B": Bd, "C": Cd, "D": Dd, "Ts": Ts})
    data = copy.deepcopy(default_dict)
    data["plant"]["pitch"] = {"mat": "id.mat", "dt": "Ts"}
    af = load_airframe(write(tmp_path, data))
    _same_plant(af.plants["pitch"], control.ss(Ac, Bc, Cc, 0.0))
    # The same matrices without dt are refused as unstable (eigenvalues near +1), with a hint.
    data["plant"]["pitch"] = {"mat": "id.mat"}
    with pytest.raises(AirframeError, match=r"plant\.pitch: unstable plant.*dt = sample time"):
        load_airframe(write(tmp_path, data))


# ---- validation -------------------------------------------------------------------------

def _set(d: dict, dotted: str, value):
    keys = dotted.split(".")
    for k in keys[:-1]:
        d = d[k]
    if value is _DEL:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value


_DEL = object()

BAD = [
    ("body.mass", _DEL, "body.mass", "missing key"),
    ("body.mass", -0.31, "body.mass", "negative"),
    ("body.mass", "heavy", "body.mass", "must be a number"),
    ("body.mass", 1.0, "body.mass", "cannot hover"),
    ("body.arm", 0.0, "body.arm", "must be > 0"),
    ("body.frame", "plus", "body.frame", "only 'x'"),
    ("rotors.saturation", 1.5, "rotors.saturation", "(0, 1]"),
    ("rotors.saturation", 0.0, "rotors.saturation", "(0, 1]"),
    ("rotors.tau", -0.01, "rotors.tau", "negative"),
    ("rotors.T_mx", 1.7, "rotors.T_mx", "unknown key"),
    ("drag.C_p", [0.1, 0.1], "drag.C_p", "must have 3 numbers"),
    ("drag.C_p", [0.1, -0.1, 0.1], "drag.C_p", ">= 0"),
    ("noise.gyro", -1.0, "noise.gyro", "negative"),
    ("plant.delay", -0.002, "plant.delay", "negative"),
    ("plant.yaw", _DEL, "plant.yaw", "missing key"),
    ("plant.roll", {"num": [450.71], "den": [1.0, -2.648]}, "plant.roll", "unstable plant"),
    ("plant.roll", {"num": [1.0, 2.0, 3.0], "den": [1.0, 2.648]}, "plant.roll.num", "improper plant"),
    ("plant.roll", {"num": [-450.71], "den": [1.0, 2.648]}, "plant.roll", "negative gain"),
    ("plant.roll", {"num": [450.71], "den": [1.0, 0.0, 0.0]}, "plant.roll", "repeated pole"),
    ("plant.roll", {"num": [450.71], "den": [2.0]}, "plant.roll.den", "no dynamics"),
    ("plant.roll", {"num": [450.71], "den": "s+2"}, "plant.roll.den", "list of numbers"),
    ("plant.roll", {"A": [[-1.0]], "B": [[1.0, 1.0]], "C": [[1.0]]}, "plant.roll.B", "non-SISO"),
    ("plant.roll", {"A": [[-1.0]], "B": [[1.0]], "C": [[1.0], [2.0]]}, "plant.roll.C", "non-SISO"),
    ("plant.roll", {"A": [[-1.0, 0.0]], "B": [[1.0]], "C": [[1.0]]}, "plant.roll.A", "square"),
    ("plant.roll", {"A": [[-1.0]], "B": [[1.0]]}, "plant.roll.C", "missing key"),
    ("plant.roll", {"num": [1.0], "den": [1.0, 1.0], "A": [[-1.0]], "B": [[1.0]], "C": [[1.0]]},
     "plant.roll", "exactly one plant form"),
    ("plant.roll", {"mat": "nothere.mat"}, "plant.roll.mat", "file not found"),
    # [plant.<axis>.discrete] (offboard identify's): the ZOH of the continuous plant beside it
    ("plant.roll", {"num": [450.71], "den": [1.0, 2.648], "discrete": [1.0]}, "plant.roll.discrete",
     "must be a table"),
    ("plant.roll", {"num": [450.71], "den": [1.0, 2.648], "discrete": {"A": [[0.99]], "B": [[0.004]],
                                                                     "C": [[450.71]], "D": [[0.0]]}},
     "plant.roll.discrete.dt", "missing key"),
    ("plant.roll", {"num": [450.71], "den": [1.0, 2.648], "discrete": {"A": [[0.99]], "B": [[0.004]],
                                                                     "C": [[450.71]], "D": [[0.0]], "dt": 0.0}},
     "plant.roll.discrete.dt", "must be > 0"),
    ("plant.roll", {"num": [450.71], "den": [1.0, 2.648], "discrete": {"A": [[0.99, 0.0]], "B": [[0.004]],
                                                                     "C": [[450.71]], "D": [[0.0]], "dt": 0.004}},
     "plant.roll.discrete.A", "must be 1x1"),
    ("plant.roll", {"num": [450.71], "den": [1.0, 2.648], "discrete": {"A": [[0.99]], "B": [[0.004]],
                                                                     "C": [[450.71]], "D": [[0.0]], "dt": 0.004,
                                                                     "K": [[0.0]]}},
     "plant.roll.discrete.K", "unknown key"),
    ("plant.roll", {"num": [450.71], "den": [1.0, 2.648], "discrete": {"A": [[0.99]], "B": [[0.004]],
                                                                     "C": [[450.71]], "D": [[0.0]], "dt": 0.004}},
     "plant.roll.discrete", "is not the zero-order-hold discretization"),
    ("rate_controller.integrator", "pid", "rate_controller.integrator", "must be one of"),
    ("params.mc_rollrate_p", 0.1, "params.mc_rollrate_p", "PX4 parameter name"),
    ("params.MC_ROLLRATE_P", "fast", "params.MC_ROLLRATE_P", "must be a number"),
]


@pytest.mark.parametrize("key,value,err_key,reason", BAD, ids=[f"{b[0]}={b[3]}" for b in BAD])
def test_bad_airframe_names_file_key_reason(default_dict, tmp_path, key, value, err_key, reason):
    data = copy.deepcopy(default_dict)
    _set(data, key, value)
    path = write(tmp_path, data, "bad.toml")
    with pytest.raises(AirframeError) as exc:
        load_airframe(path)
    e = exc.value
    assert e.file == str(path) and e.key == err_key and reason in e.reason
    msg = str(e)
    assert msg.startswith(str(path)) and err_key in msg and reason in msg


def test_mat_variable_missing_and_bad_sample_time(default_dict, tmp_path):
    scipy.io.savemat(tmp_path / "m.mat", {"A": np.array([[-1.0]]), "B": np.array([[1.0]]),
                                          "C": np.array([[2.0]]), "Ts": -0.01})
    data = copy.deepcopy(default_dict)
    data["plant"]["roll"] = {"mat": "m.mat", "A": "A_roll"}
    with pytest.raises(AirframeError, match=r"plant\.roll\.A: variable 'A_roll' not found"):
        load_airframe(write(tmp_path, data))
    data["plant"]["roll"] = {"mat": "m.mat", "dt": "Ts"}
    with pytest.raises(AirframeError, match=r"plant\.roll\.dt: the sample time must be > 0"):
        load_airframe(write(tmp_path, data))


def test_unreadable_files(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[body\nmass = 0.31\n")
    with pytest.raises(AirframeError, match=r"broken\.toml: <file>: not valid TOML"):
        load_airframe(p)
    with pytest.raises(AirframeError, match=r"missing\.toml: <file>: file not found"):
        load_airframe(tmp_path / "missing.toml")


def test_airframe_from_dict_names_its_source(default_dict):
    data = copy.deepcopy(default_dict)
    data["rotors"]["T_max"] = -1.7
    with pytest.raises(AirframeError, match=r"^flight\.toml\[airframe\]: rotors\.T_max: must be > 0"):
        airframe_from_dict(data, source="flight.toml[airframe]")


def test_special_and_binary_files_are_refused_by_kind(default_dict, tmp_path):
    """Issue 12 point 8: /dev/zero or a directory as airframe said "not found" (or read without
    bound); a FIFO hung; binary bytes were a UnicodeDecodeError traceback."""
    import os

    os.mkfifo(tmp_path / "fifo.toml")
    (tmp_path / "zero.toml").symlink_to("/dev/zero")
    (tmp_path / "bin.toml").write_bytes(b"[body]\nmass = 0.31\n\xff\n")
    for name, reason in (("fifo.toml", "is a FIFO"), ("zero.toml", "is a character device, not a regular file"),
                         ("bin.toml", "not UTF-8 text: byte 0xff at offset 19"), (".", "is a directory")):
        with pytest.raises(AirframeError, match=rf"<file>: {re.escape(reason)}"):
            load_airframe(tmp_path / name)
    # the .mat plant goes through the same reader (64 MiB limit), so a device is named as one
    data = copy.deepcopy(default_dict)
    data["plant"]["roll"] = {"mat": str(tmp_path / "zero.toml")}
    with pytest.raises(AirframeError, match=r"plant\.roll\.mat: .*is a character device, not a regular file"):
        load_airframe(write(tmp_path, data))
    data["plant"]["roll"] = {"mat": str(tmp_path)}
    with pytest.raises(AirframeError, match=r"plant\.roll\.mat: .*is a directory"):
        load_airframe(write(tmp_path, data))


# ---- [plant.<axis>.discrete] ------------------------------------------------------------

@pytest.mark.parametrize("num,den", [([450.71], [1.0, 2.648]), ([23291.6], [1.0, 43.85, 159.45]),
                                     ([15.178, 5705.11], [1.0, 45.71, 84.45])])
def test_discrete_table_is_scipy_zoh_of_the_continuous_plant_and_round_trips(default_dict, tmp_path, num, den):
    from offboard.vehicles.airframe import plant_from_tf, zoh_discretize

    P = plant_from_tf(num, den)
    dt = 0.004
    Ad, Bd, Cd, Dd = zoh_discretize(P.A, P.B, P.C, P.D, dt)
    ref = scipy.signal.cont2discrete((P.A, P.B, P.C, P.D), dt, method="zoh")
    for got, want in zip((Ad, Bd, Cd, Dd), ref[:4]):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    data = copy.deepcopy(default_dict)
    data["plant"]["roll"] = {"num": num, "den": den, "discrete": {"A": Ad.tolist(), "B": Bd.tolist(),
                                                                  "C": Cd.tolist(), "D": Dd.tolist(), "dt": dt}}
    path = write(tmp_path, data)
    back = load_airframe(path).plants.matrices("roll")
    A2, B2, C2, D2, dt2 = back.discrete
    assert dt2 == dt
    for got, want in zip((A2, B2, C2, D2), (Ad, Bd, Cd, Dd)):
        assert np.array_equal(got, want)  # the file holds the numbers exactly (repr floats)
    # the same discrete system in another state basis is accepted (Markov parameters compared)
    T = np.array([[2.0, 1.0], [0.5, 3.0]])[: Ad.shape[0], : Ad.shape[0]] if Ad.shape[0] > 1 else np.array([[2.0]])
    Ti = np.linalg.inv(T)
    data["plant"]["roll"]["discrete"] = {"A": (Ti @ Ad @ T).tolist(), "B": (Ti @ Bd).tolist(),
                                         "C": (Cd @ T).tolist(), "D": Dd.tolist(), "dt": dt}
    load_airframe(write(tmp_path, data, "basis.toml"))
    # and one at another sample time is not
    data["plant"]["roll"]["discrete"]["dt"] = 0.005
    with pytest.raises(AirframeError) as exc:
        load_airframe(write(tmp_path, data, "dt.toml"))
    assert exc.value.key == "plant.roll.discrete" and "zero-order-hold" in exc.value.reason
