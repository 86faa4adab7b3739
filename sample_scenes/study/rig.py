"""Table 4 end to end on rendered video: the shoe and a checkerboard rendered
by Blender from a rig of calibrated cameras (`skel.synth.rig_video`, `skel_addon.rig_render`),
then every step a lab would run on its own footage:

1. calibration from the board images (`skel.pipeline.cameras.calibrate_sources`, board pose 0
   on the floor = the lab frame), scored against the cameras the scene was rendered with;
2. tracking in each camera's video on its own (`skel.pipeline.track.track`, rank chosen
   automatically) from the features that camera sees in the first frame (given, as a lab
   would click or list them), in a shuffled order per camera;
3. automatic correspondence between the cameras (`skel.cameras.match`), scored against the
   truth; triangulation with the *calibrated* rig; homogeneous factorisation with K = 1..5 and
   a Spoor & Veldpaus rigid fit (`skel_study.study.video.table4_models`);
4. the RMS 3D error (mm) in the lab frame against the scene's true feature positions, with no
   alignment (the calibration fixes position, orientation and scale).

Nothing here renders: the images come as folders (``board`` and ``shoe``, one per camera).
"""

from __future__ import annotations

import time

import numpy as np

from skel.errors import SkelError
from skel.geometry import rotation_angle_deg
from . import figure_path, plain, pyplot, save_figure, section
from .video import KS, PAPER_TABLE4_MM, TABLE4_NAMES, _against_paper, _tick

BOARD_SPEC = "checkerboard:9x6:30"
# 100 frames of a motion that spans 300: about 1.7 px of image motion per frame (median)
RIG = dict(cameras=3, frames=100, motion_frames=300, reliable=30, edge=80, board_images=20,
           seed=0)


def scene(**overrides):
    """The study's rig scene (`RIG`, with ``overrides``)."""
    from skel.synth.cameras import BoardSpec
    from skel.synth.rig_video import rig_scene, studio_rig

    p = dict(RIG, **overrides)
    return rig_scene(studio_rig(p["cameras"], seed=p["seed"]), frames=p["frames"],
                     motion_frames=p["motion_frames"], reliable=p["reliable"], edge=p["edge"],
                     board=BoardSpec(9, 6, 30.0), board_images=p["board_images"],
                     seed=p["seed"])


def calibration_rows(truth, calibration) -> list[dict]:
    """Per camera and over all: reprojection RMS (px) and the errors of the calibrated pose and
    focal length against the true cameras."""
    rows = []
    for c, (t, f) in enumerate(zip(truth, calibration.cameras)):
        rows.append({"camera": t.name, "boards_found": int(calibration.n_views[c]),
                     "rms_px": float(calibration.rms_per_camera_px[c]),
                     "position_err_mm": float(np.linalg.norm(t.center - f.center)),
                     "rotation_err_deg": float(rotation_angle_deg(t.R, f.R)),
                     "focal_err_px": float(abs(t.matrix[0, 0] - f.matrix[0, 0]))})
    rows.append({"camera": "all", "boards_found": int(calibration.n_views.sum()),
                 "rms_px": float(calibration.rms_px),
                 "position_err_mm": max(r["position_err_mm"] for r in rows),
                 "rotation_err_deg": max(r["rotation_err_deg"] for r in rows),
                 "focal_err_px": max(r["focal_err_px"] for r in rows)})
    return rows


