"""Registration of the knee template, side by side: Skel's own (`--registration intensity`:
intensity least-squares affine and demons, `skel.mri.affine` / `skel.mri.elastic`) and
SimpleITK's (`--registration library`: mutual information for the whole knee and per bone,
demons on the re-rendered template, `skel.mri.register`), each through the whole pipeline.

Cases: the semi-synthetic OAI knees both ways (template = one knee's labels with DESS-like
intensities, subject = the other's; scored against the subject's manual labels), and the real
DESS knee (no manual labels: femoral cartilage beside pyKNEEr's 8,716 mm^3 and 1.93 mm, the
template as given and mirrored, since the OAI template's side is not recorded).

Per case and method: Dice of the template's labels after the whole-knee affine ("pre-alignment")
and after the deformable step ("registered"), of the final labels, thickness error, the
registration check (Dice of the template's bone and the grown bone), seconds per step and the
peak memory of the process that ran it (each run in a fresh process). The registration check
PNGs of the DESS runs go to bench/results/.
"""

from __future__ import annotations

import multiprocessing
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

from common import RESULTS, report

DATA = Path(os.environ.get("SKEL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
OAI_CASES = (("9014797_00m", "9099363_00m", (1, 2)), ("9099363_00m", "9014797_00m", (3, 4)))
DESS_TEMPLATE = ("9014797_00m", 5)
METHODS = ("intensity", "library")
PYKNEER = {"volume_mm3": 8716.0, "mean_mm": 1.93}
TARGETS = {"bone Dice": 0.97, "cartilage Dice": 0.85, "thickness error mm": 0.2,
           "DESS femoral cartilage": "8716 mm^3 +-10%, 1.93 +-0.2 mm", "seconds": 60,
           "peak GB": 4}


def _dice(a, b) -> float:
    total = int(a.sum()) + int(b.sum())
    return 2.0 * int((a & b).sum()) / total if total else float("nan")


def _run(case: dict) -> dict:
    """One pipeline run (in its own process): its result's figures."""
    from skel.io import read_volume
    from skel.pipeline.mri import segment_knee
    from skel.pipeline.mri_check import write_check_png
    from skel.synth.mri import dess_from_labels
    from skel_study.study.mri import oai_labels, score

    steps, last = {}, {"step": None, "t": time.perf_counter()}

    def progress(step, done, total):
        now = time.perf_counter()
        if last["step"] is not None:
            steps[last["step"]] = steps.get(last["step"], 0.0) + now - last["t"]
        last.update(step=step.split(":")[0], t=now)

    template_labels = oai_labels(DATA, case["template"])
    template = dess_from_labels(template_labels, seed=case["seeds"][0])
    if case["kind"] == "oai":
        truth = oai_labels(DATA, case["subject"])
        subject = dess_from_labels(truth, seed=case["seeds"][1])
    else:
        subject, truth = read_volume(DATA / "knee_mri_dess" / "dicom_echo1"), None
    start = time.perf_counter()
    result = segment_knee(subject, template, template_labels, registration=case["method"],
                          mirror_template=case.get("mirror", False), progress=progress)
    seconds = time.perf_counter() - start
    out = {"case": case["name"], "method": case["method"], "seconds": seconds,
           "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2,
           "check": {k: round(v, 3) for k, v in result.registration["check"]["dice"].items()},
           "check_passed": result.registration["check"]["passed"], "steps": steps}
    if truth is not None:
        expected = np.asarray(truth.data)
        for stage in ("affine", "deformable"):
            out[stage] = {code: _dice(result.stages[stage] == code, expected == code)
                          for code in range(1, 7)}
        out["final"] = score(result.labels, result.meshes, result.thickness, truth)
    else:
        femoral = result.thickness.get("femoral_cartilage", {})
        out["femoral_mm3"] = femoral.get("volume_mm3", float("nan"))
        out["femoral_mm"] = femoral.get("mean_mm", float("nan"))
        png = RESULTS / f"mri_register_{case['name'].replace(' ', '_')}_{case['method']}.png"
        write_check_png(png, subject, result.stages)
        out["png"] = png.name
    return out


def cases() -> list[dict]:
    out = []
    for template, subject, seeds in OAI_CASES:
        for method in METHODS:
            out.append({"kind": "oai", "name": f"OAI {template} -> {subject}",
                        "template": template, "subject": subject, "seeds": seeds,
                        "method": method})
    if (DATA / "knee_mri_dess" / "dicom_echo1").is_dir():
        for mirror in (False, True):
            for method in METHODS:
                out.append({"kind": "dess", "name": f"DESS {'mirrored' if mirror else 'as given'}",
                            "template": DESS_TEMPLATE[0], "seeds": (DESS_TEMPLATE[1], None),
                            "method": method, "mirror": mirror})
    else:
        print(f"real DESS knee not found under {DATA}", file=sys.stderr)
    return out


def main() -> None:
    RESULTS.mkdir(exist_ok=True)
    runs = []
    context = multiprocessing.get_context("spawn")
    for case in cases():
        with context.Pool(1, maxtasksperchild=1) as pool:   # a fresh process: its own peak
            runs.append(pool.apply(_run, (case,)))
        print(f"  {case['name']} ({case['method']}): {runs[-1]['seconds']:.0f} s", flush=True)
    from skel.pipeline.mri import STRUCTURES

    codes = {name: code for code, name in STRUCTURES.items()}
    oai = []
    for run in runs:
        if "final" not in run:
            continue
        for row in run["final"]:
            code = codes[row["structure"]]
            oai.append({"case": run["case"], "method": run["method"],
                        "structure": row["structure"],
                        "pre-alignment Dice": run["affine"][code],
                        "registered Dice": run["deformable"][code],
                        "final Dice": row["dice"], "thickness error mm": row["thickness_error_mm"]})
    report("mri_register_oai", "Template registration, intensity (Skel's own) against library "
           f"(SimpleITK), semi-synthetic OAI knees; targets {TARGETS}", oai, targets=TARGETS)
    dess = [{"case": run["case"], "method": run["method"],
             "femoral cartilage mm3": run["femoral_mm3"], "pyKNEEr mm3": PYKNEER["volume_mm3"],
             "volume difference %": 100 * (run["femoral_mm3"] / PYKNEER["volume_mm3"] - 1),
             "mean thickness mm": run["femoral_mm"], "pyKNEEr mm": PYKNEER["mean_mm"],
             "check passed": run["check_passed"], "png": run["png"]}
            for run in runs if "femoral_mm3" in run]
    if dess:
        report("mri_register_dess", "Real DESS knee: femoral cartilage beside pyKNEEr's "
               "report, per registration (PNGs of the template's labels in bench/results/)",
               dess)
    report("mri_register_runs", "Per run: seconds, peak memory, the registration check "
           "(Dice of the template's bone and the grown bone)",
           [{"case": r["case"], "method": r["method"], "seconds": r["seconds"],
             "peak GB": r["peak_rss_gb"], **{f"check {k}": v for k, v in r["check"].items()},
             "passed": r["check_passed"]} for r in runs])
    report("mri_register_steps", "Seconds per pipeline step",
           [{"case": r["case"], "method": r["method"], "step": step, "seconds": seconds}
            for r in runs for step, seconds in r["steps"].items()])


if __name__ == "__main__":
    main()
