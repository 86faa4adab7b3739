"""The report's skin-marker sections: the paper's Table 3 on Skel's gait generator, every
correction method on the real bone-pin data, and knee angles over a gait cycle.

Three section functions (see `skel_study.study` for the section dict):

* `table3` — 20 simulated gait data sets with systematic and random skin artefact, the RMS 3D
  reconstruction error per marker per time step (mm) of each method beside the paper's Table 3;
* `sta_pins` — bone-pose errors of each method on the ISB soft-tissue-artefact samples, whose
  bone poses come from intracortical pins or fluoroscopy (``<data>/sta_isb``);
* `knee_angles` — Grood & Suntay knee angles of a synthetic gait trial through the Table 1 chain
  of every method, against the known truth.

The scoring functions (`table3_errors`, `pin_errors`, `pin_knee_rows`) are the one definition of
these errors; bench/bench_mocap_table3.py and bench/bench_mocap_sta.py import them.
No algorithm lives here: the methods are `skel.mocap.correct.bone_poses` and
`skel.pipeline.chains.segment_chains`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from skel.errors import SkelError
from skel.geometry import invert_transform, rotation_angle_deg, transform_points
from . import figure_path, plain, pyplot, save_figure, section

# The paper's Table 3 (mm): Spoor & Veldpaus, then homogeneous factorisation with K = 1..5.
PAPER_TABLE3_RIGID_MM = 6.8
PAPER_TABLE3_FACTOR_MM = {1: 7.2, 2: 6.7, 3: 6.4, 4: 6.3, 5: 6.2}

SEGMENTS = ("thigh", "shank")

# Every method under the name a clinician reads, the same in all three sections:
# (name, skel.mocap.correct method, its options).
RIGID = ("rigid (Spoor & Veldpaus)", "rigid", {})
PCT = ("point cluster technique", "pct", {})
INTERVAL = ("interval deformation (harmonic)", "interval", {"form": "harmonic", "order": 2})


def factorisation(k: int) -> tuple[str, str, dict]:
    """The homogeneous factorisation with ``k`` basis shapes, named like the other methods."""
    return (f"factorisation K={k}", "factor", {"basis": int(k)})


# -- scoring (the one definition; the benches import these) --------------------------------------

def table3_errors(T_est, T_true, clean) -> tuple[float, float, float]:
    """Errors of one segment's estimated bone motion against the known one (the paper's Table 3).

    Both motions are taken relative to frame 0 (each method's bone frame is its own, so only the
    motion since the reference can be compared):

    * marker RMS (mm): the bone-fixed (artefact-free) markers of frame 0 carried by the estimated
      motion against their true positions, the root of the mean over markers and frames of the
      squared 3D distance: the paper's "RMS 3D reconstruction error per marker per time step";
    * orientation (deg): mean over frames of the angle between estimated and true rotation since
      frame 0;
    * origin (mm): mean over frames of the distance between the true bone origin of frame 0
      carried by the estimated motion and the true origin.

    Parameters
    ----------
    T_est, T_true : ndarray of shape (N, 4, 4)
        Estimated and true ``T_world_bone`` (mm); NaN frames are left out of the means.
    clean : ndarray of shape (N, M, 3)
        The markers fixed to the bone, without artefact or noise (mm).

    Returns
    -------
    (marker_rms_mm, orientation_deg, origin_mm)
    """
    D_est = T_est @ invert_transform(T_est[0])
    D_true = T_true @ invert_transform(T_true[0])
    angle = rotation_angle_deg(D_est[:, :3, :3], D_true[:, :3, :3])
    markers = transform_points(D_est, clean[0])
    marker_rms = np.sqrt(np.nanmean(np.sum((markers - clean) ** 2, axis=-1)))
    origin = np.linalg.norm(transform_points(D_est, T_true[0, :3, 3][None])[:, 0]
                            - T_true[:, :3, 3], axis=1)
    return float(marker_rms), float(np.nanmean(angle)), float(np.nanmean(origin))


def pin_errors(T_est, T_pin, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame orientation (deg) and origin (mm) errors of the motion relative to ``ref``.

    Orientation: the angle of R_est(n) R_est(ref)^T against R_pin(n) R_pin(ref)^T. Origin: the
    distance between the pins' anatomical origin of frame ``ref`` carried by the estimated motion
    and the pins' origin of frame n. NaN where either pose is unknown.
    """
    D_est = T_est @ invert_transform(T_est[ref])
    D_pin = T_pin @ invert_transform(T_pin[ref])
    angle = rotation_angle_deg(D_est[:, :3, :3], D_pin[:, :3, :3])
    origin_est = D_est[:, :3, :3] @ T_pin[ref, :3, 3] + D_est[:, :3, 3]
    return angle, np.linalg.norm(origin_est - T_pin[:, :3, 3], axis=1)


