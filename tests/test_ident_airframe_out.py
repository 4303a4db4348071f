"""``offboard identify --out``: the identified plant as data, continuous and discrete (issue 18).

``[plant.<axis>]`` holds the continuous transfer function (``num``, ``den``) and
``[plant.<axis>.discrete]`` its state space held over the log's period (``A, B, C, D, dt``: the
loader's controllable canonical form of ``num/den``, zero-order hold, ``plant.delay`` not
included); the loader checks the second against the first. Here on the bench's synthetic 3-axis
run folder (torque mode, 10 s, the in-process closed loop): the file loads back and each axis's
discrete table is scipy's ``cont2discrete`` (zoh) of the loaded continuous plant.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from offboard.cli import main
from offboard.vehicles.airframe import load_airframe

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    sys.path.insert(0, str(ROOT))
    from bench.identify_cmd import build_run

    d = tmp_path_factory.mktemp("identout")
    run = build_run(d / "run", seconds=10.0)
    out = d / "identified.toml"
    assert main(["identify", str(run), "--out", str(out)]) == 0
    return out


def test_the_discrete_plant_is_data_and_the_zoh_of_the_continuous_one(written):
    raw = tomllib.loads(written.read_text())
    af = load_airframe(written)
    for axis in ("roll", "pitch", "yaw"):
        tbl = raw["plant"][axis]
        assert set(tbl) == {"num", "den", "discrete"} and set(tbl["discrete"]) == {"A", "B", "C", "D", "dt"}
        P = af.plants.matrices(axis)
        A, B, C, D, dt = P.discrete
        assert dt == pytest.approx(0.004, abs=1e-9)
        ref = scipy.signal.cont2discrete((P.A, P.B, P.C, P.D), dt, method="zoh")
        for got, want in zip((A, B, C, D), ref[:4]):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
        # and the same system as the transfer function written beside it
        pd = np.exp(np.roots(tbl["den"]) * dt)
        assert np.allclose(np.sort_complex(np.linalg.eigvals(A)), np.sort_complex(pd), rtol=1e-9)


def test_a_hand_edited_discrete_table_is_refused_naming_file_and_key(written, tmp_path):
    text = written.read_text()
    bad = tmp_path / "bad.toml"
    i = text.index("\n[plant.roll.discrete]\n")
    j = text.index("dt = ", i)
    bad.write_text(text[:j] + "dt = 0.01\n" + text[text.index("\n", j) + 1:])
    from offboard.vehicles.airframe import AirframeError

    with pytest.raises(AirframeError) as exc:
        load_airframe(bad)
    assert str(exc.value).startswith(f"{bad}: plant.roll.discrete: is not the zero-order-hold discretization")


def test_a_bad_loop_rate_is_one_line(written, capsys):
    assert main(["identify", str(written.parent / "run"), "--loop-rate", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "offboard identify: error: --loop-rate: -1.0: must be 0 (off) or a rate-loop rate in Hz, up to 100000"
