"""mvba.geometry: rotations, Rigid3, S^2/S^3 reduced coordinates and homogeneous points.

Checks are against independent oracles where one exists (scipy's matrix exponential, 50-digit
decimal arithmetic, central differences, explicit matrix products), over seeded random samples
that include the awkward places: the identity (0, 1e-12, 1e-8 rad), the Taylor thresholds,
rotations near pi, points at infinity and the poles +-e_last of the spheres.
"""
from __future__ import annotations

import copy
import pickle
from decimal import Decimal, getcontext

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from mvba.geometry import (
    Rigid3, from_direction, from_euclidean, is_at_infinity, matrix_to_quat, normalize_homogeneous,
    null_space, quat_conjugate, quat_exp, quat_log, quat_multiply, quat_normalize, quat_to_matrix,
    se3_exp, se3_log, skew, so3_exp, so3_left_jacobian, so3_left_jacobian_inverse, so3_log,
    so3_right_jacobian, so3_right_jacobian_inverse, sphere, to_euclidean,
)
from mvba.geometry import rotation as rot

SEED = 20130904
HYP = settings(max_examples=150, deadline=None, derandomize=True)


def _not_small(r: float):
    """Hypothesis filter: vectors longer than r."""
    return lambda v: np.linalg.norm(v) > r

# angles where branches switch or precision is at risk
TINY_ANGLES = [0.0, 1e-300, 1e-16, 1e-12, 1e-8, 1e-6, 9.9e-5, 1e-4, 1.01e-4, 1e-2, 0.4999, 0.5001]
NEAR_PI_OFFSETS = [1e-12, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2]


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_axes(rng, n):
    return unit(rng.normal(size=(n, 3)))


def rotvec_samples(rng, n_uniform=6000, n_small=2000, n_pi=2000):
    """Rotation vectors (10,000 by default): uniform angles in [0, pi), near 0, near pi (< pi)."""
    uni = random_axes(rng, n_uniform) * rng.uniform(0.0, np.pi, size=(n_uniform, 1))
    small = random_axes(rng, n_small) * rng.choice(TINY_ANGLES, size=(n_small, 1))
    near_pi = random_axes(rng, n_pi) * (np.pi - rng.choice(NEAR_PI_OFFSETS, size=(n_pi, 1)))
    return np.concatenate([uni, small, near_pi])


def quat_samples(rng):
    """10,000 unit quaternions of either sign: uniform, near identity, near pi, exactly pi."""
    w = rotvec_samples(rng, 5000, 2500, 2000)
    exact_pi = random_axes(rng, 500) * np.pi
    q = quat_exp(np.concatenate([w, exact_pi]))
    q[: len(q) // 2] *= -1.0                                   # both signs on input
    return q


def quat_dist(q1, q2):
    """Distance between quaternions up to sign (same rotation)."""
    return np.minimum(np.linalg.norm(q1 - q2, axis=-1), np.linalg.norm(q1 + q2, axis=-1))


def random_pose(rng, scale=10.0):
    return Rigid3(quat_normalize(rng.normal(size=4)), rng.normal(size=3) * scale)


def twist_matrix(xi):
    m = np.zeros((4, 4))
    m[:3, :3] = skew(xi[:3])
    m[:3, 3] = xi[3:]
    return m


# =========================================================================== rotation
class TestConventions:
    def test_hamilton_product_of_basis_quaternions(self):
        i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
        np.testing.assert_array_equal(quat_multiply(i, j), k)     # Hamilton: ij = k
        np.testing.assert_array_equal(quat_multiply(j, i), -k)
        np.testing.assert_array_equal(quat_multiply(i, i), -np.eye(4)[0])

    def test_quaternion_is_active_rotation_wxyz(self):
        c = np.cos(np.pi / 4)
        R = quat_to_matrix([c, 0.0, 0.0, c])                      # +90 deg about z, w first
        np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-15)
        np.testing.assert_allclose(so3_exp([0, 0, np.pi / 2]) @ [1.0, 0, 0], [0, 1.0, 0],
                                   atol=1e-15)

    def test_product_composes_like_matrices(self):
        rng = np.random.default_rng(SEED)
        q1 = quat_normalize(rng.normal(size=(1000, 4)))
        q2 = quat_normalize(rng.normal(size=(1000, 4)))
        np.testing.assert_allclose(quat_to_matrix(quat_multiply(q1, q2)),
                                   quat_to_matrix(q1) @ quat_to_matrix(q2), atol=1e-14)
        # rotating a vector: q * [0, v] * conj(q) == R v
        v = rng.normal(size=(1000, 3))
        qv = np.concatenate([np.zeros((1000, 1)), v], axis=1)
        rotated = quat_multiply(quat_multiply(q1, qv), quat_conjugate(q1))
        np.testing.assert_allclose(rotated[:, 1:], (quat_to_matrix(q1) @ v[..., None])[..., 0],
                                   atol=1e-13)
        np.testing.assert_allclose(rotated[:, 0], 0.0, atol=1e-13)

    def test_conjugate_is_inverse(self):
        rng = np.random.default_rng(SEED + 1)
        q = quat_normalize(rng.normal(size=(100, 4)))
        np.testing.assert_allclose(quat_multiply(q, quat_conjugate(q)),
                                   np.tile([1.0, 0, 0, 0], (100, 1)), atol=1e-15)

    def test_skew_is_cross_product(self):
        rng = np.random.default_rng(SEED + 2)
        v, u = rng.normal(size=(2, 50, 3))
        np.testing.assert_allclose((skew(v) @ u[..., None])[..., 0], np.cross(v, u), atol=1e-14)
        np.testing.assert_array_equal(skew(v), -np.swapaxes(skew(v), -1, -2))

    def test_quat_normalize_keeps_sign_and_scales_to_one(self):
        q = quat_normalize([[-2.0, 0, 0, 0], [1e-200, 1e-200, 0, 0], [3e200, 4e200, 0, 0]])
        np.testing.assert_allclose(q, [[-1, 0, 0, 0], [2 ** -0.5, 2 ** -0.5, 0, 0],
                                       [0.6, 0.8, 0, 0]], atol=1e-15)


