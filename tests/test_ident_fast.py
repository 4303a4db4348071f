"""``offboard identify`` without scipy.signal: the numpy kernels against scipy's, and the command's imports.

The identification's filters (the model's simulation, its one-step prediction) and the empirical
frequency response's Welch spectra are numpy (``offboard.ident.models.ss_response``,
``offboard.ident.validate.welch_csd``), because ``import scipy.signal`` alone cost 1.6 s CPU of
the whole command's 4.8 s (it parses its docstrings at import, scipy >= 1.15). scipy's
``lfilter`` / ``csd`` / ``coherence`` are the reference here, on the same inputs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from offboard.ident.models import DiscreteModel, _tf, ss_response
from offboard.ident.validate import empirical_frf, welch_csd

ROOT = Path(__file__).resolve().parents[1]


def _random_stable(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    # poles inside the unit circle, one slow (0.99: the yaw axis's 2.6 rad/s at 250 Hz), a complex pair
    poles = [0.99, 0.85, 0.6 + 0.3j, 0.6 - 0.3j, -0.4, 0.2][:n]
    den = np.real(np.poly(poles))
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    T = rng.normal(size=(n, n)) + 3 * np.eye(n)
    A = T @ A @ np.linalg.inv(T)
    return A, rng.normal(size=(n, 1)), rng.normal(size=(1, n)), rng.normal(size=(1, 1))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_ss_response_is_scipy_lfilter_of_the_transfer_function(n):
    A, B, C, D = _random_stable(n, seed=n)
    u = np.random.default_rng(10 + n).normal(size=15000)
    b, a = _tf(A, B, C, D)
    ref = scipy.signal.lfilter(b, a, u)
    got = ss_response(A, B, C, D, u)
    assert got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_ss_response_short_records_and_zero_order():
    A, B, C, D = _random_stable(2, seed=1)
    for N in (1, 2, 3, 17):
        u = np.arange(1.0, N + 1)
        b, a = _tf(A, B, C, D)
        np.testing.assert_allclose(ss_response(A, B, C, D, u), scipy.signal.lfilter(b, a, u), rtol=1e-12, atol=1e-12)
    # an unstable A does not raise: the response is what the recursion gives (finite while it fits)
    Au = np.array([[1.01]])
    y = ss_response(Au, np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)), np.ones(200))
    np.testing.assert_allclose(y, scipy.signal.lfilter([0.0, 1.0], [1.0, -1.01], np.ones(200)), rtol=1e-9)


def test_model_simulate_and_predict_as_with_scipy():
    A, B, C, D = _random_stable(3, seed=7)
    D = np.zeros((1, 1))
    K = np.array([[0.1], [0.05], [-0.02]])
    m = DiscreteModel(A=A, B=B, C=C, D=D, K=K, dt=0.004, delay=0.0063)
    rng = np.random.default_rng(2)
    u = rng.normal(size=6000)
    y = m.simulate(u) + 0.01 * rng.normal(size=u.size) + 0.3 * (0.99 ** np.arange(u.size))
    from offboard.ident.models import delay_input

    ud = delay_input(u, m.delay_samples)
    b, a = _tf(A, B, C, D)
    ys_ref = scipy.signal.lfilter(b, a, ud)
    np.testing.assert_allclose(m.simulate(u), ys_ref, rtol=0, atol=1e-9 * np.max(np.abs(ys_ref)))
    # the initial state fitted: the free response columns by lfilter of impulses (the former code)
    n = 3
    imp = np.zeros(u.size + 1)
    imp[0] = 1.0
    O = np.column_stack([scipy.signal.lfilter(*_tf(A, np.eye(n)[:, i:i + 1], C, np.zeros((1, 1))), imp)[1:]
                         for i in range(n)])
    x0, *_ = np.linalg.lstsq(O, y - ys_ref, rcond=None)
    np.testing.assert_allclose(m.simulate(u, y), ys_ref + O @ x0, rtol=0, atol=1e-8 * np.max(np.abs(y)))
    At, Bt = A - K @ C, B - K @ D
    bu, a2 = _tf(At, Bt, C, D)
    by, _ = _tf(At, K, C, np.zeros((1, 1)))
    pred_ref = scipy.signal.lfilter(bu, a2, ud) + scipy.signal.lfilter(by, a2, y)
    np.testing.assert_allclose(m.predict(u, y), pred_ref, rtol=0, atol=1e-9 * np.max(np.abs(pred_ref)))


@pytest.mark.parametrize("N, nper", [(15000, 1024), (4000, 1000), (3001, 256), (700, 700)])
def test_welch_csd_and_coherence_are_scipy_s(N, nper):
    rng = np.random.default_rng(N)
    r = rng.normal(size=N) + 0.5
    u = np.convolve(r, [0.5, 0.3, 0.1], mode="same") + 0.1 * rng.normal(size=N)
    y = np.convolve(u, [0.0, 0.4, 0.3, 0.2], mode="same") + 0.2 * rng.normal(size=N)
    f_ref, S_ref = scipy.signal.csd(r, y, fs=250.0, nperseg=nper)
    f, S = welch_csd(r, y, 250.0, nper)
    np.testing.assert_allclose(f, f_ref, rtol=1e-14)
    np.testing.assert_allclose(S, S_ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(S_ref)))
    d = empirical_frf(r, u, y, 0.004, nperseg=nper)
    _, Cry = scipy.signal.coherence(r, y, fs=250.0, nperseg=nper)
    _, Cru = scipy.signal.coherence(r, u, fs=250.0, nperseg=nper)
    _, Sru = scipy.signal.csd(r, u, fs=250.0, nperseg=nper)
    np.testing.assert_allclose(d["coherence"], Cry, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d["coherence_u"], Cru, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d["G"], S_ref / Sru, rtol=1e-8)


_PROBE = r"""
import sys, json
from offboard.cli import main
rc = main(sys.argv[1:])
heavy = sorted(m for m in ("scipy.signal", "scipy.stats", "scipy.linalg", "control", "matplotlib",
               "matplotlib.pyplot", "pyulog")
               if m in sys.modules)
