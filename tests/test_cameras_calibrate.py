"""Rig calibration on rendered board images of a known, distortion-free rig."""

from __future__ import annotations

import numpy as np
import pytest

from skel.cameras.calibrate import calibrate_rig, detect, parse_board
from skel.errors import SkelError
from skel.geometry import rotation_angle_deg
from skel.synth.cameras import BoardSpec, board_images, board_poses, rig

BOARD = "checkerboard:9x6:60"


@pytest.fixture(scope="module")
def rendered():
    cameras = rig(3, seed=3, distortion=False, size=(640, 480), focal_px=720)
    T_lab_board = board_poses(12, seed=3)
    images = board_images(cameras, T_lab_board, BoardSpec(9, 6, 60.0), supersample=2)
    board = parse_board(BOARD)
    detections = [[detect(im, board) for im in row] for row in images]
    return cameras, T_lab_board, board, detections


def test_detected_corners_lie_on_the_true_projections(rendered):
    cameras, T_lab_board, board, detections = rendered
    obj = np.c_[board.object_points(), np.ones(54)]
    errors = []
    for cam, row in zip(cameras, detections):
        for T, det in zip(T_lab_board, row):
            if det is not None:
                truth = cam.project((obj @ T.T)[:, :3])
                errors.append(np.linalg.norm(det[0] - truth[det[1]], axis=1))
    errors = np.concatenate(errors)
    # the canonical order holds in every view (a flip would give errors of ~100 px) and the
    # sub-pixel corners of an anti-aliased render are good to a tenth of a pixel
    assert len(errors) >= 27 * 54
    assert errors.max() < 0.5 and np.sqrt(np.mean(errors ** 2)) < 0.15


def test_rig_is_recovered_in_the_floor_board_frame(rendered):
    cameras, T_lab_board, board, detections = rendered
    cal = calibrate_rig(detections, board, [c.size for c in cameras], origin_frame=0)
    # reprojection RMS is the corner noise (about 0.1 px, previous test)
    assert cal.rms_px < 0.2
    for truth, found in zip(cameras, cal.cameras):
        # 0.1 px of corner noise at 720 px focal and 1.5 m is 0.2 mm across the view per
        # corner; with 10 views the focal length and the distance trade against each other,
        # which multiplies that along the optical axis: a few mm and a few tenths of a degree
        assert np.linalg.norm(truth.center - found.center) < 3.0
        assert rotation_angle_deg(truth.R, found.R) < 0.3
        np.testing.assert_allclose(found.matrix, truth.matrix, atol=3.0)
        assert np.abs(found.distortions).max() < 0.05
    # the board poses come back in the lab frame too: frame 0 is the floor (identity)
    np.testing.assert_allclose(cal.T_lab_board[0], np.eye(4), atol=1e-9)


def test_a_camera_that_never_sees_the_board_is_a_clear_error(rendered):
    cameras, _, board, detections = rendered
    blind = [detections[0], [None] * len(detections[1]), detections[2]]
    with pytest.raises(SkelError, match="found in 0 images of camera cam_2"):
        calibrate_rig(blind, board, [c.size for c in cameras], names=["cam_1", "cam_2", "cam_3"])


@pytest.mark.parametrize("spec", ["checkerboard:9x9:25", "checkerboard:9x6", "chess:9x6:25",
                                  "charuco:5x7:40:50", "charuco:5x7:40:30:9x9_1"])
def test_bad_board_specs_are_refused(spec):
    with pytest.raises(SkelError, match="--board"):
        parse_board(spec)


def test_board_specs_parse():
    b = parse_board("checkerboard:9x6:25")
    assert (b.kind, b.cols, b.rows, b.square_mm) == ("checkerboard", 9, 6, 25.0)
    assert b.object_points().shape == (54, 3) and b.object_points()[-1, 0] == 200.0
    c = parse_board("charuco:7x5:40:30:5x5_100")
    assert (c.kind, c.dictionary, c.object_points().shape) == ("charuco", "5x5_100", (24, 3))


def test_charuco_board_is_detected_with_ids():
    board = parse_board("charuco:7x5:40:30")
    image = board.charuco().generateImage((700, 500), marginSize=20)
    found = detect(image, board)
    assert found is not None
    uv, ids = found
    assert len(ids) == 24 and sorted(ids) == list(range(24))
    # corner ids run row by row like object_points: corner 0 is top left, corner 5 top right
    order = np.argsort(ids)
    assert uv[order][0, 0] < uv[order][5, 0] and uv[order][0, 1] < uv[order][6, 1]
