"""Calibrated cameras (issue J): calibration, triangulation, correspondence, Table 4, speed.

1. Calibration of a 4-camera rig (800 x 600, lens distortion) from rendered checkerboard
   images (`skel.synth.cameras`, 20 board poses, frame 0 on the floor): reprojection RMS and
   each camera's pose error against the generator, in the lab frame of the floor board.
   Targets: RMS <= 0.3 px, position <= 0.5 mm, rotation <= 0.1 deg.
2. Triangulation of the synthetic shoe's points (projected, with distortion) against the truth
   at 0 / 0.5 / 1 px noise, with the true rig and with the calibrated one.
3. Correspondence: precision and recall of `skel.cameras.match` on shuffled tracks (5 % of the
   entries dropped, self-occlusion), truth = pairs co-visible in >= 10 frames. Targets >= 0.98 /
   0.9.
4. Table 4 on projected tracks: calibrated rig -> match -> triangulate -> homogeneous
   factorisation (K = 1..5) and a Spoor & Veldpaus rigid fit, RMS error (mm) per point per
   frame against the true lab positions, beside the paper's (real shoe video).
5. Speed: triangulating 100 points x 1,000 frames x 4 cameras (target <= 1 s).
"""

from __future__ import annotations

import time

import numpy as np

from common import best_of, report
from skel.cameras.calibrate import calibrate_rig, detect, parse_board
from skel.cameras.match import match_quality, match_tracks
from skel.cameras.triangulate import triangulate
from skel_study.study.rig import calibration_rows
from skel_study.study.video import table4_scores
from skel.synth.cameras import BoardSpec, board_images, board_poses, rig, shoe_tracks

N_CAMERAS = 4
BOARD_POSES = 20
SHOE = dict(frames=200, points=60, seed=0)
TABLE4 = dict(frames=60, points=30, seed=0, noise_px=0.5, missing=0.05)


def calibration():
    truth = rig(N_CAMERAS, seed=0)
    board = parse_board("checkerboard:9x6:60")
    start = time.perf_counter()
    images = board_images(truth, board_poses(BOARD_POSES, seed=0), BoardSpec(9, 6, 60.0))
    detections = [[detect(im, board) for im in row] for row in images]
    cal = calibrate_rig(detections, board, [c.size for c in truth], origin_frame=0)
    seconds = time.perf_counter() - start
    rows = calibration_rows(truth, cal)
    report("cameras_calibration", f"Rig calibration from rendered boards ({BOARD_POSES} poses, "
           f"render + detect + calibrate {seconds:.0f} s); 'all' = RMS and worst camera; "
           "targets RMS <= 0.3 px, <= 0.5 mm, <= 0.1 deg", rows)
    return truth, cal.cameras


def triangulation(truth, calibrated):
    rows = []
    for noise in (0.0, 0.5, 1.0):
        rt = shoe_tracks(truth, noise_px=noise, shuffle=False, **SHOE)
        for name, cams in (("true rig", truth), ("calibrated rig", calibrated)):
            res = triangulate(cams, rt.uv, rt.visible)
            ok = res.n_cameras >= 2
            err = np.linalg.norm(res.xyz[ok] - rt.xyz[ok], axis=-1)
            rows.append({"noise_px": noise, "rig": name,
                         "rms_mm": float(np.sqrt(np.mean(err ** 2))),
                         "p95_mm": float(np.percentile(err, 95)),
                         "reproj_rms_px": float(np.sqrt(np.mean(res.reprojection_px[ok] ** 2))),
                         "triangulated": float(ok.mean())})
    report("cameras_triangulation", "Triangulation of the shoe's points against the truth "
           f"({SHOE['frames']} frames x {SHOE['points']} points, {len(truth)} cameras; "
           "'triangulated' = fraction seen by >= 2 cameras)", rows)


def correspondence(cameras):
    rows = []
    for noise in (0.0, 0.5, 1.0):
        rt = shoe_tracks(cameras, noise_px=noise, missing=0.05, **SHOE)
        m = match_tracks(cameras, rt.uv, rt.visible)
        precision, recall = match_quality(m.index, rt.order, rt.visible, min_frames=10)
        rows.append({"noise_px": noise, "points_found": int(m.index.shape[1]),
                     "precision": precision, "recall": recall,
                     "median_score_px": float(np.median(m.score_px))})
    report("cameras_correspondence", "Correspondence of shuffled tracks between cameras "
           "(targets precision >= 0.98, recall >= 0.9)", rows)


def table4(cameras):
    rows, _ = table4_scores(cameras, **TABLE4)
    report("cameras_table4", f"Table 4 on projected tracks (calibrated rig, {len(cameras)} "
           f"cameras, {TABLE4['frames']} frames x {TABLE4['points']} points, "
           f"{TABLE4['noise_px']} px noise, {TABLE4['missing']:.0%} missing, matched "
           "automatically); error vs the true lab points: skel_mm over every matched point "
           "in every frame (occluded ones filled by the model), skel_seen_mm where "
           "triangulated",
           rows)


def speed(cameras):
    rng = np.random.default_rng(0)
    X = rng.uniform(-150, 150, (1000, 100, 3)) + [0, 0, 150]
    uv = np.stack([c.project(X) for c in cameras]) + rng.normal(0, 0.5, (len(cameras), 1000,
                                                                        100, 2))
    vis = rng.random(uv.shape[:3]) > 0.2
    seconds = best_of(lambda: triangulate(cameras, uv, vis))
    report("cameras_speed", "Triangulation speed, 100 points x 1,000 frames x 4 cameras "
           "(target <= 1 s)", [{"points": 100, "frames": 1000, "cameras": len(cameras),
                                "seconds": seconds}])


def main():
    truth, calibrated = calibration()
    triangulation(truth, calibrated)
    correspondence(calibrated)
    table4(calibrated)
    speed(calibrated)


if __name__ == "__main__":
    main()