KNEE_COMPONENTS = ("flexion_deg", "adduction_deg", "internal_rotation_deg", "medial_shift_mm",
                   "anterior_drawer_mm", "distraction_mm")


def pin_knee_rows(poses: dict, segments, methods) -> list[dict]:
    """Knee angle errors per trial and method on the bone-pin data.

    Each method's thigh and shank motion carries the pins' anatomical frames from the reference
    frame (the later of the two segments' references, so both estimates are anchored there);
    Grood & Suntay angles of those are compared with the pins' own angles.

    Parameters
    ----------
    poses : dict of (trial, segment name, method name) to ndarray (N, 4, 4)
        Each method's ``T_world_bone``; a missing key means the method failed there.
    segments : list of StaSegment
    methods : iterable of str
        Method names, in the order of the rows.

    Returns
    -------
    list of dict
        ``{"trial", "method", "<component>_rms"}`` with the RMS over frames (deg or mm) of each
        of `KNEE_COMPONENTS` (unit dropped from the key: ``flexion_rms``), NaN if no frame.
    """
    from skel.mocap.kinematics import knee_angles

    by_trial = {}
    for seg in segments:
        by_trial.setdefault(seg.trial, {})[seg.kind] = seg
    rows = []
    for trial, pair in by_trial.items():
        if set(pair) != {"thigh", "shank"}:
            continue
        thigh, shank = pair["thigh"], pair["shank"]
        side = "left" if thigh.name.startswith("L") else "right"
        ref = max(thigh.reference_frame(), shank.reference_frame())
        truth = knee_angles(thigh.T_world_anat, shank.T_world_anat, side).as_dict()
        for name in dict.fromkeys(methods):
            T_thigh = poses.get((trial, thigh.name, name))
            T_shank = poses.get((trial, shank.name, name))
            if T_thigh is None or T_shank is None:
                continue
            anat = [T @ invert_transform(T[ref]) @ seg.T_world_anat[ref]
                    for T, seg in ((T_thigh, thigh), (T_shank, shank))]
            est = knee_angles(anat[0], anat[1], side).as_dict()
            row = {"trial": trial, "method": name}
            for key in KNEE_COMPONENTS:
                d = est[key] - truth[key]
                d = d[np.isfinite(d)]
                row[key.rsplit("_", 1)[0] + "_rms"] = float(np.sqrt(np.mean(d ** 2))) \
                    if d.size else float("nan")
            rows.append(row)
    return rows


def _mean(values):
    """Mean of the finite values, NaN if there are none."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else float("nan")


# -- 1. Table 3 ------------------------------------------------------------------------------------

def table3_methods(max_basis: int = 5) -> list[tuple[str, str, dict]]:
    """The methods of the study's Table 3: rigid, factorisation K=1..max_basis, PCT, interval."""
    return [RIGID] + [factorisation(k) for k in range(1, max_basis + 1)] + [PCT, INTERVAL]


