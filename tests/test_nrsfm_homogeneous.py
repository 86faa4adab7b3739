"""Homogeneous factorisation of calibrated 3D markers (skel.nrsfm.homogeneous, eq. 15-21)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import make_transform, transform_points
from skel.nrsfm.homogeneous import (HomogeneousResult, homogeneous_factorization, rebase,
                                    to_shapes)
from skel.types import Poses, Shapes


def generate(rng, n, p, k, *, sigma=0.0, spread=50.0, amp=5.0, rotation_free=True):
    """Ground truth in the module's gauge: mean shape, centred modes, l_1 = 1, random motion.

    With ``rotation_free`` the modes carry no infinitesimal rotation of the mean shape (the
    module's default condition) and the other coefficients have zero mean, so the mean shape is
    the average shape. Returns noisy xyz (N, P, 3), the true poses (N, 4, 4), the exact points
    and the true basis.
    """
    basis = np.zeros((k, p, 3))
    basis[0] = rng.normal(scale=spread, size=(p, 3))
    centred = basis[0] - basis[0].mean(axis=0)
    inertia = np.sum(centred**2) * np.eye(3) - centred.T @ centred
    for j in range(1, k):
        mode = rng.normal(scale=amp, size=(p, 3))
        mode -= mode.mean(axis=0)
        if rotation_free:
            w = np.linalg.solve(inertia, np.cross(centred, mode).sum(axis=0))
            mode -= np.cross(w, centred)
        basis[j] = mode
    coeffs = np.concatenate([np.ones((n, 1)), rng.normal(size=(n, k - 1))], axis=1)
    if rotation_free:
        coeffs[:, 1:] -= coeffs[:, 1:].mean(axis=0)
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.uniform(-500, 500, (n, 3))
    T = make_transform(R, t)
    exact = transform_points(T, np.einsum("nk,kpj->npj", coeffs, basis))
    noisy = exact + rng.normal(scale=sigma, size=exact.shape) if sigma else exact.copy()
    return noisy, T, exact, basis


def mode_rotation_rad(result):
    """|J^-1 C_k| per mode: the infinitesimal rotation of the average shape in each mode."""
    from skel.nrsfm.homogeneous_refine import _mode_rotation
    centred = result.basis[0] - result.basis[0].mean(axis=0)
    inertia = np.sum(centred**2) * np.eye(3) - centred.T @ centred
    C = _mode_rotation(result.coeffs[:, 1:], result.basis)
    return np.linalg.norm(np.linalg.solve(inertia, C.T), axis=0)


def rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


def expected_rms(result, sigma, n_seen_points):
    """RMS per marker per frame of a least-squares fit to noise of sigma per coordinate: the
    residual sum of squares is sigma^2 times the residual degrees of freedom."""
    return sigma * np.sqrt(result.dof / n_seen_points)


# ----------------------------------------------------------------------------------------------
# (a) rigid cluster, K = 1


def test_rigid_cluster_poses_recovered_exactly():
    rng = np.random.default_rng(1)
    xyz, T, exact, basis = generate(rng, 120, 8, 1)
    result = homogeneous_factorization(xyz, k=1, reference_frame=0, reference_pose=T[0])
    assert isinstance(result, HomogeneousResult) and result.success
    # Gauge: T(0) is the given pose, so every pose is the true one and the basis is the cluster
    # in the true object frame.
    np.testing.assert_allclose(result.T_world_object, T, atol=1e-9)
    np.testing.assert_allclose(result.basis[0], basis[0], atol=1e-9)
    np.testing.assert_allclose(result.coeffs, 1.0, atol=0)
    assert result.rms_mm < 1e-9
    assert rms(result.points, exact) < 1e-9


def test_rigid_default_gauge_is_world_frame_at_frame_zero():
    rng = np.random.default_rng(2)
    xyz, T, _, basis = generate(rng, 60, 6, 1)
    result = homogeneous_factorization(xyz, k=1)
    np.testing.assert_allclose(result.T_world_object[0], np.eye(4), atol=1e-9)
    # T(t) is the motion relative to frame 0: T_true(t) T_true(0)^-1.
    np.testing.assert_allclose(result.T_world_object, T @ np.linalg.inv(T[0]), atol=1e-9)
    np.testing.assert_allclose(result.basis[0], xyz[0], atol=1e-9)


@pytest.mark.parametrize("init", ["factor", "procrustes"])
def test_rigid_both_initialisations_exact(init):
    rng = np.random.default_rng(3)
    xyz, T, exact, _ = generate(rng, 80, 10, 1)
    result = homogeneous_factorization(xyz, k=1, init=init, refine=False, reference_pose=T[0])
    assert result.init == init
    np.testing.assert_allclose(result.T_world_object, T, atol=1e-8)
    assert result.rms_mm < 1e-8


# ----------------------------------------------------------------------------------------------
# (b) K = 3 ground truth


def test_rank_is_3k_plus_1():
    """The homogeneous row is shared by all basis shapes, so W has rank 3K+1 (not 4K)."""
    rng = np.random.default_rng(4)
    xyz, *_ = generate(rng, 200, 16, 3)
    W = xyz.transpose(0, 2, 1).reshape(-1, 16)
    s = np.linalg.svd(W, compute_uv=False)
    assert s[9] > 1e-3 * s[0]
    assert s[10] < 1e-12 * s[0]


@pytest.mark.parametrize("init", ["auto", "factor", "procrustes"])
def test_k3_noise_free_reconstructs_exactly(init):
    rng = np.random.default_rng(5)
    xyz, T, exact, basis = generate(rng, 150, 12, 3)
    result = homogeneous_factorization(xyz, k=3, init=init, reference_pose=T[0])
    assert result.success
    assert result.rms_mm < 1e-8
    assert rms(result.points, exact) < 1e-8
    # The centred modes fix the translation gauge and T(0) the rigid one: the true poses.
    np.testing.assert_allclose(result.T_world_object, T, atol=1e-7)
    np.testing.assert_allclose(result.coeffs[:, 0], 1.0)
    # The recovered modes span the true ones (the basis inside the span is a gauge choice).
    true_modes = basis[1:].reshape(2, -1)
    modes = result.basis[1:].reshape(2, -1)
    proj = modes.T @ np.linalg.lstsq(modes.T, true_modes.T, rcond=None)[0]
    np.testing.assert_allclose(proj.T, true_modes, atol=1e-7)


def test_generator_modes_are_rotation_free():
    from skel.nrsfm.homogeneous_refine import _mode_rotation
    rng = np.random.default_rng(11)
    xyz, T, exact, basis = generate(rng, 50, 10, 3)
    coeffs = np.concatenate([np.ones((50, 1)), np.zeros((50, 2))], axis=1)
    np.testing.assert_allclose(_mode_rotation(coeffs[:, 1:], basis), 0.0, atol=1e-9)


def test_unconstrained_model_recovers_arbitrary_modes():
    """Modes with a rotational part: exact only for the unconstrained model, whose poses then
    match the truth; the default condition moves that rotation into T(t)."""
    rng = np.random.default_rng(12)
    xyz, T, exact, _ = generate(rng, 150, 12, 3, rotation_free=False)
    free = homogeneous_factorization(xyz, k=3, rotation_free_modes=False, reference_pose=T[0])
    assert free.rms_mm < 1e-8
    np.testing.assert_allclose(free.T_world_object, T, atol=1e-7)
    constrained = homogeneous_factorization(xyz, k=3, reference_pose=T[0])
    assert free.dof + 6 == constrained.dof
    # The condition costs residual of second order in the modes' rotational part (these random
    # modes have a large one): small against the deformation that K = 3 explains over K = 1.
    rigid = homogeneous_factorization(xyz, k=1)
    assert 1e-6 < constrained.rms_mm < 0.1 * rigid.rms_mm
    # The rotation each mode still carries (rad per unit of its unit-variance coefficient).
    assert mode_rotation_rad(constrained).max() < 1e-4
    assert mode_rotation_rad(free).max() > 1e-2


def test_algebraic_initialisation_alone_is_exact_without_noise():
    """Steps 1-3 (SVD, corrective transform G, per-frame rank 1) without any refinement."""
    rng = np.random.default_rng(6)
    for k in (2, 3, 4):
        xyz, T, exact, _ = generate(rng, 200, 14, k)
        result = homogeneous_factorization(xyz, k=k, init="factor", refine=False,
                                           reference_pose=T[0])
        assert result.rms_mm < 1e-8, k
        np.testing.assert_allclose(result.T_world_object, T, atol=1e-7)


def test_k3_noise_residual_monotone_and_at_noise_level():
    rng = np.random.default_rng(7)
    sigma = 0.5
    n, p = 300, 12
    xyz, T, exact, _ = generate(rng, n, p, 3, sigma=sigma)
    results = [homogeneous_factorization(xyz, k=k) for k in (1, 2, 3)]
    errors = [r.rms_mm for r in results]
    assert errors[0] > errors[1] > errors[2]
    # K = 1 and 2 leave a deformation of several mm unexplained; K = 3 only the noise.
    assert errors[1] > 3 * sigma
    expected = expected_rms(results[2], sigma, n * p)
    # The residual sum of squares is sigma^2 chi^2(dof): relative spread of the RMS
    # 1/sqrt(2 dof) ~ 1 %, so 5 % is a wide band.
    assert abs(errors[2] / expected - 1) < 0.05, (errors[2], expected)
    # The reconstruction is closer to the truth than the data are (noise 3D RMS sigma sqrt 3).
    assert rms(results[2].points, exact) < 0.7 * sigma * np.sqrt(3)


def test_residual_decreases_up_to_k5_as_in_table_3():
    rng = np.random.default_rng(8)
    xyz, *_ = generate(rng, 200, 16, 5, sigma=0.3)
    errors = [homogeneous_factorization(xyz, k=k).rms_mm for k in range(1, 6)]
    assert all(a > b for a, b in zip(errors, errors[1:])), errors


def test_initialisations_reach_the_same_optimum():
    rng = np.random.default_rng(9)
    xyz, *_ = generate(rng, 200, 12, 2, sigma=0.5)
    a = homogeneous_factorization(xyz, k=2, init="factor")
    b = homogeneous_factorization(xyz, k=2, init="procrustes")
    assert a.rms_mm == pytest.approx(b.rms_mm, rel=1e-7)
    np.testing.assert_allclose(a.points, b.points, atol=1e-4)


def test_more_basis_shapes_than_the_rank_bound_allows():
    """8 markers (a thigh cluster) with K = 3: P < 3K+1, so no algebraic initialisation, but
    the model is well posed and the Procrustes start reaches it."""
    rng = np.random.default_rng(10)
    xyz, T, exact, _ = generate(rng, 200, 8, 3)
    result = homogeneous_factorization(xyz, k=3, reference_pose=T[0])
    assert result.init == "procrustes"
    assert result.rms_mm < 1e-8
    np.testing.assert_allclose(result.T_world_object, T, atol=1e-7)


# ----------------------------------------------------------------------------------------------
# (c) rigid transforms and the gauge


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5])
def test_every_pose_is_proper_rigid(k):
    rng = np.random.default_rng(20 + k)
    xyz, *_ = generate(rng, 100, 16, min(k + 1, 5), sigma=1.0)
    result = homogeneous_factorization(xyz, k=k)
    T = result.T_world_object
    R = T[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (len(T), 4)))
    Poses(np.arange(len(T), dtype=float), T)  # the container's own rigidity check


def test_canonical_gauge_of_coefficients_and_modes():
    rng = np.random.default_rng(30)
    xyz, *_ = generate(rng, 200, 12, 3, sigma=0.2)
    result = homogeneous_factorization(xyz, k=3)
    l = result.coeffs
    np.testing.assert_array_equal(l[:, 0], 1.0)
    np.testing.assert_allclose(l[:, 1:].mean(axis=0), 0.0, atol=1e-10)
    np.testing.assert_allclose(l[:, 1:].T @ l[:, 1:] / len(l), np.eye(2), atol=1e-10)
    modes = result.basis[1:]
    np.testing.assert_allclose(modes.mean(axis=1), 0.0, atol=1e-10)
    gram = np.einsum("ipj,kpj->ik", modes, modes)
    assert abs(gram[0, 1]) < 1e-8 * gram[0, 0]
    assert gram[0, 0] >= gram[1, 1]
    assert mode_rotation_rad(result).max() < 1e-4
    # The model reproduces the reconstruction.
    shapes = np.einsum("nk,kpj->npj", l, result.basis)
    np.testing.assert_allclose(transform_points(result.T_world_object, shapes), result.points,
                               atol=1e-9)


def test_reference_pose_and_rebase():
    rng = np.random.default_rng(31)
    xyz, *_ = generate(rng, 100, 10, 2, sigma=0.2)
    bone = make_transform(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), [10.0, 20, 30])
    result = homogeneous_factorization(xyz, k=2, reference_frame=7, reference_pose=bone)
    np.testing.assert_allclose(result.T_world_object[7], bone, atol=1e-9)
    plain = homogeneous_factorization(xyz, k=2)
    np.testing.assert_allclose(result.points, plain.points, atol=1e-6)
    moved = rebase(plain, np.linalg.inv(plain.T_world_object[7]) @ bone)
    np.testing.assert_allclose(moved.T_world_object, result.T_world_object, atol=1e-6)
    np.testing.assert_allclose(moved.points, plain.points, atol=0)
    shapes = np.einsum("nk,kpj->npj", moved.coeffs, moved.basis)
    np.testing.assert_allclose(transform_points(moved.T_world_object, shapes), plain.points,
                               atol=1e-9)


def test_to_shapes():
    rng = np.random.default_rng(32)
    xyz, *_ = generate(rng, 50, 10, 2, sigma=0.1)
    result = homogeneous_factorization(xyz, k=2)
    time_s = np.arange(50) / 100.0
    shapes = to_shapes(result, time_s, child="thigh")
    assert isinstance(shapes, Shapes) and shapes.k == 2
    assert shapes.poses.name == "T_world_thigh"
    np.testing.assert_allclose(transform_points(shapes.poses.matrix, shapes.points),
                               result.points, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# (d) missing markers


@pytest.mark.parametrize("k", [1, 3])
def test_missing_markers_are_reconstructed(k):
    rng = np.random.default_rng(40 + k)
    sigma = 0.5
    n, p = 300, 12
    xyz, T, exact, _ = generate(rng, n, p, k, sigma=sigma)
    seen = rng.random((n, p)) > 0.1
    data = np.where(seen[..., None], xyz, np.nan)
    result = homogeneous_factorization(data, k=k, mask=seen)
    assert result.success
    hidden = result.points[~seen] - exact[~seen]
    hidden_rms = np.sqrt(np.mean(np.sum(hidden**2, axis=-1)))
    # The hidden points are predicted from the frame's other markers: within the noise.
    assert hidden_rms < 2 * sigma, hidden_rms
    assert np.linalg.norm(hidden, axis=-1).max() < 8 * sigma
    expected = expected_rms(result, sigma, seen.sum())
    assert abs(result.rms_mm / expected - 1) < 0.05


def test_missing_markers_noise_free_exact():
    rng = np.random.default_rng(43)
    xyz, T, exact, _ = generate(rng, 200, 12, 3)
    seen = rng.random((200, 12)) > 0.1
    data = np.where(seen[..., None], xyz, 1e6)  # unseen values are ignored whatever they are
    result = homogeneous_factorization(data, k=3, mask=seen, reference_pose=T[0])
    assert rms(result.points, exact) < 1e-8
    np.testing.assert_allclose(result.T_world_object, T, atol=1e-7)


def test_too_few_markers_nan_frames():
    rng = np.random.default_rng(44)
    xyz, T, exact, _ = generate(rng, 60, 8, 2)
    seen = np.ones((60, 8), dtype=bool)
    seen[5] = False
    seen[9, 2:] = False          # 2 markers: pose undefined
    with pytest.raises(SkelError, match="fewer than 3"):
        homogeneous_factorization(xyz, k=2, mask=seen)
    result = homogeneous_factorization(xyz, k=2, mask=seen, too_few="nan",
                                       reference_pose=T[0])
    assert np.isnan(result.T_world_object[[5, 9]]).all()
    assert np.isnan(result.points[[5, 9]]).all()
    good = np.ones(60, dtype=bool)
    good[[5, 9]] = False
    np.testing.assert_allclose(result.T_world_object[good], T[good], atol=1e-7)
    with pytest.raises(SkelError, match="left out"):
        to_shapes(result, np.arange(60.0))


# ----------------------------------------------------------------------------------------------
# (e) degenerate input


def test_errors():
    rng = np.random.default_rng(50)
    xyz, *_ = generate(rng, 40, 12, 2)
    with pytest.raises(SkelError, match="no mask"):
        homogeneous_factorization(np.where(rng.random((40, 12, 1)) > 0.9, np.nan, xyz), k=2)
    with pytest.raises(SkelError, match="shape"):
        homogeneous_factorization(xyz[..., :2], k=1)
    with pytest.raises(SkelError, match="infinity"):
        homogeneous_factorization(np.where(xyz > 100, np.inf, xyz), k=1)
    for bad_k in (0, -1, 1.5, True, "2"):
        with pytest.raises(SkelError, match="basis shapes"):
            homogeneous_factorization(xyz, k=bad_k)
    with pytest.raises(SkelError, match="mask of shape"):
        homogeneous_factorization(xyz, k=1, mask=np.ones((40, 11), dtype=bool))
    with pytest.raises(SkelError, match="boolean"):
        homogeneous_factorization(xyz, k=1, mask=np.ones((40, 12)))
    nan_seen = xyz.copy()
    nan_seen[3, 4] = np.nan
    with pytest.raises(SkelError, match="mask says seen"):
        homogeneous_factorization(nan_seen, k=1, mask=np.ones((40, 12), dtype=bool))
    seen = np.ones((40, 12), dtype=bool)
    seen[17] = False                                   # all markers missing in a frame
    with pytest.raises(SkelError, match="frames 17"):
        homogeneous_factorization(xyz, k=2, mask=seen)
    seen = np.ones((40, 12), dtype=bool)
    seen[:, 5] = False                                 # a marker never seen
    with pytest.raises(SkelError, match=r"markers \[5\]"):
        homogeneous_factorization(xyz, k=2, mask=seen)
    with pytest.raises(SkelError, match="at least 3 markers"):
        homogeneous_factorization(xyz[:, :2], k=1)
    with pytest.raises(SkelError, match="too little data"):
        homogeneous_factorization(xyz[:3], k=3)       # 108 coordinates, 3 frames
    with pytest.raises(SkelError, match="3K\\+1"):
        homogeneous_factorization(xyz[:, :8], k=3, init="factor")
    with pytest.raises(SkelError, match="unknown init"):
        homogeneous_factorization(xyz, k=1, init="svd")
    with pytest.raises(SkelError, match="rigid"):
        homogeneous_factorization(xyz, k=1, reference_pose=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(SkelError, match="frame index"):
        homogeneous_factorization(xyz, k=1, reference_frame=40)
    line = np.zeros((20, 5, 3))
    line[:, :, 0] = np.arange(5) * 10.0
    line += rng.normal(size=(20, 1, 3)) * 100
    with pytest.raises(SkelError, match="collinear"):
        homogeneous_factorization(line, k=1)


# ----------------------------------------------------------------------------------------------
# speed


def test_1000_frames_16_markers_k3_with_gaps_converge_to_the_noise_level():
    # (speed is measured in bench/, not asserted here)
    rng = np.random.default_rng(60)
    xyz, *_ = generate(rng, 1000, 16, 3, sigma=0.5)
    seen = rng.random((1000, 16)) > 0.05
    result = homogeneous_factorization(xyz, k=3, mask=seen)
    assert result.success
    # 0.5 mm per coordinate: the 3D residual of a seen marker is at most sqrt(3) * 0.5 mm in
    # RMS (less by the fitted degrees of freedom)
    assert result.rms_mm < np.sqrt(3) * 0.5
