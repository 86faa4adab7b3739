"""The point cluster technique, plain and with mass redistribution (Andriacchi et al. 1998).

Ground truth: a thigh-like cluster of 8 markers moved by known smooth bone motion; the bone frame
is the unit-mass cluster frame of the reference posture. Without artefact every estimate must be
exact; with one marker sliding over the bone, mass redistribution must discount that marker.
"""

from __future__ import annotations


import numpy as np
import pytest

from skel.errors import SkelError
from skel.geometry import rotation_angle_deg, transform_points
from skel.mocap.cluster import cluster_frames, principal_frame
from skel.mocap.pct import pct_poses
from skel.mocap.rigid import rigid_poses



from skel.synth.clusters import limb_cluster, smooth_motion



def trial(seed: int, n_frames: int = 200, slide: float = 0.0, noise: float = 0.0):
    """Markers, reference posture, true bone poses and the sliding marker's index.

    Marker j slides ``slide`` mm over the bone along a random direction, growing linearly from
    0 at the first frame (the reference posture) to ``slide`` at the last.
    """
    rng = np.random.default_rng(seed)
    ref = limb_cluster(seed)
    T_motion = smooth_motion(n_frames, ref.mean(axis=0), seed=seed)
    T_true = T_motion @ principal_frame(ref).T_world_cluster()[0]
    j = int(rng.integers(ref.shape[0]))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    on_bone = np.repeat(ref[None], n_frames, axis=0)
    on_bone[:, j] += slide * np.linspace(0, 1, n_frames)[:, None] * direction
    xyz = transform_points(T_motion, on_bone) + rng.normal(scale=noise, size=on_bone.shape)
    return xyz, ref, T_true, j


def orientation_error(T, T_true):
    return rotation_angle_deg(T[:, :3, :3], T_true[:, :3, :3])


@pytest.mark.parametrize("redistribute", [False, True])
def test_rigid_motion_is_recovered_exactly(redistribute):
    xyz, ref, T_true, _ = trial(0)
    xyz[40:60, 5] = np.nan  # a gap: the seen subset's own cluster frame is used there
    T, masses, info = pct_poses(xyz, ref, redistribute=redistribute)
    assert info["valid"].all() and not info["fallback"].any()
    np.testing.assert_allclose(T, T_true, atol=1e-8)
    np.testing.assert_allclose(masses[~np.isnan(xyz[..., 0])], 1.0, atol=1e-9)
    np.testing.assert_array_equal(masses[40:60, 5], 0.0)
    assert np.nanmax(info["moment_change"]) < 1e-9


def test_unseen_reference_marker_and_undefined_frames():
    xyz, ref, _, _ = trial(6)
    ref_gap = ref.copy()
    ref_gap[2] = np.nan  # never used: the bone frame is that of the 7 others
    T_true = rigid_poses(xyz[:, [0, 1, 3, 4, 5, 6, 7]], ref_gap[[0, 1, 3, 4, 5, 6, 7]])[0]
    xyz[10, 3:] = np.nan  # 2 usable markers left (marker 2 does not count)
    for redistribute in (False, True):
        T, masses, info = pct_poses(xyz, ref_gap, redistribute=redistribute)
        ok = np.arange(len(xyz)) != 10
        np.testing.assert_allclose(T[ok], T_true[ok], atol=1e-8)
        assert np.isnan(T[10]).all() and np.isnan(masses[10]).all() and not info["valid"][10]
        np.testing.assert_array_equal(masses[ok, 2], 0.0)


def test_plain_pct_is_the_cluster_frame_and_equals_it_at_the_reference():
    xyz, ref, _, _ = trial(1, slide=15.0, noise=0.5)
    xyz[0] = ref  # frame 0 is the reference posture
    T, masses, _ = pct_poses(xyz, ref, redistribute=False)
    cf = cluster_frames(xyz, reference_axes=principal_frame(ref).axes[0])
    np.testing.assert_allclose(T, cf.T_world_cluster(), atol=1e-8)
    np.testing.assert_allclose(T[0], principal_frame(ref).T_world_cluster()[0], atol=1e-9)
    np.testing.assert_array_equal(masses, 1.0)


