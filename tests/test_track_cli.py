"""`skel track`: a video and a feature list in, TRACKS.npz that `skel nrsfm` reads and an overlay
MP4 out; a clear one-line error for an unreadable video, features outside the image and an
existing output."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from skel.cli import main
from skel.pipeline.nrsfm import read_tracks
from skel.synth.video import plane, write_video
from skel.track.features import classify


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    folder = tmp_path_factory.mktemp("track")
    video = plane(frames=24, seed=0, noise=1.0)
    write_video(folder / "plane.avi", video.frames)
    features = folder / "features.csv"
    rows = ["x,y,kind"] + [f"{x:.4f},{y:.4f},{k}" for (x, y), k in zip(video.uv[0], video.kind)]
    features.write_text("\n".join(rows) + "\n")
    return folder, video


def test_writes_tracks_that_nrsfm_reads_and_an_overlay(study, tmp_path, capsys):
    folder, video = study
    out, overlay = tmp_path / "tracks.npz", tmp_path / "overlay.mp4"
    assert main(["track", str(folder / "plane.avi"), "--features", str(folder / "features.csv"),
                 "--rank", "3", "--out", str(out), "--overlay", str(overlay)]) == 0
    assert "18 features (12 reliable, 6 edge), 1 camera(s), rank 3" in capsys.readouterr().out
    tracks = read_tracks(out)
    assert tracks.uv.shape == (1, 24, 18, 2)
    # the order of the features given, and the positions of the truth (FFV1 is lossless)
    error = np.linalg.norm(tracks.uv[0] - video.uv, axis=-1)[tracks.visible[0]]
    assert np.sqrt(np.mean(error ** 2)) < 0.3
    assert tracks.visible.mean() > 0.9
    with np.load(out, allow_pickle=False) as data:
        assert list(data["kind"]) == list(video.kind)
        assert np.isfinite(data["uv"]).all()     # unseen entries filled from the model
    capture = cv2.VideoCapture(str(overlay))
    ok, frame = capture.read()
    capture.release()
    assert ok and frame.shape == (200, 200, 3)
    x, y = np.rint(video.uv[0, -1]).astype(int)            # an edge feature: filled red
    b, g, r = frame[y, x].astype(int)
    assert r > 150 and b < 100


def test_auto_features_and_auto_rank(study, tmp_path, capsys):
    folder, video = study
    out = tmp_path / "tracks.npz"
    assert main(["track", str(folder / "plane.avi"), "--features", "auto", "--reliable", "10",
                 "--edge", "5", "--rank", "auto", "--out", str(out)]) == 0
    assert "rank " in capsys.readouterr().out
    with np.load(out, allow_pickle=False) as data:
        kind = data["kind"]
    assert (kind == "reliable").sum() == 10 and (kind == "edge").sum() == 5


def test_features_are_classified_by_their_texture(study):
    _, video = study
    assert list(classify(video.frames[0], video.uv[0])) == list(video.kind)


def test_unreadable_video_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "broken.avi"
    bad.write_text("not a video")
    assert main(["track", str(bad), "--rank", "3", "--out", str(tmp_path / "t.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("skel: error:") and "broken.avi" in err and "video" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "t.npz").exists()


def test_features_outside_the_image_are_a_one_line_error(study, tmp_path, capsys):
    folder, _ = study
    features = tmp_path / "outside.csv"
    features.write_text("x,y\n50,60\n120,80\n80,100\n60,40\n250,10\n")
    assert main(["track", str(folder / "plane.avi"), "--features", str(features), "--rank", "3",
                 "--out", str(tmp_path / "t.npz")]) == 2
    err = capsys.readouterr().err
    assert "--features" in err and "outside the 200 x 200 image" in err and "#4" in err


def test_an_existing_output_is_kept_without_overwrite(study, tmp_path, capsys):
    folder, _ = study
    out = tmp_path / "tracks.npz"
    out.write_bytes(b"keep me")
    args = ["track", str(folder / "plane.avi"), "--features", str(folder / "features.csv"),
            "--rank", "3", "--out", str(out)]
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"keep me"
    assert main(args + ["--overwrite"]) == 0
    assert read_tracks(out).n_points == 18


def test_visible_all_passes_the_low_rank_fill_as_seen(study, tmp_path):
    folder, video = study
    out = tmp_path / "tracks.npz"
    assert main(["track", str(folder / "plane.avi"), "--features", str(folder / "features.csv"),
                 "--rank", "3", "--visible", "all", "--out", str(out)]) == 0
    tracks = read_tracks(out)
    assert tracks.visible.all()
    error = np.linalg.norm(tracks.uv[0] - video.uv, axis=-1)
    assert np.sqrt(np.mean(error ** 2)) < 0.3


def test_track_reads_a_folder_of_images(study, tmp_path, capsys):
    """A folder of frames (as a renderer writes them) is a video: the same tracks as from the
    lossless video of the same frames."""
    source, video = study
    folder = tmp_path / "frames"
    folder.mkdir()
    for f, frame in enumerate(video.frames):
        cv2.imwrite(str(folder / f"{f + 1:04d}.png"), frame)
    features = str(source / "features.csv")
    out = tmp_path / "tracks.npz"
    assert main(["track", str(folder), "--features", features, "--rank", "3", "--out",
                 str(out)]) == 0
    tracks = read_tracks(out)
    assert tracks.uv.shape == (1, 24, 18, 2) and tracks.visible.mean() > 0.9
    error = np.linalg.norm(tracks.uv[0] - video.uv, axis=-1)[tracks.visible[0]]
    assert np.sqrt(np.mean(error ** 2)) < 0.3
    (folder / "0003.png").write_bytes(b"not an image")
    assert main(["track", str(folder), "--features", features, "--rank", "3", "--out",
                 str(tmp_path / "t2.npz")]) == 2
    assert "0003.png: not a readable image" in capsys.readouterr().err
