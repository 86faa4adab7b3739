"""Tracking renders that look like footage (issue 26, item 4).

The torso and the face of `skel.synth.video` (30 reliable and 80 edge features, seed 0) built as
arrays by `skel.synth.rig_video.object_scene` (one pinhole camera where `video` puts its scaled
orthographic one, 640 x 480) and rendered by Blender (`skel_addon.rig_render`, Cycles on the
CPU: textured Principled surface, a sun with soft shadows and a grey ambient world, 8 samples a
pixel and a seed that changes every frame, no denoising), then tracked from the PNG folders by
`skel.pipeline.track.track` (rank chosen automatically, the features given in the first frame
with their kinds). Beside each, the rasterised `video` of the same scene, seed and frames,
tracked the same way.

The first ``--frames`` (default 150) frames of the motion that `bench_track.py` uses (torso 300,
face 200 frames), so the motion per frame is that benchmark's: Cycles costs about 2 s a frame
on this 2-core machine, and 150 frames a scene keep the run near 15 minutes. One camera for the
face too (`bench_track.py` films it with two).

Metrics as `bench_track.py`: RMS error (px) of the reliable and of the edge features over the
entries where the feature truly faces the camera, and over those the tracker also reports as
seen (``*_seen_px``); ``seen_%`` of the truly visible entries the tracker reports as seen. Also
the render's time per frame.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import quiet, report
from skel.pipeline.track import read_video, track
from skel.synth.rig_video import object_scene
from skel.synth.video import video
from skel_study.study.video import tracking_rms_px as rms

ROOT = Path(__file__).resolve().parents[1]
SCENES = (("torso", 300), ("face", 200))      # bench_track.py's motions (frames)


def scores(name, renderer, uv, visible, kind, frames, result, render_s, track_s):
    """One row of the table: `bench_track.py`'s accuracy metrics of ``result``."""
    reliable = kind == "reliable"
    seen = visible
    both = seen & result.visible
    return {"scene": name, "renderer": renderer, "frames": frames, "rank": int(result.rank),
            "skel_reliable_px": rms(result.uv[:, :, reliable], uv[:, :, reliable],
                                    seen[:, :, reliable]),
            "skel_reliable_seen_px": rms(result.uv[:, :, reliable], uv[:, :, reliable],
                                         both[:, :, reliable]),
            "skel_edge_px": rms(result.uv[:, :, ~reliable], uv[:, :, ~reliable],
                                seen[:, :, ~reliable]),
            "skel_edge_seen_px": rms(result.uv[:, :, ~reliable], uv[:, :, ~reliable],
                                     both[:, :, ~reliable]),
            "seen_%": 100 * float(result.visible[seen].mean()),
            "truly_visible_%": 100 * float(seen.mean()),
            "render_s_per_frame": render_s / frames, "track_s": track_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150, help="frames rendered per scene")
    parser.add_argument("--samples", type=int, default=8, help="Cycles samples per pixel")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_known_args()[0]     # run_all.py passes its own arguments
    sys.path.insert(0, str(ROOT))
    rows, renders = [], []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("BLENDER_USER_RESOURCES", str(Path(tmp) / "user"))
        import bpy  # noqa: F401  (started here, with a throw-away user folder)

        from skel_addon import rig_render

        for name, motion in SCENES:
            frames = min(args.frames, motion)
            scene = object_scene(name, frames=frames, motion_frames=motion, seed=args.seed)
            start = time.perf_counter()
            blender = rig_render.build(scene, engine="cycles", samples=args.samples,
                                       name=f"Skel {name}")
            with quiet():
                folders = rig_render.render(blender, Path(tmp) / "render", passes=(name,),
                                            n_board=0, n_frames=frames)
            render_s = time.perf_counter() - start
            width, height = scene.cameras[0].size
            renders.append({"scene": name, "engine": "cycles (CPU)", "samples": args.samples,
                            "size": f"{width} x {height}", "frames": frames,
                            "seconds": render_s, "s_per_frame": render_s / frames})
            videos = [read_video(folder)[0] for folder in folders[name]]
            assert videos[0].shape == (frames, height, width), videos[0].shape
            start = time.perf_counter()
            result = track(videos, list(scene.uv[:, 0]), rank=None, kind=scene.kind,
                           fps=scene.fps)
            track_s = time.perf_counter() - start
            rows.append(scores(name, "blender cycles", scene.uv, scene.visible, scene.kind,
                               frames, result, render_s, track_s))
            print(f"  {name} blender: done", flush=True)

            start = time.perf_counter()
            sc = video(name, frames=motion, seed=args.seed)
            raster_s = time.perf_counter() - start
            assert np.array_equal(sc.kind, scene.kind)
            start = time.perf_counter()
            result = track([sc.frames[0, :frames]], [sc.uv[0, 0]], rank=None, kind=sc.kind,
                           fps=sc.fps)
            track_s = time.perf_counter() - start
            rows.append(scores(name, "rasterised video()", sc.uv[:, :frames],
                               sc.visible[:, :frames], sc.kind, frames, result,
                               raster_s * frames / motion, track_s))
            print(f"  {name} rasterised: done", flush=True)
    report("track_render", "Tracking Blender renders (Cycles, lit, textured) beside the "
           "rasterised video() of the same scene: RMS error (px) against the truth, seen %",
           rows)
    report("track_render_time", "Blender render time (Cycles on the CPU, no denoising)",
           renders)


if __name__ == "__main__":
    main()