class TestQuaternionMatrix:
    def test_quat_matrix_quat_round_trip_10k(self):
        q = quat_samples(np.random.default_rng(SEED))
        assert len(q) == 10_000
        q2 = matrix_to_quat(quat_to_matrix(q))
        assert np.all(q2[:, 0] >= 0.0)
        np.testing.assert_allclose(np.linalg.norm(q2, axis=-1), 1.0, atol=1e-15)
        assert quat_dist(q, q2).max() < 5e-15
        # away from w = 0 the sign is the canonical one, not merely "up to sign"
        canon = np.where(q[:, :1] < 0, -q, q)
        sel = np.abs(q[:, 0]) > 1e-6
        assert np.abs(q2[sel] - canon[sel]).max() < 5e-15

    def test_matrix_quat_matrix_round_trip_10k(self):
        R = quat_to_matrix(quat_samples(np.random.default_rng(SEED + 3)))
        R2 = quat_to_matrix(matrix_to_quat(R))
        assert np.abs(R2 - R).max() < 5e-15

    def test_matrix_to_quat_near_identity_keeps_relative_precision(self):
        rng = np.random.default_rng(SEED + 4)
        w = random_axes(rng, 100) * 1e-8
        q = matrix_to_quat(so3_exp(w))
        np.testing.assert_allclose(q[:, 1:], 0.5 * w, rtol=1e-7)   # x, y, z ~ 5e-9: not lost

    def test_rotation_matrices_are_orthonormal(self):
        R = quat_to_matrix(quat_samples(np.random.default_rng(SEED + 5)))
        np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                                   atol=1e-15)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)

    def test_quat_to_matrix_normalises_implicitly(self):
        q = quat_normalize(np.random.default_rng(SEED + 6).normal(size=4))
        np.testing.assert_allclose(quat_to_matrix(3.7 * q), quat_to_matrix(q), atol=1e-15)


class TestSO3ExpLog:
    def test_exp_matches_matrix_exponential(self):
        w = rotvec_samples(np.random.default_rng(SEED), 300, 100, 100)
        ref = np.stack([expm(skew(x)) for x in w])
        assert np.abs(so3_exp(w) - ref).max() < 1e-14

    def test_log_exp_round_trip_10k(self):
        w = rotvec_samples(np.random.default_rng(SEED + 1))
        assert len(w) == 10_000
        w2 = so3_log(so3_exp(w))
        err = np.linalg.norm(w2 - w, axis=-1)
        assert err.max() < 2e-14
        # near the identity the error must be small *relative* to the angle
        t = np.linalg.norm(w, axis=-1)
        tiny = (t > 0) & (t < 1e-3)
        assert tiny.sum() > 1000
        assert (err[tiny] / t[tiny]).max() < 1e-14
        np.testing.assert_array_equal(so3_log(np.eye(3)), np.zeros(3))

    def test_log_near_pi_recovers_axis_and_angle(self):
        rng = np.random.default_rng(SEED + 2)
        axes = random_axes(rng, 3000)
        off = rng.choice(NEAR_PI_OFFSETS, size=(3000, 1))
        w = axes * (np.pi - off)
        w2 = so3_log(so3_exp(w))
        np.testing.assert_allclose(np.linalg.norm(w2, axis=-1), np.pi - off[:, 0], rtol=0,
                                   atol=1e-14)
        assert np.abs(w2 - w).max() < 1e-14

    def test_log_at_exactly_pi(self):
        axes = random_axes(np.random.default_rng(SEED + 3), 500)
        R = so3_exp(axes * np.pi)
        w2 = so3_log(R)
        np.testing.assert_allclose(np.linalg.norm(w2, axis=-1), np.pi, atol=1e-14)
        assert np.minimum(np.linalg.norm(w2 - axes * np.pi, axis=-1),
                          np.linalg.norm(w2 + axes * np.pi, axis=-1)).max() < 1e-13
        assert np.abs(so3_exp(w2) - R).max() < 1e-14

    def test_rotation_angle_is_accurate_at_every_angle_10k(self):
        # the atan2 form: |error| ~1e-16 rad near 0 and near pi, where arccos of the trace
        # loses up to ~1e-8 rad (near 0) and ~1e-9 rad (near pi)
        w = rotvec_samples(np.random.default_rng(SEED + 11))
        R = so3_exp(w)
        t = np.linalg.norm(w, axis=-1)
        err = np.abs(rot.rotation_angle(R) - t)
        assert err.max() < 2e-15
        arccos = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
        assert np.abs(arccos - t).max() > 1e-9            # the form it replaces is worse
        np.testing.assert_array_equal(rot.rotation_angle(R.reshape(2, -1, 3, 3)).ravel(),
                                      rot.rotation_angle(R))
        assert np.isnan(rot.rotation_angle(np.full((3, 3), np.nan)))

    def test_orthonormalize_is_the_nearest_rotation(self):
        rng = np.random.default_rng(SEED + 12)
        R = so3_exp(random_axes(rng, 500) * rng.uniform(0, np.pi, (500, 1)))
        noisy = R + 1e-6 * rng.normal(size=R.shape)
        Q = rot.orthonormalize(noisy)
        np.testing.assert_allclose(Q @ np.swapaxes(Q, 1, 2), np.broadcast_to(np.eye(3), Q.shape),
                                   atol=4e-15)
        np.testing.assert_allclose(np.linalg.det(Q), 1.0, atol=1e-14)
        assert np.abs(Q - R).max() < 1e-5                 # within the perturbation
        # nearest in the Frobenius norm: no rotation R' = Q exp(d) with small d is nearer
        best = np.linalg.norm(noisy - Q, axis=(1, 2))
        for d in random_axes(rng, 20) * 1e-7:
            assert np.all(np.linalg.norm(noisy - Q @ so3_exp(d), axis=(1, 2)) > best)
        np.testing.assert_array_equal(rot.orthonormalize(R[3]), rot.orthonormalize(R)[3])

    def test_log_returns_shortest_rotation(self):
        axes = random_axes(np.random.default_rng(SEED + 4), 200)
        w = axes * 4.0                                               # > pi: wraps to 4 - 2 pi
        np.testing.assert_allclose(so3_log(so3_exp(w)), axes * (4.0 - 2 * np.pi), atol=1e-14)

    def test_quat_exp_log(self):
        w = rotvec_samples(np.random.default_rng(SEED + 5))
        q = quat_exp(w)
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
        assert quat_dist(q, matrix_to_quat(so3_exp(w))).max() < 5e-15
        w2 = quat_log(q)
        assert np.abs(w2 - w).max() < 2e-14
        np.testing.assert_allclose(quat_log(-q), w2, atol=0)       # sign of q does not matter
        t = np.linalg.norm(w, axis=-1)
        tiny = (t > 0) & (t < 1e-3)
        assert (np.linalg.norm(w2 - w, axis=-1)[tiny] / t[tiny]).max() < 1e-14
        np.testing.assert_allclose(quat_log(7.0 * q[:50]), w2[:50], atol=1e-15)  # scale-free

    @pytest.mark.parametrize("fn", [so3_exp, quat_exp, so3_log, quat_log, matrix_to_quat,
                                    quat_to_matrix, so3_right_jacobian])
    def test_vectorises_over_leading_dimensions(self, fn):
        rng = np.random.default_rng(SEED + 6)
        w = random_axes(rng, 24) * rng.uniform(0, 3, size=(24, 1))
        x = {so3_exp: w, quat_exp: w, so3_right_jacobian: w, so3_log: so3_exp(w),
             matrix_to_quat: so3_exp(w), quat_log: quat_exp(w), quat_to_matrix: quat_exp(w)}[fn]
        flat = fn(x)
        batched = fn(x.reshape((2, 3, 4) + x.shape[1:]))
        np.testing.assert_array_equal(batched.reshape(flat.shape), flat)
        np.testing.assert_array_equal(fn(x[5]), flat[5])            # a single element works too


