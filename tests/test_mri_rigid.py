"""Rigid surface registration (point-to-plane ICP by LM) on a synthetic bone with known motion.

The bone is a smooth implicit distal femur (a shaft and two unequal condyles, no symmetry),
meshed by marching cubes on a 1 mm grid and sampled by area. Ground truth is a known rigid
transform about the bone's centroid; the fixed cloud is a *different* sampling of the moved mesh,
so that no point has an exact partner, unless a test says otherwise.

Tolerances. For Gaussian noise sigma along the normals, the least-squares estimate of the six
parameters has covariance sigma^2 (J^T J)^-1, J the point-to-plane Jacobian at the truth
(`standard_errors` below). On top of the noise, pairing a point with its nearest neighbour's
tangent plane on a curved surface is off by at most d^2 / (2 rho) (d the tangential offset,
at most about one point spacing, rho the smallest radius of curvature, the 8 mm shaft), which
biases the pose by up to the mean of d^2 / (2 rho) in mm, and that over the bone's radius in rad.
The tests allow five standard errors plus that bias.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from skimage.measure import marching_cubes

from skel.errors import SkelError
from skel.mri.rigid import (RigidFit, initial_alignment, moment_starts, point_to_plane,
                            register_rigid, surface_points)

SHAFT_RADIUS_MM = 8.0
GRID_MM = 1.0


def _segment_distance(x, a, b):
    ab = b - a
    s = np.clip(((x - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(x - a - s[..., None] * ab, axis=-1)


def bone_mesh():
    """A distal-femur-like closed surface, mm: vertices (V, 3), faces (F, 3) CCW from outside."""
    axes = [np.arange(-30.0, 30.0 + GRID_MM, GRID_MM), np.arange(-25.0, 25.0 + GRID_MM, GRID_MM),
            np.arange(-25.0, 75.0 + GRID_MM, GRID_MM)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    # inside-ness of each primitive (> 0 inside), joined by a smooth maximum
    shaft = 1.0 - _segment_distance(x, np.array([0.0, 0, 5]), np.array([0.0, 3, 65])) \
        / SHAFT_RADIUS_MM
    medial = 1.0 - np.linalg.norm((x - [-11.0, -3, -4]) / [11.0, 15, 12], axis=-1)
    lateral = 1.0 - np.linalg.norm((x - [12.0, -5, -2]) / [9.0, 13, 11], axis=-1)
    ridge = 1.0 - np.linalg.norm((x - [2.0, 9, 6]) / [7.0, 5, 9], axis=-1)
    k = 12.0
    field = np.log(sum(np.exp(k * f) for f in (shaft, medial, lateral, ridge))) / k
    verts, faces, _, _ = marching_cubes(field, 0.0, spacing=(GRID_MM,) * 3)
    verts += [axes[0][0], axes[1][0], axes[2][0]]
    # skimage orients faces along the gradient of the field (inwards here): reverse them
    return verts, faces[:, ::-1]


@pytest.fixture(scope="module")
def bone():
    return bone_mesh()


def moved(points, normals, R, t):
    return points @ R.T + t, normals @ R.T


def known_transform(seed, angle_deg=30.0, shift_mm=30.0, centre=np.zeros(3)):
    """Rotation by angle_deg about a random axis through `centre`, then shift_mm along another."""
    rng = np.random.default_rng(seed)
    axis, direction = rng.normal(size=(2, 3))
    R = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    t = centre - R @ centre + shift_mm * direction / np.linalg.norm(direction)
    return R, t


def errors(fit, R, t, centre):
    """Rotation error (deg) and the error of the image of `centre` (mm)."""
    T = fit.T_fixed_moving
    angle = np.degrees(Rotation.from_matrix(T[:3, :3].T @ R).magnitude())
    return angle, float(np.linalg.norm(T[:3, :3] @ centre + T[:3, 3] - (R @ centre + t)))


def standard_errors(points, normals, sigma_mm):
    """Standard errors of rotation (deg) and translation at the centroid (mm) of point-to-plane
    least squares with noise sigma_mm along the normals: sigma^2 (J^T J)^-1."""
    y = points - points.mean(axis=0)
    _, J = point_to_plane(np.zeros(6), y, normals, np.zeros_like(y))
    cov = sigma_mm**2 * np.linalg.inv(J.T @ J)
    return np.degrees(np.sqrt(np.trace(cov[:3, :3]))), np.sqrt(np.trace(cov[3:, 3:]))


def bounds(points, normals, sigma_mm, target):
    """Five standard errors plus the curvature bias of nearest-neighbour tangent planes, for the
    moving `points` paired with the (unmoved, noise-free) `target` surface samples."""
    se_deg, se_mm = standard_errors(points, normals, sigma_mm)
    offset2 = np.mean(cKDTree(target).query(points)[0] ** 2)
    bias_mm = offset2 / (2 * SHAFT_RADIUS_MM)
    radius = np.sqrt(np.mean(np.sum((points - points.mean(axis=0))**2, axis=1)))
    return 5 * se_deg + np.degrees(bias_mm / radius), 5 * se_mm + bias_mm


# --- the pieces ----------------------------------------------------------------------------------

def test_surface_points_lie_on_the_mesh_with_outward_unit_normals(bone):
    verts, faces = bone
    points, normals = surface_points(verts, faces, 2000, seed=1)
    assert points.shape == normals.shape == (2000, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    # outward: by the divergence theorem, area x mean(p . n) = 3 x volume, positive
    assert np.mean(np.einsum("ij,ij->i", points - points.mean(axis=0), normals)) > 0
    d = cKDTree(verts).query(points)[0]
    assert d.max() <= GRID_MM * np.sqrt(3)  # within a marching-cubes cell of a vertex


def test_point_to_plane_jacobian_is_the_derivative_of_the_residuals():
    rng = np.random.default_rng(0)
    y = rng.normal(scale=20.0, size=(50, 3))
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    base = rng.normal(size=(50, 3))
    x = np.array([0.4, -0.3, 0.2, 1.0, -2.0, 0.5])  # a 30 degree rotation vector
    _, J = point_to_plane(x, y, n, base)
    h = 1e-6
    numeric = np.stack([(point_to_plane(x + h * e, y, n, base)[0]
                         - point_to_plane(x - h * e, y, n, base)[0]) / (2 * h)
                        for e in np.eye(6)], axis=1)
    # central differences: truncation ~h^2 |r'''| ~ 1e-12 * 20 mm, rounding ~eps * 20 mm / h
    np.testing.assert_allclose(J, numeric, atol=1e-7)


def test_a_moment_start_is_exact_for_a_rigid_copy(bone):
    points, normals = surface_points(*bone, 3000, seed=1)
    R, t = known_transform(2, centre=points.mean(axis=0))
    fixed, _ = moved(points, normals, R, t)
    starts = moment_starts(points, fixed)
    assert len(starts) == 24 and len({name for name, _ in starts}) == 24
    Rs = np.array([T[:3, :3] for _, T in starts])
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-12)
    err = [np.abs(T[:3, :3] - R).max() + np.abs(T[:3, 3] - t).max() / 100 for _, T in starts]
    assert min(err) < 1e-9  # same points, same moments: the principal axes move with the bone


# --- recovery ------------------------------------------------------------------------------------

def test_exact_recovery_on_noise_free_identical_points(bone):
    """Same points moved: once the pairs are exact, LM solves a zero-residual problem, so the
    pose is exact up to the LM tolerance (1e-10 relative) and floating point."""
    points, normals = surface_points(*bone, 3000, seed=1)
    centre = points.mean(axis=0)
    R, t = known_transform(3, centre=centre)
    fixed, fixed_normals = moved(points, normals, R, t)
    fit = register_rigid(points, normals, fixed, fixed_normals, tol_mm=1e-7)
    assert isinstance(fit, RigidFit) and fit.converged
    angle, shift = errors(fit, R, t, centre)
    assert angle < 1e-6 and shift < 1e-6
    assert fit.rms_mm < 1e-6 and fit.inlier_fraction == 1.0
    assert fit.start.startswith("moments") or fit.start == "identity"


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_recovers_30_deg_30_mm_with_noise(bone, seed):
    sigma = 0.2
    points, normals = surface_points(*bone, 3000, seed=seed)
    target, target_normals = surface_points(*bone, 3000, seed=seed + 100)
    centre = points.mean(axis=0)
    R, t = known_transform(seed, centre=centre)
    rng = np.random.default_rng(seed)
    fixed, fixed_normals = moved(target + rng.normal(scale=sigma, size=target.shape),
                                 target_normals, R, t)
    fit = register_rigid(points, normals, fixed, fixed_normals)
    angle, shift = errors(fit, R, t, centre)
    max_deg, max_mm = bounds(points, normals, sigma, target)
    assert fit.converged and angle < max_deg and shift < max_mm, (angle, shift, max_deg, max_mm)
    # residual: the normal component of the noise, sigma, shrunk a little by the gate and Huber
    assert 0.5 * sigma < fit.rms_mm < 1.5 * sigma
    assert len(fit.history) == fit.n_iterations


@pytest.mark.parametrize("trim", [None, 0.7])
def test_partial_overlap_template_shaft_longer_than_the_subject(bone, trim):
    """The subject's field of view cuts the shaft 30 mm lower than the template's; with or
    without trimming (keeping 70% of the gated pairs, below the true overlap of ~73%)."""
    sigma = 0.15
    points, normals = surface_points(*bone, 3000, seed=7)
    target, target_normals = surface_points(*bone, 3000, seed=8)
    keep = target[:, 2] < 35.0
    centre = points.mean(axis=0)
    R, t = known_transform(7, centre=centre)
    rng = np.random.default_rng(7)
    fixed, fixed_normals = moved(target[keep] + rng.normal(scale=sigma, size=(keep.sum(), 3)),
                                 target_normals[keep], R, t)
    fit = register_rigid(points, normals, fixed, fixed_normals, trim=trim)
    # only the overlap constrains the pose: bound from the moving points inside it
    inside = points[:, 2] < 35.0
    max_deg, max_mm = bounds(points[inside], normals[inside], sigma, target[keep])
    angle, shift = errors(fit, R, t, centre)
    assert angle < max_deg and shift < max_mm, (angle, shift, max_deg, max_mm)
    # the template points beyond the cut find no partner
    assert fit.inlier_fraction < inside.mean() + 0.05


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_to_20_percent_outliers(bone, loss):
    """A fifth of the subject's points replaced by clutter: random points with random normals
    in the bone's bounding box (segmentation leaks)."""
    sigma = 0.15
    points, normals = surface_points(*bone, 3000, seed=9)
    target, target_normals = surface_points(*bone, 3000, seed=10)
    rng = np.random.default_rng(9)
    bad = rng.random(len(target)) < 0.2
    lo, hi = target.min(axis=0), target.max(axis=0)
    clean = target
    target = target + rng.normal(scale=sigma, size=target.shape)
    target[bad] = rng.uniform(lo, hi, size=(bad.sum(), 3))
    random_normals = rng.normal(size=(bad.sum(), 3))
    target_normals = target_normals.copy()
    target_normals[bad] = random_normals / np.linalg.norm(random_normals, axis=1)[:, None]
    centre = points.mean(axis=0)
    R, t = known_transform(9, centre=centre)
    fixed, fixed_normals = moved(target, target_normals, R, t)
    fit = register_rigid(points, normals, fixed, fixed_normals, loss=loss)
    # the pairs are with the 80% of the subject's points left on the surface
    max_deg, max_mm = bounds(points, normals, sigma, clean[~bad])
    angle, shift = errors(fit, R, t, centre)
    assert angle < max_deg and shift < max_mm, (angle, shift, max_deg, max_mm)


