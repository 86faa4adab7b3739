"""Gap filling against truth: 100 generated gaps of 0.1-1 s in skin-marker clusters.

Gait trials from Skel's generator (`skel.synth.markers.gait`: thigh and shank clusters of 8
markers with skin artefact and 0.5 mm noise, 100 Hz). One gap at a time: a random marker of a
random segment loses a random 0.1-1 s stretch (not at the trial's ends), and
`skel.mocap.gaps.fill_gaps` fills it from the cluster's rigid body (spline where that cannot) or
by spline alone. Error: RMS and max distance (mm) of the filled samples from the true ones. Also
with 4-marker clusters (the first four markers), as many labs use. The time to fill every gap of
a 2000-frame trial with 10% of its samples lost in 0.1-1 s gaps closes the table.
"""

from __future__ import annotations

import time

import numpy as np
from common import report

from skel.mocap.gaps import fill_gaps
from skel.synth.markers import gait

RATE = 100.0
GAPS = 100


def one_gap(rng, trials, markers):
    trial = trials[rng.integers(len(trials))]
    seg = ("thigh", "shank")[rng.integers(2)]
    xyz = trial[seg][:, :markers]
    length = int(rng.uniform(0.1, 1.0) * RATE)
    start = int(rng.integers(RATE, len(xyz) - length - RATE))
    marker = int(rng.integers(markers))
    lost = xyz.copy()
    lost[start:start + length, marker] = np.nan
    return xyz, lost, slice(start, start + length), marker, length / RATE


def main() -> None:
    trials = []
    for seed in range(10):
        trial = gait(seed=seed, cycles=5, cycle_s=1.0, rate_hz=RATE)
        trials.append({k: trial.markers.select(list(trial.segments[k])).xyz
                       for k in ("thigh", "shank")})
    rows = []
    for markers in (8, 4):
        rng = np.random.default_rng(0)
        errors = {"rigid body (spline where it cannot)": [], "spline alone": []}
        lengths = []
        for _ in range(GAPS):
            xyz, lost, gap, marker, seconds = one_gap(rng, trials, markers)
            lengths.append(seconds)
            for name, rigid in (("rigid body (spline where it cannot)", True),
                                ("spline alone", False)):
                filled, _ = fill_gaps(lost, max_gap_frames=int(RATE), rigid=rigid)
                errors[name].append(np.linalg.norm(filled[gap, marker] - xyz[gap, marker],
                                                   axis=1))
        lengths = np.array(lengths)
        for name, per_gap in errors.items():
            for lo, hi in ((0.1, 0.4), (0.4, 0.7), (0.7, 1.0), (0.1, 1.0)):
                pick = [e for e, s in zip(per_gap, lengths)
                        if lo <= s < hi or (hi == 1.0 and s == hi)]
                d = np.concatenate(pick)
                rows.append({"markers per cluster": markers, "fill": name,
                             "gap s": f"{lo}-{hi}", "gaps": len(pick),
                             "rms_mm": float(np.sqrt(np.mean(d ** 2))),
                             "max_mm": float(d.max())})
    report("gaps_fill", f"Gap filling against truth: {GAPS} gaps of 0.1-1 s per cluster size "
           "(generator gait, 100 Hz, skin artefact 15 mm, noise 0.5 mm)", rows)

    trial = gait(seed=99, cycles=20, cycle_s=1.0, rate_hz=RATE)
    xyz = trial.markers.select(list(trial.segments["thigh"])).xyz.copy()
    rng = np.random.default_rng(1)
    while np.isnan(xyz).any(axis=2).mean() < 0.10:
        length = int(rng.uniform(0.1, 1.0) * RATE)
        start = int(rng.integers(0, len(xyz) - length))
        xyz[start:start + length, rng.integers(xyz.shape[1])] = np.nan
    begin = time.perf_counter()
    _, flags = fill_gaps(xyz, max_gap_frames=int(RATE))
    seconds = time.perf_counter() - begin
    report("gaps_speed", "Filling a 2000-frame, 8-marker trial with 10% of its samples lost",
           [{"frames": len(xyz), "lost samples": int((flags != 0).sum()),
             "still missing": int((flags == -1).sum()), "seconds": seconds}])


if __name__ == "__main__":
    main()
