"""Markers stage: a trial in, corrected bone poses (and knee angles) out, as `skel correct` runs
it; the poses are a `skel.types.Correction`, written as POSES.npz or .csv by `skel.io.poses`
(`write_correction` here)."""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import SkelError
from ..io.poses import write_poses
from ..mocap.correct import bone_poses
from ..types import Correction, Markers, Poses
from .markers import load_markers


def parse_segments(specs) -> dict[str, list[str]]:
    """``["thigh=M1,M2,M3", ...]`` -> ``{"thigh": ["M1", "M2", "M3"]}``."""
    segments = {}
    for spec in specs:
        name, sep, labels = spec.partition("=")
        name = name.strip()
        names = [s.strip() for s in labels.split(",") if s.strip()]
        if not sep or not name or len(names) < 3:
            raise SkelError(f"expected NAME=M1,M2,M3[,...] (at least 3 markers), got {spec!r}",
                            field="--segment")
        if name in segments:
            raise SkelError(f"segment {name!r} given twice", field="--segment")
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise SkelError(f"segment {name!r} names {', '.join(map(repr, repeated))} more than "
                            "once; expected each marker once", field="--segment")
        segments[name] = names
    if not segments:
        raise SkelError("expected at least one --segment NAME=M1,M2,M3", field="--segment")
    return segments


#: A marker cluster whose markers lie closer together than this (RMS distance to their centre)
#: cannot be a cluster on a limb in mm: real clusters span tens of mm.
MIN_CLUSTER_RMS_MM = 1.0


def check_segments(markers: Markers, segments: dict[str, list[str]], source) -> None:
    """Every segment's markers are in the trial ``source`` and look like millimetres."""
    known = set(markers.names)
    for name, labels in segments.items():
        missing = [label for label in labels if label not in known]
        if missing:
            raise SkelError(f"segment {name!r}: no marker named {', '.join(map(repr, missing))};"
                            f" the file has {list(markers.names)}", source=source,
                            field="--segment")
        xyz = markers.select(labels).xyz
        complete = np.isfinite(xyz).all(axis=(1, 2))
        if not complete.any():
            continue        # the fit reports frames without a cluster
        spread = xyz[complete] - xyz[complete].mean(axis=1, keepdims=True)
        rms = float(np.median(np.sqrt((spread ** 2).sum(axis=2).mean(axis=1))))
        if rms < MIN_CLUSTER_RMS_MM:
            raise SkelError(f"segment {name!r}: its markers lie within {rms:.3g} mm (RMS) of "
                            f"their centre; expected a cluster in mm (tens of mm). Is the file "
                            f"in metres with its unit not set (TRC Units, C3D POINT:UNITS)?",
                            source=source)


