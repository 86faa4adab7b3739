"""skel calibrate / match / triangulate end to end, and their one-line errors."""

from __future__ import annotations

import tomllib

import cv2
import numpy as np
import pytest
import tomli_w

from skel.cameras.rig import read_rig, write_rig
from skel.cli import main
from skel.geometry import rotation_angle_deg
from skel.synth.cameras import BoardSpec, board_images, board_poses, rig, shoe_tracks

BOARD = "checkerboard:9x6:60"


def _one_line_error(capsys, needle):
    # progress lines (ending in \r or \n) may come first; the error is one line of its own
    lines = capsys.readouterr().err.strip().splitlines()
    err = lines[-1]
    assert err.startswith("skel: error:") and needle in err, lines
    assert not any(line.startswith("skel: error:") for line in lines[:-1])


def test_calibrate_image_folders_writes_a_rig_in_the_board_frame(tmp_path, capsys):
    cameras = rig(2, seed=7, size=(640, 480), focal_px=720)
    images = board_images(cameras, board_poses(8, seed=7), BoardSpec(9, 6, 60.0), supersample=2)
    folders = []
    for c, row in enumerate(images):
        folder = tmp_path / f"cam{c + 1}"
        folder.mkdir()
        for f, img in enumerate(row):
            cv2.imwrite(str(folder / f"{f:03d}.png"), img)
        folders.append(str(folder))
    out = tmp_path / "rig.toml"
    assert main(["calibrate", *folders, "--board", BOARD, "--origin-frame", "0",
                 "--out", str(out)]) == 0
    assert "reprojection RMS" in capsys.readouterr().out
    found = read_rig(out)
    assert [c.name for c in found] == ["cam1", "cam2"]
    for truth, cam in zip(cameras, found):
        # 8 views with distortion: looser than the 12-view distortion-free test
        assert np.linalg.norm(truth.center - cam.center) < 10.0
        assert rotation_angle_deg(truth.R, cam.R) < 0.5
    assert main(["calibrate", *folders, "--board", BOARD, "--out", str(out)]) == 2
    _one_line_error(capsys, "exists already")


def test_bad_board_spec_is_one_line(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path), "--board", "checkerboard:9x6",
                 "--out", str(tmp_path / "r.toml")]) == 2
    _one_line_error(capsys, "--board")


def test_images_without_a_board_are_one_line(tmp_path, capsys):
    folder = tmp_path / "cam1"
    folder.mkdir()
    for f in range(3):
        cv2.imwrite(str(folder / f"{f}.png"), np.full((120, 160), 128, np.uint8))
    assert main(["calibrate", str(folder), "--board", BOARD,
                 "--out", str(tmp_path / "r.toml")]) == 2
    _one_line_error(capsys, "was not found in any of the 3 frames")


@pytest.fixture()
def rig_and_tracks(tmp_path):
    cameras = rig(3, seed=2)
    write_rig(tmp_path / "rig.toml", cameras)
    rt = shoe_tracks(cameras, frames=80, points=30, seed=4)
    np.savez(tmp_path / "tracks.npz", uv=rt.uv, visible=rt.visible)
    return tmp_path, rt


def test_triangulate_with_match_recovers_the_lab_points(rig_and_tracks, capsys):
    d, rt = rig_and_tracks
    assert main(["triangulate", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"), "--match",
                 "--out", str(d / "points.npz")]) == 0
    with np.load(d / "points.npz", allow_pickle=False) as f:
        xyz, err, n = f["xyz"], f["reprojection_px"], f["n_cameras"]
    assert xyz.shape[0] == 80 and xyz.shape[2] == 3 and err.shape == n.shape == xyz.shape[:2]
    assert np.isnan(xyz[n < 2]).all() and np.nanmax(err) < 1e-3
    # each triangulated point is one of the true points (the TOML keeps 1e-12 m)
    ok = np.isfinite(xyz[..., 0])
    nearest = np.min(np.linalg.norm(xyz[:, :, None] - rt.xyz[:, None], axis=-1), axis=2)
    assert nearest[ok].max() < 1e-3


def test_match_writes_corresponding_tracks(rig_and_tracks, capsys):
    d, rt = rig_and_tracks
    assert main(["match", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"),
                 "--out", str(d / "matched.npz")]) == 0
    with np.load(d / "matched.npz", allow_pickle=False) as f:
        index, uv = f["index"], f["uv"]
    assert uv.shape[2] == index.shape[1] and index.shape[0] == 3
    for g in range(index.shape[1]):
        truth = {rt.order[c, index[c, g]] for c in range(3) if index[c, g] >= 0}
        assert len(truth) == 1


def test_triangulate_with_basis_writes_lab_shapes(rig_and_tracks, capsys):
    """--basis K: the homogeneous factorisation of the triangulated points, in the lab frame;
    noise-free tracks of the K = 3 shoe, so the model's lab positions meet the truth where
    triangulated."""
    d, rt = rig_and_tracks
    shapes = d / "shapes.npz"
    assert main(["triangulate", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"), "--match",
                 "--basis", "3", "--shapes", str(shapes), "--out", str(d / "points.npz")]) == 0
    with np.load(d / "points.npz", allow_pickle=False) as f:
        tri = f["xyz"]
    with np.load(shapes, allow_pickle=False) as f:
        xyz, T, basis, coeffs = f["xyz"], f["T_world_object"], f["basis"], f["coeffs"]
    assert T.shape == (80, 4, 4) and basis.shape[0] == 3 and coeffs.shape == (80, 3)
    seen = np.isfinite(tri[..., 0])
    assert np.sqrt(np.mean(np.sum((xyz[seen] - tri[seen]) ** 2, axis=-1))) < 0.5
    assert main(["triangulate", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"),
                 "--basis", "3", "--out", str(d / "p2.npz")]) == 2
    _one_line_error(capsys, "expected --basis K and --shapes SHAPES.npz together")