def _decimal_coefficients(theta: float):
    """(A, B, C, D) of rotation.py in 50-digit decimal arithmetic (power series)."""
    getcontext().prec = 50
    t = Decimal(theta)
    sin = cos = Decimal(0)
    term = Decimal(1)
    for k in range(60):                      # term = t^k / k!
        if k % 4 == 0:
            cos += term
        elif k % 4 == 1:
            sin += term
        elif k % 4 == 2:
            cos -= term
        else:
            sin -= term
        term = term * t / (k + 1)
    a = sin / t
    b = (1 - cos) / (t * t)
    c = (t - sin) / (t ** 3)
    d = 1 / (t * t) - (1 + cos) / (2 * t * sin)
    return [float(v) for v in (a, b, c, d)]


@pytest.mark.parametrize("theta", [1e-7, 5e-5, 9.99e-5, 1.001e-4, 1e-3, 1e-2, 0.1, 0.4999,
                                   0.5001, 1.0, 2.0, 3.0, 3.14159])
def test_series_and_closed_form_coefficients_against_50_digit_reference(theta):
    ref = _decimal_coefficients(theta)
    got = [float(f(np.array(theta))) for f in (rot._coef_a, rot._coef_b, rot._coef_c, rot._coef_d)]
    np.testing.assert_allclose(got, ref, rtol=2e-14, atol=0)


def test_coefficients_at_zero():
    got = [float(f(np.array(0.0))) for f in (rot._coef_a, rot._coef_b, rot._coef_c, rot._coef_d)]
    assert got == [1.0, 0.5, 1.0 / 6.0, 1.0 / 12.0]


class TestJacobians:
    ANGLES = [0.0, 1e-9, 5e-5, 2e-4, 5e-3, 2e-2, 0.3, 0.4999, 0.5001, 1.0, 2.0, 2.8, 3.1]

    @staticmethod
    def _numeric(omega, side, h=1e-6):
        J = np.zeros((3, 3))
        R = so3_exp(omega)
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            Rp, Rm = so3_exp(omega + e), so3_exp(omega - e)
            if side == "right":
                J[:, k] = (so3_log(R.T @ Rp) - so3_log(R.T @ Rm)) / (2 * h)
            else:
                J[:, k] = (so3_log(Rp @ R.T) - so3_log(Rm @ R.T)) / (2 * h)
        return J

    @pytest.mark.parametrize("theta", ANGLES)
    def test_right_jacobian_central_differences(self, theta):
        rng = np.random.default_rng(SEED + int(theta * 1000))
        for axis in random_axes(rng, 4):
            w = axis * theta
            np.testing.assert_allclose(so3_right_jacobian(w), self._numeric(w, "right"), atol=2e-9)

    @pytest.mark.parametrize("theta", ANGLES)
    def test_left_jacobian_central_differences(self, theta):
        rng = np.random.default_rng(SEED + 7 + int(theta * 1000))
        for axis in random_axes(rng, 4):
            w = axis * theta
            np.testing.assert_allclose(so3_left_jacobian(w), self._numeric(w, "left"), atol=2e-9)

    def test_left_right_relations_and_inverses(self):
        rng = np.random.default_rng(SEED + 8)
        w = random_axes(rng, 2000) * rng.choice(self.ANGLES + [3.14, 1e-3, 1.2e-2], size=(2000, 1))
        Jr, Jl = so3_right_jacobian(w), so3_left_jacobian(w)
        np.testing.assert_allclose(Jl, np.swapaxes(Jr, -1, -2), atol=1e-15)
        np.testing.assert_allclose(Jl, so3_right_jacobian(-w), atol=1e-15)
        np.testing.assert_allclose(Jl, so3_exp(w) @ Jr, atol=1e-14)      # Jl = R Jr
        eye = np.broadcast_to(np.eye(3), Jr.shape)
        np.testing.assert_allclose(Jr @ so3_right_jacobian_inverse(w), eye, atol=1e-12)
        np.testing.assert_allclose(Jl @ so3_left_jacobian_inverse(w), eye, atol=1e-12)


