"""Elastic registration (diffeomorphic demons) and resampling, on images with known deformations.

Ground truth is built here: an analytic texture f (a sum of random plane waves, 5-12 mm
wavelengths) gives the template M(x) = f(x) and the subject S(u) = f(u - d(u)) for a known smooth
field d, both sampled exactly on an anisotropic (1.2 x 0.8 x 0.8 mm), rotated grid. Nothing is
interpolated in making the data, so every error below is the method's.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.mri.elastic import (Deformation, jacobian_determinant, register_elastic, resample,
                              warp_normals, warp_points, warp_volume)
from skel.types import Volume

SPACING_MM = np.array([1.2, 0.8, 0.8])
SHAPE = (40, 48, 48)


def _grid_affine(spacing=SPACING_MM, angle_deg=20.0, origin=(-20.0, -15.0, -18.0)):
    A = np.eye(4)
    A[:3, :3] = Rotation.from_euler("z", angle_deg, degrees=True).as_matrix() @ np.diag(spacing)
    A[:3, 3] = origin
    return A


def _texture(seed=0, n_waves=48):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(n_waves, 3))
    k *= (2 * np.pi / rng.uniform(5, 12, n_waves) / np.linalg.norm(k, axis=1))[:, None]
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    return lambda x: np.cos(x @ k.T + phase).sum(-1) / np.sqrt(n_waves / 2)


def _smooth_field(x, amplitude_mm=1.5, wavelength_mm=40.0):
    """d(x), mm. Its largest gradient is about amplitude * 2 pi / wavelength = 0.24 < 1, so
    u -> u - d(u) is invertible."""
    s = 2 * np.pi / wavelength_mm
    return amplitude_mm * np.stack([np.sin(s * x[..., 1] + 0.3) * np.cos(s * x[..., 2]),
                                    np.sin(s * x[..., 2] + 1.0) * np.cos(s * x[..., 0]),
                                    np.sin(s * x[..., 0] + 2.0) * np.cos(s * x[..., 1])], -1)


def known_field_case():
    """World points x of the grid, the texture f, the true field d and the template f(x) and
    subject f(x - d(x)) sampled exactly (shared with tests/test_mri_register.py)."""
    affine = _grid_affine()
    x = Volume(np.zeros(SHAPE), affine).world(np.moveaxis(np.indices(SHAPE), 0, -1))
    f = _texture()
    d_true = _smooth_field(x)
    return x, f, d_true, Volume(f(x), affine), Volume(f(x - d_true), affine)


@pytest.fixture(scope="module")
def case():
    x, f, d_true, moving, fixed = known_field_case()
    deformation = register_elastic(moving, fixed, levels=3, spacing_mm=0.8,
                                   iterations=(40, 40, 100))
    return {"x": x, "f": f, "d_true": d_true, "moving": moving, "fixed": fixed,
            "deformation": deformation}


INTERIOR = (slice(6, -6),) * 3  # > 2 x the 1.5 mm amplitude from every face: data exist there


def test_a_known_smooth_deformation_is_recovered(case):
    d, d_true, fixed = case["deformation"], case["d_true"], case["fixed"]
    err = np.linalg.norm(d.displacement_mm - d_true, axis=-1)[INTERIOR]
    grad = np.linalg.norm(np.stack(np.gradient(fixed.data)), axis=0)[INTERIOR]
    strong = grad > np.median(grad)
    # Demons sees only the component of d along the local gradient; the rest is filled in by the
    # regulariser. Bound: half a voxel of the finest level (0.8 mm) in RMS where the image has
    # gradient, a quarter of the 1.5 mm amplitude.
    assert np.sqrt(np.mean(err[strong] ** 2)) < 0.4
    assert d.level_spacing_mm[-1] == pytest.approx(tuple(SPACING_MM))
    assert len(d.iterations) == 3


def test_the_warped_template_matches_the_subject(case):
    d, moving, fixed, d_true = (case[k] for k in ("deformation", "moving", "fixed", "d_true"))
    warped = warp_volume(moving, d).data
    true_warp = warp_volume(moving, Deformation(d_true, fixed.affine)).data

    def rms(a):
        return float(np.sqrt(np.mean((a - fixed.data)[INTERIOR] ** 2)))
    # The true field itself leaves the trilinear interpolation error of 5-12 mm waves sampled at
    # 0.8-1.2 mm (~0.06 of a unit-variance texture); the estimate must come within twice that,
    # and cut the residual of the pre-aligned template at least five-fold.
    assert rms(warped) < 2 * rms(true_warp)
    assert rms(warped) < rms(moving.data) / 5
    assert d.residual_after < d.residual_before / 5


def test_the_estimated_field_does_not_fold(case):
    det = jacobian_determinant(case["deformation"])
    assert det.shape == SHAPE and det.min() > 0
    assert case["deformation"].folded_fraction == 0 and case["deformation"].min_jacobian > 0


def test_identical_images_give_the_identity():
    affine = _grid_affine()
    x = Volume(np.zeros((20, 24, 24)), affine).world(np.moveaxis(np.indices((20, 24, 24)), 0, -1))
    image = Volume(_texture(1)(x), affine)
    calls = []
    d = register_elastic(image, image, levels=2, iterations=(5, 5),
                         progress=lambda done, total: calls.append((done, total)))
    # S - M = 0 everywhere: every demons update is exactly zero.
    assert np.abs(d.displacement_mm).max() == 0
    np.testing.assert_allclose(warp_volume(image, d).data, image.data, atol=1e-5)
    assert calls[-1] == (10, 10) and all(t == 10 for _, t in calls)


# --- the point and normal maps -------------------------------------------------------------------

def test_warp_points_inverts_the_map_of_warp_volume(case):
    d = case["deformation"]
    rng = np.random.default_rng(3)
    grid = Volume(np.zeros(SHAPE), d.affine)
    subject = grid.world(rng.uniform(6, np.array(SHAPE) - 7, (500, 3)))
    # warp_volume samples the template at u - d(u); sample d the same (trilinear) way.
    ijk = np.linalg.solve(d.affine[:3, :3], (subject - d.affine[:3, 3]).T).T
    from scipy.ndimage import map_coordinates
    d_at = np.stack([map_coordinates(d.displacement_mm[..., c], ijk.T, order=1)
                     for c in range(3)], axis=1)
    template = subject - d_at
    # The fixed-point iteration stops at steps below tol = 1e-3 mm; with a Lipschitz constant
    # L ~ 0.3 of d its error is below tol * L / (1 - L) < 1e-3 mm; 1e-2 allows float32 fields.
    np.testing.assert_allclose(warp_points(template, d, tol_mm=1e-4), subject, atol=1e-2)


def test_points_in_a_corner_see_the_field_of_the_whole_grid(case):
    # warp_points samples a copy of the field on the box the points can reach; the iterates
    # (here a cluster in one corner, some beyond the grid) must be those of the whole field.
    from scipy.ndimage import map_coordinates

    d = case["deformation"]
    rng = np.random.default_rng(5)
    grid = Volume(np.zeros(SHAPE), d.affine)
    p = grid.world(rng.uniform(-3, 5, (200, 3)))
    A_inv = np.linalg.inv(d.affine[:3, :3])

    def d_at(x):
        ijk = (x - d.affine[:3, 3]) @ A_inv.T
        return np.stack([map_coordinates(d.displacement_mm[..., c], ijk.T, order=1,
                                         mode="nearest") for c in range(3)], axis=1)

    u = p.copy()
    for _ in range(100):
        u = p + d_at(u)
    # steps below 1e-5 mm with a Lipschitz constant ~0.3 leave < 1e-5 mm to the fixed point
    np.testing.assert_allclose(warp_points(p, d, tol_mm=1e-5), u, atol=1e-4)
    n = rng.normal(size=p.shape)
    h = float(np.mean(np.linalg.norm(d.affine[:3, :3], axis=0)))
    G = np.stack([(d_at(u + h * e) - d_at(u - h * e)) / (2 * h) for e in np.eye(3)], axis=2)
    expected = np.einsum("nkc,nk->nc", np.eye(3) - G, n)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(warp_normals(p, n, d, warped_points_mm=u), expected, atol=1e-6)


def _linear_deformation(G, shape=(12, 14, 16)):
    affine = _grid_affine(angle_deg=35.0, origin=(-5.0, -6.0, -7.0))
    x = Volume(np.zeros(shape), affine).world(np.moveaxis(np.indices(shape), 0, -1))
    return Deformation(x @ G.T, affine), affine, shape


def test_normals_and_jacobian_of_a_linear_field_are_exact():
    # d(u) = G u: phi(u) = (I - G) u is linear, trilinear interpolation reproduces it exactly, so
    # normals go by (I - G)^T and det(I - grad d) = det(I - G) everywhere (float32 field: 1e-5).
    G = np.array([[0.10, 0.05, -0.02], [0.00, -0.08, 0.04], [0.03, 0.02, 0.06]])
    d, affine, shape = _linear_deformation(G)
    rng = np.random.default_rng(4)
    p = Volume(np.zeros(shape), affine).world(rng.uniform(3, np.array(shape) - 4, (50, 3)))
    n = rng.normal(size=(50, 3))
    u = warp_points(p, d, tol_mm=1e-6)
    np.testing.assert_allclose(u, np.linalg.solve(np.eye(3) - G, p.T).T, atol=1e-4)
    expected = n @ (np.eye(3) - G)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    got = warp_normals(p, n, d)
    np.testing.assert_allclose(got, expected, atol=1e-4)
    tangent = np.cross(n, rng.normal(size=(50, 3)))           # tangents at p, carried by psi
    carried = np.linalg.solve(np.eye(3) - G, tangent.T).T
    np.testing.assert_allclose(np.sum(got * carried, axis=1), 0, atol=1e-4)
    np.testing.assert_allclose(jacobian_determinant(d), np.linalg.det(np.eye(3) - G), rtol=1e-4)


def test_warp_points_reports_a_field_steeper_than_one():
    # u <- p + d(u) contracts only where |grad d| < 1; d = -2.5 x along one axis makes each
    # iterate overshoot (u - d(u) = 3.5 x is invertible, but not by this iteration).
    d, affine, shape = _linear_deformation(np.diag([-2.5, 0.0, 0.0]))
    p = Volume(np.zeros(shape), affine).world(np.array([[6.0, 7.0, 8.0]]))
    with pytest.warns(RuntimeWarning, match="did not converge"):
        warp_points(p, d, max_iter=20)


def test_folding_shows_as_a_negative_jacobian():
    d, _, _ = _linear_deformation(np.diag([2.5, 0.0, 0.0]))  # det(I - G) = 1 - 2.5
    np.testing.assert_allclose(jacobian_determinant(d), -1.5, rtol=1e-4)


# --- resampling ----------------------------------------------------------------------------------

def _blob(x, centre=(2.0, -3.0, 1.0), width_mm=8.0):
    return np.exp(-np.sum((x - np.array(centre)) ** 2, axis=-1) / (2 * width_mm ** 2))


def test_resample_through_a_rigid_transform_and_back():
    moving_affine = _grid_affine(spacing=(0.7, 0.365 * 2, 0.365 * 2), angle_deg=0,
                                 origin=(-20, -22, -21))
    fixed_affine = _grid_affine(spacing=(1.0, 1.0, 1.0), angle_deg=10, origin=(-16, -14, -15))
    shape_m, shape_f = (60, 60, 60), (32, 32, 32)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.15]).as_matrix()
    T[:3, 3] = [1.5, -2.0, 0.5]
    xm = Volume(np.zeros(shape_m), moving_affine).world(np.moveaxis(np.indices(shape_m), 0, -1))
    xf = Volume(np.zeros(shape_f), fixed_affine).world(np.moveaxis(np.indices(shape_f), 0, -1))
    moving = Volume(_blob(xm), moving_affine)
    on_fixed = resample(moving, Volume(np.zeros(shape_f), fixed_affine), T_fixed_moving=T)
    # The moving point p sits at T p, so the fixed image is f(T^-1 x). Trilinear error bound:
    # h^2 / 8 max|f''| per axis, with |f''| <= 1 / width^2 = 1/64 and h <= 0.73 mm: < 3e-3.
    x_moving = (xf - T[:3, 3]) @ T[:3, :3]
    ijk = (x_moving - moving_affine[:3, 3]) @ np.linalg.inv(moving_affine[:3, :3]).T
    covered = np.all((ijk >= 0) & (ijk <= np.array(shape_m) - 1), axis=-1)
    assert covered.mean() > 0.8
    np.testing.assert_allclose(on_fixed.data[covered], _blob(x_moving)[covered], atol=3e-3)
    assert np.all(on_fixed.data[~covered] == 0)  # cval beyond the moving image
    back = resample(on_fixed, moving, T_fixed_moving=np.linalg.inv(T))
    # Compare where every fixed voxel used going back was itself inside the moving image.
    used = resample(Volume(covered.astype(float), fixed_affine), moving,
                    T_fixed_moving=np.linalg.inv(T)).data
    inside = used > 1 - 1e-9
    assert inside.mean() > 0.2
    # Going back adds the 1 mm grid's bound (3 x 1/8 x 1/64 = 6e-3) to the first one.
    np.testing.assert_allclose(back.data[inside], moving.data[inside], atol=9e-3)


def test_resample_keeps_labels_integer_with_order_0():
    affine = _grid_affine(angle_deg=0)
    labels = np.zeros((20, 20, 20), np.uint16)
    labels[5:12, 6:14, 4:10] = 3
    labels[12:15, 6:14, 4:10] = 6
    # A shift of exactly (2, 3, 1) voxels moves the labels by whole voxels.
    T = np.eye(4)
    T[:3, 3] = affine[:3, :3] @ [2, 3, 1]
    out = resample(Volume(labels, affine), Volume(labels, affine), T_fixed_moving=T, order=0)
    assert out.data.dtype == np.uint16
    np.testing.assert_array_equal(out.data[2:, 3:, 1:], labels[:-2, :-3, :-1])


# --- errors --------------------------------------------------------------------------------------

def test_mismatched_grids_and_bad_options_are_refused():
    affine = _grid_affine()
    a = Volume(np.zeros((10, 10, 10)), affine)
    shifted = affine.copy()
    shifted[:3, 3] += 0.5
    with pytest.raises(SkelError, match="moving.*resample it first"):
        register_elastic(Volume(np.zeros((10, 10, 10)), shifted), a)
    with pytest.raises(SkelError, match="moving"):
        register_elastic(Volume(np.zeros((10, 10, 11)), affine), a)
    with pytest.raises(SkelError, match="mask"):
        register_elastic(a, a, mask=np.ones((10, 10, 9), bool))
    with pytest.raises(SkelError, match="iterations"):
        register_elastic(a, a, levels=2, iterations=(3, 3, 3))
    with pytest.raises(SkelError, match="sigma_fluid_mm"):
        register_elastic(a, a, sigma_fluid_mm=-1.0)
    with pytest.raises(SkelError, match="T_fixed_moving"):
        resample(a, a, T_fixed_moving=np.zeros((4, 4)))
    d = Deformation(np.zeros((10, 10, 10, 3)), affine)
    with pytest.raises(SkelError, match="moving_on_fixed"):
        warp_volume(Volume(np.zeros((10, 10, 10)), shifted), d)
    with pytest.raises(SkelError, match="points_mm"):
        warp_points(np.zeros((4, 2)), d)
    with pytest.raises(SkelError, match="displacement_mm"):
        Deformation(np.zeros((10, 10, 10)), affine)


def test_the_field_is_the_same_on_one_thread_and_on_three(case, monkeypatch):
    # the three components go to threads as separate, identical operations: bit for bit
    from skel.mri import elastic

    moving, fixed = case["moving"], case["fixed"]
    runs = []
    for threads in (1, 3):
        monkeypatch.setattr(elastic, "_component_threads", lambda n=threads: n)
        runs.append(register_elastic(moving, fixed, levels=2, spacing_mm=0.8,
                                     iterations=(5, 5)).displacement_mm)
    assert np.array_equal(runs[0], runs[1]) and np.abs(runs[0]).max() > 0
    monkeypatch.undo()
    monkeypatch.setenv("OMP_NUM_THREADS", "1")          # a worker that is one core
    assert elastic._component_threads() == 1
