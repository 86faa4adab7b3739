"""Anatomical frames and the Table 1 chain of skel.mocap (anatomy.py, chain.py)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import invert_transform, make_transform, transform_points
from skel.io import read_mri_markers_csv
from skel.mocap.anatomy import femur_frame, tibia_frame
from skel.mocap.chain import build_segment_chain
from skel.synth.markers import THIGH_LENGTH_MM, gait
from skel.types import LINKS, Markers, SegmentChain


def random_pose(rng, spread=500.0):
    return make_transform(Rotation.random(random_state=rng).as_matrix(),
                          rng.uniform(-spread, spread, 3))


def assert_rigid(T, atol=1e-9):
    good = ~np.isnan(T).any(axis=(-2, -1))
    R = T[good][:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)
    np.testing.assert_array_equal(T[good][:, 3], np.broadcast_to([0, 0, 0, 1.0], (good.sum(), 4)))


def principal_frame(points):
    """A cluster frame (centre of mass, principal axes) with signs fixed by the shape itself.

    A stand-in for the cluster-frame code of skel.mocap: any frame rigidly tied to the markers
    will do for the chain.
    """
    points = np.asarray(points, dtype=float)
    c = points.mean(axis=-2)
    d = points - c[..., None, :]
    _, v = np.linalg.eigh(np.einsum("...mi,...mj->...ij", d, d))
    v = v[..., ::-1].copy()  # largest spread first
    skew = np.einsum("...mi,...ik->...mk", d, v) ** 3
    v *= np.where(skew.sum(axis=-2) < 0, -1.0, 1.0)[..., None, :]
    v[..., 2] = np.cross(v[..., 0], v[..., 1])
    return make_transform(v, c)


# -- anatomy --------------------------------------------------------------------------------------

@pytest.mark.parametrize("side, lateral", [("right", 1.0), ("left", -1.0)])
def test_femur_frame_has_isb_axes_for_both_legs(side, lateral):
    # A femur standing in a frame with x anterior, y up, z to the subject's right.
    hip = np.array([0.0, 420.0, -5.0 * lateral])
    medial = np.array([0.0, 0.0, -40.0 * lateral])
    lat = np.array([0.0, 0.0, 40.0 * lateral])
    T = femur_frame(hip, medial, lat, side=side)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=0.02)  # hip slightly off-axis
    np.testing.assert_allclose(T[:3, 3], 0.0, atol=1e-12)          # knee centre
    np.testing.assert_allclose(T[:3, 1], (hip - 0) / np.linalg.norm(hip), atol=1e-12)
    assert_rigid(T[None])
    np.testing.assert_allclose(femur_frame(hip, medial, lat, side=side, origin="hip")[:3, 3],
                               hip)
    # a rigid motion of the landmarks moves the frame with them
    rng = np.random.default_rng(0)
    M = random_pose(rng)
    moved = femur_frame(*(M[:3, :3] @ p + M[:3, 3] for p in (hip, medial, lat)), side=side)
    np.testing.assert_allclose(moved, M @ T, atol=1e-9)


@pytest.mark.parametrize("side, lateral", [("right", 1.0), ("left", -1.0)])
@pytest.mark.parametrize("mediolateral", ["condyles", "malleoli"])
def test_tibia_frame_has_isb_axes_for_both_legs(side, lateral, mediolateral):
    mm, lm = np.array([0.0, -380.0, -35.0 * lateral]), np.array([-10.0, -390.0, 35.0 * lateral])
    mc, lc = np.array([0.0, 0.0, -38.0 * lateral]), np.array([0.0, 0.0, 38.0 * lateral])
    T = tibia_frame(mm, lm, mc, lc, side=side, mediolateral=mediolateral)
    assert_rigid(T[None])
    assert T[0, 0] > 0.95 and T[1, 1] > 0.95 and T[2, 2] > 0.95
    np.testing.assert_allclose(T[:3, 3], 0.0, atol=1e-12)
    if mediolateral == "malleoli":
        np.testing.assert_allclose(T[:3, 2], lateral * (lm - mm) / np.linalg.norm(lm - mm),
                                   atol=1e-12)
    else:
        y = (0.5 * (mc + lc) - 0.5 * (mm + lm))
        np.testing.assert_allclose(T[:3, 1], y / np.linalg.norm(y), atol=1e-12)
    ankle = tibia_frame(mm, lm, mc, lc, side=side, origin="ankle")
    np.testing.assert_allclose(ankle[:3, 3], 0.5 * (mm + lm))


def test_frames_are_vectorised_and_nan_landmarks_give_nan_frames():
    rng = np.random.default_rng(1)
    M = np.stack([random_pose(rng) for _ in range(5)])
    hip, me, le = ([0, 420, 0], [0, 0, -40], [0, 0, 40])
    pts = [transform_points(M, np.asarray(p, float)[None])[:, 0] for p in (hip, me, le)]
    pts[0][3] = np.nan
    T = femur_frame(*pts, side="right")
    assert T.shape == (5, 4, 4) and np.isnan(T[3]).all()
    np.testing.assert_allclose(np.delete(T, 3, 0), np.delete(M, 3, 0), atol=1e-9)


def test_collinear_or_coincident_landmarks_raise():
    with pytest.raises(SkelError, match="collinear"):
        femur_frame([0, 420, 0], [0, -10, 0], [0, 10, 0], side="right")
    with pytest.raises(SkelError, match="coincide"):
        femur_frame([0, 420, 0], [0, 0, 40], [0, 0, 40], side="right")
    with pytest.raises(SkelError, match="coincide"):
        tibia_frame([0, 0, 0], [0, 0, 0], [0, 0, -40], [0, 0, 40], side="left")
    with pytest.raises(SkelError, match=r"frame 2"):
        hip = np.tile([0.0, 420.0, 0.0], (4, 1))
        me, le = np.tile([0.0, 0, -40], (4, 1)), np.tile([0.0, 0, 40], (4, 1))
        hip[2] = [0.0, 0.0, 100.0]  # on the epicondylar line
        femur_frame(hip, me, le, side="right")
    with pytest.raises(SkelError, match="side"):
        femur_frame([0, 420, 0], [0, 0, -40], [0, 0, 40], side="up")


# -- the MRI marker file --------------------------------------------------------------------------

def test_read_mri_markers_csv(tmp_path):
    path = tmp_path / "markers.csv"
    path.write_text("# gadolinium marker centres, scanner RAS\nname, x, y, z\n"
                    "thigh_1, 1.5, -2, 3e1\n\nthigh_2,4,5,6\n")
    points = read_mri_markers_csv(path)
    assert list(points) == ["thigh_1", "thigh_2"]
    np.testing.assert_allclose(points["thigh_1"], [1.5, -2.0, 30.0])


@pytest.mark.parametrize("text, message, line", [
    ("name,x,y\nm,1,2\n", "header", "line 1"),
    ("name,x,y,z\nm,1,2\n", "4 fields", "line 2"),
    ("name,x,y,z\nm,1,2,3\nm,4,5,6\n", "twice", "line 3"),
    ("name,x,y,z\nm,1,two,3\n", "numbers", "line 2"),
    ("name,x,y,z\nm,1,nan,3\n", "finite", "line 2"),
    ("name,x,y,z\n,1,2,3\n", "name", "line 2"),
    ("name,x,y,z\n", "no markers", None),
    ("", "empty", None),
])
def test_bad_mri_marker_files_name_the_file_and_line(tmp_path, text, message, line):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(SkelError, match=message) as info:
        read_mri_markers_csv(path)
    assert info.value.source == str(path) and str(path) in str(info.value)
    if line:
        assert info.value.field == line and line in str(info.value)


def test_a_missing_mri_marker_file_is_named(tmp_path):
    with pytest.raises(SkelError, match="cannot read") as info:
        read_mri_markers_csv(tmp_path / "nope.csv")
    assert "nope.csv" in str(info.value)


# -- the chain ------------------------------------------------------------------------------------

def synthetic_case(seed=0, *, side="right", artefact_mm=0.0):
    """MRI scan, static trial and moving trial of one femur with known bone motion.

    The true bone frame is the generator's thigh frame (ISB, origin at the hip). Returns the
    inputs of `build_segment_chain` and the truth needed to check it.
    """
    rng = np.random.default_rng(seed)
    trial = gait(seed=seed, side=side, artefact_mm=artefact_mm, jiggle_mm=0.0, noise_mm=0.0,
                 cycles=1)
    s = 1.0 if side == "right" else -1.0
    local = trial.local["thigh"]                      # markers in the true bone frame
    names = trial.segments["thigh"]
    # Landmarks in the true bone frame, a little off the ideal axes so that frames differ.
    knee = np.array([0.0, -THIGH_LENGTH_MM, 0.0])
    landmarks = {"hip": np.array([3.0, 0.0, -2.0]),
                 "medial": knee + [4.0, 2.0, -42.0 * s], "lateral": knee + [-6.0, -3.0, 40.0 * s]}

    T_mrglobal_true = random_pose(rng, 150.0)         # the femur in the scanner
    T_static_true = random_pose(rng, 1000.0)          # the femur in the static trial
    mri_landmarks = {k: T_mrglobal_true[:3, :3] @ v + T_mrglobal_true[:3, 3]
                     for k, v in landmarks.items()}
    mri_markers = dict(zip(names, transform_points(T_mrglobal_true, local)))
    static_xyz = transform_points(T_static_true, local)

    # The pipeline's bone frame is the cluster frame of the reference posture (the static
    # trial), and its correction is exact: T_world_bone(t) = T_world_true(t) @ B.
    T_static_cluster = principal_frame(static_xyz)
    B = invert_transform(T_static_true) @ T_static_cluster
    T_world_true = trial.T_world_thigh.matrix
    idx = [trial.markers.index(n) for n in names]
    return dict(
        trial=trial, names=names, local=local, B=B, T_world_true=T_world_true,
        T_mrglobal_true=T_mrglobal_true, T_static_true=T_static_true,
        mri_landmarks=mri_landmarks, static_xyz=static_xyz, landmarks=landmarks,
        inputs=dict(segment="femur", time=trial.markers.time,
                    T_world_cluster=principal_frame(trial.markers.xyz[:, idx]),
                    T_world_bone=T_world_true @ B,
                    T_mrglobal_mranat=femur_frame(mri_landmarks["hip"], mri_landmarks["medial"],
                                                  mri_landmarks["lateral"], side=side),
                    mri_markers=mri_markers, static_markers=dict(zip(names, static_xyz)),
                    T_static_bone=T_static_cluster))


def mesh_points(case, n=50):
    """Points of a 'bone mesh' around the knee: true bone frame and MRI scanner coordinates."""
    rng = np.random.default_rng(99)
    bone = rng.normal(scale=30.0, size=(n, 3)) + [0.0, -THIGH_LENGTH_MM + 20.0, 0.0]
    return bone, transform_points(case["T_mrglobal_true"], bone)


def check_maps_mri_points_onto_the_moving_bone(chain, case):
    bone, mri = mesh_points(case)
    world = transform_points(chain.compose().matrix, mri[None])
    expected = transform_points(case["T_world_true"], bone[None])
    np.testing.assert_allclose(world, expected, atol=1e-9)
    for _, poses in chain.links:
        assert_rigid(poses.matrix)
    assert_rigid(chain.compose().matrix)


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_product_of_the_links_maps_mri_points_onto_the_moving_bone(side):
    case = synthetic_case(1, side=side)
    chain = build_segment_chain(**case["inputs"])
    check_maps_mri_points_onto_the_moving_bone(chain, case)
    # and equals the pipeline's bone pose composed with the MRI-to-MoCap registration
    registration = invert_transform(case["inputs"]["T_static_bone"]) @ case["T_static_true"] \
        @ invert_transform(case["T_mrglobal_true"])
    np.testing.assert_allclose(chain.compose().matrix,
                               case["inputs"]["T_world_bone"] @ registration, atol=1e-9)
    assert chain.registration_rms_mm < 1e-9 and chain.markers_used == case["names"]


def test_with_palpated_landmarks_the_registration_link_carries_the_difference():
    case = synthetic_case(2)
    # Palpated on the skin: epicondyles 8 mm further out and the hip a little off.
    lm = case["landmarks"]
    palpated = {"hip": lm["hip"] + [10.0, 5.0, -6.0], "medial": lm["medial"] + [2, 0, -8.0],
                "lateral": lm["lateral"] + [-3, 1, 8.0]}
    T = case["T_static_true"]
    static_frame = femur_frame(*(T[:3, :3] @ palpated[k] + T[:3, 3]
                                 for k in ("hip", "medial", "lateral")), side="right")
    chain = build_segment_chain(**case["inputs"], T_static_mocapanat=static_frame)
    check_maps_mri_points_onto_the_moving_bone(chain, case)
    link2 = chain.T_mocapanat_mranat.matrix[0]
    assert not np.allclose(link2, np.eye(4), atol=1e-3)
    # the fit really was made in the two anatomical frames: it takes the MR-anatomic marker
    # coordinates onto the MoCap-anatomic ones
    a = transform_points(invert_transform(case["inputs"]["T_mrglobal_mranat"]),
                         np.array(list(case["inputs"]["mri_markers"].values())))
    b = transform_points(invert_transform(static_frame), case["static_xyz"])
    np.testing.assert_allclose(transform_points(link2, a), b, atol=1e-9)


def test_without_palpated_landmarks_the_registration_link_is_the_identity():
    case = synthetic_case(3)
    chain = build_segment_chain(**case["inputs"])
    np.testing.assert_allclose(chain.T_mocapanat_mranat.matrix,
                               np.broadcast_to(np.eye(4), chain.T_mocapanat_mranat.matrix.shape),
                               atol=1e-9)


def test_the_bone_frame_may_be_given_by_marker_coordinates_instead():
    case = synthetic_case(4)
    inputs = dict(case["inputs"])
    T_static_bone = inputs.pop("T_static_bone")
    L_ref = transform_points(invert_transform(T_static_bone), case["static_xyz"])
    chain = build_segment_chain(**inputs, bone_markers=dict(zip(case["names"], L_ref)))
    check_maps_mri_points_onto_the_moving_bone(chain, case)
    with pytest.raises(SkelError, match="exactly one"):
        build_segment_chain(**inputs)
    with pytest.raises(SkelError, match="exactly one"):
        build_segment_chain(**case["inputs"], bone_markers=dict(zip(case["names"], L_ref)))


def test_skin_artefact_in_the_cluster_frame_cancels_when_the_correction_is_right():
    case = synthetic_case(5, artefact_mm=20.0)
    chain = build_segment_chain(**case["inputs"])
    check_maps_mri_points_onto_the_moving_bone(chain, case)
    # the deformed(t) link really is where the cluster is: its empty's world pose is C, E
    T_world_deformed = chain.T_mocapglobal_bone.matrix @ chain.T_bone_deformed.matrix
    np.testing.assert_allclose(T_world_deformed, case["inputs"]["T_world_cluster"], atol=1e-9)
    assert np.ptp(chain.T_bone_deformed.matrix[:, :3, 3], axis=0).max() > 1.0  # E_cb, C_cb move


def test_links_are_named_ordered_and_on_one_time_base():
    case = synthetic_case(6)
    chain = build_segment_chain(**case["inputs"])
    assert isinstance(chain, SegmentChain)
    assert [name for name, _ in chain.links] == [
        "MR global -> MR anatomic", "MR anatomic -> MoCap anatomic",
        "MoCap anatomic -> MoCap deformed(t)", "MoCap deformed(t) -> MoCap bone(t)",
        "MoCap bone(t) -> MoCap global(t)"]
    assert chain.kinds == ("direct", "optimisation", "direct", "optimisation", "direct")
    names = [(p.parent, p.child) for _, p in chain.links]
    assert names == [("femur_mr_anatomic", "mr_global"),
                     ("femur_mocap_anatomic", "femur_mr_anatomic"),
                     ("femur_mocap_deformed", "femur_mocap_anatomic"),
                     ("femur_mocap_bone", "femur_mocap_deformed"),
                     ("mocap_global", "femur_mocap_bone")]
    composed = chain.compose()
    assert (composed.parent, composed.child) == ("mocap_global", "mr_global")
    for (_, poses), constant in zip(chain.links, chain.constant):
        np.testing.assert_array_equal(poses.time, case["trial"].markers.time)
        if constant:
            np.testing.assert_array_equal(poses.matrix, np.broadcast_to(poses.matrix[0],
                                                                        poses.matrix.shape))
    np.testing.assert_allclose(chain.T_mranat_mrglobal.matrix[0],
                               invert_transform(case["inputs"]["T_mrglobal_mranat"]))
    np.testing.assert_array_equal(chain.T_mocapglobal_bone.matrix, case["inputs"]["T_world_bone"])
    assert len(LINKS) == 5
    # the container checks that the links chain up
    with pytest.raises(SkelError, match="parent"):
        SegmentChain("tibia", *(p for _, p in chain.links))


def test_unknown_bone_poses_stay_unknown_and_markers_are_matched_by_name():
    case = synthetic_case(7)
    inputs = dict(case["inputs"])
    bone = inputs["T_world_bone"].copy()
    bone[5] = np.nan
    inputs["T_world_bone"] = bone
    # MRI saw one marker less, the static trial is a Markers object in another order with gaps
    mri = dict(inputs["mri_markers"])
    mri.pop(case["names"][0])
    inputs["mri_markers"] = mri
    order = list(case["names"])[::-1]
    xyz = np.repeat(case["static_xyz"][::-1][None], 4, axis=0)
    xyz[1, 2] = np.nan
    inputs["static_markers"] = Markers(order, np.arange(4) * 0.01, xyz)
    chain = build_segment_chain(**inputs)
    composed = chain.compose().matrix
    assert np.isnan(composed[5]).all() and np.isnan(chain.T_bone_deformed.matrix[5]).all()
    keep = np.arange(len(composed)) != 5
    bone_pts, mri_pts = mesh_points(case)
    np.testing.assert_allclose(transform_points(composed[keep], mri_pts[None]),
                               transform_points(case["T_world_true"][keep], bone_pts[None]),
                               atol=1e-9)
    assert chain.markers_used == tuple(case["names"][1:])


def test_too_few_or_collinear_common_markers_raise():
    case = synthetic_case(8)
    inputs = dict(case["inputs"])
    names = case["names"]
    inputs["mri_markers"] = {n: inputs["mri_markers"][n] for n in names[:2]}
    with pytest.raises(SkelError, match="at least 3 markers"):
        build_segment_chain(**inputs)
    line = {n: np.array([float(i), 2.0 * i, 0.0]) for i, n in enumerate(names)}
    inputs = dict(case["inputs"], mri_markers=line, static_markers=line)
    with pytest.raises(SkelError, match="collinear"):
        build_segment_chain(**inputs)
    with pytest.raises(SkelError, match="T_world_bone"):
        build_segment_chain(**dict(case["inputs"], T_world_bone=np.eye(4)))
    with pytest.raises(SkelError, match="T_mrglobal_mranat"):
        build_segment_chain(**dict(case["inputs"], T_mrglobal_mranat=2 * np.eye(4)))