# =========================================================================== Rigid3
class TestSE3ExpLog:
    def _twists(self, rng, n_uniform=3000, n_small=1000, n_pi=1000):
        w = rotvec_samples(rng, n_uniform, n_small, n_pi)
        scale = rng.choice([0.0, 1e-12, 1e-8, 1e-3, 1.0, 100.0], size=(len(w), 1))
        return np.concatenate([w, rng.normal(size=(len(w), 3)) * scale], axis=1)

    def test_exp_matches_matrix_exponential(self):
        xi = self._twists(np.random.default_rng(SEED), 200, 100, 100)
        for x in xi:
            M = Rigid3.exp(x).matrix()
            ref = expm(twist_matrix(x))
            np.testing.assert_allclose(M, ref, rtol=0, atol=1e-13 * (1 + np.abs(x[3:]).max()))

    def test_log_exp_round_trip_vectorised(self):
        xi = self._twists(np.random.default_rng(SEED + 1))
        R, t = se3_exp(xi)
        xi2 = se3_log(R, t)
        err = np.abs(xi2 - xi).max(axis=1)
        assert (err / (1.0 + np.abs(xi).max(axis=1))).max() < 1e-13
        small = np.linalg.norm(xi, axis=1) < 1e-3
        small &= np.linalg.norm(xi, axis=1) > 0
        assert small.sum() > 100
        rel = np.linalg.norm(xi2 - xi, axis=1)[small] / np.linalg.norm(xi[small], axis=1)
        assert rel.max() < 1e-12

    def test_rigid3_log_exp_round_trip(self):
        xi = self._twists(np.random.default_rng(SEED + 2), 300, 100, 100)
        for x in xi:
            x2 = Rigid3.exp(x).log()
            assert np.abs(x2 - x).max() <= 1e-13 * (1 + np.abs(x).max())

    def test_exp_log_round_trip_of_random_poses(self):
        rng = np.random.default_rng(SEED + 3)
        for _ in range(300):
            p = random_pose(rng)
            assert Rigid3.exp(p.log()).allclose(p, angle_tol=1e-14, atol=1e-12)

    def test_tangent_order_is_rotation_then_translation(self):
        p = Rigid3.exp([0, 0, 0, 1.0, 2.0, 3.0])
        np.testing.assert_array_equal(p.translation, [1.0, 2.0, 3.0])
        np.testing.assert_array_equal(p.rotation_matrix, np.eye(3))
        p = Rigid3.exp([0, 0, 0.5, 0, 0, 0])
        np.testing.assert_allclose(p.rotation_wxyz, [np.cos(0.25), 0, 0, np.sin(0.25)], atol=1e-16)
        np.testing.assert_array_equal(p.translation, [0, 0, 0])


class TestRigid3GroupLaws:
    def test_compose_matches_matrix_product_and_apply(self):
        rng = np.random.default_rng(SEED)
        pts = rng.normal(size=(20, 3)) * 5
        for _ in range(200):
            b_from_a, a_from_x = random_pose(rng), random_pose(rng)
            b_from_x = b_from_a @ a_from_x
            np.testing.assert_allclose(b_from_x.matrix(), b_from_a.matrix() @ a_from_x.matrix(),
                                       atol=1e-13)
            np.testing.assert_allclose(b_from_x.apply(pts), b_from_a.apply(a_from_x.apply(pts)),
                                       atol=1e-12)
            assert b_from_a.compose(a_from_x) == b_from_x

    def test_apply_is_r_x_plus_t(self):
        rng = np.random.default_rng(SEED + 1)
        p = random_pose(rng)
        x = rng.normal(size=(10, 3))
        np.testing.assert_allclose(p.apply(x), x @ p.rotation_matrix.T + p.translation, atol=1e-14)
        np.testing.assert_allclose(p.apply(x[0]), p.rotation_matrix @ x[0] + p.translation,
                                   atol=1e-14)
        np.testing.assert_allclose(p.rotate(x), x @ p.rotation_matrix.T, atol=1e-14)
        np.testing.assert_allclose(p.apply(x.reshape(2, 5, 3)).reshape(10, 3), p.apply(x), atol=0)

    def test_associativity_inverse_identity(self):
        rng = np.random.default_rng(SEED + 2)
        e = Rigid3.identity()
        for _ in range(300):
            a, b, c = random_pose(rng), random_pose(rng), random_pose(rng)
            assert ((a @ b) @ c).allclose(a @ (b @ c), angle_tol=1e-14, atol=1e-12)
            assert (a @ a.inverse()).allclose(e, angle_tol=1e-14, atol=1e-13)
            assert (a.inverse() @ a).allclose(e, angle_tol=1e-14, atol=1e-13)
            assert (a @ e).allclose(a, angle_tol=1e-15, atol=0)
            assert (e @ a).allclose(a, angle_tol=1e-15, atol=0)
            assert (a @ b).inverse().allclose(b.inverse() @ a.inverse(), angle_tol=1e-14,
                                              atol=1e-12)
            x = rng.normal(size=(5, 3))
            np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)

    @HYP
    @given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(_not_small(0.1)),
           st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
           st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(_not_small(0.1)),
           st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))
    def test_group_laws_hypothesis(self, q1, t1, q2, t2):
        a = Rigid3(quat_normalize(q1), t1)
        b = Rigid3(quat_normalize(q2), t2)
        assert ((a @ b) @ a).allclose(a @ (b @ a), angle_tol=1e-14, atol=1e-10)
        assert (a @ a.inverse()).allclose(Rigid3.identity(), angle_tol=1e-14, atol=1e-10)
        assert a.local(b).shape == (6,)
        assert a.retract(a.local(b)).allclose(b, angle_tol=1e-12, atol=1e-9)


class TestRigid3Homogeneous:
    def test_apply_homogeneous_consistent_with_apply(self):
        rng = np.random.default_rng(SEED)
        p = random_pose(rng)
        P = rng.normal(size=(500, 3)) * 20
        lam = rng.choice([-3.0, -1e-3, 1e-3, 1.0, 7.0], size=(500, 1))   # any projective scale
        X = np.concatenate([P, np.ones((500, 1))], axis=1) * lam
        Y = p.apply_homogeneous(X)
        np.testing.assert_allclose(Y[:, 3], X[:, 3], atol=0)
        np.testing.assert_allclose(to_euclidean(Y), p.apply(P), rtol=1e-12, atol=1e-11)
        np.testing.assert_allclose(Y, np.concatenate([p.apply(P), np.ones((500, 1))], 1) * lam,
                                   rtol=1e-12, atol=1e-12)

    def test_points_at_infinity_are_only_rotated(self):
        rng = np.random.default_rng(SEED + 1)
        p = Rigid3(quat_normalize(rng.normal(size=4)), [1e3, -2e3, 5e2])  # large translation
        d = unit(rng.normal(size=(200, 3)))
        Y = p.apply_homogeneous(from_direction(d))
        np.testing.assert_array_equal(Y[:, 3], 0.0)
        np.testing.assert_allclose(Y[:, :3], p.rotate(d), atol=1e-15)
        assert is_at_infinity(Y).all()

    def test_far_points_approach_the_rotated_direction(self):
        rng = np.random.default_rng(SEED + 2)
        p = random_pose(rng)
        d = unit(rng.normal(size=(50, 3)))
        far = from_euclidean(d * 1e12)
        Y = normalize_homogeneous(p.apply_homogeneous(far))
        np.testing.assert_allclose(Y[:, :3], p.rotate(d), atol=1e-10)

    def test_inverse_undoes_apply_homogeneous(self):
        rng = np.random.default_rng(SEED + 3)
        p = random_pose(rng)
        X = normalize_homogeneous(rng.normal(size=(100, 4)))
        X[:10, 3] = 0.0
        np.testing.assert_allclose(p.inverse().apply_homogeneous(p.apply_homogeneous(X)), X,
                                   atol=1e-13)