def test_a_to_b_is_the_inverse_of_b_to_a(bone):
    sigma = 0.1
    a, na = surface_points(*bone, 3000, seed=11)
    b0, nb0 = surface_points(*bone, 3000, seed=12)
    R, t = known_transform(11, angle_deg=20.0, shift_mm=20.0, centre=a.mean(axis=0))
    rng = np.random.default_rng(11)
    b, nb = moved(b0 + rng.normal(scale=sigma, size=b0.shape), nb0, R, t)
    ab = register_rigid(a, na, b, nb).T_fixed_moving
    ba = register_rigid(b, nb, a, na).T_fixed_moving
    loop = ab @ ba  # identity if consistent
    centre = b.mean(axis=0)
    angle = np.degrees(Rotation.from_matrix(loop[:3, :3]).magnitude())
    shift = np.linalg.norm(loop[:3, :3] @ centre + loop[:3, 3] - centre)
    max_deg, max_mm = bounds(a, na, sigma, b0)
    assert angle < 2 * max_deg and shift < 2 * max_mm, (angle, shift)


def test_identity_and_given_starts(bone):
    points, normals = surface_points(*bone, 2000, seed=13)
    centre = points.mean(axis=0)
    R, t = known_transform(13, angle_deg=10.0, shift_mm=5.0, centre=centre)
    fixed, fixed_normals = moved(points, normals, R, t)
    by_identity = register_rigid(points, normals, fixed, fixed_normals, init="identity",
                                 tol_mm=1e-7)
    T_init = np.eye(4)
    T_init[:3, 3] = t
    given = register_rigid(points, normals, fixed, fixed_normals, T_init=T_init, tol_mm=1e-7)
    assert by_identity.start == "identity" and given.start == "T_init"
    for fit in (by_identity, given):
        angle, shift = errors(fit, R, t, centre)
        assert angle < 1e-6 and shift < 1e-6