# Measured on this generator (8 markers, 15 mm slide, reference moments >= 15 % apart), the mean
# orientation error of PCT with redistribution over that of unit-mass PCT is, for seeds 0-7:
# 0.29 0.37 0.25 0.70 0.25 0.30 0.30 0.65 (mean 0.39); the centre error ratio is 0.21-0.69. Over
# 30 seeds: median 0.33, mean 0.44, max 1.10 -- the weak cases are slide directions that barely
# change the principal moments (a moment-based cost cannot see them) and one where the other
# markers' masses absorbed the moment change. The thresholds (every seed <= 0.8, mean <= 0.5,
# centre <= 0.75) sit above those measured values; the seeds are fixed, so the test is
# deterministic.
SEEDS = range(8)


def test_mass_redistribution_discounts_a_sliding_marker():
    ratios, pos_ratios = [], []
    for seed in SEEDS:
        xyz, ref, T_true, j = trial(seed, slide=15.0)
        T_unit, _, _ = pct_poses(xyz, ref, redistribute=False)
        T_mass, masses, info = pct_poses(xyz, ref, redistribute=True)
        err_unit = orientation_error(T_unit, T_true).mean()
        err_mass = orientation_error(T_mass, T_true).mean()
        ratios.append(err_mass / err_unit)
        pos_unit = np.linalg.norm(T_unit[:, :3, 3] - T_true[:, :3, 3], axis=1).mean()
        pos_mass = np.linalg.norm(T_mass[:, :3, 3] - T_true[:, :3, 3], axis=1).mean()
        pos_ratios.append(pos_mass / pos_unit)
        # the sliding marker ends with the smallest mass, and the moments change far less
        assert np.argmin(masses[-1]) == j and masses[-1, j] <= 0.5, (seed, masses[-1])
        assert np.nanmean(info["moment_change"]) < 0.7 * np.nanmean(info["moment_change_unit"])
        assert ratios[-1] <= 0.8, (seed, ratios[-1])
    assert np.mean(ratios) <= 0.5, ratios
    # the centre of mass moves by m_j / sum(m) of the slide: 1/8 with unit masses
    assert np.max(pos_ratios) <= 0.75, pos_ratios


def test_masses_within_bounds_and_summing_to_the_seen_total():
    xyz, ref, _, _ = trial(2, slide=20.0, noise=0.3)
    xyz[50:80, 1] = np.nan
    xyz[90, 3:] = np.nan  # 3 seen
    xyz[91, 2:] = np.nan  # 2 seen: undefined
    for bounds in [(0.2, 3.0), (0.5, 1.5)]:
        T, masses, info = pct_poses(xyz, ref, redistribute=True, bounds=bounds)
        ok = info["valid"]
        assert not ok[91] and np.isnan(T[91]).all() and np.isnan(masses[91]).all()
        assert ok.sum() >= 190
        seen = np.isfinite(xyz).all(axis=-1)
        m = masses[ok]
        s = seen[ok]
        np.testing.assert_array_equal(m[~s], 0.0)
        assert m[s].min() >= bounds[0] - 1e-12 and m[s].max() <= bounds[1] + 1e-12
        np.testing.assert_allclose(m.sum(axis=1), s.sum(axis=1), rtol=0, atol=1e-9)
        R = T[ok, :3, :3]
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
        assert np.nanmax(info["angle_to_rigid_deg"]) < 10.0


def test_pct_and_rigid_agree_without_artefact_with_noise_free_reference_frame():
    xyz, ref, T_true, _ = trial(4)
    T_rigid, _ = rigid_poses(xyz, ref)
    T_pct, _, _ = pct_poses(xyz, ref, redistribute=True)
    np.testing.assert_allclose(T_pct, T_rigid, atol=1e-8)
    np.testing.assert_allclose(T_rigid, T_true, atol=1e-8)


def test_bad_arguments():
    xyz, ref, _, _ = trial(5, n_frames=5)
    with pytest.raises(SkelError, match="bounds"):
        pct_poses(xyz, ref, redistribute=True, bounds=(1.2, 3.0))
    with pytest.raises(SkelError, match="bounds"):
        pct_poses(xyz, ref, redistribute=True, bounds=(0.2, 0.9))
    with pytest.raises(SkelError, match="reference"):
        pct_poses(xyz, ref[:4], redistribute=True)
    with pytest.raises(SkelError, match="regularisation"):
        pct_poses(xyz, ref, redistribute=True, regularisation=-1.0)