print("MODULES " + json.dumps({"rc": rc, "heavy": heavy}))
"""


@pytest.fixture(scope="module")
def run60(tmp_path_factory):
    """The bench's 3-axis run folder (bench/identify_cmd.py), 20 s of it (the imports do not depend on the length)."""
    sys.path.insert(0, str(ROOT))
    from bench.identify_cmd import build_run

    return build_run(tmp_path_factory.mktemp("ident") / "run", seconds=20.0)


def _probe(args: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-c", _PROBE, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=600)
    line = [s for s in p.stdout.splitlines() if s.startswith("MODULES ")]
    assert line, p.stdout[-2000:] + p.stderr[-2000:]
    return json.loads(line[-1][len("MODULES "):])


def test_identify_run_folder_imports_neither_scipy_signal_nor_control_nor_matplotlib(run60):
    out = _probe(["identify", str(run60), "--axes", "roll"])
    assert out == {"rc": 0, "heavy": []}


def test_identify_figures_import_matplotlib_only_when_asked(run60, tmp_path):
    out = _probe(["identify", str(run60), "--axes", "roll", "--figures", str(tmp_path / "fig")])
    assert out["rc"] == 0
    assert "matplotlib" in out["heavy"] and "scipy.signal" not in out["heavy"] and "control" not in out["heavy"]
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == ["ident_roll_bode.png", "ident_roll_residuals.png"]


@pytest.mark.parametrize("seed, n", [(1, 1), (2, 2), (3, 3), (4, 4), (5, 6)])
def test_continuous_equivalent_by_eigenvectors_is_scipy_logm_s(seed, n):
    import scipy.linalg

    from offboard.ident.models import _zoh_continuous_eig

    A, B, C, D = _random_stable(n, seed)
    A = A.copy()
    if n == 6:  # no pole on the negative real axis for the continuous equivalent: replace -0.4
        A = A @ A  # squares: all poles in the right half of the unit disc
    dt = 0.004
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:], M[n:, n:] = A, B, 1.0
    L = np.real(scipy.linalg.logm(M)) / dt
    Ac, Bc = _zoh_continuous_eig(A, B, dt)
    np.testing.assert_allclose(Ac, L[:n, :n], rtol=1e-8, atol=1e-8 * np.max(np.abs(L)))
    np.testing.assert_allclose(Bc, L[:n, n:], rtol=1e-8, atol=1e-8 * np.max(np.abs(L)))
    # round trip: expm of the continuous pair is the discrete one
    E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((1, n + 1))]]) * dt)
    np.testing.assert_allclose(E[:n, :n], A, atol=1e-10)
    np.testing.assert_allclose(E[:n, n:], B, atol=1e-10)
    # an integrator (pole at z = 1) and a repeated pole (a Jordan block) fall back to scipy
    assert _zoh_continuous_eig(np.array([[1.0]]), np.ones((1, 1)), dt) is None
    assert _zoh_continuous_eig(np.array([[0.9, 1.0], [0.0, 0.9]]), np.ones((2, 1)), dt) is None
    m = DiscreteModel(A=np.array([[0.9, 1.0], [0.0, 0.9]]), B=np.ones((2, 1)), C=np.ones((1, 2)),
                      D=np.zeros((1, 1)), K=np.zeros((2, 1)), dt=dt)
    Ac2, Bc2, _, _ = m.to_continuous()
    np.testing.assert_allclose(scipy.linalg.expm(Ac2 * dt), m.A, atol=1e-10)


def test_no_command_help_prints_a_doubled_percent():
    """argparse %-formats help strings (where "%%" is one "%") but not a description: ``offboard
    identify --help`` printed "99 %%" from its description."""
    import argparse

    from offboard.cli import SUBCOMMANDS, build_parser

    for name in SUBCOMMANDS:
        parser = build_parser(name)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        if name not in sub.choices:
            continue  # (not installed here)
        text = sub.choices[name].format_help()
        assert "%%" not in text, (name, text[text.index("%%") - 60:text.index("%%") + 20])
    text = next(a for a in build_parser("identify")._actions
                if isinstance(a, argparse._SubParsersAction)).choices["identify"].format_help()
    assert "99 % jackknife" in " ".join(text.split())
