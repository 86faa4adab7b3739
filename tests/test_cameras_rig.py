"""The camera rig TOML: round trip, a hand-written Pose2Sim file, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from skel.cameras.rig import Camera, read_rig, write_rig
from skel.errors import SkelError
from skel.synth.cameras import rig

POSE2SIM = """\
[cam_01]
name = "cam_01"
size = [ 1920.0, 1080.0,]
matrix = [ [ 1203.5, 0.0, 955.2,], [ 0.0, 1201.9, 531.7,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.0512, 0.0731, 0.0012, -0.0007,]
rotation = [ 1.6234, 0.0123, -0.0456,]
translation = [ 0.2315, 0.8123, 3.1204,]
fisheye = false

[cam_02]
name = "cam_02"
size = [ 1920.0, 1080.0,]
matrix = [ [ 1198.1, 0.0, 962.4,], [ 0.0, 1197.0, 540.3,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.0488, 0.0702, -0.0003, 0.0009,]
rotation = [ 1.2011, -1.0234, 0.9876,]
translation = [ -0.4512, 0.7321, 3.3345,]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""


def test_round_trip_keeps_every_field_and_mm(tmp_path):
    cameras = rig(3, seed=4)
    path = tmp_path / "rig.toml"
    write_rig(path, cameras)
    back = read_rig(path)
    assert [c.name for c in back] == [c.name for c in cameras]
    for a, b in zip(cameras, back):
        assert a.size == b.size
        np.testing.assert_allclose(b.matrix, a.matrix, rtol=1e-15)
        np.testing.assert_allclose(b.distortions, a.distortions, rtol=1e-15)
        np.testing.assert_allclose(b.rotation, a.rotation, rtol=1e-15)
        np.testing.assert_allclose(b.translation, a.translation, rtol=1e-12)  # m and back
    # metres in the file
    text = path.read_text()
    assert 'translation_unit = "m"' in text
    assert f"{cameras[0].translation[0] / 1000:.6f}"[:6] in text


def test_pose2sim_file_reads_in_metres_as_mm(tmp_path):
    path = tmp_path / "Calib.toml"
    path.write_text(POSE2SIM)
    cams = read_rig(path)
    assert len(cams) == 2 and cams[0].name == "cam_01" and cams[1].size == (1920, 1080)
    np.testing.assert_allclose(cams[0].translation, [231.5, 812.3, 3120.4])
    np.testing.assert_allclose(cams[1].distortions, [-0.0488, 0.0702, -0.0003, 0.0009])
    assert cams[0].matrix[0, 2] == 955.2
    # the camera centre is where R x + t = 0
    np.testing.assert_allclose(cams[0].R @ cams[0].center + cams[0].translation, 0, atol=1e-9)
    mm = read_rig(path, translation_unit="mm")
    np.testing.assert_allclose(mm[0].translation, [0.2315, 0.8123, 3.1204])


def test_missing_field_names_the_section_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(POSE2SIM.replace("distortions = [ -0.0488, 0.0702, -0.0003, 0.0009,]\n", ""))
    with pytest.raises(SkelError, match=r"\[cam_02\].*missing distortions"):
        read_rig(path)


def test_bad_values_and_bad_toml_are_refused(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(POSE2SIM.replace("[ 0.0, 0.0, 1.0,],]", "[ 0.0, 0.0,],]", 1))
    with pytest.raises(SkelError, match="matrix"):
        read_rig(path)
    path.write_text("[cam_1\nname = 1")
    with pytest.raises(SkelError, match="not a readable TOML"):
        read_rig(path)


def test_projection_matches_the_opencv_model():
    cam = Camera("c", (640, 480), [[800, 0, 320], [0, 810, 240], [0, 0, 1]],
                 [-0.1, 0.02, 0.001, -0.002, 0.0], [0.1, -0.2, 0.05], [10.0, -20.0, 1500.0])
    X = np.array([[30.0, -40.0, 100.0], [-100.0, 50.0, -20.0]])
    pc = X @ cam.R.T + cam.translation
    x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    r2 = x * x + y * y
    k1, k2, p1, p2 = -0.1, 0.02, 0.001, -0.002
    xd = x * (1 + k1 * r2 + k2 * r2 ** 2) + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * (1 + k1 * r2 + k2 * r2 ** 2) + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    np.testing.assert_allclose(cam.project(X), np.stack([800 * xd + 320, 810 * yd + 240], 1),
                               atol=1e-9)
    np.testing.assert_allclose(cam.normalized(cam.project(X)), np.stack([x, y], 1), atol=1e-9)
