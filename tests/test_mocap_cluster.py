"""Cluster frames (eq. 2) and the rigid baseline (Spoor & Veldpaus), on clusters with known motion.

Ground truth is built here: a marker cluster in a reference posture, moved by known rigid
transforms. For a rigid cluster the centre of mass moves with the cluster and the principal axes
rotate with it, so every expectation below is exact up to floating point (1e-9).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import make_transform, transform_points
from skel.mocap.cluster import ClusterFrames, cluster_frames, principal_frame
from skel.mocap.rigid import rigid_poses

TOL = 1e-9


from skel.synth.clusters import limb_cluster, smooth_motion  # noqa: E402


# --- cluster frames -----------------------------------------------------------------------------

def test_rigid_cluster_frames_move_with_the_cluster():
    ref = limb_cluster(1)
    T = smooth_motion(150, ref.mean(axis=0), seed=2)
    xyz = transform_points(T, ref[None])
    base = principal_frame(ref)
    frames = cluster_frames(xyz, reference_axes=base.axes[0])
    R = T[:, :3, :3]
    assert isinstance(frames, ClusterFrames) and frames.valid.all()
    np.testing.assert_allclose(frames.axes, R @ base.axes[0], atol=TOL)
    np.testing.assert_allclose(frames.centre, transform_points(T, base.centre[0][None])[:, 0],
                               atol=1e-9 * 1e3)
    np.testing.assert_allclose(frames.moments, np.broadcast_to(base.moments, (150, 3)),
                               rtol=1e-9)
    # L(i, n) of eq. 2 is constant for a rigid cluster, and G = C + E L
    L = frames.local(xyz)
    np.testing.assert_allclose(L, np.broadcast_to(base.local(ref[None]), L.shape), atol=1e-9)
    G = frames.centre[:, None] + np.einsum("nij,nmj->nmi", frames.axes, L)
    np.testing.assert_allclose(G, xyz, atol=1e-9)
    np.testing.assert_allclose(frames.T_world_cluster(), T @ base.T_world_cluster(), atol=1e-8)
    assert np.all(np.diff(frames.moments, axis=1) > 0)  # ascending


def test_signs_from_the_cluster_shape_are_equivariant_without_reference():
    """Without reference_axes the first frame's signs come from the cluster itself (third moment),
    so a moved cluster gets moved axes even if the trial starts far from the reference."""
    ref = limb_cluster(3)
    R0 = Rotation.from_rotvec([2.0, -1.0, 0.5]).as_matrix()  # ~130 degrees
    T = make_transform(R0, [10.0, 20.0, 30.0])[None]
    frames = cluster_frames(transform_points(T, ref[None]))
    np.testing.assert_allclose(frames.axes[0], R0 @ principal_frame(ref).axes[0], atol=TOL)


def test_signs_continuous_over_720_degrees():
    ref = limb_cluster(4)
    n = 721
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = Rotation.from_rotvec(np.linspace(0, 4 * np.pi, n)[:, None] * axis).as_matrix()
    T = make_transform(R, np.c_[np.linspace(0, 500, n), np.zeros(n), np.zeros(n)])
    base = principal_frame(ref)
    frames = cluster_frames(transform_points(T, ref[None]), reference_axes=base.axes[0])
    assert frames.valid.all()
    np.testing.assert_allclose(frames.axes, R @ base.axes[0], atol=TOL)
    step = np.einsum("nik,nik->nk", frames.axes[1:], frames.axes[:-1])
    assert step.min() > np.cos(np.radians(2.0))  # 1 degree per frame, never a flip
    np.testing.assert_allclose(np.linalg.det(frames.axes), 1.0, atol=1e-12)


def test_reference_axes_choose_the_signs():
    ref = limb_cluster(5)
    base = principal_frame(ref).axes[0]
    flipped = base * [-1, -1, 1]  # a proper rotation too
    frames = cluster_frames(ref[None], reference_axes=flipped)
    np.testing.assert_allclose(frames.axes[0], flipped, atol=TOL)


def test_right_handed_with_noise_and_reflected_input():
    rng = np.random.default_rng(6)
    ref = limb_cluster(6)
    xyz = ref[None] + rng.normal(scale=2.0, size=(200, 8, 3))
    mirrored = xyz * [-1, 1, 1]  # a mirror image of the cluster
    for data in (xyz, mirrored):
        frames = cluster_frames(data)
        np.testing.assert_allclose(np.linalg.det(frames.axes[frames.valid]), 1.0, atol=1e-12)
        E = frames.axes[frames.valid]
        np.testing.assert_allclose(np.swapaxes(E, 1, 2) @ E, np.broadcast_to(np.eye(3), E.shape),
                                   atol=1e-12)


def octahedron(scale=50.0):
    return scale * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.]])


def test_equal_moments_are_flagged_not_guessed():
    R = Rotation.from_rotvec([0.3, 0.2, -0.4]).as_matrix()
    octa = octahedron() @ R.T + 100.0                               # three equal moments
    prism = np.r_[octahedron()[:4], [[0, 0, 80], [0, 0, -80.]]]     # two equal (square + axis)
    line = np.c_[np.linspace(0, 100, 6), np.zeros(6), np.zeros(6)]  # collinear: two equal
    good = limb_cluster(7)[:6]
    frames = cluster_frames(np.stack([octa, prism, line, good]))
    np.testing.assert_array_equal(frames.valid, [False, False, False, True])
    assert np.isnan(frames.axes[:3]).all() and np.isnan(frames.T_world_cluster()[:3]).all()
    assert np.isfinite(frames.T_world_cluster()[3]).all()
    # centre and moments are still reported: they are defined
    np.testing.assert_allclose(frames.centre[0], [100.0, 100.0, 100.0], atol=1e-9)
    np.testing.assert_allclose(frames.moments[0], 4 * 50.0**2, rtol=1e-12)
    # near-equal moments: half extents a, b = a sqrt(1.06), c = a sqrt(2) on the axes give
    # moments 2(b^2 + c^2), 2(a^2 + c^2), 2(a^2 + b^2): a gap of 0.06 a^2 / 7.65 a^2 ~ 2 %
    a2 = 50.0**2
    box = octahedron(1.0) * np.sqrt([a2, a2 * 1.06, a2 * 2.0])
    lam = principal_frame(box, equal_tol=0).moments[0]
    np.testing.assert_allclose(lam, 2 * a2 * np.array([1 + 1.06, 1 + 2, 1.06 + 2]), rtol=1e-12)
    gap = np.min(np.diff(lam)) / lam[2]
    assert 0.01 < gap < 0.05
    assert not cluster_frames(box[None]).valid[0]                 # default 5 %
    assert cluster_frames(box[None], equal_tol=0.01).valid[0]
    with pytest.raises(SkelError, match="undefined"):
        principal_frame(octa)


def test_fewer_than_three_markers_are_flagged():
    ref = limb_cluster(8)
    xyz = np.repeat(ref[None], 4, axis=0)
    xyz[1, 2:] = np.nan   # 2 seen
    xyz[2, :] = np.nan    # none seen
    xyz[3, 3:] = np.nan   # 3 seen: a scalene triangle has distinct moments
    xyz[3, :3] = [[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [10.0, 40.0, 0.0]]
    frames = cluster_frames(xyz)
    np.testing.assert_array_equal(frames.valid, [True, False, False, True])
    assert np.isnan(frames.axes[1]).all() and np.isnan(frames.centre[2]).all()
    np.testing.assert_allclose(frames.centre[1], ref[:2].mean(axis=0), atol=1e-9)
    assert np.isnan(frames.T_world_cluster()[[1, 2]]).all()
    assert np.isnan(frames.local(xyz)[[1, 2]]).all()


def test_unseen_markers_are_ignored():
    ref = limb_cluster(9)
    T = smooth_motion(40, ref.mean(axis=0), seed=9)
    xyz = transform_points(T, ref[None])
    holes = xyz.copy()
    holes[10:20, 3] = np.nan
    holes[15:30, 6, 1] = np.nan  # one NaN coordinate hides the marker
    base = principal_frame(ref).axes[0]
    got = cluster_frames(holes, reference_axes=base)
    subset = [0, 1, 2, 4, 5, 6, 7]
    for n in (12, 17, 25):
        keep = [i for i in range(8) if np.isfinite(holes[n, i]).all()]
        want = cluster_frames(xyz[n:n + 1, keep], reference_axes=got.axes[n])
        np.testing.assert_allclose(got.centre[n], want.centre[0], atol=1e-9)
        np.testing.assert_allclose(got.moments[n], want.moments[0], rtol=1e-9)
        np.testing.assert_allclose(got.axes[n], want.axes[0], atol=TOL)
    # a marker of mass 0 counts as unseen
    m = np.ones(8)
    m[3] = 0.0
    zero = cluster_frames(xyz[:1], masses=m)
    sub = cluster_frames(xyz[:1, subset])
    np.testing.assert_allclose(zero.centre, sub.centre, atol=1e-9)
    np.testing.assert_allclose(zero.moments, sub.moments, rtol=1e-9)
    assert np.isnan(got.local(holes)[12, 3]).all() and np.isfinite(got.local(holes)[12, 2]).all()


def test_masses_weight_like_duplicated_markers():
    """A marker of mass 2 is the same point mass as that marker listed twice."""
    ref = limb_cluster(10)
    T = smooth_motion(30, ref.mean(axis=0), seed=10)
    xyz = transform_points(T, ref[None])
    masses = np.array([1, 2, 1, 3, 1, 1, 2, 1], dtype=float)
    dup = np.repeat(np.arange(8), masses.astype(int))
    base = principal_frame(ref).axes[0]
    a = cluster_frames(xyz, masses=masses, reference_axes=base)
    b = cluster_frames(xyz[:, dup], reference_axes=base)
    np.testing.assert_allclose(a.centre, b.centre, atol=1e-9)
    np.testing.assert_allclose(a.moments, b.moments, rtol=1e-9)
    np.testing.assert_allclose(a.axes, b.axes, atol=TOL)
    # per-frame masses (N, M) are used frame by frame
    per_frame = np.ones((30, 8))
    per_frame[7] = masses
    c = cluster_frames(xyz, masses=per_frame, reference_axes=base)
    np.testing.assert_allclose(c.centre[7], a.centre[7], atol=1e-9)
    np.testing.assert_allclose(c.centre[8], cluster_frames(xyz).centre[8], atol=1e-9)
    # the weighted centre moves towards the heavy markers
    np.testing.assert_allclose(a.centre[0], masses @ xyz[0] / masses.sum(), atol=1e-9)


def test_bad_input_names_the_field():
    ref = limb_cluster(11)
    with pytest.raises(SkelError, match="xyz"):
        cluster_frames(ref)
    with pytest.raises(SkelError, match="masses"):
        cluster_frames(ref[None], masses=np.ones(7))
    with pytest.raises(SkelError, match="masses"):
        cluster_frames(ref[None], masses=-np.ones(8))
    with pytest.raises(SkelError, match="reference_axes"):
        cluster_frames(ref[None], reference_axes=np.eye(2))
    with pytest.raises(SkelError, match="xyz"):
        cluster_frames(np.full((1, 8, 3), np.inf))


# --- rigid baseline -----------------------------------------------------------------------------

def test_rigid_poses_recover_the_motion_exactly():
    ref = limb_cluster(12)
    T = smooth_motion(100, ref.mean(axis=0), seed=12)
    xyz = transform_points(T, ref[None])
    xyz[30:40, 2] = np.nan
    xyz[50, 3:] = np.nan  # 3 markers left: still defined
    xyz[60, 2:] = np.nan  # 2 left: undefined
    T_bone, rms = rigid_poses(xyz, ref)
    T_true = T @ principal_frame(ref).T_world_cluster()[0]
    ok = np.arange(100) != 60
    np.testing.assert_allclose(T_bone[ok], T_true[ok], atol=1e-8)
    assert np.all(rms[ok] < 1e-9)
    assert np.isnan(T_bone[60]).all() and np.isnan(rms[60])


def test_rigid_at_the_reference_posture_is_the_reference_cluster_frame():
    ref = limb_cluster(13)
    T = smooth_motion(20, ref.mean(axis=0), seed=13)
    rng = np.random.default_rng(13)
    xyz = transform_points(T, ref[None]) + rng.normal(scale=1.0, size=(20, 8, 3))
    T_bone, rms = rigid_poses(xyz, xyz[0])
    np.testing.assert_allclose(T_bone[0], principal_frame(xyz[0]).T_world_cluster()[0],
                               atol=1e-9)
    assert rms[0] < 1e-9 and np.all(rms[1:] > 0.1)


def test_rigid_weights_and_validation():
    ref = limb_cluster(14)
    xyz = ref[None].copy()
    xyz[0, 0] += [30.0, 0, 0]  # one marker off
    _, rms_unit = rigid_poses(xyz, ref)
    _, rms_w = rigid_poses(xyz, ref, masses=np.r_[0.0, np.ones(7)])
    assert rms_unit[0] > 1.0 and rms_w[0] < 1e-9
    with pytest.raises(SkelError, match="reference"):
        rigid_poses(xyz, ref[:5])
    with pytest.raises(SkelError, match="reference"):
        rigid_poses(octahedron()[None], octahedron())
