"""The rigid fit and transform helpers of skel.geometry."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import (fit_rigid, invert_transform, make_transform, quaternion_from_rotation,
                           rotation_angle_deg, rotation_from_quaternion, transform_points)


def random_poses(rng, n):
    R = Rotation.random(n, random_state=rng).as_matrix()
    return make_transform(R, rng.uniform(-500, 500, (n, 3)))


def cluster(rng, m=8, spread=80.0):
    return rng.normal(scale=spread, size=(m, 3))


def test_invert_transform_composes_to_identity():
    rng = np.random.default_rng(0)
    T = random_poses(rng, 20)
    np.testing.assert_allclose(T @ invert_transform(T), np.broadcast_to(np.eye(4), T.shape),
                               atol=1e-12)


def test_transform_points_matches_homogeneous_product():
    rng = np.random.default_rng(1)
    T = random_poses(rng, 5)
    p = rng.normal(size=(5, 7, 3))
    homogeneous = np.concatenate([p, np.ones((5, 7, 1))], axis=-1)
    expected = np.einsum("nij,nmj->nmi", T, homogeneous)[..., :3]
    np.testing.assert_allclose(transform_points(T, p), expected, atol=1e-12)


def test_fit_rigid_recovers_known_motion_exactly_without_noise():
    rng = np.random.default_rng(2)
    local = cluster(rng)
    T_true = random_poses(rng, 50)
    T, rms = fit_rigid(local, transform_points(T_true, local))
    np.testing.assert_allclose(T, T_true, atol=1e-9)
    assert np.all(rms < 1e-9)


def test_fit_rigid_matches_scipy_align_vectors_frame_by_frame():
    rng = np.random.default_rng(3)
    local = cluster(rng)
    observed = transform_points(random_poses(rng, 10), local) + rng.normal(scale=2.0,
                                                                           size=(10, 8, 3))
    T, _ = fit_rigid(local, observed)
    for n in range(10):
        centred_obs = observed[n] - observed[n].mean(0)
        R_scipy, _ = Rotation.align_vectors(centred_obs, local - local.mean(0))
        assert rotation_angle_deg(T[n, :3, :3], R_scipy.as_matrix()) < 1e-6


def test_fit_rigid_never_returns_a_reflection():
    rng = np.random.default_rng(4)
    local = cluster(rng, m=6)
    mirrored = local * [-1, 1, 1]  # the best orthogonal map is a reflection
    T, _ = fit_rigid(local, mirrored)
    assert np.linalg.det(T[0, :3, :3]) == pytest.approx(1.0, abs=1e-12)


def test_fit_rigid_ignores_nan_markers_like_a_fit_on_the_seen_ones():
    rng = np.random.default_rng(5)
    local = cluster(rng)
    observed = transform_points(random_poses(rng, 3), local) + rng.normal(size=(3, 8, 3))
    observed[1, [2, 5]] = np.nan
    T, rms = fit_rigid(local, observed)
    keep = [0, 1, 3, 4, 6, 7]
    T_subset, rms_subset = fit_rigid(local[keep], observed[1, keep])
    np.testing.assert_allclose(T[1], T_subset[0], atol=1e-10)
    assert rms[1] == pytest.approx(rms_subset[0])
    assert np.isfinite(T[[0, 2]]).all()


def test_fit_rigid_marks_frames_with_too_few_or_collinear_markers_nan():
    rng = np.random.default_rng(6)
    local = cluster(rng, m=5)
    observed = np.repeat(local[None], 3, axis=0).copy()
    observed[0, 2:] = np.nan  # two markers seen
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    T, rms = fit_rigid(np.stack([local, line, local]), np.stack([observed[0], line, local]))
    assert np.isnan(T[0]).all() and np.isnan(rms[0])
    assert np.isnan(T[1]).all() and np.isnan(rms[1])
    np.testing.assert_allclose(T[2], np.eye(4), atol=1e-9)


def test_fit_rigid_residual_matches_noise_degrees_of_freedom():
    # With isotropic noise sigma on M target points, the least-squares residual has
    # 3M - 6 degrees of freedom: E[rms^2] = sigma^2 (3M - 6) / M.
    rng = np.random.default_rng(7)
    m, n, sigma = 8, 4000, 1.5
    local = cluster(rng, m=m, spread=100.0)
    observed = transform_points(random_poses(rng, n), local) + rng.normal(scale=sigma,
                                                                          size=(n, m, 3))
    _, rms = fit_rigid(local, observed)
    expected = sigma**2 * (3 * m - 6) / m
    # The mean of n chi-square(3M-6)/M draws has relative SD sqrt(2/((3M-6) n)) ~ 0.5%.
    assert np.mean(rms**2) == pytest.approx(expected, rel=4 * np.sqrt(2 / ((3 * m - 6) * n)))


def test_fit_rigid_weights_zero_equal_missing():
    rng = np.random.default_rng(8)
    local = cluster(rng)
    observed = transform_points(random_poses(rng, 1), local) + rng.normal(size=(1, 8, 3))
    w = np.ones(8)
    w[3] = 0
    nan_obs = observed.copy()
    nan_obs[0, 3] = np.nan
    np.testing.assert_allclose(fit_rigid(local, observed, weights=w)[0],
                               fit_rigid(local, nan_obs)[0], atol=1e-12)


def test_fit_rigid_rejects_mismatched_point_counts():
    with pytest.raises(SkelError, match="same number of points"):
        fit_rigid(np.zeros((4, 3)), np.zeros((2, 5, 3)))


def test_quaternions_are_sign_continuous_and_round_trip():
    angles = np.linspace(0, 4 * np.pi, 200)
    R = Rotation.from_rotvec(angles[:, None] * [0, 0, 1]).as_matrix()
    q = quaternion_from_rotation(R, scalar_first=True)
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)
    np.testing.assert_allclose(rotation_from_quaternion(q, scalar_first=True), R, atol=1e-12)
    np.testing.assert_allclose(q[0], [1, 0, 0, 0], atol=1e-12)  # w first


unit_cluster = st.integers(min_value=0, max_value=2**31 - 1)


@settings(max_examples=40, deadline=None)
@given(seed=unit_cluster)
def test_fit_rigid_is_equivariant_to_rigid_motion_of_the_target(seed):
    # Moving the observed points by a rigid G moves the fitted transform by G.
    rng = np.random.default_rng(seed)
    local = cluster(rng, m=rng.integers(3, 12))
    observed = transform_points(random_poses(rng, 1), local) + rng.normal(size=(1, len(local), 3))
    G = random_poses(rng, 1)
    T, rms = fit_rigid(local, observed)
    T_moved, rms_moved = fit_rigid(local, transform_points(G, observed))
    np.testing.assert_allclose(T_moved, G @ T, atol=1e-6)
    np.testing.assert_allclose(rms_moved, rms, atol=1e-8)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
def test_fit_rigid_recovers_half_turns(axis):
    # A rotation by 180 degrees has quaternion w = 0, where Horn's adjugate column vanishes and
    # the SVD fallback must take over.
    rng = np.random.default_rng(9)
    local = cluster(rng)
    R = Rotation.from_rotvec(np.pi * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()
    T_true = make_transform(R, [10.0, -20.0, 30.0])[None]
    T, rms = fit_rigid(local, transform_points(T_true, local))
    np.testing.assert_allclose(T, T_true, atol=1e-9)


def test_fit_rigid_small_cluster_far_from_the_origin():
    # A 30 mm plate of 4 coplanar markers 3 m from the lab origin: the case of real clusters.
    rng = np.random.default_rng(10)
    local = np.array([[0, 0, 0], [30, 0, 0], [0, 30, 0], [30, 30, 0.0]]) + 3000.0
    T_true = make_transform(Rotation.random(200, random_state=3).as_matrix(),
                            rng.uniform(-3000, 3000, (200, 3)))
    T, rms = fit_rigid(local, transform_points(T_true, local))
    np.testing.assert_allclose(T[:, :3, :3], T_true[:, :3, :3], atol=1e-9)
    np.testing.assert_allclose(T[:, :3, 3], T_true[:, :3, 3], atol=1e-7)  # 1e-11 relative to 6 m


def test_blocks_of_frames_give_the_one_pass_result():
    # fit_rigid works through long inputs in blocks (for the cache); the answer must not change.
    from skel.geometry import _CHUNK, _fit_rigid_frames

    rng = np.random.default_rng(5)
    n, m = _CHUNK * 2 + 17, 6
    local = rng.normal(scale=50.0, size=(m, 3))
    observed = np.einsum("nij,mj->nmi", Rotation.random(n, random_state=4).as_matrix(), local)
    observed += rng.normal(size=observed.shape)
    observed[rng.random((n, m)) < 0.2] = np.nan
    weights = rng.uniform(0.5, 2.0, (n, m))
    T, rms = fit_rigid(local, observed, weights=weights)
    T_one, rms_one = _fit_rigid_frames(local, observed, weights, 3)
    np.testing.assert_array_equal(T, T_one)
    np.testing.assert_array_equal(rms, rms_one)


@pytest.mark.parametrize("sigma", [1e-4, 0.01, 1.0])
def test_rms_equals_the_residuals_of_the_fit(sigma):
    # rms comes from 2 (e0 - lambda) where that is safe and from the residuals where not; both
    # must give the RMS distance of the fitted points.
    rng = np.random.default_rng(6)
    local = rng.normal(scale=80.0, size=(8, 3))
    observed = np.einsum("nij,mj->nmi", Rotation.random(500, random_state=5).as_matrix(), local)
    observed += rng.normal(scale=sigma, size=observed.shape)
    T, rms = fit_rigid(local, observed)
    residual = transform_points(T, local) - observed
    direct = np.sqrt(np.mean(np.sum(residual ** 2, axis=-1), axis=1))
    np.testing.assert_allclose(rms, direct, rtol=1e-6)


def test_nearest_rotation_is_the_polar_factor():
    from skel.geometry import nearest_rotation

    R = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    S = np.array([[1.1, 0.05, 0.0], [0.05, 0.95, 0.02], [0.0, 0.02, 1.04]])   # SPD stretch
    np.testing.assert_allclose(nearest_rotation(R @ S), R, atol=1e-12)
    flip = nearest_rotation(-np.eye(3))                  # a reflection maps to a proper rotation
    assert np.linalg.det(flip) == pytest.approx(1.0)


def test_skew_is_the_cross_product_for_one_vector_and_a_stack():
    from skel.geometry import skew

    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(2, 5, 4, 3))
    np.testing.assert_allclose(skew(a) @ b[..., None], np.cross(a, b)[..., None], atol=1e-12)
    np.testing.assert_allclose(skew(a[0, 0]) @ b[0, 0], np.cross(a[0, 0], b[0, 0]), atol=1e-12)
    np.testing.assert_array_equal(skew(a), -np.swapaxes(skew(a), -1, -2))


def test_nearest_rotation_of_a_stack_is_the_svd_polar_factor_with_the_reflection_fixed():
    from skel.geometry import _rotation_svd, nearest_rotation

    A = np.random.default_rng(8).normal(size=(200, 3, 3))
    U, _, Vt = np.linalg.svd(A)
    by_hand = np.array([u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ v))]) @ v
                        for u, v in zip(U, Vt)])
    np.testing.assert_allclose(nearest_rotation(A), by_hand, atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(nearest_rotation(A)), 1.0, atol=1e-12)
    # the Kabsch fallback of fit_rigid: V diag(1, 1, det) U^T of H = U S V^T
    V, Ut = np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2)
    kabsch = np.array([v @ np.diag([1.0, 1.0, np.sign(np.linalg.det(v @ u))]) @ u
                       for v, u in zip(V, Ut)])
    np.testing.assert_allclose(_rotation_svd(A), kabsch, atol=1e-12)


def test_the_inner_quaternion_matrix_of_fit_rigid_is_scipys_scalar_first_conversion():
    from skel.geometry import _matrix_from_wxyz

    q = Rotation.random(500, random_state=9).as_quat(scalar_first=True)
    np.testing.assert_allclose(_matrix_from_wxyz(q),
                               Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-15)


def test_quaternion_orders_are_the_scalar_last_quaternion_rolled():
    R = Rotation.random(50, random_state=10).as_matrix()
    last = quaternion_from_rotation(R, scalar_first=False)
    np.testing.assert_array_equal(quaternion_from_rotation(R, scalar_first=True),
                                  np.roll(last, 1, axis=-1))
    np.testing.assert_allclose(rotation_from_quaternion(np.roll(last, 1, axis=-1),
                                                        scalar_first=True), R, atol=1e-15)
    np.testing.assert_allclose(rotation_from_quaternion(last, scalar_first=False), R, atol=1e-15)


def test_left_jacobian_is_the_closed_form_and_the_first_order_rotation_update():
    from skel.geometry import left_jacobian, skew

    rng = np.random.default_rng(13)
    w = rng.normal(size=(50, 3)) * rng.choice([1e-7, 1e-5, 1e-3, 0.5, 2.0], (50, 1))
    t = np.linalg.norm(w, axis=1)[:, None, None]
    K = skew(w)
    closed = np.eye(3) + (1 - np.cos(t)) / t**2 * K + (t - np.sin(t)) / t**3 * K @ K
    big = t[:, 0, 0] > 1e-3           # where the closed form keeps its digits
    np.testing.assert_allclose(left_jacobian(w)[big], closed[big], atol=1e-12)
    np.testing.assert_allclose(left_jacobian(w)[~big], np.eye(3) + 0.5 * K[~big]
                               + K[~big] @ K[~big] / 6.0, atol=1e-9)
    np.testing.assert_allclose(left_jacobian(w[0]), left_jacobian(w)[0], atol=0)
    d = 1e-7 * rng.normal(size=3)
    R = Rotation.from_rotvec(w[-1])
    step = (Rotation.from_rotvec(w[-1] + d) * R.inv()).as_rotvec()
    np.testing.assert_allclose(step, left_jacobian(w[-1]) @ d, atol=1e-13)
