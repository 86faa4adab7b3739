"""Video stage: videos in, tracked features out, as `skel track` runs it (paper section 3.2).

Features are given in the first frame (FILE.csv with a header ``x,y``, one row a feature, pixels,
and optionally a column ``kind`` of ``reliable`` or ``edge``; one file per video, row i being
the same physical feature in every video) or found automatically in a single video
(`auto_features`). Without a ``kind`` column, a feature is reliable when its patch has 2D texture
(`classify`). Reliable features are tracked with affine Lucas-Kanade (`skel.track.lk`), then
every feature with the rank-constrained multi-frame flow (`skel.track.rank`).

TRACKS.npz holds what `skel nrsfm` reads: ``uv`` (C, F, P, 2) pixels, finite everywhere (the
tracked positions where seen and the low-rank model's elsewhere), ``visible`` (C, F, P) where
the feature was seen; and ``kind`` (P,), ``rank``, ``time`` (F,) seconds.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import SkelError
from ..io.atomic import atomic_path
from ..io.npz import write_arrays
from ..track.lk import check_points, track_affine
from ..track.rank import choose_rank, rank_flow

KINDS = ("reliable", "edge")
BLUE, RED = (255, 0, 0), (0, 0, 255)  # BGR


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


def read_features(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Positions (P, 2) and kinds (P,) or None from FILE.csv (see the module notes)."""
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
            header = [h.strip() for h in (rows[0].keys() if rows else [])]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise SkelError(f"not a readable CSV file ({exc})", source=path) from None
    if not rows or not {"x", "y"} <= set(header):
        raise SkelError(f"expected a header with columns x,y and at least one row, got "
                        f"{header}", source=path)
    xy, kinds = [], []
    for i, row in enumerate(rows, start=2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        try:
            xy.append((float(row["x"]), float(row["y"])))
        except ValueError:
            raise SkelError(f"line {i}: expected numbers x,y, got {row['x']!r},{row['y']!r}",
                            source=path) from None
        if "kind" in row:
            if row["kind"] not in KINDS:
                raise SkelError(f"line {i}: expected kind 'reliable' or 'edge', got "
                                f"{row['kind']!r}", source=path, field="kind")
            kinds.append(row["kind"])
    return np.array(xy), (np.array(kinds) if "kind" in header else None)


def _eigen(frame: np.ndarray, window: int):
    """Smallest and largest eigenvalue of the structure tensor over a window, per pixel."""
    img = frame.astype(np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
    box = (window, window)
    a, b, c = (cv2.boxFilter(v, -1, box) for v in (gx * gx, gx * gy, gy * gy))
    root = np.sqrt(((a - c) / 2) ** 2 + b ** 2)
    return (a + c) / 2 - root, (a + c) / 2 + root


def classify(frame: np.ndarray, xy: np.ndarray, *, window: int = 15,
             ratio: float = 0.1) -> np.ndarray:
    """"reliable" where the patch's structure tensor has both eigenvalues large (2D texture:
    the smaller at least ``ratio`` times the larger), "edge" elsewhere."""
    lo, hi = _eigen(frame, window)
    i = np.clip(np.rint(xy[:, 1]).astype(int), 0, frame.shape[0] - 1)
    j = np.clip(np.rint(xy[:, 0]).astype(int), 0, frame.shape[1] - 1)
    return np.where(lo[i, j] >= ratio * np.maximum(hi[i, j], 1e-9), "reliable", "edge")


def auto_features(frame: np.ndarray, *, reliable: int = 30, edge: int = 80,
                  window: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """Features in the first frame: the ``reliable`` best corners (cv2.goodFeaturesToTrack,
    Shi-Tomasi), then ``edge`` points of strong 1D texture (large largest eigenvalue, small
    ratio), at least a window apart from each other and from the corners."""
    half = window // 2
    corners = cv2.goodFeaturesToTrack(frame, reliable, 0.01, window, blockSize=7)
    corners = np.zeros((0, 2)) if corners is None else corners.reshape(-1, 2).astype(float)
    lo, hi = _eigen(frame, window)
    score = np.where(lo < 0.1 * hi, hi, 0.0)
    score[:half + 1], score[-half - 1:], score[:, :half + 1], score[:, -half - 1:] = 0, 0, 0, 0
    threshold = 0.05 * score.max() if score.max() > 0 else np.inf
    ys, xs = np.nonzero((score >= threshold) & (score == cv2.dilate(score, np.ones((3, 3)))))
    order = np.argsort(-score[ys, xs], kind="stable")
    chosen = list(corners)
    edges = []
    for k in order:
        p = np.array([xs[k], ys[k]], float)
        if chosen and np.min(np.linalg.norm(np.array(chosen) - p, axis=1)) < window:
            continue
        chosen.append(p)
        edges.append(p)
        if len(edges) == edge:
            break
    xy = np.concatenate([corners, np.array(edges).reshape(-1, 2)])
    kind = np.array(["reliable"] * len(corners) + ["edge"] * len(edges))
    return xy, kind


def track(videos, features, *, rank: int | None, kind=None, window: int = 15,
          refresh: int = 10, fps: float = 30.0, progress=None) -> TrackResult:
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
    progress : callable, optional
        ``progress(step, done, total)``.

    Returns
    -------
    TrackResult
    """
    frames = np.stack([np.asarray(v) for v in videos])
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

    def step(done, total):
        if progress is not None:
            progress(f"rank-constrained flow, r = {rank}", done, total)
    result = rank_flow(frames, x0, tracks, known, ~reliable, rank=rank, progress=step)
    return TrackResult(uv=result.uv, visible=result.observed, kind=kind, rank=rank, fps=fps)


def write_tracks(path, result: TrackResult, *, overwrite: bool = False) -> None:
    """Write TRACKS.npz (see the module notes) through a temporary file."""
    n_frames = result.uv.shape[1]
    write_arrays(path, {"uv": result.uv, "visible": result.visible,
                        "kind": result.kind.astype(str), "rank": np.array(result.rank),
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