def track_cameras(rig, shoe_folders, *, seed: int = 0, progress=None):
    """Each camera's video tracked on its own; returns ``(uv (C, F, P, 2), visible, order
    (C, P), rows)`` with ``order[c, j]`` the true feature of track j of camera c (-1 for
    padding) and one row of tracking errors (px, against the true projections where the
    feature is visible and tracked) per camera."""
    from skel.pipeline.track import read_video, track

    rng = np.random.default_rng(seed + 29)
    n_cam, n_frames = len(rig.cameras), len(rig.coeffs)
    counts = rig.tracked.sum(axis=1)
    width = int(counts.max())
    uv = np.full((n_cam, n_frames, width, 2), np.nan)
    vis = np.zeros((n_cam, n_frames, width), bool)
    order = np.full((n_cam, width), -1)
    rows = []
    for c, folder in enumerate(shoe_folders):
        frames, _ = read_video(folder)
        if frames.shape[0] != n_frames:
            raise SkelError(f"expected {n_frames} frames, found {frames.shape[0]}",
                            source=folder)
        index, uv0, kind = rig.features(c)
        perm = rng.permutation(len(index))
        index, uv0, kind = index[perm], uv0[perm], kind[perm]
        start = time.perf_counter()
        res = track([frames], [uv0], rank=None, kind=kind, fps=rig.fps)
        seconds = time.perf_counter() - start
        n = len(index)
        uv[c, :, :n], vis[c, :, :n], order[c, :n] = res.uv[0], res.visible[0], index
        truth = rig.uv[c][:, index]
        seen = rig.visible[c][:, index] & res.visible[0]
        err = np.linalg.norm(res.uv[0] - truth, axis=-1)
        row = {"camera": rig.cameras[c].name, "features": n, "rank": int(res.rank)}
        for name in ("reliable", "edge"):
            sel = seen & (kind == name)[None]
            row[f"{name}_px"] = float(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() \
                else float("nan")
        row["tracked"] = float(seen.sum() / max(rig.visible[c][:, index].sum(), 1))
        row["seconds"] = seconds
        rows.append(row)
        _tick(progress, c + 1, n_cam + len(KS))
    return uv, vis, order, rows


def scores(rig, folders: dict, *, progress=None) -> dict:
    """The whole study on rendered ``folders`` (``{"board": [...], "shoe": [...]}``, one folder
    per camera in the rig's order): calibration, tracking, matching and Table 4 rows."""
    from skel.cameras.match import match_quality
    from skel.pipeline.cameras import calibrate_sources
    from skel.pipeline.track import read_video
    from .video import table4_models

    start = time.perf_counter()
    cal = calibrate_sources(folders["board"], BOARD_SPEC, origin_frame=0)
    seconds = {"calibration": time.perf_counter() - start}
    start = time.perf_counter()
    uv, vis, order, tracking = track_cameras(rig, folders["shoe"], progress=progress)
    seconds["tracking"] = time.perf_counter() - start

    def truth_of(m):
        first = np.argmax(m.index >= 0, axis=0)
        points = order[first, m.index[first, np.arange(m.index.shape[1])]]
        return rig.xyz[:, points]

    n_cam = len(rig.cameras)
    start = time.perf_counter()
    images = [read_video(folder)[0] for folder in folders["shoe"]]
    rows, m = table4_models(cal.cameras, uv, vis, truth_of, images=images,
                            progress=lambda d, n: _tick(progress, n_cam + d, n_cam + n))
    seconds["table4"] = time.perf_counter() - start
    # recall over the true pairs trusted together in >= 10 frames, and in >= 1 (every pair a
    # matcher could have seen together; the stricter figure)
    precision, recall = match_quality(m.index, order, vis, min_frames=10)
    _, recall_any = match_quality(m.index, order, vis, min_frames=1)
    return {"calibration": calibration_rows(rig.cameras, cal), "tracking": tracking,
            "matching": {"precision": precision, "recall": recall,
                         "recall_seen_once": recall_any, "points": int(m.index.shape[1])},
            "table4": rows, "seconds": seconds}


def _frames_figure(folders, rig, path) -> None:
    """The first shoe frame of every camera with its tracked features' true positions."""
    import cv2

    from skel.pipeline.track import IMAGE_SUFFIXES

    plt = pyplot()
    n = len(folders)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 2.6))
    for c, (ax, folder) in enumerate(zip(np.atleast_1d(axes), folders)):
        first = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[0]
        ax.imshow(cv2.imread(str(first), cv2.IMREAD_GRAYSCALE), cmap="gray", vmin=0, vmax=255)
        index, uv0, kind = rig.features(c)
        for name, style in (("reliable", dict(facecolors="none", edgecolors="tab:blue")),
                            ("edge", dict(color="tab:red"))):
            sel = kind == name
            ax.scatter(uv0[sel, 0], uv0[sel, 1], s=10, linewidths=0.8, **style)
        ax.set_title(f"{rig.cameras[c].name}: {len(index)} features", fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def report_section(out, rig, folders: dict, result: dict) -> dict:
    """The report's section on the rendered rig (see the module notes)."""
    cal, trk, mat, rows = (result[k] for k in ("calibration", "tracking", "matching", "table4"))
    seen_mm = {r["model"]: r["skel_seen_mm"] for r in rows}
    every_mm = {r["model"]: r["skel_mm"] for r in rows}
    path, rel = figure_path(out, "table4_rendered")
    _against_paper(path, [seen_mm[f"K = {k}"] for k in KS], "Skel (triangulated entries)", [
        (seen_mm["rigid (S&V)"], "tab:blue", "--", "Skel rigid (S&V)"),
        (seen_mm["triangulated"], "tab:green", ":", "triangulated")], PAPER_TABLE4_MM,
        ylabel="RMS 3D error (mm)", title="Table 4 end to end: Blender-rendered shoe")
    frames_path, frames_rel = figure_path(out, "rig_frames")
    _frames_figure(folders["shoe"], rig, frames_path)
    best = min(KS, key=lambda k: seen_mm[f"K = {k}"])
    every = cal[-1]
    text = (
        f"The synthetic shoe and a {BOARD_SPEC.split(':', 1)[1]} checkerboard rendered by "
        f"Blender (Workbench, {rig.cameras[0].size[0]} x {rig.cameras[0].size[1]}) from "
        f"{len(rig.cameras)} cameras (`skel.synth.rig_video`, `skel_addon.rig_render`): "
        f"{len(rig.T_lab_board)} board images per camera, {len(rig.coeffs)} frames of the "
        "shoe. Everything after the render uses the images alone: the rig is calibrated from "
        f"the board images (reprojection RMS {every['rms_px']:.3f} px; worst camera "
        f"{every['position_err_mm']:.2f} mm and {every['rotation_err_deg']:.3f} deg from the "
        "cameras the scene was rendered with); each camera's video is tracked on its own "
        "from the features it sees in the first frame, in a shuffled order; the cameras' "
        f"tracks are matched automatically (precision {mat['precision']:.3f}, recall "
        f"{mat['recall']:.3f} over the pairs seen together in at least 10 frames, "
        f"{mat['recall_seen_once']:.3f} over those seen together at all; "
        f"{mat['points']} points), triangulated with the calibrated rig and factorised. "
        "Error: RMS 3D distance (mm) to the true lab position, no alignment, over the "
        "triangulated entries and over every matched point of every frame. Lowest where "
        f"triangulated at K = {best} ({seen_mm[f'K = {best}']:.2f} mm) against "
        f"{seen_mm['rigid (S&V)']:.2f} mm rigid and {seen_mm['triangulated']:.2f} mm for the "
        "triangulated points themselves; the paper's numbers are from its real shoe video.")
    tables = [
        {"caption": "Table 4 end to end: RMS 3D error per point per frame (mm) in the lab "
                    "frame, Blender-rendered shoe, calibrated from rendered board images, "
                    "tracked and matched automatically, beside the paper's",
         "header": ["model", "Skel RMS, triangulated entries (mm)",
                    "Skel RMS, every matched point (mm)", "paper (mm)"],
         "rows": [[TABLE4_NAMES.get(r["model"], r["model"]), plain(seen_mm[r["model"]]),
                   plain(every_mm[r["model"]]), plain(r["paper_mm"])] for r in rows]},
        {"caption": "Calibration from the rendered board images against the true cameras",
         "header": ["camera", "boards found", "RMS (px)", "position error (mm)",
                    "rotation error (deg)", "focal length error (px)"],
         "rows": [[r["camera"], r["boards_found"], plain(r["rms_px"]),
                   plain(r["position_err_mm"]), plain(r["rotation_err_deg"]),
                   plain(r["focal_err_px"])] for r in cal]},
        {"caption": "Tracking in each camera against the true projections (where visible and "
                    "tracked)",
         "header": ["camera", "features", "rank", "reliable RMS (px)", "edge RMS (px)",
                    "fraction tracked", "time (s)"],
         "rows": [[r["camera"], r["features"], r["rank"], plain(r["reliable_px"]),
                   plain(r["edge_px"]), plain(r["tracked"]), plain(r["seconds"])]
                  for r in trk]}]
    return section("table4_rendered", "Table 4 end to end: the shoe rendered by Blender from "
                   "calibrated cameras", text, tables=tables,
                   figures=[{"path": frames_rel, "caption": "First frame of each camera with "
                             "the features it tracks (reliable hollow blue, edge filled red)"},
                            {"path": rel, "caption": "RMS 3D error (mm, triangulated entries) "
                             "against K, end to end from rendered images; the paper's "
                             "Table 4 in grey"}])


def folders_of(root, n_cameras: int) -> dict:
    """``{"board": [...], "shoe": [...]}``: the folders `skel_addon.rig_render.render` writes
    under ``root``, one per camera."""
    from pathlib import Path

    root = Path(root)
    return {name: [root / name / f"cam_{c + 1}" for c in range(n_cameras)]
            for name in ("board", "shoe")}


def table4_rendered(out, *, folder, progress=None, **params) -> dict:
    """The report's section on the rig rendered into ``folder`` (`folders_of`) from the scene
    `scene(**params)`."""
    rig = scene(**params)
    folders = folders_of(folder, len(rig.cameras))
    missing = [str(f) for fs in folders.values() for f in fs if not f.is_dir()]
    if missing:
        raise SkelError(f"the rendered rig is missing ({', '.join(missing)}); render it with "
                        "skel_addon.rig_render first", source=folder)
    result = scores(rig, folders, progress=progress)
    return dict(report_section(out, rig, folders, result), scores=result)


__all__ = ["scene", "scores", "report_section", "table4_rendered", "folders_of",
           "calibration_rows", "track_cameras",
           "BOARD_SPEC", "RIG"]