def reference_markers(markers: Markers, reference: str | int, names) -> int | np.ndarray:
    """A frame index of the trial, or the mean posture of a static trial file (C3D/TRC)."""
    if isinstance(reference, int) or str(reference).lstrip("-").isdigit():
        return int(reference)
    static = load_markers(reference).select(names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN markers stay NaN
        return np.nanmean(static.xyz, axis=0)


# Names under which a segment counts as the femur or the tibia for the knee angles.
FEMUR_NAMES = ("thigh", "femur")
TIBIA_NAMES = ("shank", "tibia")


def knee_from_reference(T_world_thigh, T_world_shank, ref: int, *, side: str,
                        lab_axes: str = "x,z,-y", centre_thigh=None,
                        centre_shank=None) -> dict[str, np.ndarray]:
    """Knee angles (Grood & Suntay) with anatomical axes taken from the standing reference.

    Without palpated landmarks the anatomical frames of both bones are taken as aligned with the
    lab in the reference frame (the subject stands facing the lab's anterior axis), so the angles
    are zero there and describe the motion from that posture. Translations need joint centres:
    they are added when the knee centre is given in both bone frames (``centre_thigh``,
    ``centre_shank``, mm, e.g. a functional calibration), as the tibia's displacement from the
    femur's knee centre (zero when the two copies of the centre coincide).
    """
    from ..geometry import invert_transform, make_transform
    from ..mocap.kinematics import axes_matrix, knee_angles

    # lab_axes names the lab axes pointing anterior, up and right: the columns of R_world_anat.
    R_world_anat = axes_matrix(lab_axes)
    T_bones = []
    for T in (T_world_thigh, T_world_shank):
        T_world_anat_ref = make_transform(R_world_anat, T[ref, :3, 3])
        T_bones.append(T @ (invert_transform(T[ref]) @ T_world_anat_ref))
    points = {}
    if centre_thigh is not None and centre_shank is not None:
        # The centre in each anatomical frame: T_anat_bone c, with T_anat_bone fixed (ref).
        for key, T_bone, T_anat, c in (("femur_point", T_world_thigh[ref], T_bones[0][ref],
                                        centre_thigh),
                                       ("tibia_point", T_world_shank[ref], T_bones[1][ref],
                                        centre_shank)):
            T = invert_transform(T_anat) @ T_bone
            points[key] = T[:3, :3] @ np.asarray(c, float) + T[:3, 3]
    angles = knee_angles(T_bones[0], T_bones[1], side, **points)
    if points:
        return angles.as_dict()
    return {"flexion_deg": angles.flexion, "adduction_deg": angles.adduction,
            "internal_rotation_deg": angles.internal_rotation}


def condition_markers(markers: Markers, segments: dict[str, list[str]], *, fill_gap_s=None,
                      lowpass_hz=None) -> tuple[Markers, dict[str, np.ndarray]]:
    """Each segment's gaps of at most ``fill_gap_s`` filled (from the cluster's rigid body, else by
    spline; `skel.mocap.gaps.fill_gaps`), then every marker low-pass filtered at ``lowpass_hz``
    (zero-lag Butterworth, `skel.mocap.gaps.lowpass`). Returns the markers and, when gaps were
    filled, each segment marker's flags."""
    from ..mocap.gaps import fill_gaps, lowpass

    xyz = markers.xyz.copy()
    flags = {}
    rate = rate_of(markers)
    if fill_gap_s is not None:
        fill_gap_s = float(fill_gap_s)
        if not (np.isfinite(fill_gap_s) and fill_gap_s > 0):
            raise SkelError(f"expected a positive gap length in seconds, got {fill_gap_s}",
                            field="--fill-gaps")
        frames = max(1, int(round(fill_gap_s * rate)))
        index = {name: k for k, name in enumerate(markers.names)}
        for labels in segments.values():
            cols = [index[label] for label in labels]
            filled, seg_flags = fill_gaps(xyz[:, cols], max_gap_frames=frames)
            xyz[:, cols] = filled
            flags.update({label: seg_flags[:, j] for j, label in enumerate(labels)})
    if lowpass_hz is not None:
        try:
            xyz, skipped = lowpass(xyz, rate_hz=rate, cutoff_hz=lowpass_hz)
        except SkelError as exc:
            raise SkelError(exc.reason, field="--lowpass") from None
        if skipped:
            warnings.warn(f"{skipped} samples lie in runs too short for the filter and are left "
                          "unfiltered", stacklevel=2)
    return Markers(markers.names, markers.time, xyz), flags


def rate_of(markers: Markers) -> float:
    """The trial's sampling rate (Hz) from its time stamps."""
    step = np.diff(markers.time)
    if len(step) == 0 or not np.all(step > 0):
        raise SkelError("expected increasing time stamps to know the sampling rate",
                        field="time")
    return float(1.0 / np.median(step))


def auto_reference(markers: Markers, segments: dict[str, list[str]]) -> int:
    """The first frame where every segment's cluster is complete."""
    complete = np.ones(len(markers.time), bool)
    for labels in segments.values():
        complete &= np.isfinite(markers.select(labels).xyz).all(axis=(1, 2))
    if not complete.any():
        worst = {name: int(np.isfinite(markers.select(labels).xyz).all(axis=(1, 2)).sum())
                 for name, labels in segments.items()}
        raise SkelError("no frame shows every marker of every segment (complete frames per "
                        f"segment: {worst}); fill gaps (--fill-gaps) or give a static trial",
                        field="--reference")
    return int(np.argmax(complete))


OUTPUT_SUFFIXES = (".npz", ".csv", ".mot", ".trc")


def check_output(path) -> None:
    """Refuse an output suffix `write_correction` cannot write, before any work."""
    from pathlib import Path

    if Path(path).suffix.lower() not in OUTPUT_SUFFIXES:
        raise SkelError(f"unsupported suffix {Path(path).suffix or '(none)'!r}, expected one of "
                        f"{', '.join(OUTPUT_SUFFIXES)}", source=path, field="--out")


def angle_columns(result: Correction) -> dict[str, np.ndarray]:
    """Every angle series of ``result`` (deg) under a .mot column label: ``knee_flexion``,
    ``<joint>_adduction``, ..."""
    columns = {}
    for prefix, values in [("knee", result.knee)] + list(result.joints.items()):
        for key, value in values.items():
            if key.endswith("_deg"):
                label = key[:-len("_deg")].replace("internal_rotation", "rotation")
                columns[f"{prefix}_{label}"] = np.asarray(value)
    return columns


def virtual_markers(markers: Markers, segments: dict[str, list[str]], result: Correction,
                    reference) -> Markers:
    """Bone-embedded virtual markers: each segment's reference posture carried by its bone poses
    (what the correction says the markers would be without skin motion)."""
    from ..geometry import invert_transform
    from ..mocap.cluster import principal_frame
    from ..mocap.correct import reference_posture
    from ..mocap.rigid import REFERENCE_EQUAL_TOL

    if str(reference) == "auto":
        reference = result.reference
    names, tracks = [], []
    for name, labels in segments.items():
        posture = reference_posture(markers.select(labels).xyz,
                                    reference_markers(markers, reference, labels))
        # The bone frame is the cluster's principal frame in the reference posture.
        T_ref = principal_frame(posture, equal_tol=REFERENCE_EQUAL_TOL).T_world_cluster()[0]
        local = posture @ invert_transform(T_ref)[:3, :3].T + invert_transform(T_ref)[:3, 3]
        T = result.poses[name].matrix
        tracks.append(np.einsum("nij,mj->nmi", T[:, :3, :3], local) + T[:, None, :3, 3])
        names += labels
    return Markers(tuple(names), markers.time, np.concatenate(tracks, axis=1))


def write_correction(path, result: Correction, *, overwrite: bool = False, markers=None,
                     segments=None, reference=None, lab_axes: str = "x,z,-y") -> None:
    """POSES.npz / .csv (`skel.io.poses`), or for OpenSim the angles as .mot and the
    bone-embedded virtual markers as .trc in OpenSim's axes (`skel.io.opensim`; .trc needs the
    ``markers``, ``segments`` and ``reference`` of the correction)."""
    from pathlib import Path

    from ..io.opensim import write_mot, write_opensim_trc

    check_output(path)
    suffix = Path(path).suffix.lower()
    if suffix in (".npz", ".csv"):
        write_poses(path, result, overwrite=overwrite)
    elif suffix == ".mot":
        columns = angle_columns(result)
        if not columns:
            raise SkelError("no angles to write: name a thigh and a shank, or joints with "
                            "--angles", source=path, field="--out")
        write_mot(path, result.time, columns, name=Path(path).stem, overwrite=overwrite)
    else:
        if markers is None or segments is None:
            raise SkelError("a .trc output needs the trial's markers and segments", source=path)
        from ..mocap.kinematics import axes_matrix

        write_opensim_trc(path, virtual_markers(markers, segments, result, reference),
                          axes_matrix(lab_axes), overwrite=overwrite)


def parse_angles(specs, segments, side: str = "right") -> dict[str, tuple[str, str, str]]:
    """``["knee=thigh,shank", "left_knee=lthigh,lshank:left"]`` -> ``{"knee": ("thigh", "shank",
    "right"), ...}``: a joint, its proximal and distal segments, and its side (``--side`` unless
    given after a colon)."""
    joints = {}
    for spec in specs or ():
        name, sep, rest = spec.partition("=")
        pair, _, joint_side = rest.partition(":")
        parts = [p.strip() for p in pair.split(",")]
        joint_side = joint_side.strip() or side
        if not sep or not name.strip() or len(parts) != 2 or not all(parts):
            raise SkelError(f"expected JOINT=PROXIMAL,DISTAL[:left|right], got {spec!r}",
                            field="--angles")
        unknown = [p for p in parts if p not in segments]
        if unknown:
            raise SkelError(f"joint {name.strip()!r}: no segment named "
                            f"{', '.join(map(repr, unknown))} (segments: {', '.join(segments)})",
                            field="--angles")
        if joint_side not in ("right", "left"):
            raise SkelError(f"joint {name.strip()!r}: expected side left or right, got "
                            f"{joint_side!r}", field="--angles")
        if parts[0] == parts[1]:
            raise SkelError(f"joint {name.strip()!r}: expected two different segments",
                            field="--angles")
        joints[name.strip()] = (parts[0], parts[1], joint_side)
    return joints


def correct(markers: Markers, segments: dict[str, list[str]], *, reference="0",
            method: str = "rigid", side: str = "right", lab_axes: str = "x,z,-y",
            fill_gap_s=None, lowpass_hz=None, angles=None, **options) -> Correction:
    """Bone poses of every segment of ``markers`` by ``method`` (`_correct`), after filling gaps of
    at most ``fill_gap_s`` seconds and low-pass filtering at ``lowpass_hz`` where asked
    (`condition_markers`). ``reference="auto"`` takes the first frame where every segment's
    cluster is complete (after filling); the result's ``reference`` names the frame used."""
    flags = {}
    if fill_gap_s is not None or lowpass_hz is not None:
        markers, flags = condition_markers(markers, segments, fill_gap_s=fill_gap_s,
                                           lowpass_hz=lowpass_hz)
    if str(reference) == "auto":
        reference = str(auto_reference(markers, segments))
    result = _correct(markers, segments, reference=reference, method=method, side=side,
                      lab_axes=lab_axes, **options)
    result.filled = flags
    if str(reference).lstrip("-").isdigit():
        result.reference = int(reference) % len(markers.time)
    for joint, (proximal, distal, joint_side) in parse_angles(angles, segments, side).items():
        if result.reference is None:
            raise SkelError("joint angles are measured from the reference posture: give a frame "
                            "of the trial as --reference", field="--angles")
        result.joints[joint] = knee_from_reference(
            result.poses[proximal].matrix, result.poses[distal].matrix, result.reference,
            side=joint_side, lab_axes=lab_axes)
    return result


def _correct(markers: Markers, segments: dict[str, list[str]], *, reference="0",
             method: str = "rigid", side: str = "right", lab_axes: str = "x,z,-y",
             **options) -> Correction:
    """Bone poses of every segment of ``markers`` by ``method`` (see skel.mocap.correct).

    When a thigh (femur) and a shank (tibia) are both given and the reference is a frame of the
    trial, knee angles are added (see `knee_from_reference`).

    ``method="global"`` estimates the thigh and the shank together with a knee model
    (`skel.mocap.global_fit.global_poses`; options ``inner`` (a single-segment method for each
    segment's own fit, default rigid), ``joint`` ("hinge" or "spherical"), and the inner
    method's options). It needs a thigh (or femur) and a shank (or tibia) segment; any other
    segment gets the inner method alone. The knee translations are then reported about the
    calibrated knee centre, and ``forced`` says how far the knee model moved each segment.
    """
    femur = next((n for n in FEMUR_NAMES if n in segments), None)
    tibia = next((n for n in TIBIA_NAMES if n in segments), None)
    ref_frame = int(reference) if str(reference).lstrip("-").isdigit() else None
    if method == "global":
        return _correct_global(markers, segments, femur, tibia, reference, ref_frame,
                               side=side, lab_axes=lab_axes, **options)
    if method == "model":
        return _correct_model(markers, segments, femur, tibia, reference, ref_frame,
                              side=side, lab_axes=lab_axes, **options)
    # The artefact model's options mean nothing to the single-segment methods.
    options = {k: v for k, v in options.items() if k not in ("artefact_model", "anatomical_axes")}
    if method == "interval" and options.get("form") == "flexion" \
            and options.get("flexion_deg") is None:
        # The flexion form needs the knee angle before the correction: take it from rigid fits.
        if not (femur and tibia and ref_frame is not None):
            raise SkelError("the flexion form needs a thigh and a shank segment and a reference "
                            "frame of the trial", field="--form")
        rigid = correct(markers, {femur: segments[femur], tibia: segments[tibia]},
                        reference=reference, method="rigid", side=side, lab_axes=lab_axes)
        options = {**options, "flexion_deg": np.nan_to_num(rigid.knee["flexion_deg"])}
    poses = {}
    for name, labels in segments.items():
        cluster = markers.select(labels)
        ref = reference_markers(markers, reference, labels)
        try:
            T = bone_poses(cluster.xyz, reference=ref, method=method, time=markers.time,
                           **options)
        except SkelError as exc:        # say which segment (the field says which input)
            raise SkelError(f"segment {name!r}: {exc.reason}", source=exc.source,
                            field=exc.field) from None
        lost = np.isnan(T[:, 0, 0])
        if lost.any():
            warnings.warn(f"segment {name}: {int(lost.sum())} of {len(T)} frames have too few "
                          "markers to place the bone; their poses are NaN", stacklevel=2)
        poses[name] = Poses(markers.time, T, parent="world", child=name)
    result = Correction(markers.time, poses, method)
    if femur and tibia and ref_frame is not None:
        result.knee = knee_from_reference(poses[femur].matrix, poses[tibia].matrix, ref_frame,
                                          side=side, lab_axes=lab_axes)
    return result


def _model_options(ref_frame, femur, tibia, *, side, lab_axes, artefact_model=None,
                   anatomical_axes=None) -> dict:
    """What the artefact model needs: the model, the side, the reference frame and the bones'
    anatomical axes there (``anatomical_axes``, {segment: (3, 3)}, e.g. from the MRI; default
    the lab's, for a subject standing in the reference posture)."""
    from ..mocap.artefact import DEFAULT_MODEL, load_model
    from ..mocap.kinematics import axes_matrix

    if ref_frame is None:
        raise SkelError("the artefact model counts knee flexion from the reference posture: "
                        "give a frame of the trial as --reference", field="--reference")
    R = axes_matrix(lab_axes)
    axes = anatomical_axes or {}
    return {"model": load_model(artefact_model or DEFAULT_MODEL), "side": side,
            "ref": ref_frame, "R_world_anat_thigh": axes.get(femur, R),
            "R_world_anat_shank": axes.get(tibia, R)}


def _pair_segments(method, segments, femur, tibia):
    if not (femur and tibia):
        raise SkelError(f"method {method!r} estimates a thigh and a shank together: name one "
                        f"segment {' or '.join(FEMUR_NAMES)} and one {' or '.join(TIBIA_NAMES)}"
                        f" (got {', '.join(segments)})", field="--segment")


def _correct_model(markers, segments, femur, tibia, reference, ref_frame, *, side, lab_axes,
                   artefact_model=None, anatomical_axes=None, **options) -> Correction:
    """Thigh and shank by the knee-angle-driven artefact model (`skel.mocap.artefact`); other
    segments by the rigid fit."""
    from ..mocap.artefact import model_poses

    _pair_segments("model", segments, femur, tibia)
    model_options = _model_options(ref_frame, femur, tibia, side=side, lab_axes=lab_axes,
                                   artefact_model=artefact_model,
                                   anatomical_axes=anatomical_axes)
    fit = model_poses(markers.select(segments[femur]).xyz, markers.select(segments[tibia]).xyz,
                      reference_thigh=reference_markers(markers, reference, segments[femur]),
                      reference_shank=reference_markers(markers, reference, segments[tibia]),
                      **model_options)
    others = {n: labels for n, labels in segments.items() if n not in (femur, tibia)}
    result = correct(markers, others, reference=reference, method="rigid", side=side,
                     lab_axes=lab_axes) if others else None
    poses = {}
    for name in segments:
        T = {femur: fit.T_world_thigh, tibia: fit.T_world_shank}.get(name)
        poses[name] = result.poses[name] if T is None else \
            Poses(markers.time, T, parent="world", child=name)
    out = Correction(markers.time, poses, "model")
    for name, kind in ((femur, "thigh"), (tibia, "shank")):
        predicted = fit.predicted[kind]
        out.forced[f"{name}_deg"] = np.linalg.norm(predicted[:, :3], axis=1)
        out.forced[f"{name}_mm"] = np.linalg.norm(predicted[:, 3:], axis=1)
    out.knee = knee_from_reference(fit.T_world_thigh, fit.T_world_shank, ref_frame, side=side,
                                   lab_axes=lab_axes)
    return out


def _correct_global(markers, segments, femur, tibia, reference, ref_frame, *, side, lab_axes,
                    inner="rigid", joint="hinge", artefact_model=None, anatomical_axes=None,
                    **options) -> Correction:
    from ..mocap.global_fit import global_poses

    _pair_segments("global", segments, femur, tibia)
    if inner == "model":
        # The artefact model inside: its poses and scatter are the prior of the knee fit.
        options = _model_options(ref_frame, femur, tibia, side=side, lab_axes=lab_axes,
                                 artefact_model=artefact_model,
                                 anatomical_axes=anatomical_axes)
    if inner == "interval" and options.get("form") == "flexion":
        raise SkelError("the flexion form is not available inside the global fit; use "
                        "harmonic or poly", field="--form")
    fit = global_poses(markers.select(segments[femur]).xyz, markers.select(segments[tibia]).xyz,
                       reference_thigh=reference_markers(markers, reference, segments[femur]),
                       reference_shank=reference_markers(markers, reference, segments[tibia]),
                       inner=inner, joint=joint, time=markers.time, **options)
    others = {n: labels for n, labels in segments.items() if n not in (femur, tibia)}
    if inner == "model":
        inner, options = "rigid", {}
    result = correct(markers, others, reference=reference, method=inner, side=side,
                     lab_axes=lab_axes, **options) if others else None
    poses = {}
    for name in segments:
        if name == femur:
            T = fit.T_world_thigh
        elif name == tibia:
            T = fit.T_world_shank
        else:
            poses[name] = result.poses[name]
            continue
        poses[name] = Poses(markers.time, T, parent="world", child=name)
    out = Correction(markers.time, poses, "global")
    for name, kind in ((femur, "thigh"), (tibia, "shank")):
        out.forced[f"{name}_deg"] = fit.forced_deg[kind]
        out.forced[f"{name}_mm"] = fit.forced_mm[kind]
    out.forced["knee_gap_own_mm"] = fit.knee_gap_mm["own"]
    out.forced["knee_gap_global_mm"] = fit.knee_gap_mm["global"]
    if ref_frame is not None:
        out.knee = knee_from_reference(fit.T_world_thigh, fit.T_world_shank, ref_frame,
                                       side=side, lab_axes=lab_axes,
                                       centre_thigh=fit.calibration.centre_a,
                                       centre_shank=fit.calibration.centre_b)
    return out
