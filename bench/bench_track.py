"""Video tracking against ground truth (paper section 3.2, Figure 4), side by side in one run.

The synthetic videos of `skel.synth.video` (640 x 480, the shoe, torso and face of
`skel.synth.nrsfm` textured and rendered, large rotations, lighting change, 1 grey level of
noise), each with 30 reliable (2D texture) and 80 edge (1D texture) features given in the first
frame with their kinds. Every scene goes through `skel.pipeline.track` from a lossless video
file (FFV1), the way `skel track` runs it.

1. Accuracy: RMS error (px) over the entries where the feature truly faces the camera, of the
   reliable and of the edge features: plain pyramidal Lucas-Kanade (cv2.calcOpticalFlowPyrLK
   from frame to frame, every feature) against Skel's tracker (affine Lucas-Kanade for the
   reliable features, then the rank-constrained flow for all). The rank is chosen by held-out
   prediction of the reliable tracks (``--rank auto``); the shoe also with r = 3K + 1 (the
   exact rank of the scene's tracks: K basis shapes and the translation) and the paper's r = 9.
   ``*_seen_px`` is the error over the entries the tracker reports as seen (``visible``); the
   others include its low-rank fill of the entries it did not see. Targets: reliable <= 0.3 px,
   edge <= 1 px where plain LK drifts > 3 px.
2. End to end: the tracks -> `skel.pipeline.nrsfm` (BMM, the scene's K) -> Akhter's 3D error
   against the scene's true 3D points, next to the same reconstruction from the true 2D
   positions and from plain LK's tracks. Every entry is used (the tracker's low-rank fill where
   a feature was not seen; the true projection of hidden points): BMM fails on the sparse
   visibility of these sequences (a singular camera update; reported to the maintainer).
3. Speed: 110 features over the shoe's 500 frames: the tracker (rank chosen automatically)
   against plain pyramidal LK on the same frames (target: <= 3x).

Every scene is drawn with several seeds (``--seeds``, default 0, 1, 2: the motion's courses,
the texture, the features and the noise): one draw is one sample of a tracker whose result
turns on which features drift (docs/limitations.md). The fixed ranks of the shoe and the
speed use the first seed; a last table gives the median and the worst over the seeds.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from common import report
from skel.io.tracks import read_tracks
from skel_study.study.video import tracking_rms_px as rms
from skel_study.study.video import video_3d_error
from skel.pipeline.track import read_video, track, write_tracks
from skel.synth.nrsfm import K_TRUE
from skel.synth.video import video, write_video
from skel.track.lk import pyramidal_lk

SCENES = (("shoe", 500, 1), ("torso", 300, 1), ("face", 200, 2))


def error_3d(uv, scene, k):
    """Akhter's error of BMM on every entry of ``uv`` (C, F, P, 2); NaN if the fit fails."""
    try:
        return video_3d_error(uv, scene, k)
    except (np.linalg.LinAlgError, ValueError) as exc:
        print(f"  nrsfm failed: {exc}", flush=True)
        return float("nan")