def test_moments_init_is_initial_alignment_then_refinement(bone):
    points, normals = surface_points(*bone, 2000, seed=14)
    target, target_normals = surface_points(*bone, 2000, seed=15)
    R, t = known_transform(14, centre=points.mean(axis=0))
    fixed, fixed_normals = moved(target, target_normals, R, t)
    name, T0 = initial_alignment(points, normals, fixed, fixed_normals)
    by_moments = register_rigid(points, normals, fixed, fixed_normals)
    from_start = register_rigid(points, normals, fixed, fixed_normals, T_init=T0)
    assert by_moments.start == name and from_start.start == "T_init"
    np.testing.assert_array_equal(by_moments.T_fixed_moving, from_start.T_fixed_moving)


# --- errors --------------------------------------------------------------------------------------

def _cloud(n=20, seed=0):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    return rng.normal(size=(n, 3)), normals / np.linalg.norm(normals, axis=1)[:, None]


@pytest.mark.parametrize("change, field", [
    (lambda p, n: (p[:5], n[:5]), "moving_mm"),                       # too few points
    (lambda p, n: (np.where(np.arange(20)[:, None] == 3, np.nan, p), n), "moving_mm"),
    (lambda p, n: (p[:, :2], n), "moving_mm"),                        # not (N, 3)
    (lambda p, n: (p, n[:-1]), "moving_normals"),                     # one normal per point
    (lambda p, n: (p, 2 * n), "moving_normals"),                      # not unit
    (lambda p, n: ("points", n), "moving_mm"),
])
def test_bad_clouds_are_refused_naming_the_field(change, field):
    p, n = _cloud()
    q, m = _cloud(seed=1)
    bad_p, bad_n = change(p, n)
    with pytest.raises(SkelError) as info:
        register_rigid(bad_p, bad_n, q, m)
    assert info.value.field == field
    with pytest.raises(SkelError) as info:  # the same checks on the fixed cloud
        register_rigid(q, m, bad_p, bad_n)
    assert info.value.field == field.replace("moving", "fixed")


