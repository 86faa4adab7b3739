"""Gadolinium marker centres on the full-size protocol phantom; generator speed.

Accuracy: `find_markers` (n = 8) on `knee_phantom` at the paper's protocol (256 x 160 x 128,
0.625 x 0.75 x 1.3 mm) for seeds 0-2 of the subject and the template and three cartilage SNRs
(50, 25, 10; 25 is the default, of the order of a 1.5 T knee SPGR), bias +-20 %; error = distance
of each true centre to the found one nearest it. Target: every centre within 0.3 mm.
No parameter of the detector is set from these scans: its scales come from the diameter range
(4-15 mm) and its thresholds from the half level and the noise (see skel.mri.markers).

Speed: time to generate the phantom and to make `dess_from_labels` of a full OAI label map
(160 x 384 x 384) from ../shared/data/knee_labels_oai, if present.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from common import report
from skel.io import read_volume
from skel.mri.markers import find_markers
from skel.synth.mri import dess_from_labels, knee_phantom

DATA = Path(os.environ.get("SKEL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def main() -> None:
    rows, gen_times = [], []
    for variant in ("subject", "template"):
        for seed in (0, 1, 2):
            for snr in (50.0, 25.0, 10.0):
                ph, gen_s = _timed(lambda: knee_phantom(seed=seed, variant=variant, snr=snr))
                gen_times.append(gen_s)
                found, find_s = _timed(lambda: find_markers(ph.volume, n=8))
                err = np.linalg.norm(found[:, None] - ph.markers_mm[None], axis=2).min(axis=0)
                rows.append({"variant": variant, "seed": seed, "snr": snr, "found": len(found),
                             "mean_err_mm": float(err.mean()), "max_err_mm": float(err.max()),
                             "find_s": find_s})
    worst = max(r["max_err_mm"] for r in rows)
    report("mri_markers", "Gd marker centres, full-size protocol phantom (8 markers, 8 mm)",
           rows, target_mm=0.3, worst_max_err_mm=worst, met=worst < 0.3)

    speed = [{"what": "knee_phantom 256x160x128", "seconds": float(np.median(gen_times))}]
    oai = DATA / "knee_labels_oai" / "9014797_00m_labels.nii.gz"
    if oai.is_file():
        labels = read_volume(oai)
        _, dess_s = _timed(lambda: dess_from_labels(labels, seed=0))
        speed.append({"what": f"dess_from_labels {'x'.join(map(str, labels.shape))}",
                      "seconds": dess_s})
    else:
        print(f"(no OAI label map at {oai}: dess_from_labels not timed)", file=sys.stderr)
    report("mri_generators_speed", "MRI generators: wall time (median over the phantoms above)",
           speed)


if __name__ == "__main__":
    main()
