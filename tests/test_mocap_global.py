"""Thigh and shank together with a knee model (skel.mocap.global_fit, `skel correct --method
global`).

Ground truth: a thigh moved smoothly and a shank hanging from it at an exact hinge knee; marker
clusters on both. The artefact is the one a single cluster cannot see: the whole thigh cluster
slides along the bone and twists about it, rigidly, at a rhythm unrelated to the knee flexion.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.cli import main
from skel.errors import SkelError
from skel.geometry import invert_transform, make_transform, rotation_angle_deg
from skel.io import write_markers
from skel.mocap.correct import bone_poses
from skel.mocap.global_fit import (
    SIGMA_KNEE_MM,
    SIGMA_MM,
    global_poses,
    jacobian_sparsity,
)
from skel.synth.clusters import smooth_motion
from skel.types import Markers

KNEE_IN_THIGH = np.array([0.0, -420.0, 0.0])   # mm; the shank frame's origin is the knee


def cluster(rng, n, radius, y_range):
    angle = rng.uniform(-1.2, 1.2, n)
    return np.c_[radius * np.sin(angle) + rng.uniform(-5, 5, n), rng.uniform(*y_range, n),
                 radius * np.cos(angle)]


def hinge_trial(n=300, seed=0, slide_mm=0.0, twist_deg=0.0):
    """Markers and true poses; the thigh cluster slides ``slide_mm`` along the femur and twists
    ``twist_deg`` about it (both zero at frame 0, the reference)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)
    T_thigh = smooth_motion(n, [0.0, 0.0, 900.0], seed=seed) @ make_transform(
        np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), [0.0, 0.0, 900.0])
    flexion = np.radians(60) * (1 - np.cos(2 * np.pi * t)) / 2
    R_rel = Rotation.from_rotvec(-flexion[:, None] * [0, 0, 1.0]).as_matrix()
    T_shank = T_thigh @ make_transform(R_rel, KNEE_IN_THIGH)
    L_thigh = cluster(rng, 8, 70.0, (-330, -170))
    L_shank = cluster(rng, 6, 50.0, (-300, -100))
    centre = L_thigh.mean(axis=0)
    slide = slide_mm * np.sin(2 * np.pi * 3 * t)
    twist = np.radians(twist_deg) * np.sin(2 * np.pi * 2 * t)
    S = make_transform(Rotation.from_rotvec(twist[:, None] * [0, 1.0, 0]).as_matrix(),
                       np.c_[0 * t, slide, 0 * t])
    moved = np.einsum("nij,mj->nmi", S[:, :3, :3], L_thigh - centre) + centre \
        + S[:, None, :3, 3]
    xyz_thigh = np.einsum("nij,nmj->nmi", T_thigh[:, :3, :3], moved) + T_thigh[:, None, :3, 3]
    xyz_shank = np.einsum("nij,mj->nmi", T_shank[:, :3, :3], L_shank) + T_shank[:, None, :3, 3]
    return xyz_thigh, xyz_shank, T_thigh, T_shank


def errors(T, T_true):
    """Orientation (deg) and origin (mm) error of the motion relative to frame 0, mean."""
    D, D_true = T @ invert_transform(T[0]), T_true @ invert_transform(T_true[0])
    origin = D[:, :3, :3] @ T_true[0, :3, 3] + D[:, :3, 3]
    return (rotation_angle_deg(D[:, :3, :3], D_true[:, :3, :3]).mean(),
            np.linalg.norm(origin - T_true[:, :3, 3], axis=1).mean())


@pytest.mark.parametrize("joint", ["hinge", "spherical"])
@pytest.mark.parametrize("inner", ["rigid", "pct"])
def test_without_artefact_the_joint_model_changes_nothing(joint, inner):
    xyz_t, xyz_s, T_t, T_s = hinge_trial()
    fit = global_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, joint=joint,
                       inner=inner)
    for T, T_true in ((fit.T_world_thigh, T_t), (fit.T_world_shank, T_s)):
        angle, origin = errors(T, T_true)
        assert angle < 1e-5 and origin < 1e-4
    assert np.nanmax(fit.forced_deg["thigh"]) < 1e-5 and np.nanmax(fit.knee_gap_mm["global"]) \
        < 1e-4
    assert fit.calibration.axis_rms_deg < 1e-4


def test_a_whole_cluster_slide_is_undone_by_the_knee():
    xyz_t, xyz_s, T_t, T_s = hinge_trial(slide_mm=12.0, twist_deg=4.0)
    rigid = [bone_poses(x, reference=0) for x in (xyz_t, xyz_s)]
    fit = global_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, joint="hinge")
    rigid_angle, rigid_origin = errors(rigid[0], T_t)
    angle, origin = errors(fit.T_world_thigh, T_t)
    # The knee gap is shared by inverse variance: the thigh takes sigma_t^2 / (sigma_t^2 +
    # sigma_s^2 + sigma_knee^2) = 2/3 of it, so about a third of the slide is left.
    share = SIGMA_MM["thigh"] ** 2 / (SIGMA_MM["thigh"] ** 2 + SIGMA_MM["shank"] ** 2
                                      + SIGMA_KNEE_MM ** 2)
    assert origin < (1 - share) * rigid_origin + 1.0
    assert angle < 0.9 * rigid_angle       # the hinge sees part of the twist
    # ... and the clean shank pays little for it.
    shank_angle, shank_origin = errors(fit.T_world_shank, T_s)
    assert shank_angle < 0.5 and shank_origin < 0.5 * rigid_origin
    assert np.mean(fit.knee_gap_mm["global"]) < 0.5 * np.mean(fit.knee_gap_mm["own"])
    assert np.mean(fit.forced_mm["thigh"]) > np.mean(fit.forced_mm["shank"])


