"""Speed of the correction methods against frames (8-marker cluster with skin artefact).

Targets (issue C): rigid >= 1 M frames/s; interval deformation <= 2 s per segment for 1,000
frames; cost linear in frames (1x, 10x, 100x).
"""

from __future__ import annotations


from common import best_of, report
from skel.mocap.correct import bone_poses
from skel.synth.markers import gait

# The optimisation methods stop at 10x: at 100,000 frames they take minutes each, which
# `make bench` cannot afford on two cores; 1x -> 10x already shows whether cost is linear.
SIZES = {"rigid": (1_000, 10_000, 100_000), "pct": (1_000, 10_000, 100_000),
         "pct-mass": (1_000, 10_000, 100_000), "interval": (1_000, 10_000),
         "factor": (1_000, 10_000)}


def thigh(frames: int):
    trial = gait(seed=1, cycles=max(1, frames // 100), cycle_s=1.0, rate_hz=100.0)
    return trial.markers.select(trial.segments["thigh"]).xyz[:frames], trial.markers.time[:frames]


def main() -> None:
    rows = []
    for method, sizes in SIZES.items():
        for frames in sizes:
            xyz, time = thigh(frames)
            options = {"period_s": 1.0} if method == "interval" else \
                {"basis": 2} if method == "factor" else {}
            repeat = 3 if frames <= 10_000 else 1
            seconds = best_of(lambda: bone_poses(xyz, reference=0, method=method, time=time,
                                                 **options), repeat=repeat)
            rows.append({"method": method, "frames": frames, "seconds": seconds,
                         "frames_per_s": frames / seconds,
                         "s_per_1000_frames": 1000 * seconds / frames})
    report("mocap_speed", "Correction speed, one 8-marker thigh cluster", rows)


if __name__ == "__main__":
    main()
