"""Calibrated cameras end to end on rendered video (issue J, item 4).

The shoe and a checkerboard rendered by Blender (`skel_addon.rig_render`, Workbench) from the
cameras of `skel_study.study.rig.scene` (3 cameras, 640 x 480), then on the images alone:

1. calibration from the board images against the cameras the scene was rendered with
   (targets RMS <= 0.3 px, <= 0.5 mm, <= 0.1 deg);
2. tracking of each camera's video on its own (`skel.pipeline.track`, rank chosen
   automatically) against the true projections;
3. automatic correspondence: precision and recall (targets >= 0.98 / 0.9);
4. Table 4: triangulation with the calibrated rig, homogeneous factorisation K = 1..5 and a
   Spoor & Veldpaus rigid fit, RMS 3D error (mm) in the lab frame beside the paper's.

Also the render's own time. Takes about 2.5 minutes on 2 cores.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

from common import quiet, report

ROOT = Path(__file__).resolve().parents[1]


def main():
    sys.path.insert(0, str(ROOT))
    from skel_study.study import rig as study_rig

    rig = study_rig.scene()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("BLENDER_USER_RESOURCES", str(Path(tmp) / "user"))
        import bpy  # noqa: F401  (started here, with a throw-away user folder)

        from skel_addon import rig_render

        start = time.perf_counter()
        scene = rig_render.build(rig)
        with quiet():
            folders = rig_render.render(scene, Path(tmp) / "rig",
                                        n_board=len(rig.T_lab_board), n_frames=len(rig.coeffs))
        seconds = time.perf_counter() - start
        n_images = len(rig.cameras) * (len(rig.T_lab_board) + len(rig.coeffs))
        result = study_rig.scores(rig, folders)
    width, height = rig.cameras[0].size
    report("cameras_video_render", "Blender render of the rig scene (Workbench, "
           f"{width} x {height}; board 8x multisampling, shoe FXAA)",
           [{"cameras": len(rig.cameras), "board_images": len(rig.T_lab_board),
             "shoe_frames": len(rig.coeffs), "seconds": seconds,
             "images_per_s": n_images / seconds}])
    report("cameras_video_calibration", "Calibration from the Blender-rendered board "
           "('all' = RMS and worst camera; targets RMS <= 0.3 px, <= 0.5 mm, <= 0.1 deg)",
           result["calibration"])
    report("cameras_video_tracking", "Tracking each camera's rendered video on its own, RMS "
           "(px) against the true projections where visible and tracked", result["tracking"])
    m = result["matching"]
    report("cameras_video_correspondence", "Automatic correspondence of the tracked features "
           "(targets precision >= 0.98, recall >= 0.9)", [m])
    report("cameras_video_table4", "Table 4 end to end on rendered video (calibrated rig, "
           "automatic tracking and matching); skel_seen_mm over the triangulated entries, "
           "skel_mm over every matched point of every frame", result["table4"],
           seconds=result["seconds"])


if __name__ == "__main__":
    main()
