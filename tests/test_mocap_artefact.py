"""The knee-angle-driven artefact model (skel.mocap.artefact; `skel correct --method model`).

Ground truth: a thigh and a shank at an exact hinge knee (the trial of test_mocap_global), with
the thigh cluster displaced rigidly over the bone by a known linear function of knee flexion:
rotation about its centroid and a slide, both in the thigh's anatomical axes. Learning from the
true poses must give back the slopes, and applying the learned model to the markers alone must
give back the bone motion, both to round-off.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_mocap_global import cluster, hinge_trial

from skel.cli import main
from skel.errors import SkelError
from skel.geometry import invert_transform, rotation_angle_deg
from skel.io import write_markers
from skel.io.sta import read_sta_folder
from skel.mocap.artefact import (
    FLEXION_TOL_DEG,
    ArtefactModel,
    TrialSlopes,
    learn,
    learn_from_pins,
    load_model,
    model_poses,
    slopes_from_pins,
)
from skel.mocap.correct import bone_poses
from skel.mocap.global_fit import _Problem, _segment, global_poses
from skel.mocap.joint import calibrate_joint
from skel.mocap.kinematics import axes_matrix, knee_angles
from skel.types import Markers

ROT_PER_DEG = np.array([0.02, -0.08, 0.05])     # deg of cluster rotation per deg of flexion
SLIDE_PER_DEG = np.array([0.05, -0.15, 0.03])   # mm per deg


def artefact_trial(n=200, seed=0):
    """Markers with the flexion-driven thigh artefact, and the true poses."""
    _, xyz_s, T_thigh, T_shank = hinge_trial(n=n, seed=seed)
    rng = np.random.default_rng(seed + 1)
    L = cluster(rng, 8, 70.0, (-330, -170))
    c = L.mean(axis=0)
    flexion = knee_angles(T_thigh, T_shank, "right").flexion
    change = flexion - flexion[0]
    R = Rotation.from_rotvec(change[:, None] * ROT_PER_DEG, degrees=True).as_matrix()
    moved = np.einsum("nij,mj->nmi", R, L - c) + c + (change[:, None] * SLIDE_PER_DEG)[:, None]
    xyz_t = np.einsum("nij,nmj->nmi", T_thigh[:, :3, :3], moved) + T_thigh[:, None, :3, 3]
    return xyz_t, xyz_s, T_thigh, T_shank, change


def motion_error(T_est, T_true):
    """Largest angle (deg) and origin distance (mm) between the motions since frame 0."""
    D_est = T_est @ invert_transform(T_est[0])
    D_true = T_true @ invert_transform(T_true[0])
    angle = rotation_angle_deg(D_est[:, :3, :3], D_true[:, :3, :3])
    origin = D_est[:, :3, :3] @ T_true[0, :3, 3] + D_est[:, :3, 3]
    return float(angle.max()), float(np.linalg.norm(origin - T_true[:, :3, 3], axis=1).max())


def learned(xyz_t, xyz_s, T_thigh, T_shank):
    slopes = slopes_from_pins(xyz_t, xyz_s, T_thigh, T_shank, ref=0, side="right",
                              trial="synthetic", subject="one")
    return slopes, learn([slopes])


def test_the_pins_give_back_the_slopes_of_the_artefact():
    xyz_t, xyz_s, T_thigh, T_shank, change = artefact_trial()
    assert np.ptp(change) > 50          # the knee moves through 60 deg
    slopes, _ = learned(xyz_t, xyz_s, T_thigh, T_shank)
    thigh, shank = slopes["thigh"], slopes["shank"]
    np.testing.assert_allclose(thigh.slope[:3], ROT_PER_DEG, atol=1e-9)
    np.testing.assert_allclose(thigh.slope[3:] * thigh.lever_mm, SLIDE_PER_DEG, atol=1e-9)
    np.testing.assert_allclose(shank.slope, 0, atol=1e-9)   # the shank cluster is fixed
    assert thigh.residual_sd.max() < 1e-9
    assert 100 < thigh.lever_mm < 300                        # the cluster sits 250 mm up


def test_the_learned_model_gives_back_the_bones_from_the_markers_alone():
    xyz_t, xyz_s, T_thigh, T_shank, _ = artefact_trial()
    _, model = learned(xyz_t, xyz_s, T_thigh, T_shank)
    fit = model_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, ref=0, model=model,
                      R_world_anat_thigh=T_thigh[0, :3, :3],
                      R_world_anat_shank=T_shank[0, :3, :3])
    rigid_angle, rigid_mm = motion_error(bone_poses(xyz_t, reference=0), T_thigh)
    assert rigid_angle > 2.0 and rigid_mm > 5.0              # the artefact the rigid fit keeps
    # The iteration stops when flexion moves less than FLEXION_TOL_DEG: the pose is then off
    # by at most the slopes times that (the origin lies within 500 mm of the cluster).
    angle, mm = motion_error(fit.T_world_thigh, T_thigh)
    assert angle < 2 * FLEXION_TOL_DEG * np.linalg.norm(ROT_PER_DEG)
    assert mm < 2 * FLEXION_TOL_DEG * (np.linalg.norm(SLIDE_PER_DEG)
                                       + 500 * np.radians(np.linalg.norm(ROT_PER_DEG)))
    angle, mm = motion_error(fit.T_world_shank, T_shank)
    assert angle < 1e-6 and mm < 1e-6
    assert fit.iterations < 10                               # flexion and poses agree


def test_a_model_of_no_artefact_is_the_rigid_fit():
    xyz_t, xyz_s, *_ = artefact_trial(n=80)
    zero = {s: np.zeros(6) for s in ("thigh", "shank")}
    fit = model_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, ref=0,
                      model=ArtefactModel(zero, zero, zero))
    np.testing.assert_allclose(fit.T_world_thigh, bone_poses(xyz_t, reference=0), atol=1e-9)


def slopes(subject, value, se=0.01, trial=None):
    return {kind: TrialSlopes(trial or subject, subject, kind, np.full(6, value), np.full(6, se),
                              np.full(6, 0.1), 100.0, 60.0, 100) for kind in ("thigh", "shank")}


def test_population_pools_a_subjects_trials_and_shrinks_what_subjects_disagree_on():
    agree = learn([slopes("a", 0.05), slopes("b", 0.05)])
    # No spread (tau = 0): the mean's standard error is 0.01 / sqrt(2), shrinking it by
    # 1 - se^2 / mean^2 = 0.98.
    np.testing.assert_allclose(agree.slope["thigh"], 0.05 * (1 - 0.01 ** 2 / 2 / 0.05 ** 2))
    assert agree.slope_sd["thigh"].max() < 0.01
    # Two subjects with opposite slopes: the mean is noise, and predicts nothing.
    disagree = learn([slopes("a", 0.05), slopes("b", -0.05)])
    np.testing.assert_allclose(disagree.slope["thigh"], 0, atol=1e-12)
    assert disagree.slope_sd["thigh"].min() > 0.04
    # Two trials of one subject are one subject, not two.
    model = learn([slopes("a", 0.05, trial="t1"), slopes("a", 0.05, trial="t2"),
                   slopes("b", -0.05)])
    assert model.provenance["subjects"] == ["a", "b"]
    np.testing.assert_allclose(model.slope["thigh"], 0, atol=1e-12)


def test_model_file_round_trip_and_refusals(tmp_path):
    model = learn([slopes("a", 0.05), slopes("b", 0.04)], {"data": "test"})
    path = tmp_path / "model.json"
    model.save(path)
    back = load_model(path)
    for kind in ("thigh", "shank"):
        np.testing.assert_array_equal(back.slope[kind], model.slope[kind])
        np.testing.assert_array_equal(back.slope_sd[kind], model.slope_sd[kind])
    assert back.provenance["data"] == "test"
    with pytest.raises(SkelError, match="exists"):
        model.save(path)
    text = path.read_text().replace('"slope_per_deg"', '"slope"', 1)
    (tmp_path / "bad.json").write_text(text)
    with pytest.raises(SkelError) as err:
        load_model(tmp_path / "bad.json")
    assert err.value.field == "segments.thigh.slope_per_deg"
    (tmp_path / "other.json").write_text('{"format": "other"}')
    with pytest.raises(SkelError, match="format"):
        load_model(tmp_path / "other.json")


def test_the_packaged_model_says_where_it_was_learned():
    model = load_model()
    assert len(model.provenance["trials"]) >= 7 and len(model.provenance["subjects"]) >= 4
    assert "Cereatti" in model.provenance["data"]


def test_inside_the_global_fit_an_exact_model_holds_and_the_sparsity_is_stated():
    xyz_t, xyz_s, T_thigh, T_shank, _ = artefact_trial(n=120)
    _, model = learned(xyz_t, xyz_s, T_thigh, T_shank)
    options = {"model": model, "ref": 0, "R_world_anat_thigh": T_thigh[0, :3, :3],
               "R_world_anat_shank": T_shank[0, :3, :3]}
    fit = global_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, inner="model",
                       **options)
    # The exact hinge and the model agree, so the knee model has nothing to move: the error is
    # the model's own, bounded by its iteration tolerance (as without the knee model).
    angle, mm = motion_error(fit.T_world_thigh, T_thigh)
    assert angle < 2 * FLEXION_TOL_DEG * np.linalg.norm(ROT_PER_DEG)
    assert mm < 2 * FLEXION_TOL_DEG * (np.linalg.norm(SLIDE_PER_DEG)
                                       + 500 * np.radians(np.linalg.norm(ROT_PER_DEG)))
    # The prior's rows depend on each segment's own unknowns only.
    few = np.linspace(0, 119, 5).astype(int)      # five frames that span the flexion
    own = model_poses(xyz_t[few], xyz_s[few], reference_thigh=0, reference_shank=0, **options)
    segs = []
    for kind, x, T in (("thigh", xyz_t[few], own.T_world_thigh),
                       ("shank", xyz_s[few], own.T_world_shank)):
        seg = _segment(x, T, x[0], T[0], 10.0, 0.07, virtual=True)
        seg["prior_sd"] = np.full((5, 6), 0.1)
        seg["prior_axes"] = own.R_world_anat[kind]
        segs.append(seg)
    problem = _Problem(segs, calibrate_joint(own.T_world_thigh, own.T_world_shank), "hinge",
                       5.0, 0.087)
    x0 = np.random.default_rng(0).normal(scale=0.01, size=60)
    r0 = problem.residuals(x0)
    dense = np.stack([(problem.residuals(x0 + 1e-6 * e) - r0) / 1e-6 for e in np.eye(60)], 1)
    assert dense.shape[0] == problem.sparsity().shape[0]
    assert not np.any(np.abs(dense[~problem.sparsity().toarray()]) > 1e-9)


def test_cli_model_alone_and_inside_global(tmp_path):
    xyz_t, xyz_s, T_thigh, T_shank, _ = artefact_trial(n=120)
    _, model = learned(xyz_t, xyz_s, T_thigh, T_shank)
    model.save(tmp_path / "model.json")
    names = [f"t{i}" for i in range(8)] + [f"s{i}" for i in range(6)]
    path = tmp_path / "trial.trc"
    write_markers(path, Markers(names, np.arange(120) / 100.0,
                                np.concatenate([xyz_t, xyz_s], axis=1)))
    segs = ["--segment", "thigh=" + ",".join(names[:8]), "--segment",
            "shank=" + ",".join(names[8:])]
    for method in (["--method", "model"], ["--method", "global", "--inner", "model"]):
        out = tmp_path / f"{method[1]}.npz"
        assert main(["correct", str(path), *segs, *method, "--artefact-model",
                     str(tmp_path / "model.json"), "--out", str(out)]) == 0
        with np.load(out, allow_pickle=False) as data:
            assert str(data["method"]) == method[1]
            T = data["T_world_thigh"]
            assert np.isfinite(data["knee_flexion_deg"]).all()
    # The command's anatomical axes are the lab's at the reference (x,z,-y by default).
    R = axes_matrix("x,z,-y")
    direct = model_poses(xyz_t, xyz_s, reference_thigh=0, reference_shank=0, ref=0, model=model,
                         R_world_anat_thigh=R, R_world_anat_shank=R)
    with np.load(tmp_path / "model.npz", allow_pickle=False) as data:
        np.testing.assert_allclose(data["T_world_thigh"], direct.T_world_thigh, atol=1e-6)
        assert data["forced_thigh_deg"].max() > 1.0     # what the model took off
    assert T.shape == (120, 4, 4)


def test_cli_model_needs_a_shank_and_a_reference_frame(tmp_path, capsys):
    xyz_t, xyz_s, *_ = artefact_trial(n=60)
    names = [f"t{i}" for i in range(8)] + [f"s{i}" for i in range(6)]
    path = tmp_path / "trial.trc"
    write_markers(path, Markers(names, np.arange(60) / 100.0,
                                np.concatenate([xyz_t, xyz_s], axis=1)))
    assert main(["correct", str(path), "--segment", "thigh=" + ",".join(names[:8]),
                 "--method", "model", "--out", str(tmp_path / "p.npz")]) == 2
    assert "thigh and a shank together" in capsys.readouterr().err
    static = tmp_path / "static.trc"
    write_markers(static, Markers(names, np.arange(3) / 100.0,
                                  np.concatenate([xyz_t, xyz_s], axis=1)[:3]))
    assert main(["correct", str(path), "--segment", "thigh=" + ",".join(names[:8]),
                 "--segment", "shank=" + ",".join(names[8:]), "--method", "model",
                 "--reference", str(static), "--out", str(tmp_path / "p.npz")]) == 2
    assert "--reference" in capsys.readouterr().err


@pytest.mark.data
def test_the_packaged_model_is_what_the_pins_give(data_dir):
    """core/mocap/artefact_model.json is reproduced from ../shared/data/sta_isb by the same steps
    as bench/learn_artefact_model.py: its figures come from the pins and nothing else."""
    again = learn_from_pins(read_sta_folder(data_dir / "sta_isb"))
    packaged = load_model()
    assert again.provenance["trials"] == packaged.provenance["trials"]
    for kind in ("thigh", "shank"):
        np.testing.assert_allclose(again.slope[kind], packaged.slope[kind], rtol=1e-9,
                                   atol=1e-15)
        np.testing.assert_allclose(again.slope_sd[kind], packaged.slope_sd[kind], rtol=1e-9)


def test_a_left_leg_is_learned_as_the_mirror_image_of_a_right_one():
    xyz_t, xyz_s, T_thigh, T_shank, _ = artefact_trial()
    # The trial's lateral (anatomical z, right) axis is the lab's -y: mirror the lab y -> -y.
    M = np.diag([1.0, -1.0, 1.0])
    S = np.diag([1.0, 1.0, -1.0])      # the left leg's ISB z points to the subject's right
    def mirror(T):
        out = T.copy()
        out[:, :3, :3] = M @ T[:, :3, :3] @ S
        out[:, :3, 3] = T[:, :3, 3] @ M
        return out
    right = slopes_from_pins(xyz_t, xyz_s, T_thigh, T_shank, ref=0, side="right")
    left = slopes_from_pins(xyz_t @ M, xyz_s @ M, mirror(T_thigh), mirror(T_shank), ref=0,
                            side="left")
    for kind in ("thigh", "shank"):
        np.testing.assert_allclose(left[kind].slope, right[kind].slope, atol=1e-9)
    # ... and the model learned on the right leg corrects the left one.
    model = learn([right])
    R = {k: mirror(T)[0, :3, :3] for k, T in (("thigh", T_thigh), ("shank", T_shank))}
    fit = model_poses(xyz_t @ M, xyz_s @ M, reference_thigh=0, reference_shank=0, ref=0,
                      model=model, side="left", R_world_anat_thigh=R["thigh"],
                      R_world_anat_shank=R["shank"])
    angle, _ = motion_error(fit.T_world_thigh, mirror(T_thigh))
    assert angle < 2 * FLEXION_TOL_DEG * np.linalg.norm(ROT_PER_DEG)


def write_isb(path, trials):
    """An ISB STA file (Cereatti et al. 2017) of ``{"subj01": {"trial01": (xyz_t, xyz_s, T_t,
    T_s)}}``: each segment's pose row-major and its markers in its anatomical frame."""
    from scipy.io import savemat

    top = {"info": {"sampling_frequency": "100 Hz"}}
    for subject, by_trial in trials.items():
        top[subject] = {}
        for trial, (xyz_t, xyz_s, T_t, T_s) in by_trial.items():
            segs = {}
            for name, xyz, T in (("R_thigh", xyz_t, T_t), ("R_shank", xyz_s, T_s)):
                local = np.einsum("nji,nmj->nmi", T[:, :3, :3], xyz - T[:, None, :3, 3])
                segs[name] = {"gRa": T[:, :3, :3].reshape(-1, 9), "gta": T[:, :3, 3],
                              "mrk": {f"M{i + 1:02d}": local[:, i] for i in range(xyz.shape[1])}}
            top[subject][trial] = segs
    savemat(path, {f"dataSample_{path.stem}": top})


