"""Calibrated cameras as `skel calibrate`, `skel match` and `skel triangulate` run them, and the
calibrated markerless pipeline (paper section 2.6): tracks of a rig -> correspondence ->
triangulation -> homogeneous factorisation with K basis shapes, in the lab frame.

Files (all in `skel.io`, layouts in ``docs/formats.md``): the rig TOML (`skel.io.rig`), the
TRACKS.npz read (one of all cameras, or one per camera stacked by `stack_tracks`), MATCHED.npz
(`write_matched`), POINTS.npz (`write_points`) and SHAPES.npz with lab poses
(`write_lab_shapes`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..cameras.calibrate import Calibration, calibrate_rig, detect, parse_board
from ..cameras.match import Matching, match_tracks, reorder
from ..cameras.rig import read_rig, write_rig
from ..cameras.triangulate import Triangulation, check_tracks_for_rig, triangulate
from ..errors import SkelError
from ..geometry import fit_rigid
from ..io import points as points_io
from ..io import shapes as shapes_io
from ..io import tracks as tracks_io
from ..nrsfm.homogeneous import HomogeneousResult, homogeneous_factorization
from ..types import Tracks
from .track import IMAGE_SUFFIXES, read_image_folder, read_video  # noqa: F401 (re-exported)


def read_frames(source) -> list[np.ndarray]:
    """Grey frames of one camera: a folder of images (sorted by name) or a video file."""
    source = Path(source)
    if source.is_dir():
        return list(read_image_folder(source))   # calibration: one image is enough
    if not source.is_file():
        raise SkelError("no such file or folder", source=source)
    frames, _ = read_video(source)      # the tracking stage's reader: truncation checked too
    return list(frames)


def calibrate_sources(sources, board_spec: str, *, origin_frame: int | None = None,
                      refine_intrinsics: bool = True, progress=None) -> Calibration:
    """Calibrate a rig from one image folder or video per camera (frame f of each taken at the
    same instant) showing the board ``board_spec`` (see `skel.cameras.calibrate.parse_board`)."""
    board = parse_board(board_spec)
    if len(sources) < 1:
        raise SkelError("expected at least one camera's images or video", field="sources")
    detections, sizes, names = [], [], []
    counts = []
    for i, src in enumerate(sources):
        frames = read_frames(src)
        counts.append(len(frames))
        sizes.append((frames[0].shape[1], frames[0].shape[0]))
        names.append(Path(src).stem or f"cam_{i + 1}")
        found = []
        for f, img in enumerate(frames):
            found.append(detect(img, board))
            if progress:
                progress(i, f + 1, len(frames))
        if not any(d is not None for d in found):
            raise SkelError(f"the board {board_spec} was not found in any of the "
                            f"{len(frames)} frames", source=src)
        detections.append(found)
    if len(set(counts)) > 1:
        raise SkelError(f"the cameras have different numbers of frames ({counts}); frames "
                        f"must be taken at the same instants", field="sources")
    if len(set(names)) < len(names):
        names = [f"cam_{i + 1}" for i in range(len(names))]
    return calibrate_rig(detections, board, sizes, names=names, origin_frame=origin_frame,
                         refine_intrinsics=refine_intrinsics)


def write_calibration(path, calibration: Calibration, *, board_spec: str = "",
                      overwrite: bool = False) -> None:
    """rig.toml with the reprojection RMS (px) in ``[metadata] error``."""
    write_rig(path, calibration.cameras, overwrite=overwrite,
              metadata={"adjusted": True, "error": calibration.rms_px, "board": board_spec,
                        "lab_frame": calibration.lab_frame})


def stack_tracks(tracks, sources=None) -> Tracks:
    """One Tracks of all cameras from several (one file per camera, as `skel track` writes
    each camera's own features): cameras in the order given, each keeping its own features,
    padded with unseen columns to the largest count. All must have the same frames."""
    tracks = list(tracks)
    sources = list(sources) if sources is not None else [None] * len(tracks)
    if len(tracks) == 1:
        return tracks[0]
    frames = [t.uv.shape[1] for t in tracks]
    if len(set(frames)) > 1:
        raise SkelError(f"expected the same number of frames in every file, got {frames}",
                        source=sources[int(np.argmin(frames))], field="uv")
    n = max(t.uv.shape[2] for t in tracks)
    uv, vis = [], []
    for t in tracks:
        pad = n - t.uv.shape[2]
        uv.append(np.pad(t.uv, ((0, 0), (0, 0), (0, pad), (0, 0)), constant_values=np.nan))
        vis.append(np.pad(t.visible, ((0, 0), (0, 0), (0, pad)), constant_values=False))
    return Tracks(np.concatenate(uv), np.concatenate(vis))


def read_tracks_of_rig(paths) -> tuple[Tracks, Path]:
    """The tracks of one TRACKS.npz of all cameras, or of one file per camera stacked
    (`stack_tracks`); and the file to name in errors (the first)."""
    from .nrsfm import read_tracks

    paths = [Path(p) for p in paths]
    return stack_tracks([read_tracks(p) for p in paths], paths), paths[0]


def _tracks_for_rig(tracks: Tracks, cameras, source=None):
    uv, vis = check_tracks_for_rig(cameras, tracks.uv, tracks.visible, source=source)
    return uv, vis


def read_frames_of_rig(sources, cameras, n_frames: int) -> list[list[np.ndarray]]:
    """Grey frames of every camera (`read_frames`: one folder of images or one video per
    camera, in the rig's order), checked against the rig's cameras (their number and image
    size) and the tracks' frames."""
    if len(sources) != len(cameras):
        raise SkelError(f"expected one video or folder of images per camera ({len(cameras)}), "
                        f"got {len(sources)}", field="frames")
    frames = []
    for src, cam in zip(sources, cameras):
        images = read_frames(src)
        if len(images) != n_frames:
            raise SkelError(f"expected {n_frames} frames (as many as the tracks), found "
                            f"{len(images)}", source=src, field="frames")
        width, height = cam.size
        if images[0].shape[:2] != (height, width):
            raise SkelError(f"expected images of {width} x {height} pixels (camera "
                            f"{cam.name} of the rig), found {images[0].shape[1]} x "
                            f"{images[0].shape[0]}", source=src, field="frames")
        frames.append(images)
    return frames


def match(tracks: Tracks, cameras, *, threshold_px: float = 3.0, source=None, frames=None):
    """``(uv, visible, Matching)``: the tracks re-ordered so that features correspond.

    ``frames`` (`read_frames_of_rig`), when given, add the patches' appearance to the matching,
    which then also leaves out (unseen) the frames where a matched track disagrees with the
    others (`skel.cameras.match.match_tracks`, docs/cameras.md)."""
    uv, vis = _tracks_for_rig(tracks, cameras, source)
    m = match_tracks(cameras, uv, vis, threshold_px=threshold_px, images=frames)
    uv_m, vis_m = reorder(uv, vis, m.index, m.agree)
    return uv_m, vis_m, m


def write_matched(path, uv, visible, matching: Matching, *, overwrite: bool = False) -> None:
    """MATCHED.npz, TRACKS.npz re-ordered so that point g is column g in every camera, with
    the matching (``index``, ``score_px``, ``frames``); `skel nrsfm` and `skel triangulate`
    read it as tracks."""
    tracks_io.write_tracks(path, uv, visible,
                           extra={"index": matching.index, "score_px": matching.score_px,
                                  "frames": matching.frames}, overwrite=overwrite)


def write_points(path, result: Triangulation, *, overwrite: bool = False) -> None:
    """POINTS.npz (`skel.io.points.write_points`): NaN where fewer than two cameras saw a
    point or where it reprojects worse than ``--max-reprojection`` (`drop_outliers`)."""
    points_io.write_points(path, result.xyz, result.reprojection_px, result.n_cameras,
                           overwrite=overwrite)


def load_rig(path):
    return read_rig(path)


@dataclass(frozen=True)
class CalibratedResult:
    """The calibrated pipeline's parts: the matching, the triangulation (of the matched points)
    and the homogeneous factorisation (None when too few points were triangulated)."""

    matching: Matching
    triangulation: Triangulation
    shapes: HomogeneousResult | None


def drop_outliers(tri: Triangulation, max_reprojection_px: float | None) -> Triangulation:
    """The triangulation with the entries that reproject worse than ``max_reprojection_px``
    set to NaN (None: unchanged)."""
    if max_reprojection_px is None:
        return tri
    if not max_reprojection_px > 0:
        raise SkelError(f"expected a positive number of pixels, got {max_reprojection_px}",
                        field="max_reprojection_px")
    bad = tri.reprojection_px > max_reprojection_px            # NaN compares False
    if not bad.any():
        return tri
    return replace(tri, xyz=np.where(bad[..., None], np.nan, tri.xyz),
                   reprojection_px=np.where(bad, np.nan, tri.reprojection_px))


def write_lab_shapes(path, result: HomogeneousResult, *, fps: float = 30.0,
                     overwrite: bool = False) -> None:
    """SHAPES.npz of a calibrated reconstruction: ``points``, ``basis``, ``coeffs`` in the
    object frame (as `skel nrsfm` writes them, for the add-on), plus ``T_world_object``
    (F, 4, 4) lab <- object and ``xyz`` (F, P, 3), the model's lab positions, mm."""
    from ..nrsfm.homogeneous import to_shapes

    if np.isnan(result.coeffs).any():
        bad = np.flatnonzero(np.isnan(result.coeffs).any(axis=1))
        raise SkelError(f"{len(bad)} frames (the first {bad[0]}) had fewer than 3 "
                        "triangulated points and were not fitted", field="--basis")
    shapes = to_shapes(result, np.arange(len(result.coeffs)) / fps)
    shapes_io.write_shapes(path, shapes, method="homogeneous",
                           extra={"T_world_object": result.T_world_object,
                                  "xyz": result.points}, overwrite=overwrite)


def calibrated_pipeline(cameras, uv, visible, *, k: int, matched: bool = False,
                        threshold_px: float = 3.0,
                        max_reprojection_px: float | None = 3.0) -> CalibratedResult:
    """Tracks of a calibrated rig -> (correspondence unless ``matched``) -> triangulation ->
    homogeneous factorisation with ``k`` basis shapes; shapes with absolute pose in the lab
    frame (``T_world_object`` is lab <- object, the object frame being the lab frame at
    frame 0).

    Triangulated entries whose reprojection RMS exceeds ``max_reprojection_px`` (a track that
    drifted off its feature in that frame: its cameras no longer agree) are left out (NaN in
    the triangulation, unseen by the factorisation); None keeps them all.
    """
    uv, vis = check_tracks_for_rig(cameras, uv, visible)
    if matched:
        idx = np.tile(np.arange(uv.shape[2]), (len(cameras), 1))
        m = Matching(idx, np.zeros(uv.shape[2]), np.zeros(uv.shape[2], int))
    else:
        m = match_tracks(cameras, uv, vis, threshold_px=threshold_px)
        uv, vis = reorder(uv, vis, m.index)
    tri = drop_outliers(triangulate(cameras, uv, vis), max_reprojection_px)
    seen = np.isfinite(tri.xyz[..., 0])
    shapes = homogeneous_factorization(np.where(seen[..., None], tri.xyz, 0.0), k=k, mask=seen,
                                       too_few="nan")
    return CalibratedResult(m, tri, shapes)


def rigid_reconstruction(xyz) -> np.ndarray:
    """Spoor & Veldpaus rigid baseline: the shape of the frame with the most triangulated points
    fitted (`skel.geometry.fit_rigid`) to every frame; points missing in that frame stay NaN."""
    seen = np.isfinite(xyz[..., 0])
    ref = xyz[int(np.argmax(seen.sum(axis=1)))]
    T, _ = fit_rigid(ref, xyz)
    return np.einsum("fij,pj->fpi", T[:, :3, :3], ref) + T[:, None, :3, 3]


__all__ = ["stack_tracks", "read_tracks_of_rig", "drop_outliers", "write_lab_shapes",
           "read_frames", "read_frames_of_rig", "calibrate_sources", "write_calibration", "match", "write_matched",
           "write_points", "load_rig", "calibrated_pipeline", "CalibratedResult",
           "rigid_reconstruction", "triangulate"]
