"""Video stage: videos in, tracked features out, as `skel track` runs it (paper section 3.2).

Features are given in the first frame (a features CSV, `skel.io.points.read_features`, one per
video, row i the same physical feature in every video) or found automatically in a single video
(`skel.track.features.auto_features`); without kinds, a feature is reliable when its patch has
2D texture (`skel.track.features.classify`). Reliable features are tracked with affine
Lucas-Kanade (`skel.track.lk`), then every feature with the rank-constrained multi-frame flow
(`skel.track.rank`); the result is written as TRACKS.npz (`skel.io.tracks`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import SkelError
from ..io.atomic import atomic_path
from ..io.points import KINDS, read_features  # noqa: F401 (re-exported)
from ..io.tracks import write_tracks as _write_tracks
from ..track.features import auto_features, classify  # noqa: F401 (re-exported)
from ..track.lk import check_points, inside, track_affine
from ..track.rank import MIN_AREA, choose_rank, model_warps, rank_flow

BLUE, RED = (255, 0, 0), (0, 0, 255)  # BGR
REDETECT_PASSES = 1
# Half side of the square searched about the rank model's prediction, pixels: where the model
# holds, its predictions of the lost reliable features are within a pixel (the shoe of
# bench/bench_track.py: median 0.4 px), and patches found farther off are mostly other texture
# (beyond 3 px, two in three more than 2 px from the truth).
SEARCH_PX = 3.0
# A patch the rank model shows at less than `skel.track.rank.MIN_AREA` of its first area (the
# surface within about 15 degrees of edge-on, turned away, or a warp the model cannot give) is
# not looked for.


@dataclass(frozen=True)
class TrackResult:
    """The tracks of a study.

    Attributes
    ----------
    uv : ndarray of shape (C, F, P, 2)
        Positions in every frame, pixels.
    visible : ndarray of bool, shape (C, F, P)
        Seen there (tracked, or the patch matched).
    kind : ndarray of str, shape (P,)
        "reliable" or "edge".
    rank : int
    fps : float
    """

    uv: np.ndarray
    visible: np.ndarray
    kind: np.ndarray
    rank: int
    fps: float


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def read_image_folder(path) -> np.ndarray:
    """Grey frames (F, H, W) uint8 of a folder of images, in the order of their names."""
    path = Path(path)
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise SkelError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder", source=path)
    frames = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SkelError("not a readable image", source=p)
        if frames and img.shape != frames[0].shape:
            raise SkelError(f"expected every image of the folder to be {frames[0].shape[1]} x "
                            f"{frames[0].shape[0]}, got {img.shape[1]} x {img.shape[0]}",
                            source=p)
        frames.append(img)
    return np.stack(frames)


def read_video(path, *, folder_fps: float = 30.0) -> tuple[np.ndarray, float]:
    """Grey frames (F, H, W) uint8 and the frame rate of a video file (cv2.VideoCapture), or
    of a folder of images (one frame each, in name order, at ``folder_fps``)."""
    path = Path(path)
    if path.is_dir():
        frames = read_image_folder(path)
        if len(frames) < 2:
            raise SkelError(f"expected at least 2 images in the folder, found {len(frames)}",
                            source=path)
        return frames, float(folder_fps)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    capture = cv2.VideoCapture(str(path))
    frames = []
    try:
        if not capture.isOpened():
            raise SkelError("not a readable video (OpenCV could not open it)", source=path)
        fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
        declared = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame)
    finally:
        capture.release()
    if len(frames) < 2:
        raise SkelError(f"not a readable video: expected at least 2 frames, decoded "
                        f"{len(frames)}", source=path)
    # Containers estimate their frame count from the duration, so allow a little slack; far
    # fewer frames than declared is a file cut short (a partial copy), not a short recording.
    if declared > 0 and len(frames) < 0.9 * declared - 1:
        raise SkelError(f"truncated video: the container declares {declared} frames, "
                        f"{len(frames)} could be decoded", source=path)
    return np.stack(frames), float(fps) if fps > 0 else 30.0


def track(videos, features, *, rank: int | None, kind=None, window: int = 15,
          refresh: int = 10, fps: float = 30.0, redetect_passes: int = REDETECT_PASSES,
          progress=None) -> TrackResult:
    """Track the features through the videos of a fixed set of cameras.

    Parameters
    ----------
    videos : sequence of ndarray of uint8, shape (F, H, W)
        One grey video per camera, the same F instants.
    features : sequence of ndarray of shape (P, 2)
        Each video's feature positions in its first frame, row i the same feature in all.
    rank : int or None
        Rank of the trajectory space (`skel.track.rank.rank_flow`); None chooses it by
        held-out prediction of the reliable tracks (`skel.track.rank.choose_rank`).
    kind : ndarray of str, shape (P,), optional
        "reliable" or "edge" per feature; by default `classify` on the first video.
    window : int
        Lucas-Kanade patch side, pixels.
    refresh : int
        Frames between reference-patch updates.
    fps : float
        Frame rate, for ``time``.
    redetect_passes : int
        Rounds of re-detection: the reliable features tracked again, each looked for where the
        rank model of the round before predicts it in the frames Lucas-Kanade lost it
        (`skel.track.lk.track_affine`'s ``prediction``; only where the predicted patch keeps
        at least `MIN_AREA` of its first area), then the rank-constrained flow again.
    progress : callable, optional
        ``progress(step, done, total)``.

    Returns
    -------
    TrackResult
    """
    # one video: a view, not a copy (a video of 500 VGA frames is 150 MB)
    frames = np.asarray(videos[0])[None] if len(videos) == 1 else \
        np.stack([np.asarray(v) for v in videos])
    C, F = frames.shape[:2]
    if len(features) != C:
        raise SkelError(f"expected one feature list per video ({C}), got {len(features)}",
                        field="--features")
    height, width = frames.shape[2:]
    x0 = np.stack([check_points(xy, width, height, field="--features") for xy in features])
    P = x0.shape[1]
    if kind is None:
        kind = classify(frames[0, 0], x0[0], window=window)
    kind = np.asarray(kind)
    reliable = kind == "reliable"
    tracks = np.full((C, F, P, 2), np.nan)
    known = np.zeros((C, F, P), bool)
    for c in range(C):
        def step(done, total, c=c):
            if progress is not None:
                progress(f"Lucas-Kanade, camera {c + 1}/{C}", done, total)
        lk = track_affine(frames[c], x0[c, reliable], window=window, refresh=refresh,
                          progress=step)
        tracks[c][:, reliable] = lk.uv
        known[c][:, reliable] = lk.visible

    if rank is None:
        if progress is not None:
            progress("choosing the rank", 0, 1)
        rank, _ = choose_rank(np.nan_to_num(tracks[:, :, reliable]), known[:, :, reliable])

    def step(done, total, label=""):
        if progress is not None:
            progress(f"rank-constrained flow{label}, r = {rank}", done, total)
    result = rank_flow(frames, x0, tracks, known, ~reliable, rank=rank, progress=step)
    if redetect_passes and reliable.any():
        # the reliable features lost by Lucas-Kanade (most of them after turning away and back)
        # looked for where the rank model puts them, tracked on from there; then the flow again
        for n in range(redetect_passes):
            A, det = model_warps(result, x0[0])
            for c in range(C):
                def step_lk(done, total, c=c, n=n):
                    if progress is not None:
                        progress(f"re-detection {n + 1}, camera {c + 1}/{C}", done, total)
                usable = (det[c][:, reliable] > MIN_AREA) & inside(result.uv[c][:, reliable],
                                                                    width, height, window // 2)
                lk = track_affine(frames[c], x0[c, reliable], window=window, refresh=refresh,
                                  prediction=(result.uv[c][:, reliable], A[c][:, reliable],
                                              usable), search_px=SEARCH_PX, progress=step_lk)
                tracks[c][:, reliable] = lk.uv
                known[c][:, reliable] = lk.visible
            result = rank_flow(frames, x0, tracks, known, ~reliable, rank=rank,
                               progress=lambda d, t, n=n: step(d, t, f" (pass {n + 2})"))
    return TrackResult(uv=result.uv, visible=result.observed, kind=kind, rank=rank, fps=fps)


def write_tracks(path, result: TrackResult, *, overwrite: bool = False) -> None:
    """Write TRACKS.npz (`skel.io.tracks.write_tracks`) with the kinds, rank and times."""
    n_frames = result.uv.shape[1]
    _write_tracks(path, result.uv, result.visible,
                  extra={"kind": result.kind.astype(str), "rank": np.array(result.rank),
                         "time": np.arange(n_frames) / result.fps}, overwrite=overwrite)


def write_overlay(path, videos, result: TrackResult, *, camera: int = 0,
                  overwrite: bool = False) -> None:
    """An MP4 of one camera's video with its tracks: reliable features as hollow blue circles,
    edge features as filled red ones (the paper's Figure 4); unseen entries are not drawn."""
    path = Path(path)
    frames = np.asarray(videos[camera])
    height, width = frames.shape[1:]
    with atomic_path(path, overwrite=overwrite) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), result.fps,
                                 (width, height))
        if not writer.isOpened():
            raise SkelError("cannot open an MP4 writer (mp4v)", source=path)
        try:
            for f, frame in enumerate(frames):
                img = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                for p, (x, y) in enumerate(result.uv[camera, f]):
                    if not result.visible[camera, f, p]:
                        continue
                    centre = (int(round(x * 4)), int(round(y * 4)))
                    if result.kind[p] == "reliable":
                        cv2.circle(img, centre, 16, BLUE, 1, cv2.LINE_AA, shift=2)
                    else:
                        cv2.circle(img, centre, 12, RED, -1, cv2.LINE_AA, shift=2)
                writer.write(img)
        finally:
            writer.release()


__all__ = ["TrackResult", "read_video", "read_features", "classify", "auto_features", "track",
           "write_tracks", "write_overlay", "KINDS"]