def score_trials(trials, methods, progress=None) -> dict:
    """`table3_errors` of every method on every segment of every trial.

    The harmonic interval deformation is given each trial's stride time as its period. A method
    that raises a `SkelError` on a segment (e.g. principal moments too close for the PCT) scores
    NaN there and is counted as undefined.

    Returns
    -------
    dict of (segment, method name) to ndarray (n_trials, 3)
        Rows of ``(marker_rms_mm, orientation_deg, origin_mm)``.
    """
    from skel.mocap.correct import bone_poses

    scores = {}
    total, done = len(trials) * len(SEGMENTS), 0
    for trial in trials:
        cycle_s = trial.params.get("cycle_s")
        for segment in SEGMENTS:
            names = trial.segments[segment]
            xyz = trial.markers.select(names).xyz
            clean = trial.clean.select(names).xyz
            truth = getattr(trial, f"T_world_{segment}").matrix
            for name, method, options in methods:
                options = dict(options)
                if method == "interval" and options.get("form") == "harmonic" and cycle_s:
                    options["period_s"] = cycle_s
                try:
                    T = bone_poses(xyz, reference=0, method=method, time=trial.markers.time,
                                   **options)
                    err = table3_errors(T, truth, clean)
                except SkelError:
                    err = (np.nan, np.nan, np.nan)
                scores.setdefault((segment, name), []).append(err)
            done += 1
            if progress is not None:
                progress(done, total)
    return {key: np.array(value, dtype=float) for key, value in scores.items()}


