"""The MRI pipeline end to end (`skel.pipeline.mri.segment_knee`), scored against labels.

Cases
-----
* semi-synthetic from the shared OAI label maps (real anatomy, DESS-like intensities made by
  `skel.synth.mri.dess_from_labels`): template = one knee, subject = the other, both ways;
* the synthetic protocol phantom (`skel.synth.mri.knee_phantom`): subject and a template of
  another shape; also the gadolinium marker centres;
* the real DESS knee (no manual labels): femoral cartilage volume and mean thickness beside what
  pyKNEEr reported (8716 mm^3, 1.93 mm), and a PNG of sagittal slices with the contours.

Scores: Dice per structure; mean symmetric surface distance per bone (mm, between vertices of
the estimated and the true meshes); cartilage mean thickness error (mm: the estimate's mean
thickness along the bone normals against the same measure on the true labels); time and the
process' peak memory after the case.
"""

from __future__ import annotations

import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from common import RESULTS, report
from skel.io import read_volume
from skel.mri.surface import mesh_from_mask
from skel_study.figures import contours
from skel.pipeline.mri import CARTILAGE_OF, STRUCTURES, segment_knee
from skel_study.study import mri as study_mri
from skel.types import Volume

DATA = Path(os.environ.get("SKEL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
OAI = DATA / "knee_labels_oai"
TARGETS = {"bone Dice": 0.97, "cartilage Dice": 0.85, "thickness error mm": 0.2}
PYKNEER = study_mri.PYKNEER


def oai_labels(name: str) -> Volume:
    return study_mri.oai_labels(DATA, name)


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


def score(case: str, result, truth: Volume, seconds: float) -> list[dict]:
    rows = study_mri.score(result.labels, result.meshes, result.thickness, truth)
    return [{"case": case, **{k: v for k, v in row.items() if k != "true_thickness_mm"},
             "seconds": seconds, "peak_rss_gb": peak_rss_gb()} for row in rows]


#: Seconds per pipeline step of every case run, filled by `stages`.
STAGES: list[dict] = []


def stages(case: str):
    """A progress callback that records the time of each step of `segment_knee`."""
    last = {"step": None, "t": time.perf_counter()}

    def progress(step, done, total):
        now = time.perf_counter()
        if last["step"] is not None:
            STAGES.append({"case": case, "step": last["step"], "seconds": now - last["t"]})
        last.update(step=step, t=now)
    return progress


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def semi_synthetic() -> list[dict]:
    from skel.synth.mri import dess_from_labels

    rows = []
    for template_name, subject_name, seeds in (("9014797_00m", "9099363_00m", (1, 2)),
                                               ("9099363_00m", "9014797_00m", (3, 4))):
        template_labels, subject_labels = oai_labels(template_name), oai_labels(subject_name)
        template = dess_from_labels(template_labels, seed=seeds[0])
        subject = dess_from_labels(subject_labels, seed=seeds[1])
        case = f"OAI {template_name} -> {subject_name}"
        result, seconds = timed(lambda: segment_knee(subject, template, template_labels,
                                                     progress=stages(case)))
        rows += score(case, result, subject_labels, seconds)
    return rows


def phantom() -> tuple[list[dict], list[dict]]:
    from skel.synth.mri import knee_phantom

    subject = knee_phantom(seed=0, variant="subject")
    template = knee_phantom(seed=1, variant="template")
    result, seconds = timed(lambda: segment_knee(subject.volume, template.volume,
                                                 template.labels,
                                                 markers=len(subject.markers_mm),
                                                 progress=stages("phantom")))
    rows = score("phantom", result, subject.labels, seconds)
    found = result.markers_mm
    distance, _ = cKDTree(found).query(subject.markers_mm)
    markers = [{"case": "phantom", "markers": len(subject.markers_mm), "found": len(found),
                "mean_error_mm": float(distance.mean()), "max_error_mm": float(distance.max()),
                "target_mm": 0.3}]
    return rows, markers


def real_dess() -> list[dict]:
    from skel.synth.mri import dess_from_labels

    folder = DATA / "knee_mri_dess" / "dicom_echo1"
    subject = read_volume(folder)
    template_labels = oai_labels("9014797_00m")
    template = dess_from_labels(template_labels, seed=5)
    rows = []
    # the OAI template's side is not recorded and the DESS knee is a right one: both ways
    for mirror in (False, True):
        case = f"real DESS, template {'mirrored' if mirror else 'as given'}"
        result, seconds = timed(lambda: segment_knee(subject, template, template_labels,
                                                     mirror_template=mirror,
                                                     progress=stages(case)))
        femoral = result.thickness.get("femoral_cartilage", {})
        name = f"mri_dess_contours{'_mirrored' if mirror else ''}.png"
        RESULTS.mkdir(exist_ok=True)
        contours(subject, result.labels, RESULTS / name)
        rows.append({"case": case,
                     "femoral_cartilage_mm3": femoral.get("volume_mm3", float("nan")),
                     "pykneer_mm3": PYKNEER["volume_mm3"],
                     "mean_thickness_mm": femoral.get("mean_mm", float("nan")),
                     "pykneer_mm": PYKNEER["mean_mm"],
                     "affine_cost": result.registration["affine_cost"], "seconds": seconds,
                     "peak_rss_gb": peak_rss_gb(), "contours": name})
    return rows


def meshing_speed() -> list[dict]:
    """Per-bone meshing on its crop against one whole-volume marching-cubes call (same mask)."""
    from skimage.measure import marching_cubes

    from common import best_of

    labels = oai_labels("9014797_00m")
    data = np.asarray(labels.data)
    rows = []
    for code in CARTILAGE_OF:
        mask = data == code
        whole = best_of(lambda: marching_cubes(mask.astype(np.float32), 0.5), repeat=2)
        crop = best_of(lambda: mesh_from_mask(mask, labels.affine, smooth_iterations=0),
                       repeat=2)
        smooth = best_of(lambda: mesh_from_mask(mask, labels.affine), repeat=2)
        rows.append({"bone": STRUCTURES[code], "whole_volume_mc_s": whole,
                     "crop_mc_s": crop, "ratio": crop / whole, "target_ratio": 0.3,
                     "with_taubin_s": smooth})
    return rows


def main() -> None:
    rows = semi_synthetic()
    phantom_rows, marker_rows = phantom()
    rows += phantom_rows
    report("mri_segmentation", "MRI pipeline: Dice, surface distance (mm), cartilage thickness "
           f"(mm); targets {TARGETS}", rows, targets=TARGETS)
    report("mri_markers_pipeline", "Gadolinium markers found by the pipeline (phantom)",
           marker_rows)
    report("mri_meshing", "Meshing one bone on its crop against one whole-volume marching "
           "cubes (OAI 160x384x384)", meshing_speed())
    if (DATA / "knee_mri_dess" / "dicom_echo1").is_dir():
        report("mri_dess", "Real DESS knee: femoral cartilage beside pyKNEEr's report "
               "(contours in bench/results/)", real_dess())
    else:
        print(f"real DESS knee not found under {DATA}", file=sys.stderr)
    report("mri_stages", "Seconds per step of the pipeline", STAGES)


if __name__ == "__main__":
    main()
