"""The knee-angle-driven artefact model on bone pins, leave one subject out, beside every method.

For every trial of ../shared/data/sta_isb with a thigh and a shank: rigid, PCT, factor K=2, the
global hinge fit (rigid inside), the artefact model alone (`skel.mocap.artefact.model_poses`) and
the global hinge fit with the model as its prior (``inner="model"``). The model scored on a trial
is learned from the pins of the other subjects only (trials of one lab's subject count as one
subject); applying it uses the skin markers and the anatomical axes at the reference frame (the
pins' there: the static calibration a lab makes with landmarks).

Reported per trial: thigh and shank orientation error (deg) and origin error (mm) of the motion
since the reference against the pins, their ratio to rigid; per method the median and worst ratio,
and the knee (Grood & Suntay) RMS errors against the pins' angles; the time per 1000 frames of two
segments on a synthetic gait trial. Errors are those of bench_mocap_sta (`motion_errors`).
bench/results/mocap_model_artefact.png plots the pins' cluster rotations against flexion per
trial with the left-out model's slope.

Two rows are diagnostics, not results: the same subject's model learned on its other tasks (NTU
and UNIBO have 2 and 3), and the ceiling of the model's form, fitted on the very trial it is
scored on (what a perfectly known subject and task would give).
"""

from __future__ import annotations

import time

import numpy as np
import sta
from bench_mocap_global import pairs, score
from common import RESULTS, best_of, report

from skel.errors import SkelError
from skel.mocap.artefact import learn, model_poses, trial_slopes
from skel.mocap.correct import bone_poses
from skel.mocap.global_fit import global_poses

METHODS = ("rigid", "pct", "factor K=2", "global hinge", "model", "global hinge +model",
           "model, same subject's other tasks", "ceiling: model fitted on the scored trial")
TARGET = {"thigh_median": 0.85, "thigh_worst": 1.05, "shank_median": 1.0, "shank_worst": 1.1}


def run(trial, thigh, shank, model, extra=()):
    ref = max(thigh.reference_frame(), shank.reference_frame())
    t = np.arange(len(thigh.xyz)) / thigh.rate_hz
    model_options = {"model": model, "side": thigh.side, "ref": ref,
                     "R_world_anat_thigh": thigh.T_world_anat[ref, :3, :3],
                     "R_world_anat_shank": shank.T_world_anat[ref, :3, :3]}
    runs = {
        "rigid": lambda: [bone_poses(s.xyz, reference=ref) for s in (thigh, shank)],
        "pct": lambda: [bone_poses(s.xyz, reference=ref, method="pct") for s in (thigh, shank)],
        "factor K=2": lambda: [bone_poses(s.xyz, reference=ref, method="factor", basis=2)
                               for s in (thigh, shank)],
        "global hinge": lambda: _pair(global_poses(thigh.xyz, shank.xyz, reference_thigh=ref,
                                                   reference_shank=ref, time=t)),
        "model": lambda: _pair(model_poses(thigh.xyz, shank.xyz, reference_thigh=ref,
                                           reference_shank=ref, **model_options)),
        "global hinge +model": lambda: _pair(global_poses(
            thigh.xyz, shank.xyz, reference_thigh=ref, reference_shank=ref, inner="model",
            **model_options)),
    }
    for name, other in extra:
        runs[name] = lambda other=other: _pair(model_poses(
            thigh.xyz, shank.xyz, reference_thigh=ref, reference_shank=ref,
            **{**model_options, "model": other}))
    out = {}
    for name, fn in runs.items():
        start = time.perf_counter()
        try:
            T = fn()
        except SkelError as exc:
            out[name] = (None, None, 0.0, exc.reason[:50])
            continue
        out[name] = (T[0], T[1], time.perf_counter() - start, "")
    return ref, out


def _pair(fit):
    return [fit.T_world_thigh, fit.T_world_shank]


def speed():
    """Seconds of the model alone and inside the global fit, 1000-frame synthetic gait trial."""
    from skel.mocap.artefact import load_model
    from skel.synth.markers import gait

    trial = gait(seed=0, cycles=10, cycle_s=1.0, rate_hz=100.0)
    xyz = [trial.markers.select(list(trial.segments[k])).xyz for k in ("thigh", "shank")]
    model = load_model()
    alone = best_of(lambda: model_poses(xyz[0], xyz[1], reference_thigh=0, reference_shank=0,
                                        ref=0, model=model))
    inside = best_of(lambda: global_poses(xyz[0], xyz[1], reference_thigh=0, reference_shank=0,
                                          inner="model", model=model, ref=0))
    return alone, inside