def table3(out: Path, *, n_datasets: int = 20, seed: int = 0, progress=None) -> dict:
    """The paper's Table 3 on Skel's generator (`skel.synth.markers.table3_datasets`).

    ``n_datasets`` gait trials of three cycles (thigh and shank clusters of 8 markers, thigh
    artefact 10-25 mm, jiggle, noise) drawn from ``seed``; every method of `table3_methods` on
    every segment, reference posture frame 0, scored by `table3_errors`. One table (marker RMS
    and orientation error, mean over data sets, beside the paper's numbers) and one figure
    (error against K).
    """
    plt = pyplot()

    from skel.synth.markers import table3_datasets

    trials = table3_datasets(n_datasets, seed=seed)
    methods = table3_methods()
    scores = score_trials(trials, methods, progress)

    def mean(segment, name, column):
        return _mean(scores[(segment, name)][:, column])

    def defined(segment, name):
        return int(np.isfinite(scores[(segment, name)][:, 0]).sum())

    rows = []
    for name, method, options in methods:
        thigh, shank = mean("thigh", name, 0), mean("shank", name, 0)
        if method == "rigid":
            paper = PAPER_TABLE3_RIGID_MM
        elif method == "factor":
            paper = PAPER_TABLE3_FACTOR_MM.get(options["basis"])
        else:
            paper = None
        rows.append([name, plain(thigh), plain(shank), plain(0.5 * (thigh + shank)), paper,
                     plain(mean("thigh", name, 1)), plain(mean("shank", name, 1)),
                     defined("thigh", name), defined("shank", name)])
    header = ["method", "thigh marker RMS (mm)", "shank marker RMS (mm)",
              "mean of thigh and shank (mm)", "paper (mm)", "thigh orientation (deg)",
              "shank orientation (deg)", f"thigh data sets defined (of {n_datasets})",
              f"shank data sets defined (of {n_datasets})"]
    caption = (f"Table 3 on Skel's generator: {n_datasets} simulated gait data sets (seed "
               f"{seed}; 3 strides, 8 markers per segment, systematic skin artefact, jiggle and "
               "noise). Marker RMS = root mean square over markers and frames of the 3D distance "
               "between the bone-fixed (artefact-free) markers carried by the estimated bone "
               "motion since frame 0 and their true positions (mm), then the mean over data "
               "sets; orientation = mean angle between estimated and true bone rotation since "
               "frame 0 (deg). The paper's column is its Table 3 (RMS 3D reconstruction error "
               "per marker per time step, mm; it reports one number per method, so the "
               "comparison is with the mean of thigh and shank). Means are over the data sets "
               "where the method is defined.")

    ks = sorted(PAPER_TABLE3_FACTOR_MM)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    colours = {"thigh": "tab:blue", "shank": "tab:orange"}
    for segment in SEGMENTS:
        ax.plot(ks, [mean(segment, factorisation(k)[0], 0) for k in ks], "o-",
                color=colours[segment], label=f"Skel {segment}, factorisation")
        ax.axhline(mean(segment, RIGID[0], 0), color=colours[segment], ls="--",
                   label=f"Skel {segment}, rigid (Spoor & Veldpaus)")
    ax.plot(ks, [PAPER_TABLE3_FACTOR_MM[k] for k in ks], "s-", color="black",
            label="paper, factorisation")
    ax.axhline(PAPER_TABLE3_RIGID_MM, color="black", ls="--",
               label="paper, rigid (Spoor & Veldpaus)")
    ax.set_xticks(ks)
    ax.set_xlabel("number of basis shapes K")
    ax.set_ylabel("RMS 3D error per marker per frame (mm)")
    ax.set_ylim(bottom=0)
    ax.set_title(f"Table 3: error against K ({n_datasets} gait data sets)")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    path, relative = figure_path(out, "table3_error_vs_k")
    save_figure(fig, path)

    def both(name):
        return 0.5 * (mean("thigh", name, 0) + mean("shank", name, 0))

    def compare(value, reference):
        """'x % better/worse than' in words, from the two errors."""
        change = 100 * (value / reference - 1)
        return f"{abs(change):.1f} % {'lower' if change < 0 else 'higher'} than"

    rigid_mean = both(RIGID[0])
    factor_means = {k: both(factorisation(k)[0]) for k in ks}
    best_k = min(factor_means, key=factor_means.get)
    spread_mm = max(abs(v - rigid_mean) for v in factor_means.values())
    paper_change = 100 * (PAPER_TABLE3_FACTOR_MM[5] / PAPER_TABLE3_RIGID_MM - 1)
    trend = ("does not reproduce the paper's trend" if factor_means[5] > 0.97 * rigid_mean
             else "follows the paper's trend")
    text = (
        f"{n_datasets} simulated gait data sets (`skel.synth.markers.table3_datasets`, seed "
        f"{seed}) as in the paper's section 3.4: thigh and shank clusters of 8 markers "
        "contaminated with skin sliding, muscle bulging, a common-mode cluster motion, jiggle "
        "after heel strike and white noise, with the true bone motion known. Every method "
        "estimates each segment's bone motion from its markers with frame 0 as the reference "
        "posture (`skel.mocap.correct.bone_poses`); the harmonic interval deformation (order 2) "
        "is given the stride time as its period. The error is the paper's RMS 3D reconstruction "
        "error per marker per time step, read here as the error of the bone-fixed markers the "
        "estimated motion carries (the paper does not say whether its 'known, generated data' "
        "are the bone-fixed or the skin markers).\n\n"
        f"Skel's rigid fit gives {rigid_mean:.2f} mm, mean of thigh and shank (paper "
        f"{PAPER_TABLE3_RIGID_MM} mm). Skel's factorisation {trend}: the paper's error falls "
        f"from {PAPER_TABLE3_RIGID_MM} mm (rigid) to {PAPER_TABLE3_FACTOR_MM[5]} mm at K=5 "
        f"({paper_change:+.0f} %), Skel's stays within {spread_mm:.3f} mm of its rigid fit for "
        f"every K from 1 to 5 (best K={best_k}, {factor_means[best_k]:.3f} mm); on these data "
        "the extra basis shapes give no better bone motion. Skel's absolute errors differ from "
        "the paper's because its generator's artefact is not the paper's (whose amplitudes are "
        "not published): compare trends, not levels. The point cluster technique is "
        f"{compare(both(PCT[0]), rigid_mean)} rigid and the harmonic interval deformation "
        f"{compare(both(INTERVAL[0]), rigid_mean)} rigid ({both(INTERVAL[0]):.1f} mm): on these "
        "data a common rotation of the cluster over the bone is only weakly fixed by its fit "
        "(see `skel.mocap.interval`, 'the gauge'). The PCT with mass redistribution and the "
        "interval deformation given the generator's own artefact (the 'oracle' of "
        "bench/bench_mocap_table3.py) are left out of the report for time.")
    return section("table3", f"Table 3: skin-marker correction on {n_datasets} simulated gait "
                   "data sets", text,
                   tables=[{"caption": caption, "header": header, "rows": rows}],
                   figures=[{"path": relative,
                             "caption": "Marker RMS error (mm, mean over data sets) against the "
                                        "number of basis shapes K of the factorisation, thigh "
                                        "and shank, with the rigid fit dashed; the paper's "
                                        "Table 3 in black."}])


