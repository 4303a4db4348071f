"""offboard.control.lti.expm / block_diag against scipy.linalg (the physics model's zero-order hold
without scipy on the mock's start-up path, issue 16)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg

from offboard.control.lti import block_diag, expm


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6, 8])
@pytest.mark.parametrize("scale", [1e-6, 1e-3, 0.1, 1.0, 5.0, 40.0, 300.0])
def test_expm_matches_scipy(n, scale):
    rng = np.random.default_rng(n * 1000 + int(scale * 10))
    for _ in range(20):
        A = rng.standard_normal((n, n)) * scale / np.sqrt(n)
        ref = scipy.linalg.expm(A)
        got = expm(A)
        # exp's own condition grows with ||A||: both algorithms agree to ~eps ||A||^2 relative
        # (1e-16 at the physics' ||F h|| ~ 1e-3 .. 0.1, 8e-11 at ||A|| = 400)
        tol = 1e-14 * max(1.0, np.linalg.norm(A, 1)) ** 2
        assert np.linalg.norm(got - ref, 1) <= tol * np.linalg.norm(ref, 1)


def test_expm_closed_forms():
    np.testing.assert_allclose(expm(np.zeros((3, 3))), np.eye(3), rtol=0, atol=4e-16)
    th = 0.7
    R = expm(np.array([[0.0, -th], [th, 0.0]]))
    assert np.allclose(R, [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], rtol=0, atol=1e-15)
    # a Jordan block: exp([[a, 1], [0, a]] t) = e^{at} [[1, t], [0, 1]]
    a, t = -4.0, 0.001
    E = expm(np.array([[a, 1.0], [0.0, a]]) * t)
    assert np.allclose(E, np.exp(a * t) * np.array([[1.0, t], [0.0, 1.0]]), rtol=1e-15, atol=0)
    # the zero-order hold of 1/(s + 4) over 1 ms (the mock's axis): x+ = e^{-4h} x + (1 - e^{-4h}) / 4 u
    h = 1e-3
    F = np.array([[-4.0, 1.0], [0.0, 0.0]]) * h
    E = expm(F)
    assert E[0, 0] == pytest.approx(np.exp(-4 * h), rel=1e-15)
    assert E[0, 1] == pytest.approx((1 - np.exp(-4 * h)) / 4, rel=1e-14)


def test_expm_refuses_bad_input():
    with pytest.raises(ValueError, match="square"):
        expm(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        expm(np.array([[np.nan]]))
    assert expm(np.zeros((0, 0))).shape == (0, 0)


def test_block_diag_matches_scipy():
    rng = np.random.default_rng(1)
    blocks = [rng.standard_normal((2, 2)), rng.standard_normal((1, 3)), rng.standard_normal((3, 1))]
    assert block_diag(*blocks).tolist() == scipy.linalg.block_diag(*blocks).tolist()


def test_the_mock_fcu_starts_without_scipy():
    """The mock's import path (server, autopilot, physics) loads no scipy module at all."""
    code = "import sys, mock_fcu.server; print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