class TestRigid3Tangent:
    def test_retract_is_left_perturbation_in_frame_b(self):
        rng = np.random.default_rng(SEED)
        p = random_pose(rng)
        moved = p.retract([0, 0, 0, 0.1, 0.2, 0.3])          # pure translation, in frame b
        np.testing.assert_allclose(moved.translation, p.translation + [0.1, 0.2, 0.3], atol=1e-15)
        np.testing.assert_allclose(moved.rotation_matrix, p.rotation_matrix, atol=0)
        xi = rng.normal(size=6) * 0.3
        assert p.retract(xi) == Rigid3.exp(xi) @ p
        assert not p.retract(xi).allclose(p @ Rigid3.exp(xi), angle_tol=1e-6, atol=1e-6)

    def test_local_inverts_retract(self):
        rng = np.random.default_rng(SEED + 1)
        for _ in range(200):
            p, q = random_pose(rng), random_pose(rng)
            assert p.retract(p.local(q)).allclose(q, angle_tol=1e-13, atol=1e-11)
            xi = np.concatenate([random_axes(rng, 1)[0] * rng.uniform(0, 3.1), rng.normal(size=3)])
            np.testing.assert_allclose(p.local(p.retract(xi)), xi, atol=1e-12)
        np.testing.assert_allclose(p.local(p), np.zeros(6), atol=1e-14)

    def test_angle_and_distance(self):
        rng = np.random.default_rng(SEED + 2)
        world_from_rig1 = random_pose(rng)
        c1 = world_from_rig1.translation
        turn = Rigid3.exp([0, 0, 0.3, 0, 0, 0])
        world_from_rig2 = Rigid3(
            (world_from_rig1 @ turn).rotation_wxyz, c1 + [3.0, 4.0, 0.0])
        rig1_from_world, rig2_from_world = world_from_rig1.inverse(), world_from_rig2.inverse()
        assert rig1_from_world.angle_to(rig2_from_world) == pytest.approx(0.3, abs=1e-14)
        assert rig1_from_world.distance_to(rig2_from_world) == pytest.approx(5.0, abs=1e-12)
        assert rig2_from_world.distance_to(rig1_from_world) == pytest.approx(5.0, abs=1e-12)
        # consistent with local(): |omega| and |translation of other @ self^-1|
        xi = rig1_from_world.local(rig2_from_world)
        assert np.linalg.norm(xi[:3]) == pytest.approx(0.3, abs=1e-14)
        assert np.linalg.norm((rig2_from_world @ rig1_from_world.inverse()).translation) == \
            pytest.approx(5.0, abs=1e-12)
        assert Rigid3.exp([0, 0, np.pi - 1e-9, 0, 0, 0]).angle_to(Rigid3()) == \
            pytest.approx(np.pi - 1e-9, abs=1e-15)
        assert world_from_rig1.angle_to(world_from_rig1) < 1e-15


