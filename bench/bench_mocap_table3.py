"""The paper's Table 3 on Skel's generator: 20 gait data sets with skin artefact, every method.

Per data set and segment (thigh, shank; 8 markers each), reference = frame 0. Errors against the
known bone motion, all on the motion relative to the reference (the bone frame itself is each
method's own):
- marker RMS: the bone-fixed marker positions carried by the estimated motion against their
  true positions, mm per marker per frame (the paper's "RMS 3D reconstruction error");
- orientation: angle between estimated and true rotation since the reference, deg;
- position: distance between the estimated and true bone origin, mm.

"interval oracle" is interval deformation given the generator's own artefact as its functional
form (the temporal modes of the true, noise-free artefact above 1% of the largest): the best any
form could do, which tells a wrong form from a limit of the method.
"""

from __future__ import annotations

import time

import numpy as np

from common import report
from skel.errors import SkelError
from skel.mocap.correct import bone_poses
from skel.mocap.interval import interval_poses
# The one definition of the Table 3 errors (the report's table3 section uses it too).
from skel_study.study.markers import table3_errors as errors
from skel.synth.markers import artefact_modes, table3_datasets

METHODS = [("rigid", {}), ("pct", {}), ("pct-mass", {}),
           ("interval", {"form": "harmonic", "order": 2}),
           ("interval", {"form": "poly", "order": 3})] + \
          [("factor", {"basis": k}) for k in range(1, 6)] + [("interval oracle", {})]


def label(method, options):
    extra = options.get("form") or (f"K={options['basis']}" if "basis" in options else "")
    return f"{method} {extra}".strip()


def main() -> None:
    trials = table3_datasets(20, seed=0)
    results = {}
    for trial in trials:
        cycle = trial.params.get("cycle_s")
        for segment, truth in (("thigh", trial.T_world_thigh), ("shank", trial.T_world_shank)):
            names = trial.segments[segment]
            xyz = trial.markers.select(names).xyz
            clean = trial.clean.select(names).xyz
            for method, options in METHODS:
                opts = dict(options)
                if method == "interval" and options["form"] == "harmonic" and cycle:
                    opts["period_s"] = cycle
                start = time.perf_counter()
                try:
                    if method == "interval oracle":
                        T = interval_poses(xyz, reference_frame=0,
                                           basis=artefact_modes(trial.artefact[segment], 1e-2)
                                           ).T_world_bone
                    else:
                        T = bone_poses(xyz, reference=0, method=method,
                                       time=trial.markers.time, **opts)
                    err = errors(T, truth.matrix, clean)
                except SkelError as exc:
                    print(f"  {label(method, options)} on {segment}: {exc.reason}")
                    err = (np.nan, np.nan, np.nan)
                results.setdefault((segment, label(method, options)), []).append(
                    err + (time.perf_counter() - start,))
    rows = []
    for (segment, name), values in results.items():
        v = np.array(values)
        rigid = np.array(results[(segment, "rigid")])
        rows.append({"segment": segment, "method": name,
                     "defined": f"{int(np.isfinite(v[:, 0]).sum())}/{len(v)}",
                     "marker_rms_mm": float(np.nanmean(v[:, 0])),
                     "orient_deg": float(np.nanmean(v[:, 1])),
                     "orient_vs_rigid_%": float(100 * (np.nanmean(v[:, 1]) /
                                                       np.nanmean(rigid[:, 1]) - 1)),
                     "position_mm": float(np.nanmean(v[:, 2])),
                     "s_per_trial": float(np.mean(v[:, 3]))})
    report("mocap_table3", "Table 3 on the generator: 20 gait data sets, mean over data sets "
           "(paper: S&V 6.8 mm; K=1..5: 7.2, 6.7, 6.4, 6.3, 6.2 mm)", rows)


if __name__ == "__main__":
    main()