def displacements(thigh, shank):
    """Per frame: knee flexion change and each cluster's displacement over its bone (pins), the
    data each trial's slopes are fitted to."""
    from skel.mocap.artefact import pin_displacements

    ref = max(thigh.reference_frame(), shank.reference_frame())
    change, moved, _ = pin_displacements(thigh.xyz, shank.xyz, thigh.T_world_anat,
                                         shank.T_world_anat, ref=ref, side=thigh.side)
    return change, moved


def plot(trials, models, path):
    """The pins' cluster rotations against knee flexion change, per trial, with the slope the
    left-out model predicts for it: where a population model could work, the lines follow the
    points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (trial, thigh, shank) in enumerate(trials):
        change, moved = displacements(thigh, shank)
        x = np.linspace(np.nanmin(change), np.nanmax(change), 20)
        for row, kind in enumerate(("thigh", "shank")):
            for col in range(3):
                ax = axes[row, col]
                ax.plot(change, moved[kind][:, col], ".", ms=2, color=colours[i % 10],
                        label=trial if row == col == 0 else None)
                ax.plot(x, x * models[trial].slope[kind][col], "--", color=colours[i % 10])
                ax.set_title(f"{kind}: rotation about {'xyz'[col]} (ISB)", fontsize=9)
                ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("knee flexion change since the reference (deg)")
    for ax in axes[:, 0]:
        ax.set_ylabel("cluster rotation over the bone (deg)")
    fig.legend(loc="lower center", ncol=4, fontsize=8, markerscale=4)
    fig.suptitle("Pins (points) and the leave-one-subject-out model (dashed) per trial")
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    path.parent.mkdir(exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}\n")


def main() -> None:
    trials = pairs()
    slopes = {trial: trial_slopes(thigh, shank) for trial, thigh, shank in trials}
    subject = {trial: thigh.subject for trial, thigh, _ in trials}
    rows, knee, models = [], [], {}
    for trial, thigh, shank in trials:
        # Leave one subject out: none of this subject's trials teaches the model.
        train = [s for t, s in slopes.items() if subject[t] != subject[trial]]
        model = models[trial] = learn(train, {"left_out": subject[trial]})
        # Two diagnostics, not results: a model of the same subject learned on its other tasks
        # (where it has any), and the ceiling of this model form, fitted on the scored trial.
        extra = [("ceiling: model fitted on the scored trial", learn([slopes[trial]]))]
        same = [s for t, s in slopes.items() if subject[t] == subject[trial] and t != trial]
        if same:
            extra.append(("model, same subject's other tasks", learn(same)))
        ref, results = run(trial, thigh, shank, model, extra)
        trial_rows, trial_knee = score(trial, thigh, shank, ref, results)
        rows += trial_rows
        knee += trial_knee
    rigid = {r["trial"]: r for r in rows if r["method"] == "rigid"}
    for r in rows:
        for kind in ("thigh", "shank"):
            key = f"{kind}_orient_deg"
            r[f"{kind}_ratio"] = r[key] / rigid[r["trial"]][key]
    report("mocap_model_trials", "Artefact model on STA bone pins, leave one subject out: per "
           "trial (orientation deg, origin mm, ratio = orientation / rigid's)", rows)

    table = []
    for name in METHODS:
        group = [r for r in rows if r["method"] == name]
        if not group:
            continue
        entry = {"method": name, "trials": len(group)}
        for kind in ("thigh", "shank"):
            ratio = np.array([r[f"{kind}_ratio"] for r in group])
            entry[f"{kind}_deg_median"] = float(np.nanmedian([r[f"{kind}_orient_deg"]
                                                              for r in group]))
            entry[f"{kind}_ratio_median"] = float(np.nanmedian(ratio))
            entry[f"{kind}_ratio_worst"] = float(np.nanmax(ratio))
            entry[f"{kind}_mm_median"] = float(np.nanmedian([r[f"{kind}_origin_mm"]
                                                             for r in group]))
        k = [r for r in knee if r["method"] == name]
        for key in ("flexion_rms", "adduction_rms", "rotation_rms"):
            entry[f"knee_{key}"] = float(np.mean([r[key] for r in k])) if k else float("nan")
        entry["s_per_1000"] = float(np.mean([r["s_per_1000"] for r in group]))
        table.append(entry)
    report("mocap_model_summary", "Thigh and shank against the pins, leave one subject out: "
           "median and worst per-trial ratio to rigid (target thigh median <= 0.85, worst <= "
           "1.05; shank median <= 1, worst <= 1.1), knee RMS (deg) mean over trials", table,
           target=TARGET)

    plot(trials, models, RESULTS / "mocap_model_artefact.png")

    alone, inside = speed()
    report("mocap_model_speed", "Artefact model on a synthetic gait trial of 1000 frames, thigh "
           "+ shank (best of 3; target <= 2 s)",
           [{"what": "model alone", "seconds": float(alone)},
            {"what": "global hinge +model", "seconds": float(inside)}])


if __name__ == "__main__":
    main()