class TestRigid3Value:
    def test_from_matrix_round_trip(self):
        rng = np.random.default_rng(SEED)
        for _ in range(100):
            p = random_pose(rng)
            assert Rigid3.from_matrix(p.matrix()).allclose(p, angle_tol=1e-15, atol=1e-14)
            assert Rigid3.from_matrix(p.matrix()[:3]).allclose(p, angle_tol=1e-15, atol=1e-14)
        M = np.eye(4)
        M[:3, 3] = [1, 2, 3]
        np.testing.assert_array_equal(Rigid3.from_matrix(M).matrix(), M)

    def test_from_matrix_rejects_bad_input(self):
        rng = np.random.default_rng(SEED + 1)
        M = random_pose(rng).matrix()
        bad_row = M.copy()
        bad_row[3, 0] = 0.1
        scaled = M.copy()
        scaled[:3, :3] *= 1.01
        mirror = M.copy()
        mirror[:3, 0] *= -1
        nan = M.copy()
        nan[0, 3] = np.nan
        for bad, msg in [(bad_row, "last row"), (scaled, "not a rotation"),
                         (mirror, "not a rotation"),
                         (nan, "finite"), (M[:3, :3], r"\(3, 4\) or \(4, 4\)"), ("abc", "numeric")]:
            with pytest.raises(ValueError, match=msg):
                Rigid3.from_matrix(bad)

    def test_constructor_validates(self):
        with pytest.raises(ValueError, match="unit quaternion"):
            Rigid3([2.0, 0, 0, 0], [0, 0, 0])
        with pytest.raises(ValueError, match="unit quaternion"):
            Rigid3([0.0, 0, 0, 0], [0, 0, 0])
        with pytest.raises(ValueError, match=r"shape \(\.\.\., 4\)"):
            Rigid3([1.0, 0, 0], [0, 0, 0])
        with pytest.raises(ValueError, match=r"shape \(4,\)"):
            Rigid3([[1.0, 0, 0, 0]], [0, 0, 0])
        with pytest.raises(ValueError, match="finite"):
            Rigid3([1.0, 0, 0, 0], [0, np.inf, 0])
        with pytest.raises(ValueError, match=r"shape \(6,\)"):
            Rigid3.exp(np.zeros((2, 6)))
        with pytest.raises(ValueError):
            Rigid3().apply(np.zeros((5, 4)))
        with pytest.raises(ValueError, match="finite"):
            Rigid3().apply_homogeneous([[0, 0, np.nan, 1.0]])
        with pytest.raises(ValueError, match="Rigid3"):
            Rigid3().compose(np.eye(4))

    def test_every_operation_stores_w_nonnegative(self):
        rng = np.random.default_rng(SEED + 5)
        for _ in range(200):
            a, b = random_pose(rng), random_pose(rng)
            xi = np.concatenate([random_axes(rng, 1)[0] * rng.uniform(2.5, 3.14),
                                 rng.normal(size=3)])
            for p in (a @ b, a.inverse(), Rigid3.exp(xi), a.retract(xi),
                      Rigid3.from_matrix(a.matrix())):
                assert p.rotation_wxyz[0] >= 0.0
        # w = 0 exactly (a half turn): the first non-zero component is made positive
        assert Rigid3([0.0, 0, -1.0, 0], [0, 0, 0]).rotation_wxyz.tolist() == [0.0, 0.0, 1.0, 0.0]

    def test_rounded_quaternion_accepted_and_normalised_with_w_nonnegative(self):
        p = Rigid3([-0.7071, 0, 0, -0.7071], [1, 2, 3])   # 4 decimals, negative w
        np.testing.assert_allclose(p.rotation_wxyz, [2 ** -0.5, 0, 0, 2 ** -0.5], atol=1e-15)
        assert p.rotation_wxyz[0] >= 0

    def test_immutable(self):
        p = random_pose(np.random.default_rng(SEED + 2))
        with pytest.raises(AttributeError):
            p.translation = np.zeros(3)
        with pytest.raises(AttributeError):
            p._t = np.zeros(3)
        with pytest.raises(ValueError):
            p.translation[0] = 5.0
        with pytest.raises(ValueError):
            p.rotation_matrix[0, 0] = 5.0
        t = np.array([1.0, 2.0, 3.0])
        p2 = Rigid3([1, 0, 0, 0], t)
        t[0] = 99.0                                          # caller's array is copied
        assert p2.translation[0] == 1.0
        m = p2.matrix()
        m[0, 3] = 42.0                                       # matrix() is a fresh copy
        assert p2.translation[0] == 1.0

    def test_equality_hash_pickle_copy_repr(self):
        p = random_pose(np.random.default_rng(SEED + 3))
        q = Rigid3(p.rotation_wxyz, p.translation)
        assert p == q and hash(p) == hash(q)
        assert p != p.retract([0, 0, 0, 1e-12, 0, 0])
        assert pickle.loads(pickle.dumps(p)) == p
        assert copy.deepcopy(p) == p
        r = eval(repr(p), {"Rigid3": Rigid3})
        assert r.allclose(p, angle_tol=1e-15, atol=0)
        assert repr(Rigid3()) == ("Rigid3(rotation_wxyz=[1.0, 0.0, 0.0, 0.0], "
                                  "translation=[0.0, 0.0, 0.0])")

    def test_allclose_tolerances(self):
        p = random_pose(np.random.default_rng(SEED + 4))
        turn = Rigid3.exp([1e-10, 0, 0, 0, 0, 0])          # right factor: t is unchanged
        assert p.allclose(p @ turn)
        assert not p.allclose(p @ Rigid3.exp([1e-8, 0, 0, 0, 0, 0]))
        assert p.allclose(p @ Rigid3.exp([1e-8, 0, 0, 0, 0, 0]), angle_tol=1e-7)
        assert p.allclose(p.retract([1e-8, 0, 0, 0, 0, 0]), angle_tol=1e-7, atol=1e-5)
        assert not p.allclose(Rigid3(p.rotation_wxyz, p.translation + [0, 0, 1e-6]))


# =========================================================================== sphere
def sphere_samples(rng, n, count):
    """Unit vectors in R^n: uniform, at/near +-e_n, on/near the equator x_n = 0, near the seam."""
    uni = unit(rng.normal(size=(count, n)))
    pole = np.zeros(n)
    pole[-1] = 1.0
    extra = [pole, -pole]
    for eps in (1e-15, 1e-9, 1e-5):
        for sgn in (1.0, -1.0):
            v = rng.normal(size=(20, n)) * eps
            v[:, -1] = sgn
            extra.append(unit(v))
    eq = unit(rng.normal(size=(50, n)) * np.r_[np.ones(n - 1), 0.0])
    extra.append(eq)
    near_eq = eq.copy()
    near_eq[:, -1] = rng.choice([-1e-12, 1e-12, -1e-6, 1e-6], size=50)
    extra.append(unit(near_eq))
    seam = unit(np.concatenate([unit(rng.normal(size=(40, n - 1))) * np.sqrt(0.75),
                                rng.choice([-0.5 - 1e-12, -0.5, -0.5 + 1e-12], size=(40, 1))], 1))
    extra.append(seam)
    return np.concatenate([uni] + [np.atleast_2d(e) for e in extra])


