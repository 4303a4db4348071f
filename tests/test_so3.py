"""SO(3) helpers checked against their defining identities (thesis section 2.2.1, Appendix A.1)."""

import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from offboard.control import so3

rng = np.random.default_rng(7)


def random_rotation():
    return Rotation.random(random_state=rng).as_matrix()


def test_hat_is_cross_product_and_vee_inverts_it():
    for _ in range(50):
        w, v = rng.normal(size=3), rng.normal(size=3)
        S = so3.hat(w)
        assert np.allclose(S @ v, np.cross(w, v), atol=1e-15)
        assert np.allclose(S, -S.T)
        assert np.allclose(so3.vee(S), w)


def test_skew_part_and_vee_skew_agree():
    A = rng.normal(size=(3, 3))
    assert np.allclose(so3.skew(A) + so3.skew(A).T, 0.0)
    assert np.allclose(so3.vee(so3.skew(A)), so3.vee_skew(A))


@pytest.mark.parametrize("scale", [1e-9, 1e-4, 0.3, 2.0, math.pi - 1e-3])
def test_expm_matches_matrix_exponential(scale):
    for _ in range(20):
        w = rng.normal(size=3)
        w *= scale / np.linalg.norm(w)
        assert np.allclose(so3.expm_so3(w), expm(so3.hat(w)), atol=1e-14)
        assert np.allclose(so3.logm_so3(so3.expm_so3(w)), w, atol=1e-9)


def test_logm_near_half_turn():
    for axis in np.eye(3):
        R = so3.expm_so3(math.pi * axis)
        w = so3.logm_so3(R)
        assert abs(np.linalg.norm(w) - math.pi) < 1e-9
        assert np.allclose(so3.expm_so3(w), R, atol=1e-9)


def test_integration_stays_on_so3_over_1e5_steps():
    R_b = np.eye(3)
    R_w = np.eye(3)
    dt = 1e-3
    for k in range(100_000):
        w = np.array((math.sin(1e-3 * k), 2.0 * math.cos(3e-4 * k), 0.7))
        R_b = so3.integrate_body(R_b, w, dt)
        R_w = so3.integrate_world(R_w, w, dt)
    for R in (R_b, R_w):
        assert np.max(np.abs(R.T @ R - np.eye(3))) < 1e-12
        assert abs(np.linalg.det(R) - 1.0) < 1e-12


def test_body_and_world_integration_are_exact_for_constant_rate():
    w = np.array((0.3, -0.2, 0.9))
    R0 = random_rotation()
    R = R0.copy()
    for _ in range(1000):
        R = so3.integrate_body(R, w, 1e-3)
    assert np.allclose(R, R0 @ expm(so3.hat(w)), atol=1e-12)
    R = R0.copy()
    for _ in range(1000):
        R = so3.integrate_world(R, w, 1e-3)
    assert np.allclose(R, expm(so3.hat(w)) @ R0, atol=1e-12)


def test_quaternion_round_trip_and_scipy_agreement():
    for _ in range(200):
        R = random_rotation()
        q = so3.rot_to_quat(R)
        assert q[0] >= 0.0 and abs(np.linalg.norm(q) - 1.0) < 1e-14
        assert np.allclose(so3.quat_to_rot(q), R, atol=1e-13)
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        assert np.allclose(np.abs(q), np.abs((w, x, y, z)), atol=1e-12)
    # A denormalized quaternion from the wire still gives a rotation.
    assert so3.is_rotation(so3.quat_to_rot((2.0, 0.0, 0.0, 0.0)))


def test_euler_zyx_round_trip_matches_scipy():
    for _ in range(100):
        roll, pitch, yaw = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        R = so3.euler_to_rot(roll, pitch, yaw)
        assert np.allclose(R, Rotation.from_euler("ZYX", (yaw, pitch, roll)).as_matrix(), atol=1e-13)
        assert np.allclose(so3.rot_to_euler(R), (roll, pitch, yaw), atol=1e-9)


def test_attitude_error_index_spans_0_to_0707():
    assert so3.attitude_error_index(np.eye(3)) == 0.0
    for th in np.linspace(0.0, math.pi, 13):
        R = so3.expm_so3(th * np.array((0.0, 0.6, 0.8)))
        assert math.isclose(so3.attitude_error_index(R), math.sqrt(1 - math.cos(th)) / 2, abs_tol=1e-14)
        assert math.isclose(so3.rotation_angle(R), th, abs_tol=1e-7)
    # R(0) of (5.2), a half turn about x, gives the maximum 1/sqrt(2).
    assert math.isclose(so3.attitude_error_index(np.diag((1.0, -1.0, -1.0))), 1 / math.sqrt(2))


def test_rot_to_quat_rows_matches_rot_to_quat_on_every_branch():
    """The plain-float form agrees with the ndarray form to rounding, in all four Shepperd
    branches (trace > 0, and each diagonal element largest), with w >= 0."""
    rng = np.random.default_rng(7)
    worst = 0.0
    branches = set()
    for k in range(4000):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, math.pi) if k % 4 else math.pi - 1e-3 * rng.uniform()
        R = so3.expm_so3(angle * axis)
        t = np.trace(R)
        branches.add(0 if t > 0 else 1 + int(np.argmax(np.diag(R))))
        a = so3.rot_to_quat(R)
        b = np.array(so3.rot_to_quat_rows(R.tolist()))
        assert b[0] >= 0.0 and abs(np.linalg.norm(b) - 1.0) < 1e-15
        worst = max(worst, float(np.max(np.abs(a - b))))
    assert branches == {0, 1, 2, 3}
    assert worst < 1e-15