def summary(accuracy):
    """Per scene (rank chosen automatically): the median and the worst over the seeds."""
    rows = []
    for name, _, _ in SCENES:
        runs = [r for r in accuracy if r["scene"] == name and r["rank"].endswith("(auto)")]
        if not runs:
            continue
        row = {"scene": name, "seeds": len(runs)}
        for key, worst in (("skel_reliable_seen_px", max), ("skel_edge_seen_px", max),
                           ("seen_%", min)):
            values = [r[key] for r in runs]
            row[f"{key} median"] = float(np.median(values))
            row[f"{key} worst"] = float(worst(values))
        rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated scene seeds")
    # parse_known_args: under run_all, sys.argv holds run_all's own arguments
    seeds = [int(v) for v in parser.parse_known_args()[0].seeds.split(",")]
    accuracy, end_to_end, speed = [], [], []
    with tempfile.TemporaryDirectory() as folder:
        for (name, frames, cameras), seed in ((scene, seed) for scene in SCENES
                                              for seed in seeds):
            start = time.perf_counter()
            sc = video(name, frames=frames, cameras=cameras, seed=seed)
            render_s = time.perf_counter() - start
            paths = [Path(folder) / f"{name}{c}.avi" for c in range(cameras)]
            for c, path in enumerate(paths):
                write_video(path, sc.frames[c], fps=sc.fps)
            videos = [read_video(path)[0] for path in paths]
            reliable = sc.reliable
            seen = sc.visible
            start = time.perf_counter()
            plain = np.stack([pyramidal_lk(v, sc.uv[c, 0])[0] for c, v in enumerate(videos)])
            plain_s = time.perf_counter() - start
            k = K_TRUE[name]
            ranks = [None] + ([3 * k + 1, 9] if name == "shoe" and seed == seeds[0] else [])
            for rank in ranks:
                start = time.perf_counter()
                result = track(videos, list(sc.uv[:, 0]), rank=rank, kind=sc.kind, fps=sc.fps)
                track_s = time.perf_counter() - start
                out = Path(folder) / f"{name}_seed{seed}_{result.rank}.npz"
                write_tracks(out, result)
                tracks = read_tracks(out)
                accuracy.append({
                    "scene": name, "seed": seed, "cameras": cameras, "frames": frames,
                    "rank": f"{result.rank}" + (" (auto)" if rank is None else ""),
                    "plain_reliable_px": rms(plain[:, :, reliable], sc.uv[:, :, reliable],
                                             seen[:, :, reliable]),
                    "skel_reliable_px": rms(result.uv[:, :, reliable], sc.uv[:, :, reliable],
                                            seen[:, :, reliable]),
                    "plain_edge_px": rms(plain[:, :, ~reliable], sc.uv[:, :, ~reliable],
                                         seen[:, :, ~reliable]),
                    "skel_reliable_seen_px": rms(
                        result.uv[:, :, reliable], sc.uv[:, :, reliable],
                        (seen & result.visible)[:, :, reliable]),
                    "skel_edge_px": rms(result.uv[:, :, ~reliable], sc.uv[:, :, ~reliable],
                                        seen[:, :, ~reliable]),
                    "skel_edge_seen_px": rms(result.uv[:, :, ~reliable], sc.uv[:, :, ~reliable],
                                             (seen & result.visible)[:, :, ~reliable]),
                    "seen_%": 100 * float(result.visible[seen].mean()),
                    "truly_visible_%": 100 * float(seen.mean()),
                    "render_s": render_s, "track_s": track_s})
                if rank is None:
                    end_to_end.append({
                        "scene": name, "seed": seed, "cameras": cameras, "K": k,
                        "rank": result.rank,
                        "3d_error_from_tracks": error_3d(result.uv, sc, k),
                        "3d_error_from_true_2d": error_3d(sc.uv, sc, k),
                        "3d_error_from_plain_lk": error_3d(plain, sc, k),
                        "tracks_file_points_seen_%": 100 * float(tracks.visible.mean()),
                        # frames where the tracker trusts no feature: `skel nrsfm` refuses them
                        "frames_with_none_seen": int((~tracks.visible.any(axis=(0, 2))).sum())})
                if name == "shoe" and rank is None and seed == seeds[0]:
                    speed.append({"what": "110 features, 500 frames 640x480", "plain_lk_s":
                                  plain_s, "skel_s": track_s, "ratio": track_s / plain_s,
                                  "target_ratio": 3.0})
                print(f"  {name} seed {seed} r={result.rank}: done", flush=True)
    report("track_accuracy", "Tracking: RMS error (px) against ground truth, plain pyramidal "
           "LK vs Skel (affine LK + rank-constrained flow)", accuracy)
    report("track_end_to_end", "Video -> tracks -> nrsfm (BMM): Akhter's 3D error", end_to_end)
    report("track_speed", "Tracking speed (shoe)", speed)
    report("track_seeds", "Tracking over the seeds (rank chosen automatically): median and "
           "worst, where seen (targets: reliable <= 1 px, edge <= 1.5 px, seen >= 80 %)",
           summary(accuracy))


if __name__ == "__main__":
    main()
