"""Skin-motion correction on real soft tissue artefact with bone pins (ISB STA samples).

For every thigh and shank of ../shared/data/sta_isb: lab markers G = R m + t, reference = the
first complete frame, and each method's bone motion relative to the reference compared with the
pins': orientation error = angle of R_est(n) R_est(ref)^T against R_pin(n) R_pin(ref)^T (deg),
position error = distance between the anatomical origin carried by the estimated motion and the
pins' origin (mm). Knee angles (Grood & Suntay) where a trial has both segments, with the
anatomical frames calibrated at the reference frame.
"""

from __future__ import annotations

import time

import numpy as np

import sta
from common import report
from skel.errors import SkelError
from skel.mocap.correct import bone_poses
# The one definition of these errors (the report's sta_pins section uses it too).
from skel_study.study.markers import KNEE_COMPONENTS, pin_knee_rows
from skel_study.study.markers import pin_errors as motion_errors

METHODS = [("rigid", {}), ("pct", {}), ("pct-mass", {}),
           ("interval", {"form": "harmonic", "order": 2}),
           ("interval", {"form": "poly", "order": 3}),
           ("factor", {"basis": 1}), ("factor", {"basis": 2})]


COMPONENTS = KNEE_COMPONENTS   # the knee's six coordinates (bench_mocap_global uses it)


def label(method, options):
    extra = options.get("form") or (f"K={options['basis']}" if "basis" in options else "")
    return f"{method} {extra}".strip()


def knee_rows(poses, segments):
    """Knee angle errors per trial and method (`skel_study.study.markers.pin_knee_rows`)."""
    return pin_knee_rows(poses, segments, [label(m, o) for m, o in METHODS])


def main() -> None:
    segments = sta.load()
    rows, summary, timings, poses = [], {}, {}, {}
    for seg in segments:
        ref = seg.reference_frame()
        t = np.arange(len(seg.xyz)) / seg.rate_hz
        for method, options in METHODS:
            name = label(method, options)
            start = time.perf_counter()
            try:
                T = bone_poses(seg.xyz, reference=ref, method=method, time=t, **options)
            except SkelError as exc:
                # e.g. principal moments too close for a principal-axes method: reported, and
                # the method scores as undefined on this segment rather than being skipped.
                rows.append({"trial": seg.trial, "segment": seg.name, "method": name,
                             "frames": 0, "orient_mean_deg": float("nan"),
                             "orient_max_deg": float("nan"), "origin_mean_mm": float("nan"),
                             "origin_max_mm": float("nan"), "note": exc.reason[:60]})
                summary.setdefault((seg.kind, name), []).append(rows[-1])
                continue
            timings.setdefault(name, []).append((time.perf_counter() - start, len(t)))
            poses[(seg.trial, seg.name, name)] = T
            angle, origin = motion_errors(T, seg.T_world_anat, ref)
            ok = np.isfinite(angle)
            rows.append({"trial": seg.trial, "segment": seg.name, "method": name,
                         "frames": int(ok.sum()), "orient_mean_deg": float(angle[ok].mean()),
                         "orient_max_deg": float(angle[ok].max()),
                         "origin_mean_mm": float(origin[ok].mean()),
                         "origin_max_mm": float(origin[ok].max()), "note": ""})
            summary.setdefault((seg.kind, name), []).append(rows[-1])
    report("mocap_sta_trials", "STA bone-pin data: error of each method per segment", rows)

    table = []
    for (kind, name), group in summary.items():
        rigid = summary[(kind, "rigid")]
        # Mean over the segments where the method is defined, against rigid on the same ones.
        done = [i for i, r in enumerate(group) if np.isfinite(r["orient_mean_deg"])]
        if not done:
            table.append({"segment": kind, "method": name, "segments": f"0/{len(group)}",
                          "orient_mean_deg": float("nan"), "vs_rigid_%": float("nan"),
                          "origin_mean_mm": float("nan"), "s_per_1000_frames": float("nan")})
            continue
        o = np.mean([group[i]["orient_mean_deg"] for i in done])
        o_rigid = np.mean([rigid[i]["orient_mean_deg"] for i in done])
        p = np.mean([group[i]["origin_mean_mm"] for i in done])
        table.append({"segment": kind, "method": name, "segments": f"{len(done)}/{len(group)}",
                      "orient_mean_deg": float(o), "vs_rigid_%": float(100 * (o - o_rigid) /
                                                                       o_rigid),
                      "origin_mean_mm": float(p),
                      "s_per_1000_frames": float(1000 * sum(s for s, _ in timings[name]) /
                                                 sum(n for _, n in timings[name]))})
    table.sort(key=lambda r: (r["segment"], r["orient_mean_deg"]))
    report("mocap_sta_summary", "STA summary: mean over segments (negative = better than "
           "rigid)", table)

    knee = knee_rows(poses, segments)
    report("mocap_sta_knee_trials", "STA knee angles against the pins' (RMS per trial; deg, mm)",
           knee)
    knee_table = []
    rigid = {r["trial"]: r for r in knee if r["method"] == "rigid"}
    for name in dict.fromkeys(r["method"] for r in knee):
        group = [r for r in knee if r["method"] == name]
        keys = [k for k in group[0] if k.endswith("_rms")]
        row = {"method": name, "trials": len(group)}
        for key in keys:
            row[key] = float(np.mean([r[key] for r in group]))
        # against rigid on the same trials, averaged over the six components
        row["vs_rigid_%"] = float(100 * np.mean([
            np.mean([r[k] for r in group]) / np.mean([rigid[r["trial"]][k] for r in group]) - 1
            for k in keys]))
        knee_table.append(row)
    report("mocap_sta_knee", "STA knee angles: mean over trials of the RMS error against the "
           "pins (deg for angles, mm for translations; vs_rigid_% on the same trials, mean of "
           "the six components)", knee_table)


if __name__ == "__main__":
    main()