def test_isb_files_read_back_and_skel_learn_artefact_learns_from_them(tmp_path, capsys):
    xyz_t, xyz_s, T_thigh, T_shank, _ = artefact_trial(n=150)
    write_isb(tmp_path / "LAB_task.mat", {"subj01": {"trial01": (xyz_t, xyz_s, T_thigh,
                                                                  T_shank)}})
    segments = read_sta_folder(tmp_path)
    assert [s.name for s in segments] == ["R_thigh", "R_shank"]
    thigh = segments[0]
    assert thigh.trial == "LAB_task/subj01/trial01" and thigh.subject == "LAB/subj01"
    assert thigh.rate_hz == 100.0 and thigh.side == "right"
    np.testing.assert_allclose(thigh.xyz, xyz_t, atol=1e-9)
    np.testing.assert_allclose(thigh.T_world_anat, T_thigh, atol=1e-12)
    out = tmp_path / "model.json"
    assert main(["learn-artefact", str(tmp_path), "--out", str(out)]) == 0
    assert "1 trials of 1 subjects" in capsys.readouterr().out
    model = load_model(out)
    np.testing.assert_allclose(model.slope["thigh"][:3], ROT_PER_DEG, atol=1e-6)
    assert main(["learn-artefact", str(tmp_path), "--out", str(out)]) == 2   # kept
    assert "exists" in capsys.readouterr().err
    (tmp_path / "broken.mat").write_bytes(b"MATLAB 5.0 MAT-file, truncated")
    assert main(["learn-artefact", str(tmp_path / "broken.mat"), "--out",
                 str(tmp_path / "m2.json")]) == 2
    assert "broken.mat" in capsys.readouterr().err and not (tmp_path / "m2.json").exists()