def test_match_reads_one_tracks_file_per_camera(rig_and_tracks, capsys):
    """As `skel track` writes them: one file per camera, each with its own features (here
    camera 2 keeps only 20 of its tracks)."""
    d, rt = rig_and_tracks
    files = []
    for c in range(3):
        keep = slice(None) if c < 2 else slice(0, 20)
        files.append(d / f"cam{c}.npz")
        np.savez(files[-1], uv=rt.uv[c:c + 1, :, keep], visible=rt.visible[c:c + 1, :, keep])
    assert main(["match", *map(str, files), "--rig", str(d / "rig.toml"),
                 "--out", str(d / "matched.npz")]) == 0
    with np.load(d / "matched.npz", allow_pickle=False) as f:
        index = f["index"]
    assert index.shape[0] == 3 and index[2].max() < 20
    for g in range(index.shape[1]):
        assert len({rt.order[c, index[c, g]] for c in range(3) if index[c, g] >= 0}) == 1
    np.savez(d / "short.npz", uv=rt.uv[2:, :40], visible=rt.visible[2:, :40])
    assert main(["match", str(files[0]), str(files[1]), str(d / "short.npz"), "--rig",
                 str(d / "rig.toml"), "--out", str(d / "m2.npz")]) == 2
    _one_line_error(capsys, "expected the same number of frames in every file")


def test_tracks_with_another_camera_count_are_one_line(rig_and_tracks, capsys):
    d, rt = rig_and_tracks
    np.savez(d / "two.npz", uv=rt.uv[:2], visible=rt.visible[:2])
    assert main(["triangulate", str(d / "two.npz"), "--rig", str(d / "rig.toml"),
                 "--out", str(d / "p.npz")]) == 2
    _one_line_error(capsys, "the tracks have 2 cameras but the rig has 3")


def test_rig_missing_a_field_is_one_line(rig_and_tracks, capsys):
    d, _ = rig_and_tracks
    rig_toml = tomllib.loads((d / "rig.toml").read_text())
    for section in rig_toml.values():
        section.pop("matrix", None)
    (d / "bad.toml").write_text(tomli_w.dumps(rig_toml))
    assert main(["triangulate", str(d / "tracks.npz"), "--rig", str(d / "bad.toml"),
                 "--out", str(d / "p.npz")]) == 2
    _one_line_error(capsys, "missing matrix")


def test_match_with_frames_gives_the_matching_the_images(rig_and_tracks, capsys):
    """--frames: the videos of the tracks (here one folder of PNGs per camera) go to the
    matching as its images, so the command's order is that of `match_tracks` with the same
    images (and still right); a wrong number of videos, images of another size than the
    rig's camera, or --frames without --match, is one line."""
    from skel.cameras.match import match_tracks
    from skel.pipeline.cameras import read_frames

    d, rt = rig_and_tracks
    cameras = read_rig(d / "rig.toml")
    rng = np.random.default_rng(5)
    folders = []
    for c, cam in enumerate(cameras):
        width, height = cam.size
        texture = cv2.GaussianBlur(rng.random((height, width)).astype(np.float32), (0, 0), 2.0)
        image = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        folder = d / f"video{c}"
        folder.mkdir()
        for f in range(rt.uv.shape[1]):
            cv2.imwrite(str(folder / f"{f:03d}.png"), image)
        folders.append(str(folder))
    assert main(["match", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"),
                 "--frames", *folders, "--out", str(d / "matched.npz")]) == 0
    with np.load(d / "matched.npz", allow_pickle=False) as f:
        index = f["index"]
    expected = match_tracks(cameras, rt.uv, rt.visible,
                            images=[read_frames(folder) for folder in folders])
    np.testing.assert_array_equal(index, expected.index)
    assert index.shape[1] >= 20
    for g in range(index.shape[1]):
        assert len({rt.order[c, index[c, g]] for c in range(3) if index[c, g] >= 0}) == 1
    assert main(["match", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"),
                 "--frames", *folders[:2], "--out", str(d / "m2.npz")]) == 2
    _one_line_error(capsys, "--frames: expected one video or folder of images per camera (3)")
    assert main(["triangulate", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"),
                 "--frames", *folders, "--out", str(d / "p.npz")]) == 2
    _one_line_error(capsys, "give --match too")
    small = d / "small"
    small.mkdir()
    for f in range(rt.uv.shape[1]):
        cv2.imwrite(str(small / f"{f:03d}.png"), np.zeros((120, 160), np.uint8))
    assert main(["match", str(d / "tracks.npz"), "--rig", str(d / "rig.toml"),
                 "--frames", *folders[:2], str(small), "--out", str(d / "m3.npz")]) == 2
    _one_line_error(capsys, "found 160 x 120")