def test_jacobian_is_block_diagonal_so_the_work_grows_linearly_with_frames():
    one = jacobian_sparsity(1, 8, 6, "hinge")
    many = jacobian_sparsity(50, 8, 6, "hinge")
    assert many.shape == (50 * one.shape[0], 50 * 12)
    assert many.nnz == 50 * one.nnz
    rows, cols = many.nonzero()
    assert np.all(rows // one.shape[0] == cols // 12)
    # Marker rows of the thigh never touch the shank's unknowns.
    block = one.toarray()
    assert not block[:24, 6:].any() and not block[24:42, :6].any()
    assert jacobian_sparsity(1, 8, 6, "spherical").shape[0] == one.shape[0] - 3


def test_the_stated_sparsity_holds_for_the_real_residuals():
    from skel.mocap.global_fit import _Problem, _segment
    from skel.mocap.joint import calibrate_joint

    xyz_t, xyz_s, _, _ = hinge_trial(n=5, slide_mm=5.0)
    xyz_t, xyz_s = xyz_t[:5], xyz_s[:5]
    own = [bone_poses(x, reference=0) for x in (xyz_t, xyz_s)]
    segs = [_segment(x, T, x[0], T[0], 10.0, 0.07, virtual=False) for x, T in
            zip((xyz_t, xyz_s), own)]
    cal = calibrate_joint(*own)
    problem = _Problem(segs, cal, "hinge", 5.0, 0.087)
    x0 = np.random.default_rng(0).normal(scale=0.01, size=60)
    r0 = problem.residuals(x0)
    dense = np.stack([(problem.residuals(x0 + 1e-6 * e) - r0) / 1e-6 for e in np.eye(60)], 1)
    pattern = problem.sparsity().toarray()
    assert not np.any(np.abs(dense[~pattern]) > 1e-9)


def test_cli_global_writes_both_bones_knee_translations_and_what_was_forced(tmp_path):
    xyz_t, xyz_s, _, _ = hinge_trial(n=120, slide_mm=8.0)
    names = [f"t{i}" for i in range(8)] + [f"s{i}" for i in range(6)]
    path = tmp_path / "trial.trc"
    write_markers(path, Markers(names, np.arange(120) / 100.0, np.concatenate([xyz_t, xyz_s],
                                                                             axis=1)))
    out = tmp_path / "poses.npz"
    assert main(["correct", str(path), "--segment", "thigh=" + ",".join(names[:8]),
                 "--segment", "shank=" + ",".join(names[8:]), "--method", "global",
                 "--joint", "hinge", "--out", str(out), "--out",
                 str(tmp_path / "poses.csv")]) == 0
    with np.load(out, allow_pickle=False) as data:
        assert str(data["method"]) == "global"
        assert data["T_world_thigh"].shape == (120, 4, 4)
        assert np.isfinite(data["knee_anterior_drawer_mm"]).all()
        assert data["forced_thigh_mm"].max() > 1.0
        # the knee centre carried by each bone: the translations are small at an exact hinge
        assert np.abs(data["knee_distraction_mm"]).max() < 8.0
    header = (tmp_path / "poses.csv").read_text().splitlines()[0]
    assert "forced_thigh_deg" in header and "knee_medial_shift_mm" in header


def test_cli_global_without_a_shank_says_what_it_needs(tmp_path, capsys):
    xyz_t, _, _, _ = hinge_trial(n=50)
    path = tmp_path / "t.trc"
    names = [f"t{i}" for i in range(8)]
    write_markers(path, Markers(names, np.arange(50) / 100.0, xyz_t))
    assert main(["correct", str(path), "--segment", "thigh=" + ",".join(names), "--method",
                 "global", "--out", str(tmp_path / "p.npz")]) == 2
    assert "thigh and a shank together" in capsys.readouterr().err


def test_bad_input_is_refused_with_the_field_named():
    xyz_t, xyz_s, _, _ = hinge_trial(n=60)
    with pytest.raises(SkelError, match="method.*global_poses"):
        bone_poses(xyz_t, reference=0, method="global")
    with pytest.raises(SkelError, match="joint.*hinge, spherical"):
        global_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, joint="ball")
    with pytest.raises(SkelError, match="inner"):
        global_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, inner="global")
    with pytest.raises(SkelError, match="sigma_knee_mm.*positive"):
        global_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, sigma_knee_mm=0)
    with pytest.raises(SkelError, match="xyz_shank.*same frames"):
        global_poses(xyz_t, xyz_s[:-1], reference_thigh=0, reference_shank=0)
    with pytest.raises(SkelError, match="xyz_thigh.*\\(N, M, 3\\)"):
        global_poses(xyz_t[0], xyz_s, reference_thigh=0, reference_shank=0)


def test_unknown_frames_keep_their_own_poses_and_the_rest_is_fitted():
    xyz_t, xyz_s, _, _ = hinge_trial(n=150, slide_mm=10.0)
    xyz_s = xyz_s.copy()
    xyz_s[40:45] = np.nan            # the shank is lost for 5 frames
    fit = global_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0)
    assert np.isnan(fit.T_world_shank[40:45]).all()
    np.testing.assert_allclose(fit.T_world_thigh[40:45], fit.own["thigh"][40:45])
    assert np.isnan(fit.forced_deg["thigh"][40:45]).all()
    assert np.isfinite(fit.T_world_thigh).all()