@pytest.mark.parametrize("options, field", [
    ({"loss": "l1"}, "loss"), ({"init": "random"}, "init"), ({"trim": 1.5}, "trim"),
    ({"f_scale_mm": -1.0}, "f_scale_mm"), ({"max_iter": 0}, "max_iter"),
    ({"T_init": np.diag([1.0, 1.0, -1.0, 1.0])}, "T_init"), ({"T_init": np.eye(3)}, "T_init"),
])
def test_bad_options_are_refused_naming_the_option(options, field):
    p, n = _cloud()
    with pytest.raises(SkelError) as info:
        register_rigid(p, n, p, n, **options)
    assert info.value.field == field


def test_the_24_starts_are_scipys_octahedral_group_in_the_hand_written_order():
    from itertools import permutations, product

    from skel.mri.rigid import _proper_signed_permutations

    old = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            S = np.zeros((3, 3))
            S[range(3), perm] = signs
            if np.linalg.det(S) > 0:
                old.append((perm, signs, S))
    old.sort(key=lambda e: e[0] != (0, 1, 2))
    new = _proper_signed_permutations()
    assert len(new) == 24
    assert [(p, s) for p, s, _ in new] == [(p, s) for p, s, _ in old]
    for (_, _, S_new), (_, _, S_old) in zip(new, old):
        np.testing.assert_array_equal(S_new, S_old)