@pytest.mark.parametrize("n", [3, 4])
class TestSphere:
    def test_null_space_is_orthonormal_and_orthogonal_to_x(self, n):
        x = sphere_samples(np.random.default_rng(SEED + n), n, 5000)
        J = null_space(x)
        assert J.shape == x.shape + (n - 1,)
        Jt = np.swapaxes(J, -1, -2)
        assert np.abs((Jt @ x[..., None])[..., 0]).max() < 1e-15
        assert np.abs(Jt @ J - np.eye(n - 1)).max() < 2e-15
        # together with x it spans R^n: J J^T = I - x x^T
        np.testing.assert_allclose(J @ Jt, np.eye(n) - x[:, :, None] * x[:, None, :], atol=1e-15)

    def test_null_space_at_the_poles(self, n):
        pole = np.zeros(n)
        pole[-1] = 1.0
        np.testing.assert_array_equal(null_space(pole), np.eye(n)[:, : n - 1])
        Jm = null_space(-pole)
        np.testing.assert_array_equal(np.abs(Jm), np.eye(n)[:, : n - 1])
        np.testing.assert_array_equal(null_space(5.0 * pole), null_space(pole))   # scale-free

    def test_null_space_is_continuous_across_the_equator_and_near_the_poles(self, n):
        """Lipschitz ~2 on x_n > -1/2: a sign-by-x_n Householder would jump at x_n = 0."""
        rng = np.random.default_rng(SEED + 10 + n)
        x = sphere_samples(rng, n, 3000)
        band = unit(np.concatenate([unit(rng.normal(size=(500, n - 1))) * 0.87,
                                    rng.uniform(-0.499, -0.2, size=(500, 1))], 1))
        x = np.concatenate([x[x[:, -1] > -0.499], band])       # smooth down to the seam at -1/2
        eps = 1e-6
        y = unit(x + rng.normal(size=x.shape) * eps)
        dist = np.linalg.norm(y - x, axis=1)
        jump = np.linalg.norm(null_space(y) - null_space(x), axis=(1, 2))
        assert (jump / dist).max() < 6.0
        # crossing the equator explicitly (points at infinity with Xh of either sign)
        eq = unit(np.concatenate([rng.normal(size=(100, n - 1)), np.zeros((100, 1))], 1))
        up, down = eq.copy(), eq.copy()
        up[:, -1], down[:, -1] = 1e-9, -1e-9
        assert np.abs(null_space(unit(up)) - null_space(unit(down))).max() < 1e-8

    def test_null_space_has_no_seam_along_meridians_down_to_minus_half(self, n):
        rng = np.random.default_rng(SEED + 15 + n)
        for axis in unit(rng.normal(size=(20, n - 1))):
            phi = np.linspace(0.0, np.arccos(-0.4999), 20001)          # from +e_n to x_n = -0.4999
            x = np.concatenate([np.sin(phi)[:, None] * axis, np.cos(phi)[:, None]], axis=1)
            J = null_space(x)
            step = np.linalg.norm(np.diff(J, axis=0), axis=(1, 2)) / (phi[1] - phi[0])
            assert step.max() < 3.0

    def test_null_space_closed_form_and_branch(self, n):
        rng = np.random.default_rng(SEED + 16 + n)
        x = sphere_samples(rng, n, 2000)
        x = x[np.abs(x[:, -1] + 0.5) > 1e-9]        # exactly at the seam rounding picks the side
        x0, xn = x[:, :-1], x[:, -1]
        s = np.where(xn >= -0.5, 1.0, -1.0)
        top = np.eye(n - 1) - x0[:, :, None] * x0[:, None, :] / (1.0 + s * xn)[:, None, None]
        ref = np.concatenate([top, -(s[:, None] * x0)[:, None, :]], axis=1)
        np.testing.assert_allclose(null_space(x), ref, atol=1e-15)

    def test_null_space_is_smooth_c1_on_the_upper_region(self, n):
        """Second differences vanish like h^2: no kinks (checks smoothness, not just continuity)."""
        rng = np.random.default_rng(SEED + 20 + n)
        x = sphere_samples(rng, n, 500)
        x = x[x[:, -1] > -0.45]
        d = rng.normal(size=x.shape)
        h = 1e-4
        second = null_space(x + h * d) - 2 * null_space(x) + null_space(x - h * d)
        assert np.abs(second).max() < 50 * h * h

    def test_retract_keeps_unit_norm_and_moves_in_the_tangent(self, n):
        rng = np.random.default_rng(SEED + 30 + n)
        x = sphere_samples(rng, n, 3000)
        dx = rng.normal(size=(len(x), n - 1)) * rng.choice([0.0, 1e-9, 1e-3, 0.5, 3.0],
                                                            size=(len(x), 1))
        y = sphere.retract(x, dx)
        np.testing.assert_allclose(np.linalg.norm(y, axis=-1), 1.0, atol=2e-16)
        np.testing.assert_allclose(sphere.retract(x, np.zeros((len(x), n - 1))), x, rtol=0,
                                   atol=5e-16)
        expected = x + (null_space(x) @ dx[..., None])[..., 0]
        np.testing.assert_allclose(y, unit(expected), atol=1e-15)

    def test_reduce_inverts_retract(self, n):
        rng = np.random.default_rng(SEED + 40 + n)
        x = sphere_samples(rng, n, 3000)
        dx = rng.normal(size=(len(x), n - 1)) * rng.choice([1e-12, 1e-8, 1e-4, 1e-2, 1.0],
                                                            size=(len(x), 1))
        r = sphere.reduce(x, sphere.retract(x, dx))
        exact = dx / np.sqrt(1.0 + np.sum(dx * dx, axis=1, keepdims=True))
        assert np.abs(r - exact).max() < 1e-15
        small = np.linalg.norm(dx, axis=1) <= 1e-4 * np.sqrt(n)
        ndx = np.linalg.norm(dx, axis=1)
        assert np.all((np.linalg.norm(r - dx, axis=1) <= ndx ** 3 + 1e-15)[small])  # ~|dx|^3/2
        mid = (np.linalg.norm(dx, axis=1) > 1e-5) & small
        rel = np.linalg.norm(r - dx, axis=1)[mid] / np.linalg.norm(dx[mid], axis=1)
        assert 0 < rel.max() < 1e-7                               # ~|dx|^2 / 2, not exact
        np.testing.assert_allclose(sphere.reduce(x, x), 0.0, atol=1e-15)
        np.testing.assert_allclose(sphere.reduce(x, 3.0 * x), 0.0, atol=1e-15)

    def test_reduce_measures_the_angle(self, n):
        rng = np.random.default_rng(SEED + 50 + n)
        x = sphere_samples(rng, n, 500)
        dx = rng.normal(size=(len(x), n - 1)) * 0.1
        y = sphere.retract(x, dx)
        ang = np.arccos(np.clip(np.sum(x * y, axis=1), -1, 1))
        np.testing.assert_allclose(np.linalg.norm(sphere.reduce(x, y), axis=1), np.sin(ang),
                                   atol=1e-12)

    def test_broadcasting_and_validation(self, n):
        rng = np.random.default_rng(SEED + 60 + n)
        x = unit(rng.normal(size=n))
        dx = rng.normal(size=(7, n - 1)) * 0.1
        y = sphere.retract(x, dx)
        assert y.shape == (7, n)
        np.testing.assert_allclose(sphere.reduce(x, y), sphere.reduce(np.tile(x, (7, 1)), y),
                                   atol=0)
        assert null_space(np.tile(x, (2, 3, 1))).shape == (2, 3, n, n - 1)
        with pytest.raises(ValueError, match="zero"):
            null_space(np.zeros(n))
        with pytest.raises(ValueError, match="dx must have shape"):
            sphere.retract(x, np.zeros(n))
        with pytest.raises(ValueError, match="finite"):
            sphere.reduce(x, np.full(n, np.nan))
        with pytest.raises(ValueError, match="same last dimension"):
            sphere.reduce(x, np.ones(n + 1))
        with pytest.raises(ValueError, match="zero"):
            sphere.normalize(np.zeros((3, n)))