# -- 2. Bone pins ---------------------------------------------------------------------------------

def sta_methods() -> list[tuple[str, str, dict]]:
    """The methods scored on the bone-pin data (the bench's slow polynomial interval is left
    out)."""
    return [RIGID, PCT, INTERVAL, factorisation(1), factorisation(2)]


def sta_pins(out: Path, *, data_root, progress=None) -> dict:
    """Bone-pose errors of every method on the ISB soft-tissue-artefact data with bone pins.

    For every thigh and shank of ``data_root/"sta_isb"`` (`sta_data.load`): reference = the first
    complete frame; each method's bone motion relative to the reference against the pins'
    (`pin_errors`); per segment kind and method, the mean over segments of the per-segment mean
    orientation (deg) and origin (mm) errors, and the orientation error relative to rigid on the
    same segments. Knee angles (Grood & Suntay, `pin_knee_rows`) where a trial has both segments.
    """
    from skel.mocap.correct import bone_poses
    from .sta_data import load

    folder = Path(data_root) / "sta_isb"
    title = "Skin-marker correction on real bone-pin data (ISB soft tissue artefact)"
    segments = load(folder) if folder.is_dir() else []
    if not segments:
        return section("sta_pins", title,
                       f"The real data folder {folder} was not found or holds no segments "
                       "(expected ../shared/data/sta_isb, or $SKEL_DATA/sta_isb): this section "
                       "was not computed.")

    plt = pyplot()

    methods = sta_methods()
    names = [m[0] for m in methods]
    per_segment = {}     # (kind, method) -> list of (orientation deg, origin mm), NaN if failed
    poses = {}
    for i, seg in enumerate(segments):
        ref = seg.reference_frame()
        t = np.arange(len(seg.xyz)) / seg.rate_hz
        for name, method, options in methods:
            try:
                T = bone_poses(seg.xyz, reference=ref, method=method, time=t, **options)
            except SkelError:
                per_segment.setdefault((seg.kind, name), []).append((np.nan, np.nan))
                continue
            poses[(seg.trial, seg.name, name)] = T
            angle, origin = pin_errors(T, seg.T_world_anat, ref)
            ok = np.isfinite(angle)
            per_segment.setdefault((seg.kind, name), []).append(
                (float(angle[ok].mean()), float(origin[ok].mean())) if ok.any()
                else (np.nan, np.nan))
        if progress is not None:
            progress(i + 1, len(segments) + 1)

    rows, bars = [], {}
    for kind in SEGMENTS:
        rigid = np.array(per_segment.get((kind, RIGID[0]), []), dtype=float).reshape(-1, 2)
        for name in names:
            group = np.array(per_segment.get((kind, name), []), dtype=float).reshape(-1, 2)
            if not len(group):
                continue
            # The mean over the segments where the method is defined, against rigid on those.
            done = np.isfinite(group[:, 0])
            orient = _mean(group[done, 0])
            orient_rigid = _mean(rigid[done, 0])
            rows.append([kind, name, plain(orient),
                         plain(100 * (orient / orient_rigid - 1)) if done.any() else None,
                         plain(_mean(group[done, 1])), int(done.sum()), len(group)])
            bars[(kind, name)] = orient
    header = ["segment", "method", "orientation error (deg)", "orientation vs rigid (%)",
              "origin error (mm)", "segments defined", "segments"]
    files = sorted({s.trial.split("/")[0] for s in segments})
    caption = (f"Bone-pose errors against bone pins or fluoroscopy on {len(segments)} real "
               f"segments ({len(files)} ISB soft tissue artefact samples, Cereatti et al. 2017). "
               "Per segment: the reference is the first complete frame; orientation error = "
               "mean over frames of the angle between the estimated and the pins' rotation "
               "since the reference (deg); origin error = mean over frames of the distance "
               "between the pins' anatomical origin carried by the estimated motion and the "
               "pins' origin (mm). Then the mean over the segments where the method is defined; "
               "'vs rigid' compares with the rigid fit on the same segments (negative = better "
               "than rigid). No paper column: the paper has no bone-pin data.")
    tables = [{"caption": caption, "header": header, "rows": rows}]

    knee = pin_knee_rows(poses, segments, names)
    if knee:
        knee_table = []
        for name in names:
            group = [r for r in knee if r["method"] == name]
            if group:
                knee_table.append([name, len(group)] + [
                    plain(_mean([r[key] for r in group]))
                    for key in ("flexion_rms", "adduction_rms", "internal_rotation_rms")])
        tables.append({
            "caption": "Knee angles (Grood & Suntay) against the pins' on the trials with both "
                       "a thigh and a shank: per trial the RMS over frames of the angle error "
                       "(deg), each method's motion carrying the pins' anatomical frames from "
                       "the reference frame; then the mean over the trials where the method is "
                       "defined on both segments.",
            "header": ["method", "trials", "flexion/extension RMS (deg)",
                       "ab/adduction RMS (deg)", "internal/external rotation RMS (deg)"],
            "rows": knee_table})
    if progress is not None:
        progress(len(segments) + 1, len(segments) + 1)

    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    width = 0.8 / len(names)
    x = np.arange(len(SEGMENTS))
    for j, name in enumerate(names):
        ax.bar(x + (j - (len(names) - 1) / 2) * width,
               [bars.get((kind, name), np.nan) for kind in SEGMENTS], width, label=name)
    ax.set_xticks(x, list(SEGMENTS))
    ax.set_ylabel("mean orientation error (deg)")
    ax.set_title("Bone-pin data: orientation error per method")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path, relative = figure_path(out, "sta_pins_orientation")
    save_figure(fig, path)

    def against_rigid(kind):
        return ", ".join(f"{r[1]} {r[3]:+.2f} %" for r in rows
                         if r[0] == kind and r[1] != RIGID[0] and r[3] is not None)

    better = sorted({f"{r[1]} ({r[0]})" for r in rows if r[3] is not None and r[3] < -1.0})
    partial = [f"{r[1]} on {r[5]} of {r[6]} {r[0]} segments" for r in rows if r[5] < r[6]]
    text = (
        f"Real skin markers with the bone's true motion from intracortical pins or fluoroscopy: "
        f"the ISB soft tissue artefact samples in {folder} ({', '.join(files)}). Each method "
        "estimates each segment's bone motion from its skin markers alone "
        "(`skel.mocap.correct.bone_poses`; the harmonic interval deformation, order 2, takes the "
        "trial's duration as its period, since not all these trials are periodic), and its "
        "motion since the reference frame is compared with the pins'. Orientation error against "
        f"the rigid fit on the same segments: thigh {against_rigid('thigh')}; shank "
        f"{against_rigid('shank')}. "
        + (f"Better than rigid by more than 1 %: {', '.join(better)}. " if better else
           "No method beats the rigid fit by more than 1 %. ")
        + (f"Defined only on some segments (the others raise an error, e.g. principal moments "
           f"too close to order the axes): {'; '.join(partial)}. " if partial else "")
        + "The polynomial interval form of bench/bench_mocap_sta.py (about 43 s per 1000 "
          "frames) and the PCT with mass redistribution are left out for time.")
    return section("sta_pins", title, text, tables=tables,
                   figures=[{"path": relative,
                             "caption": "Mean orientation error (deg) against the bone pins, "
                                        "per method, thigh and shank (mean over segments where "
                                        "the method is defined)."}])


