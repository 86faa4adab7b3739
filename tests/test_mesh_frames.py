"""Anatomical frames of femur and tibia from knee meshes: `skel.mocap.mesh_frames`."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import make_transform, transform_points
from skel.mocap.anatomy import femur_frame
from skel.mocap.mesh_frames import frames_from_landmarks, frames_from_meshes
from skel.mri.surface import mesh_from_mask
from skel.synth.mri import knee_phantom
from skel.types import Mesh

# skel.synth.mri's knee frame (x right, y anterior, z proximal) -> ISB axes (columns)
R_KNEE_ISB = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@pytest.fixture(scope="module")
def knee():
    phantom = knee_phantom(seed=0, scale=0.5, markers=0)
    labels = phantom.labels
    meshes = {name: mesh_from_mask(labels.data == code, labels.affine, name=name)
              for code, name in ((1, "femur"), (3, "tibia"), (5, "patella"))}
    return meshes, np.asarray(phantom.params["T_world_knee"], dtype=float)


def moved(mesh, T):
    return Mesh(transform_points(T, mesh.vertices), mesh.faces, name=mesh.name)


def test_frames_move_exactly_with_the_meshes(knee):
    meshes, _ = knee
    before = frames_from_meshes(meshes["femur"], meshes["tibia"], patella=meshes["patella"])
    T = make_transform(Rotation.from_euler("xyz", [30, -50, 120], degrees=True).as_matrix(),
                       [120.0, -40.0, 75.0])
    after = frames_from_meshes(*(moved(meshes[n], T) for n in ("femur", "tibia")),
                               patella=moved(meshes["patella"], T))
    for bone in ("femur", "tibia"):
        np.testing.assert_allclose(after[bone].T_mrglobal_anat,
                                   T @ before[bone].T_mrglobal_anat, atol=1e-8)
        for name, point in before[bone].landmarks.items():
            np.testing.assert_allclose(after[bone].landmarks[name],
                                       transform_points(T, point[None])[0], atol=1e-8)


def test_frames_are_the_phantoms_isb_axes(knee):
    # the phantom's bones are built in its knee frame; its femoral shaft leans 5 +- 1.5 deg
    # (valgus) over a metaphysis that stands straight, so the femur's long axis is within 6 deg
    meshes, T_world_knee = knee
    frames = frames_from_meshes(meshes["femur"], meshes["tibia"], patella=meshes["patella"])
    R_true = T_world_knee[:3, :3] @ R_KNEE_ISB
    for bone, limit in (("femur", 6.0), ("tibia", 2.0)):
        R = frames[bone].T_mrglobal_anat[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        angle = np.degrees(Rotation.from_matrix(R_true.T @ R).magnitude())
        assert angle < limit, (bone, angle)
    # the femur's origin between the epicondyles, the tibia's on the plateau: a few mm apart
    gap = frames["femur"].T_mrglobal_anat[:3, 3] - frames["tibia"].T_mrglobal_anat[:3, 3]
    assert 5.0 < np.linalg.norm(gap) < 40.0


def test_left_knee_names_the_other_sides(knee):
    meshes, _ = knee
    right = frames_from_meshes(meshes["femur"], meshes["tibia"], patella=meshes["patella"])
    left = frames_from_meshes(meshes["femur"], meshes["tibia"], patella=meshes["patella"],
                              side="left")
    np.testing.assert_allclose(left["femur"].T_mrglobal_anat, right["femur"].T_mrglobal_anat)
    np.testing.assert_allclose(left["femur"].landmarks["medial_epicondyle"],
                               right["femur"].landmarks["lateral_epicondyle"])


def test_landmarks_override_and_reproduce_femur_frame(knee):
    meshes, _ = knee
    frames = frames_from_meshes(meshes["femur"], meshes["tibia"], patella=meshes["patella"])
    points = {"hip_centre": [0.0, 0.0, 450.0], "medial_epicondyle": [-40.0, 0.0, 10.0],
              "lateral_epicondyle": [40.0, 5.0, 12.0]}
    out = frames_from_landmarks(points, side="right", mesh_frames=frames)
    np.testing.assert_allclose(out["femur"].T_mrglobal_anat,
                               femur_frame(*points.values(), side="right"))
    assert "tibia" not in out
    # epicondyles alone: the long axis from the mesh, exactly
    no_hip = frames_from_landmarks({k: v for k, v in points.items() if k != "hip_centre"},
                                   mesh_frames=frames)
    y = no_hip["femur"].T_mrglobal_anat[:3, 1]
    np.testing.assert_allclose(y, frames["femur"].T_mrglobal_anat[:3, 1], atol=1e-12)


def test_bad_landmarks_are_refused():
    with pytest.raises(SkelError, match="unknown landmark"):
        frames_from_landmarks({"knee": [0, 0, 0]})
    with pytest.raises(SkelError, match="without its partner"):
        frames_from_landmarks({"medial_epicondyle": [0, 0, 0]})
    with pytest.raises(SkelError, match="needs its mesh"):
        frames_from_landmarks({"medial_epicondyle": [0, 0, 0], "lateral_epicondyle": [80, 0, 0]})


def test_a_mesh_that_is_no_bone_is_refused():
    tiny = Mesh(np.eye(3), np.array([[0, 1, 2]]), name="femur")
    with pytest.raises(SkelError, match="expected a bone surface"):
        frames_from_meshes(tiny, tiny)