@HYP
@given(st.lists(st.floats(-1e3, 1e3), min_size=4, max_size=4).filter(_not_small(1e-3)),
       st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3))
def test_sphere_properties_hypothesis(x, dx):
    x, dx = np.array(x), np.array(dx)
    J = null_space(x)
    xu = x / np.linalg.norm(x)
    assert np.abs(J.T @ xu).max() < 1e-15
    assert np.abs(J.T @ J - np.eye(3)).max() < 1e-15
    y = sphere.retract(x, dx)
    assert abs(np.linalg.norm(y) - 1.0) < 1e-15
    np.testing.assert_allclose(sphere.reduce(x, y), dx / np.sqrt(1 + dx @ dx), atol=1e-15)


# =========================================================================== homogeneous
class TestHomogeneous:
    def test_from_to_euclidean_round_trip(self):
        rng = np.random.default_rng(SEED)
        P = rng.normal(size=(1000, 3)) * rng.choice([1e-6, 1.0, 1e3, 1e8], size=(1000, 1))
        X = from_euclidean(P)
        np.testing.assert_allclose(np.linalg.norm(X, axis=1), 1.0, atol=1e-15)
        assert np.all(X[:, 3] > 0)
        np.testing.assert_allclose(to_euclidean(X), P, rtol=1e-14, atol=1e-20)
        np.testing.assert_allclose(from_euclidean(P[0]), X[0], atol=0)

    def test_from_euclidean_does_not_overflow_for_huge_points(self):
        X = from_euclidean([[1e200, 0, 0], [0, -3e300, 4e300]])
        np.testing.assert_allclose(X, [[1, 0, 0, 1e-200], [0, -0.6, 0.8, 2e-301]], rtol=1e-14)
        assert np.all(X[:, 3] > 0)

    def test_normalize_homogeneous(self):
        rng = np.random.default_rng(SEED + 1)
        X = rng.normal(size=(1000, 4)) * rng.choice([1e-100, 1.0, 1e100], size=(1000, 1))
        Y = normalize_homogeneous(X)
        np.testing.assert_allclose(np.linalg.norm(Y, axis=1), 1.0, atol=1e-15)
        assert np.all(Y[:, 3] >= 0)
        # same projective point: Y = X / (+-|X|)
        s = np.sign(X[:, 3:]) / np.linalg.norm(X / np.abs(X).max(1, keepdims=True), axis=1,
                                               keepdims=True) / np.abs(X).max(1, keepdims=True)
        np.testing.assert_allclose(Y, X * s, atol=1e-15)
        np.testing.assert_array_equal(normalize_homogeneous([[0, 0, -2.0, 0]]), [[0, 0, -1.0, 0]])
        with pytest.raises(ValueError, match="zero"):
            normalize_homogeneous(np.zeros(4))

    def test_to_euclidean_at_infinity_and_negative_weight(self):
        X = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [2, 4, 6, -2], [1, 1, 1, 1e-300]])
        P = to_euclidean(X)
        assert np.all(P[:2] == np.inf)
        np.testing.assert_allclose(P[2], [-1, -2, -3])
        assert np.all(np.abs(P[3]) > 1e299)

    def test_from_direction_and_is_at_infinity(self):
        rng = np.random.default_rng(SEED + 2)
        d = rng.normal(size=(100, 3)) * 5
        X = from_direction(d)
        np.testing.assert_allclose(X[:, :3], unit(d), atol=1e-16)
        np.testing.assert_array_equal(X[:, 3], 0.0)
        assert is_at_infinity(X).all()
        assert not is_at_infinity(from_euclidean(d)).any()
        assert from_direction(d[0]).shape == (4,)
        with pytest.raises(ValueError, match="zero"):
            from_direction([0.0, 0, 0])

    def test_is_at_infinity_tolerance_is_scale_invariant(self):
        X = np.array([[1.0, 0, 0, 1e-10], [1, 0, 0, 1e-8], [1e6, 0, 0, 1e-4], [1e6, 0, 0, 1.0]])
        np.testing.assert_array_equal(is_at_infinity(X), [True, False, True, False])
        np.testing.assert_array_equal(is_at_infinity(X, tol=1e-7), [True, True, True, False])
        np.testing.assert_array_equal(is_at_infinity(X, tol=0.0), [False, False, False, False])
        with pytest.raises(ValueError, match="tol"):
            is_at_infinity(X, tol=-1.0)

    @pytest.mark.parametrize("fn,bad", [(from_euclidean, np.zeros((2, 4))),
                                        (to_euclidean, np.zeros((2, 3))),
                                        (from_direction, [[np.nan, 0, 1]]),
                                        (normalize_homogeneous, [[np.inf, 0, 0, 1]]),
                                        (is_at_infinity, np.zeros(3))])
    def test_validation(self, fn, bad):
        with pytest.raises(ValueError):
            fn(bad)

    @HYP
    @given(st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3))
    def test_round_trip_hypothesis(self, p):
        X = from_euclidean(p)
        assert abs(np.linalg.norm(X) - 1.0) < 1e-15 and X[3] > 0
        np.testing.assert_allclose(to_euclidean(X), p, rtol=1e-14, atol=1e-300)


@pytest.mark.parametrize("fn,bad", [
    (quat_normalize, np.zeros((3, 3))), (quat_to_matrix, [1.0, 0, 0]),
    (matrix_to_quat, np.eye(4)), (so3_exp, np.zeros(4)), (so3_log, np.zeros(3)),
    (skew, np.zeros(2)), (quat_log, np.zeros(4)), (quat_to_matrix, np.zeros(4)),
    (quat_normalize, np.zeros(4)), (so3_exp, [np.nan, 0, 0]),
    (matrix_to_quat, np.full((3, 3), np.inf)),
])
def test_rotation_input_validation(fn, bad):
    with pytest.raises(ValueError):
        fn(bad)