# -- 3. Knee angles over the gait cycle ---------------------------------------------------------

KNEE_ANGLES = (("flexion_deg", "flexion (+) / extension (deg)"),
               ("adduction_deg", "adduction (+) / abduction (deg)"),
               ("internal_rotation_deg", "internal (+) / external rotation (deg)"))


def knee_methods() -> list[tuple[str, str, dict]]:
    """The methods of the knee-angle section."""
    return [RIGID, PCT, INTERVAL, factorisation(2)]


def gait_registrations(trial) -> dict:
    """What an MRI of this subject would give each segment, for the Table 1 chain.

    The scan is taken in the posture of frame 0 with the scanner frame on the true thigh frame
    there; the MR anatomical frame of each segment is its true ISB bone frame (exact landmarks)
    and the MRI marker centres are the bone-fixed markers where the true bone puts them (as if
    the scan had covered the clusters), as `skel.pipeline.chains.knee_flexion_steps` does.
    """
    from skel.pipeline.chains import Registration

    T_thigh0_world = invert_transform(trial.T_world_thigh.matrix[0])
    registrations = {}
    for segment in SEGMENTS:
        T_mrglobal_bone = T_thigh0_world @ getattr(trial, f"T_world_{segment}").matrix[0]
        centres = transform_points(T_mrglobal_bone, trial.local[segment])
        registrations[segment] = Registration(T_mrglobal_bone,
                                              dict(zip(trial.segments[segment], centres)))
    return registrations


