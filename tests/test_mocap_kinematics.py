"""Grood & Suntay knee kinematics of skel.mocap.kinematics."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import make_transform
from skel.mocap.kinematics import axes_matrix, jcs_transform, knee_angles
from skel.types import Poses

SIGNS = {"right": np.array([-1.0, 1.0, 1.0]), "left": np.array([-1.0, -1.0, -1.0])}


def random_femur(rng, n):
    return make_transform(Rotation.random(n, random_state=rng).as_matrix(),
                          rng.uniform(-800, 800, (n, 3)))


def cardan(a, b, c):
    """R_z(a) R_x(b) R_y(c) written out by hand (radians): the JCS order."""
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, cb, -sb], [0, sb, cb]])
    Ry = np.array([[cc, 0, sc], [0, 1, 0], [-sc, 0, cc]])
    return Rz @ Rx @ Ry


def frame(x, y, z, origin=(0.0, 0.0, 0.0)):
    R = np.stack([x, y, z], axis=1).astype(float)
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    return make_transform(R, np.asarray(origin, dtype=float))


@pytest.mark.parametrize("side", ["right", "left"])
def test_known_cardan_angles_in_the_jcs_order_are_recovered_exactly(side):
    rng = np.random.default_rng(0)
    n = 200
    abc = np.column_stack([rng.uniform(-2.5, 0.3, n), rng.uniform(-0.5, 0.5, n),
                           rng.uniform(-0.8, 0.8, n)])
    T_world_femur = random_femur(rng, n)
    T_femur_tibia = make_transform(np.array([cardan(*v) for v in abc]),
                                   rng.uniform(-20, 20, (n, 3)))
    k = knee_angles(T_world_femur, T_world_femur @ T_femur_tibia, side)
    expected = np.degrees(abc) * SIGNS[side]
    np.testing.assert_allclose(np.column_stack([k.flexion, k.adduction, k.internal_rotation]),
                               expected, atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
def test_angles_agree_with_scipy_intrinsic_zxy(side):
    rng = np.random.default_rng(1)
    T_world_femur = random_femur(rng, 50)
    T_world_tibia = random_femur(rng, 50)
    R_femur_tibia = np.swapaxes(T_world_femur[:, :3, :3], 1, 2) @ T_world_tibia[:, :3, :3]
    euler = Rotation.from_matrix(R_femur_tibia).as_euler("ZXY", degrees=True)
    k = knee_angles(T_world_femur, T_world_tibia, side)
    got = np.column_stack([k.flexion, k.adduction, k.internal_rotation]) * SIGNS[side]
    np.testing.assert_allclose(got, euler, atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
def test_pure_flexion_has_no_adduction_or_rotation_and_flexes_positive(side):
    theta = np.radians(np.linspace(0, 120, 13))
    # Flexion swings the distal tibia backwards: its long axis (proximal) tilts forward.
    T_tibia = np.array([frame([np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1])
                        for t in theta])
    k = knee_angles(np.eye(4), T_tibia, side)
    np.testing.assert_allclose(k.flexion, np.degrees(theta), atol=1e-9)
    np.testing.assert_allclose(k.adduction, 0, atol=1e-9)
    np.testing.assert_allclose(k.internal_rotation, 0, atol=1e-9)
    np.testing.assert_allclose(k.translation, 0, atol=1e-9)


@pytest.mark.parametrize("side, medial", [("right", -1.0), ("left", 1.0)])
def test_an_explicit_varus_knee_has_positive_adduction(side, medial):
    # Varus: the distal tibia moves toward the midline, so the proximal long axis tilts away
    # from it. ISB z points to the right: medial is -z on a right leg, +z on a left leg.
    t = np.radians(7.0)
    y = [0.0, np.cos(t), -medial * np.sin(t)]
    z = [0.0, medial * np.sin(t), np.cos(t)]
    k = knee_angles(np.eye(4), frame([1, 0, 0], y, z), side)
    assert k.adduction[0] == pytest.approx(7.0, abs=1e-9)
    assert abs(k.flexion[0]) < 1e-9 and abs(k.internal_rotation[0]) < 1e-9
    distal_end = -np.asarray(y)
    assert np.sign(distal_end[2]) == medial  # the foot really went medial


@pytest.mark.parametrize("side, medial", [("right", -1.0), ("left", 1.0)])
def test_an_explicit_internally_rotated_tibia_has_positive_internal_rotation(side, medial):
    # Internal rotation: the tibia's anterior axis turns toward the midline.
    t = np.radians(12.0)
    x = [np.cos(t), 0.0, medial * np.sin(t)]
    z = [-medial * np.sin(t), 0.0, np.cos(t)]
    k = knee_angles(np.eye(4), frame(x, [0, 1, 0], z), side)
    assert k.internal_rotation[0] == pytest.approx(12.0, abs=1e-9)
    assert abs(k.flexion[0]) < 1e-9 and abs(k.adduction[0]) < 1e-9


@pytest.mark.parametrize("side", ["right", "left"])
def test_a_known_anterior_translation_is_the_drawer_at_any_flexion(side):
    for flex in (0.0, 30.0, 75.0):
        t = np.radians(flex)
        x = np.array([np.cos(t), -np.sin(t), 0.0])
        # the tibia moved 6 mm along its own anterior axis (the floating axis in pure flexion)
        T_tibia = frame(x, [np.sin(t), np.cos(t), 0], [0, 0, 1], origin=6.0 * x)
        k = knee_angles(np.eye(4), T_tibia, side)
        np.testing.assert_allclose(k.translation[0], [0.0, 6.0, 0.0], atol=1e-9)
        assert k.anterior_drawer[0] == pytest.approx(6.0, abs=1e-9)


@pytest.mark.parametrize("side, medial", [("right", -1.0), ("left", 1.0)])
def test_medial_shift_and_distraction_signs(side, medial):
    # Straight knee: tibia 3 mm toward the midline and 2 mm distal (the joint opens).
    T_tibia = make_transform(np.eye(3), [0.0, -2.0, 3.0 * medial])
    k = knee_angles(np.eye(4), T_tibia, side)
    np.testing.assert_allclose(k.translation[0], [3.0, 0.0, 2.0], atol=1e-12)
    assert k.as_dict()["distraction_mm"][0] == pytest.approx(2.0)


@pytest.mark.parametrize("side", ["right", "left"])
def test_jcs_transform_is_the_exact_inverse_including_oblique_translations(side):
    rng = np.random.default_rng(2)
    n = 100
    angles = np.column_stack([rng.uniform(-10, 140, n), rng.uniform(-25, 25, n),
                              rng.uniform(-40, 40, n)])
    translation = rng.uniform(-10, 10, (n, 3))
    femur_point, tibia_point = np.array([0.0, -420.0, 0.0]), np.array([2.0, 10.0, -3.0])
    T_femur_tibia = jcs_transform(*angles.T, translation, side=side, femur_point=femur_point,
                                  tibia_point=tibia_point)
    T_world_femur = random_femur(rng, n)
    k = knee_angles(Poses(np.arange(n) * 0.01, T_world_femur),
                    T_world_femur @ T_femur_tibia, side, femur_point=femur_point,
                    tibia_point=tibia_point)
    np.testing.assert_allclose(np.column_stack([k.flexion, k.adduction, k.internal_rotation]),
                               angles, atol=1e-9)
    np.testing.assert_allclose(k.translation, translation, atol=1e-9)


def test_the_translation_components_rebuild_the_vector_on_the_oblique_axes():
    rng = np.random.default_rng(3)
    R = Rotation.from_euler("ZXY", [-50, 20, 15], degrees=True).as_matrix()
    H = rng.normal(size=3) * 5
    k = knee_angles(np.eye(4), make_transform(R, H), "right")
    q = k.translation[0] * [-1, 1, -1]
    e1, e3 = np.array([0.0, 0.0, 1.0]), R[:, 1]
    e2 = np.cross(e3, e1) / np.linalg.norm(np.cross(e3, e1))
    np.testing.assert_allclose(q[0] * e1 + q[1] * e2 + q[2] * e3, H, atol=1e-12)


def test_another_axis_layout_gives_the_same_angles():
    rng = np.random.default_rng(4)
    T_f, T_t = random_femur(rng, 20), random_femur(rng, 20)
    # The same bones described with z proximal and y to the left (anterior x, proximal z,
    # right -y): R_world_input = R_world_isb @ M^T.
    M = axes_matrix("x,z,-y")
    other_f, other_t = T_f.copy(), T_t.copy()
    other_f[:, :3, :3] = T_f[:, :3, :3] @ M.T
    other_t[:, :3, :3] = T_t[:, :3, :3] @ M.T
    a = knee_angles(T_f, T_t, "left").as_dict()
    b = knee_angles(other_f, other_t, "left", axes="x,z,-y").as_dict()
    for key in a:
        np.testing.assert_allclose(a[key], b[key], atol=1e-9)


def test_unknown_frames_give_nan_and_bad_input_is_named():
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    T[1] = np.nan
    k = knee_angles(T, np.eye(4), "right")
    assert np.isnan(k.flexion[1]) and np.isnan(k.translation[1]).all()
    assert np.isfinite(k.flexion[[0, 2]]).all()
    assert list(k.as_dict()) == ["flexion_deg", "adduction_deg", "internal_rotation_deg",
                                 "medial_shift_mm", "anterior_drawer_mm", "distraction_mm"]
    with pytest.raises(SkelError, match="right"):
        knee_angles(T, T, "both")
    with pytest.raises(SkelError, match=r"\(N, 4, 4\)"):
        knee_angles(np.eye(3), T, "right")
    with pytest.raises(SkelError, match="same number"):
        knee_angles(T, T[:2], "left")
    with pytest.raises(SkelError, match="right-handed"):
        knee_angles(T, T, "right", axes="x,y,-z")
    with pytest.raises(SkelError, match="three signed axes"):
        knee_angles(T, T, "right", axes="x,y")


def _old_angles(R):
    """The hand-written Z-X'-Y'' decomposition that scipy's intrinsic "ZXY" replaced (radians)."""
    a = np.arctan2(-R[:, 0, 1], R[:, 1, 1])
    b = np.arctan2(R[:, 2, 1], np.hypot(R[:, 2, 0], R[:, 2, 2]))
    c = np.arctan2(-R[:, 2, 0], R[:, 2, 2])
    return np.stack([a, b, c], axis=1)


def test_scipys_intrinsic_zxy_equals_the_hand_written_cardan_products_and_angles():
    rng = np.random.default_rng(11)
    abc = np.column_stack([rng.uniform(-np.pi, np.pi, 2000), rng.uniform(-1.55, 1.55, 2000),
                           rng.uniform(-np.pi, np.pi, 2000)])
    by_hand = np.array([cardan(*row) for row in abc])
    library = Rotation.from_euler("ZXY", abc).as_matrix()
    np.testing.assert_allclose(library, by_hand, atol=1e-14)
    np.testing.assert_allclose(Rotation.from_matrix(by_hand).as_euler("ZXY"), _old_angles(by_hand),
                               atol=1e-9)
    R = Rotation.random(2000, random_state=3).as_matrix()       # any rotation, b in [-90, 90]
    np.testing.assert_allclose(Rotation.from_matrix(R).as_euler("ZXY"), _old_angles(R), atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
def test_knee_angles_equal_the_hand_written_decomposition_on_random_poses(side):
    rng = np.random.default_rng(12)
    Tf, Tt = random_femur(rng, 300), random_femur(rng, 300)
    Tt[5] = np.nan
    out = knee_angles(Tf, Tt, side)
    R = np.swapaxes(Tf[:, :3, :3], 1, 2) @ Tt[:, :3, :3]
    old = np.degrees(_old_angles(R)) * SIGNS[side]
    got = np.column_stack([out.flexion, out.adduction, out.internal_rotation])
    np.testing.assert_allclose(got, old, atol=1e-8)
    assert np.isnan(got[5]).all() and np.isfinite(np.delete(got, 5, axis=0)).all()
