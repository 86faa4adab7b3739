"""Thigh and shank together with a knee model, against single-segment methods, on bone pins.

Same data, reference frames and error definitions as bench_mocap_sta (its `motion_errors` and
method list are reused): for every trial of ../shared/data/sta_isb with a thigh and a shank,
rigid, every single-segment method and the global variants (joint model x inner method) are run
in one go. Reported: thigh and shank orientation error (deg) and anatomical-origin error (mm) of
the motion relative to the reference frame, mean over segments; the six Grood & Suntay knee
components against the pins' (RMS and max per trial, mean over trials); the time per 1000 frames
of two segments, and the same on a 1000-frame synthetic gait trial (best of 3).

The global fit's weights are its documented defaults (skel.mocap.global_fit); nothing here is
fitted to these files. ``python bench/bench_mocap_global.py quick`` leaves out the slowest
single-segment method (interval poly) while developing.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import sta
from bench_mocap_sta import COMPONENTS, METHODS, label, motion_errors
from common import best_of, report

from skel.errors import SkelError
from skel.geometry import invert_transform
from skel.mocap.correct import bone_poses
from skel.mocap.global_fit import global_poses
from skel.mocap.kinematics import knee_angles

# (label, joint, inner method, inner options)
GLOBAL = [("global hinge", "hinge", "rigid", {}),
          ("global spherical", "spherical", "rigid", {}),
          ("global hinge +pct", "hinge", "pct", {}),
          ("global hinge +factor K=2", "hinge", "factor", {"basis": 2}),
          ("global hinge +interval harmonic", "hinge", "interval",
           {"form": "harmonic", "order": 2})]


def pairs():
    by_trial = {}
    for seg in sta.load():
        by_trial.setdefault(seg.trial, {})[seg.kind] = seg
    return [(trial, p["thigh"], p["shank"]) for trial, p in by_trial.items()
            if set(p) == {"thigh", "shank"}]


def run_methods(thigh, shank, quick):
    """{label: (T_thigh, T_shank, seconds, note)} for every method on one trial."""
    ref = max(thigh.reference_frame(), shank.reference_frame())
    t = np.arange(len(thigh.xyz)) / thigh.rate_hz
    out = {}
    for method, options in METHODS:
        name = label(method, options)
        if quick and name == "interval poly":
            continue
        start = time.perf_counter()
        try:
            T = [bone_poses(seg.xyz, reference=ref, method=method, time=t, **options)
                 for seg in (thigh, shank)]
        except SkelError as exc:
            out[name] = (None, None, 0.0, exc.reason[:50])
            continue
        out[name] = (T[0], T[1], time.perf_counter() - start, "")
    for name, joint, inner, options in GLOBAL:
        start = time.perf_counter()
        try:
            fit = global_poses(thigh.xyz, shank.xyz, reference_thigh=ref, reference_shank=ref,
                               inner=inner, joint=joint, time=t, **options)
        except SkelError as exc:
            out[name] = (None, None, 0.0, exc.reason[:50])
            continue
        seconds = time.perf_counter() - start
        note = (f"knee gap {np.nanmean(fit.knee_gap_mm['own']):.1f}->"
                f"{np.nanmean(fit.knee_gap_mm['global']):.1f} mm, moved thigh "
                f"{np.nanmean(fit.forced_deg['thigh']):.1f} deg shank "
                f"{np.nanmean(fit.forced_deg['shank']):.1f} deg")
        out[name] = (fit.T_world_thigh, fit.T_world_shank, seconds, note)
    return ref, out


def knee_errors(T_thigh, T_shank, thigh, shank, ref):
    side = "left" if thigh.name.startswith("L") else "right"
    truth = knee_angles(thigh.T_world_anat, shank.T_world_anat, side).as_dict()
    anat = [T @ invert_transform(T[ref]) @ seg.T_world_anat[ref]
            for T, seg in ((T_thigh, thigh), (T_shank, shank))]
    est = knee_angles(anat[0], anat[1], side).as_dict()
    row = {}
    for key in COMPONENTS:
        d = est[key] - truth[key]
        d = np.abs(d[np.isfinite(d)])
        short = key.rsplit("_", 1)[0].replace("internal_", "").replace("anterior_", "")
        row[f"{short}_rms"] = float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")
        row[f"{short}_max"] = float(d.max()) if d.size else float("nan")
    return row


def score(trial, thigh, shank, ref, results):
    """Rows of each method's thigh and shank errors (mean over frames of `motion_errors`) and
    its knee errors, from ``results`` {label: (T_thigh, T_shank, seconds, note)}."""
    rows, knee = [], []
    for name, (T_thigh, T_shank, seconds, note) in results.items():
        row = {"trial": trial, "method": name}
        for kind, T, seg in (("thigh", T_thigh, thigh), ("shank", T_shank, shank)):
            if T is None:
                row[f"{kind}_orient_deg"] = row[f"{kind}_origin_mm"] = float("nan")
                continue
            angle, origin = motion_errors(T, seg.T_world_anat, ref)
            ok = np.isfinite(angle)
            row[f"{kind}_orient_deg"] = float(angle[ok].mean())
            row[f"{kind}_origin_mm"] = float(origin[ok].mean())
        row["s_per_1000"] = 1000 * seconds / len(thigh.xyz)
        row["note"] = note
        rows.append(row)
        if T_thigh is not None:
            knee.append({"trial": trial, "method": name,
                         **knee_errors(T_thigh, T_shank, thigh, shank, ref)})
    return rows, knee


def synthetic_speed():
    """Seconds of the default global fit for a 1000-frame two-segment gait trial."""
    from skel.synth.markers import gait

    trial = gait(seed=0, cycles=10, cycle_s=1.0, rate_hz=100.0)
    xyz = [trial.markers.select(list(trial.segments[k])).xyz for k in ("thigh", "shank")]
    return best_of(lambda: global_poses(xyz[0], xyz[1], reference_thigh=0, reference_shank=0))


def main() -> None:
    quick = "quick" in sys.argv[1:]
    rows, knee = [], []
    for trial, thigh, shank in pairs():
        ref, results = run_methods(thigh, shank, quick)
        trial_rows, trial_knee = score(trial, thigh, shank, ref, results)
        rows += trial_rows
        knee += trial_knee
    report("mocap_global_trials", "Global fit on STA bone pins: per trial", rows)

    names = list(dict.fromkeys(r["method"] for r in rows))
    rigid = {r["trial"]: r for r in rows if r["method"] == "rigid"}
    table = []
    for name in names:
        group = [r for r in rows if r["method"] == name and np.isfinite(r["thigh_orient_deg"])]
        entry = {"method": name, "trials": f"{len(group)}/{len(rigid)}"}
        for kind in ("thigh", "shank"):
            o = np.mean([r[f"{kind}_orient_deg"] for r in group]) if group else np.nan
            o_rigid = np.mean([rigid[r["trial"]][f"{kind}_orient_deg"] for r in group]) \
                if group else np.nan
            entry[f"{kind}_deg"] = float(o)
            entry[f"{kind}_vs_rigid_%"] = float(100 * (o / o_rigid - 1))
            entry[f"{kind}_origin_mm"] = float(np.mean([r[f"{kind}_origin_mm"] for r in group])
                                               if group else np.nan)
        entry["s_per_1000_frames"] = float(np.mean([r["s_per_1000"] for r in group])) \
            if group else float("nan")
        table.append(entry)
    report("mocap_global_summary", "Thigh and shank against the pins: mean over trials "
           "(orientation deg, origin mm; vs_rigid_% on the same trials, negative = better)",
           table)

    knee_table = []
    for name in names:
        group = [r for r in knee if r["method"] == name]
        if not group:
            continue
        entry = {"method": name, "trials": len(group)}
        for key in group[0]:
            if key.endswith(("_rms", "_max")):
                entry[key] = float(np.mean([r[key] for r in group]))
        knee_table.append(entry)
    report("mocap_global_knee", "Knee (Grood & Suntay) against the pins: RMS and max error "
           "per trial, mean over trials (deg for flexion, adduction, rotation; mm for medial "
           "shift, drawer, distraction)", knee_table)

    seconds = synthetic_speed()
    report("mocap_global_speed", "Global fit (hinge, rigid inside) on a synthetic gait trial "
           "of 1000 frames, thigh + shank, 8 markers each (best of 3)",
           [{"frames": 1000, "seconds": float(seconds), "target_s": 5.0}])


if __name__ == "__main__":
    main()