def chain_knee_angles(trial, name, method, options) -> dict:
    """Grood & Suntay knee angles (deg) of ``trial`` through the Table 1 chain of ``method``.

    `skel.pipeline.chains.segment_chains` builds each segment's five links; their product (MR
    global -> lab) times the MR anatomical frame is the anatomical frame in the lab, and
    `skel.mocap.kinematics.knee_angles` of thigh and shank gives the angles. Keys of
    `KNEE_ANGLES`.
    """
    from skel.mocap.kinematics import knee_angles as jcs_angles
    from skel.pipeline.chains import segment_chains

    registrations = gait_registrations(trial)
    options = dict(options)
    if method == "interval" and options.get("form") == "harmonic":
        options["period_s"] = trial.params["cycle_s"]
    segments = {s: list(trial.segments[s]) for s in SEGMENTS}
    chains = segment_chains(trial.markers, segments, registrations, method=method, reference=0,
                            **options)
    anat = {s: chains[s].compose().matrix @ registrations[s].T_mrglobal_mranat for s in SEGMENTS}
    angles = jcs_angles(anat["thigh"], anat["shank"], trial.side).as_dict()
    return {key: angles[key] for key, _ in KNEE_ANGLES}


def knee_angles(out: Path, *, seed: int = 0, cycles: int = 3, progress=None) -> dict:
    """Knee angles over the gait cycle, truth and every method, through the Table 1 chain.

    A right-leg gait trial (`skel.synth.markers.gait`, ``cycles`` strides of 1 s at 100 Hz, thigh
    artefact 15 mm, jiggle 3 mm, noise 0.5 mm) with known knee kinematics. Figure: flexion,
    ab/adduction and rotation (deg) against percent of the gait cycle (mean over strides), truth
    black, methods in colour. Table: RMS error per method and angle (deg, over all frames), and
    peak flexion of each method beside the truth's.
    """
    plt = pyplot()

    from skel.synth.markers import gait

    trial = gait(seed=seed, cycles=cycles)
    truth = {key: np.asarray(trial.knee[key]) for key, _ in KNEE_ANGLES}
    methods = knee_methods()
    estimates = {}
    for i, (name, method, options) in enumerate(methods):
        try:
            estimates[name] = chain_knee_angles(trial, name, method, options)
        except SkelError:
            estimates[name] = None
        if progress is not None:
            progress(i + 1, len(methods))

    def rms(d):
        d = d[np.isfinite(d)]
        return float(np.sqrt(np.mean(d ** 2))) if d.size else None

    peak_truth = float(np.max(truth["flexion_deg"]))
    rows = [["truth", 0.0, 0.0, 0.0, peak_truth, peak_truth]]
    for name, _, _ in methods:
        est = estimates[name]
        if est is None:
            rows.append([name, None, None, None, None, peak_truth])
            continue
        rows.append([name] + [rms(est[key] - truth[key]) for key, _ in KNEE_ANGLES]
                    + [plain(np.nanmax(est["flexion_deg"])), peak_truth])
    header = ["method", "flexion/extension RMS error (deg)", "ab/adduction RMS error (deg)",
              "internal/external rotation RMS error (deg)", "peak flexion (deg)",
              "true peak flexion (deg)"]

    # Percent of the gait cycle: strides of equal length, heel strike at 0 %.
    n = len(trial.markers.time)
    per_cycle = n // cycles
    percent = 100.0 * np.arange(per_cycle) / per_cycle

    def stride_mean(values):
        return np.nanmean(np.asarray(values)[:per_cycle * cycles].reshape(cycles, per_cycle),
                          axis=0)

    fig, axes = plt.subplots(3, 1, figsize=(6.4, 8.0), sharex=True)
    for ax, (key, label) in zip(axes, KNEE_ANGLES):
        ax.plot(percent, stride_mean(truth[key]), color="black", lw=2.0, label="truth")
        for name, _, _ in methods:
            if estimates[name] is not None:
                ax.plot(percent, stride_mean(estimates[name][key]), lw=1.2, label=name)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"Knee angles over the gait cycle (mean of {cycles} strides)")
    axes[-1].set_xlabel("gait cycle (%, heel strike at 0)")
    fig.tight_layout()
    path, relative = figure_path(out, "knee_angles_gait")
    save_figure(fig, path)

    by_name = {r[0]: r for r in rows}
    worst = max((r for r in rows[1:] if r[1] is not None), key=lambda r: r[1], default=None)
    rigid = by_name[RIGID[0]]
    text = (
        f"A synthetic right-leg gait trial (`skel.synth.markers.gait`, seed {seed}, {cycles} "
        "strides of 1 s at 100 Hz; thigh artefact 15 mm peak, shank 6 mm, jiggle after heel "
        "strike, 0.5 mm noise) whose knee kinematics are known. For each method the Table 1 "
        "chain of thigh and shank is built (`skel.pipeline.chains.segment_chains`, reference "
        "posture frame 0, an MRI taken in that posture with exact anatomical landmarks); the "
        "chain's product gives each bone's anatomical frame in the lab and the Grood & Suntay "
        "joint coordinate system gives flexion/extension, ab/adduction and internal/external "
        "rotation (deg). Errors are RMS over all frames against the true angles. "
        + (f"The rigid fit is off by {rigid[1]:.1f} deg in flexion, {rigid[2]:.1f} deg in "
           f"ab/adduction and {rigid[3]:.1f} deg in rotation (peak flexion {rigid[4]:.1f} deg, "
           f"true {peak_truth:.1f} deg). " if rigid[1] is not None else "")
        + (f"The largest flexion error is that of {worst[0]} ({worst[1]:.1f} deg). "
           if worst is not None else "")
        + f"The true ab/adduction spans {np.ptp(truth['adduction_deg']):.1f} deg and the "
          f"rotation {np.ptp(truth['internal_rotation_deg']):.1f} deg over the cycle, so errors "
          "of a degree or two there are large against what a clinician reads from the curves.")
    return section("knee_angles", "Knee angles over the gait cycle", text,
                   tables=[{"caption": "Knee angles of a synthetic gait trial through the Table 1 "
                                       "chain: RMS over all frames of the error against the true "
                                       "Grood & Suntay angles (deg), and the largest flexion "
                                       "(deg) of each method beside the truth's. No paper column: "
                                       "the paper reports no knee angles.",
                            "header": header, "rows": rows}],
                   figures=[{"path": relative,
                             "caption": "Knee flexion/extension, ab/adduction and internal/"
                                        "external rotation (deg) against percent of the gait "
                                        "cycle (mean over strides): truth in black, each "
                                        "method in colour."}])


__all__ = ["table3", "sta_pins", "knee_angles", "table3_errors", "pin_errors", "pin_knee_rows",
           "score_trials", "table3_methods", "sta_methods", "knee_methods", "chain_knee_angles",
           "gait_registrations", "factorisation", "RIGID", "PCT", "INTERVAL",
           "PAPER_TABLE3_RIGID_MM", "PAPER_TABLE3_FACTOR_MM", "KNEE_COMPONENTS"]
