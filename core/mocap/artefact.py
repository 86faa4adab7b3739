"""An artefact model driven by the knee angle: the rigid slide and twist of each cluster over its
bone as a linear function of knee flexion, learned from bone-pin trials and applied to skin markers.

Most of the real thigh artefact is a rigid displacement of the whole cluster over the bone, which no
single-cluster method sees. Its main part follows the joint angles (Barre et al. 2017; Bonci et al.
2014; Andersen et al. 2012). The model here:

* **What is modelled.** Per segment, the cluster's rigid displacement over the bone since the
  reference posture, ``D(n) = C(n) C(ref)^-1`` with ``C = T_anat_cluster`` (the cluster pose in the
  bone's anatomical frame): three rotations about the cluster's centroid (deg, rotation vector) and
  the centroid's slide (mm), both in the anatomical axes (ISB: x anterior, y proximal, z to the
  right; a left leg is mirrored onto a right one, z -> -z). The slide is divided by the lever, the
  centroid's distance from the knee centre in the reference posture, so that clusters placed nearer
  or further from the knee share one coefficient (``slide / lever``, unitless).
* **Form: linear in the change of knee flexion since the reference, through zero.** ``D(ref)`` is
  the identity by construction, and a lab knows flexion changes far better than its zero (the
  anatomical frame's calibration shifts it by degrees): a slope is the one form that depends only on
  the change. A quadratic term (tried on the pins) fitted each trial better but transferred worse
  across subjects (docs/mocap.md gives the figures). Hip angles would enter the same way, but no
  pin trial of ../shared/data tracks a pelvis, so none is learned.
* **Per trial** the six slopes and their standard errors come from the pins (least squares; the
  standard error widened for the residual's lag-1 autocorrelation, since neighbouring frames of one
  movement are not independent).
* **Population** (random effects, DerSimonian & Laird 1986): trials of one subject are pooled by
  inverse variance; subjects by the random-effects mean, whose between-subject variance ``tau^2``
  is estimated from the spread of the subjects' slopes. A new subject's slope is predicted by that
  mean shrunk towards zero by ``c = 1 - se^2 / mean^2`` (the factor of least expected error when
  the mean comes from a few subjects), with the predictive standard deviation
  ``sqrt(tau^2 + (1 - c)^2 mean^2 + c^2 se^2)``; the within-trial residual
  scatter about the line adds to it. These scatters, not a tuned constant, weigh the model where it
  is a prior (`skel.mocap.global_fit` with ``inner="model"``).

Learning uses the pins only; applying uses the skin markers only (knee flexion from the corrected
poses, iterated with the poses until they agree) and the anatomical axes in the reference posture
(from a static calibration, or the lab's axes for a subject standing as in
`skel.pipeline.correct.knee_from_reference`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..geometry import invert_transform, make_transform

SEGMENTS = ("thigh", "shank")
DOFS = ("rot_x_deg", "rot_y_deg", "rot_z_deg", "slide_x", "slide_y", "slide_z")
# Mirroring a left leg onto a right one (z -> -z): a rotation vector is a pseudovector.
MIRROR = np.array([-1.0, -1.0, 1.0, 1.0, 1.0, -1.0])
SIDES = ("right", "left")
# The packaged population model (learned from every pin trial of ../shared/data/sta_isb).
DEFAULT_MODEL = Path(__file__).with_name("artefact_model.json")
FORMAT = "skel-artefact-model"
# Iterations of knee flexion and poses, and the change of flexion (deg) where they agree.
ITERATIONS = 10
FLEXION_TOL_DEG = 1e-3
# The smallest predictive standard deviation (deg, mm): far below any lab's resolution, it keeps
# a prior's weight finite for a model learned from noise-free data.
SD_FLOOR = 1e-3


def _side_sign(side: str) -> np.ndarray:
    if side not in SIDES:
        raise SkelError(f"expected side 'right' or 'left', got {side!r}", field="side")
    return MIRROR if side == "left" else np.ones(6)


def _check_poses(T, name):
    T = np.asarray(T, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise SkelError(f"expected poses of shape (N, 4, 4), got {T.shape}", field=name)
    return T


def lever_mm(T_world_thigh, T_world_shank, ref: int, centroids) -> dict[str, float]:
    """Each cluster centroid's distance (mm) from the functional knee centre at ``ref``.

    ``centroids``: ``{"thigh": (3,), "shank": (3,)}`` in the lab at the reference. The knee centre
    is SCoRE's (`skel.mocap.joint.score_centre`) on the given poses.
    """
    from .joint import score_centre

    c_a, _, _, _ = score_centre(T_world_thigh, T_world_shank)
    knee = T_world_thigh[ref, :3, :3] @ c_a + T_world_thigh[ref, :3, 3]
    return {kind: float(np.linalg.norm(np.asarray(centroids[kind], float) - knee))
            for kind in SEGMENTS}


def displacement(T_world_cluster, T_world_anat, ref: int, centroid, lever: float,
                 side: str) -> np.ndarray:
    """The cluster's rigid displacement over the bone since ``ref``, (N, 6) in `DOFS` units.

    ``T_world_cluster``: the cluster's rigid fit (any frame fixed in the cluster);
    ``T_world_anat``: the bone's anatomical frame (pins); ``centroid`` (3,): the cluster's
    centroid in the lab at ``ref``. Rotation about that centroid, slide divided by ``lever`` (mm),
    both in the anatomical axes, mirrored to a right leg for ``side="left"``. NaN where either pose
    is unknown.
    """
    K = _check_poses(T_world_cluster, "T_world_cluster")
    A = _check_poses(T_world_anat, "T_world_anat")
    # The anatomical axes with their origin on the centroid (fixed in the bone).
    T_anat_world = invert_transform(A[ref])
    T_anat_anatc = make_transform(np.eye(3), T_anat_world[:3, :3] @ np.asarray(centroid, float)
                                  + T_anat_world[:3, 3])
    C = invert_transform(A @ T_anat_anatc) @ K
    D = C @ invert_transform(C[ref])
    out = np.full((len(D), 6), np.nan)
    ok = np.isfinite(D).all(axis=(1, 2))
    out[ok, :3] = Rotation.from_matrix(D[ok, :3, :3]).as_rotvec(degrees=True)
    out[ok, 3:] = D[ok, :3, 3] / lever
    return out * _side_sign(side)


@dataclass(frozen=True)
class TrialSlopes:
    """One trial's slopes of the six displacements against knee flexion (per degree).

    ``se``: their standard errors (autocorrelation-widened); ``residual_sd``: the scatter about
    the line; ``lever_mm``: the lever the slides were divided by; ``flexion_range_deg``: the range
    of flexion change the slopes come from.
    """

    trial: str
    subject: str
    segment: str
    slope: np.ndarray
    se: np.ndarray
    residual_sd: np.ndarray
    lever_mm: float
    flexion_range_deg: float
    frames: int


def fit_slopes(displacements, flexion_change_deg, *, trial="", subject="", segment="",
               lever=float("nan")) -> TrialSlopes:
    """Least-squares slopes (through zero) of (N, 6) displacements against (N,) flexion change."""
    Y = np.asarray(displacements, dtype=float)
    x = np.asarray(flexion_change_deg, dtype=float)
    ok = np.isfinite(Y).all(axis=1) & np.isfinite(x)
    Y, x = Y[ok], x[ok]
    sxx = float(x @ x)
    if len(x) < 3 or sxx <= 0:
        raise SkelError(f"{trial or 'trial'} {segment}: expected at least 3 frames with a "
                        f"flexion change, got {len(x)}", field="flexion")
    b = x @ Y / sxx
    r = Y - np.outer(x, b)
    sd = np.sqrt((r ** 2).sum(axis=0) / max(len(x) - 1, 1))
    # Lag-1 autocorrelation of the residual: effective frames N (1 - rho) / (1 + rho).
    rho = np.array([np.clip(np.corrcoef(r[1:, k], r[:-1, k])[0, 1], 0, 0.999)
                    if r[:, k].std() > 0 else 0.0 for k in range(6)])
    n_eff = np.clip(len(x) * (1 - rho) / (1 + rho), 2, len(x))
    se = sd / np.sqrt(sxx * n_eff / len(x))
    return TrialSlopes(trial, subject, segment, b, se, sd, float(lever),
                       float(x.max() - x.min()), int(len(x)))


def _random_effects(b, se):
    """DerSimonian-Laird pooled mean, its standard error and tau^2, per column."""
    w = 1.0 / se ** 2
    mean_fe = (w * b).sum(axis=0) / w.sum(axis=0)
    k = len(b)
    q = (w * (b - mean_fe) ** 2).sum(axis=0)
    c = w.sum(axis=0) - (w ** 2).sum(axis=0) / w.sum(axis=0)
    tau2 = np.maximum(0.0, (q - (k - 1)) / np.where(c > 0, c, np.inf)) if k > 1 \
        else np.zeros(b.shape[1])
    w_re = 1.0 / (se ** 2 + tau2)
    mean = (w_re * b).sum(axis=0) / w_re.sum(axis=0)
    return mean, np.sqrt(1.0 / w_re.sum(axis=0)), tau2


@dataclass(frozen=True)
class ArtefactModel:
    """A population model: per segment the mean slopes and their predictive scatter.

    ``slope[seg]`` (6,): per degree of flexion change, `DOFS`; ``slope_sd[seg]`` (6,): predictive
    standard deviation of a new subject's slope; ``residual_sd[seg]`` (6,): scatter about the line
    within a trial; ``provenance``: where it was learned (trials, subjects, data, method).
    """

    slope: dict
    slope_sd: dict
    residual_sd: dict
    provenance: dict = field(default_factory=dict)

    def predict(self, segment: str, flexion_change_deg, lever: float, side: str):
        """Mean and standard deviation (N, 6) of the displacement, in deg and mm."""
        x = np.asarray(flexion_change_deg, dtype=float)[:, None]
        units = np.array([1, 1, 1, lever, lever, lever], dtype=float)
        sign = _side_sign(side)
        mean = x * self.slope[segment] * units * sign
        sd = np.sqrt((x * self.slope_sd[segment]) ** 2 + self.residual_sd[segment] ** 2) * units
        return mean, np.maximum(sd, SD_FLOOR)

    def to_json(self) -> dict:
        return {"format": FORMAT, "version": 1, "dofs": list(DOFS),
                "form": "linear in knee flexion change since the reference, through zero",
                "segments": {s: {"slope_per_deg": self.slope[s].tolist(),
                                 "slope_sd_per_deg": self.slope_sd[s].tolist(),
                                 "residual_sd": self.residual_sd[s].tolist()}
                             for s in self.slope},
                "provenance": self.provenance}

    def save(self, path, *, overwrite: bool = False) -> None:
        from ..io.atomic import atomic_path

        with atomic_path(Path(path), overwrite=overwrite) as tmp:
            Path(tmp).write_text(json.dumps(self.to_json(), indent=1) + "\n")


def load_model(path=DEFAULT_MODEL) -> ArtefactModel:
    """Read an artefact model written by `ArtefactModel.save` (JSON)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SkelError(f"cannot read an artefact model: {exc}", source=path) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise SkelError(f"expected format {FORMAT!r}", source=path, field="format")
    out = {"slope": {}, "slope_sd": {}, "residual_sd": {}}
    for seg in SEGMENTS:
        entry = data.get("segments", {}).get(seg)
        if not isinstance(entry, dict):
            raise SkelError(f"expected an entry for the {seg}", source=path,
                            field=f"segments.{seg}")
        for key, name in (("slope", "slope_per_deg"), ("slope_sd", "slope_sd_per_deg"),
                          ("residual_sd", "residual_sd")):
            value = np.asarray(entry.get(name, []), dtype=float)
            if value.shape != (6,) or not np.isfinite(value).all() or \
                    (key != "slope" and (value < 0).any()):
                raise SkelError(f"expected 6 finite numbers{'' if key == 'slope' else ' >= 0'}"
                                f", got {entry.get(name)!r}", source=path,
                                field=f"segments.{seg}.{name}")
            out[key][seg] = value
    return ArtefactModel(out["slope"], out["slope_sd"], out["residual_sd"],
                         data.get("provenance", {}))


def learn(trials: list[dict[str, TrialSlopes]], provenance: dict | None = None) -> ArtefactModel:
    """The population model from per-trial slopes (``[{"thigh": TrialSlopes, "shank": ...}]``).

    Trials of one subject (same ``subject``) count as one subject, pooled by inverse variance.
    """
    slope, slope_sd, residual = {}, {}, {}
    for seg in SEGMENTS:
        rows = [t[seg] for t in trials if seg in t]
        if not rows:
            raise SkelError(f"no trial gives the {seg}", field="trials")
        by_subject = {}
        for r in rows:
            by_subject.setdefault(r.subject, []).append(r)
        b, se = [], []
        for group in by_subject.values():
            w = np.array([1.0 / g.se ** 2 for g in group])
            b.append((w * np.array([g.slope for g in group])).sum(axis=0) / w.sum(axis=0))
            se.append(1.0 / np.sqrt(w.sum(axis=0)))
        mean, mean_se, tau2 = _random_effects(np.array(b), np.array(se))
        # A mean from a few subjects is shrunk towards no artefact by the factor that minimises
        # a new subject's expected squared error, c = 1 - se^2 / mean^2 (James & Stein 1961, per
        # coefficient): a slope its own standard error cannot tell from zero predicts nothing.
        c = np.clip(1.0 - mean_se ** 2 / np.maximum(mean ** 2, 1e-300), 0.0, 1.0)
        slope[seg] = c * mean
        slope_sd[seg] = np.sqrt(tau2 + ((1 - c) * mean) ** 2 + (c * mean_se) ** 2)
        residual[seg] = np.sqrt(np.mean([r.residual_sd ** 2 for r in rows], axis=0))
    info = {"subjects": sorted({r.subject for t in trials for r in t.values()}),
            "trials": sorted({r.trial for t in trials for r in t.values()}),
            "method": "per-trial least-squares slopes against the knee flexion change; "
                      "DerSimonian-Laird random effects over subjects; mean shrunk by "
                      "1 - se^2 / mean^2"}
    info.update(provenance or {})
    return ArtefactModel(slope, slope_sd, residual, info)


def pin_displacements(xyz_thigh, xyz_shank, T_world_thigh_anat, T_world_shank_anat, *,
                      ref: int, side: str):
    """What a pin trial's slopes are fitted to: the knee flexion change since ``ref`` (N,) from
    the pins (Grood & Suntay), each cluster's displacement over its bone (`displacement`, (N, 6))
    and the levers (mm)."""
    from .kinematics import knee_angles
    from .rigid import rigid_poses

    K, centroids = {}, {}
    for kind, xyz in (("thigh", xyz_thigh), ("shank", xyz_shank)):
        xyz = np.asarray(xyz, float)
        K[kind] = rigid_poses(xyz, xyz[ref])[0]
        centroids[kind] = np.nanmean(xyz[ref], axis=0)
    lever = lever_mm(K["thigh"], K["shank"], ref, centroids)
    flexion = knee_angles(T_world_thigh_anat, T_world_shank_anat, side).flexion
    moved = {kind: displacement(K[kind], T_anat, ref, centroids[kind], lever[kind], side)
             for kind, T_anat in (("thigh", T_world_thigh_anat), ("shank", T_world_shank_anat))}
    return flexion - flexion[ref], moved, lever


def slopes_from_pins(xyz_thigh, xyz_shank, T_world_thigh_anat, T_world_shank_anat, *, ref: int,
                     side: str, trial: str = "", subject: str = "") -> dict[str, TrialSlopes]:
    """One pin trial's slopes (`fit_slopes`) of its `pin_displacements`."""
    change, moved, lever = pin_displacements(xyz_thigh, xyz_shank, T_world_thigh_anat,
                                             T_world_shank_anat, ref=ref, side=side)
    return {kind: fit_slopes(moved[kind], change, trial=trial, subject=subject, segment=kind,
                             lever=lever[kind]) for kind in SEGMENTS}


def trial_slopes(thigh, shank) -> dict[str, TrialSlopes]:
    """`slopes_from_pins` of one pin trial's thigh and shank (`skel.io.sta.StaSegment`), from the
    later of their first complete frames."""
    ref = max(thigh.reference_frame(), shank.reference_frame())
    return slopes_from_pins(thigh.xyz, shank.xyz, thigh.T_world_anat, shank.T_world_anat,
                            ref=ref, side=thigh.side, trial=thigh.trial, subject=thigh.subject)


def learn_from_pins(segments, provenance: dict | None = None) -> ArtefactModel:
    """The population model of every trial with a thigh and a shank among ``segments``
    (`skel.io.sta.read_sta`)."""
    from ..io.sta import trial_pairs

    pairs = trial_pairs(segments)
    if not pairs:
        raise SkelError("expected pin trials with a thigh and a shank, found none",
                        field="segments")
    return learn([trial_slopes(thigh, shank) for _, thigh, shank in pairs], provenance)


@dataclass(frozen=True)
class ModelFit:
    """Bone poses corrected by an artefact model, with what the model predicted.

    ``T_world_thigh``, ``T_world_shank`` (N, 4, 4): bone poses in the rigid fit's bone frames
    (the cluster frame in the reference posture); ``flexion_change_deg`` (N,): the knee flexion
    change the poses and the model agree on; ``predicted`` / ``predicted_sd``: per segment the
    displacement (N, 6; deg and mm) and its standard deviation; ``rigid``: the rigid fits;
    ``lever_mm``; ``R_world_anat``: per segment the anatomical axes the poses carry (N, 3, 3);
    ``iterations``.
    """

    T_world_thigh: np.ndarray
    T_world_shank: np.ndarray
    flexion_change_deg: np.ndarray
    predicted: dict
    predicted_sd: dict
    rigid: dict
    lever_mm: dict
    R_world_anat: dict
    iterations: int


def model_poses(xyz_thigh, xyz_shank, *, reference_thigh, reference_shank, ref: int,
                model: ArtefactModel | None = None, side: str = "right",
                R_world_anat_thigh=None, R_world_anat_shank=None) -> ModelFit:
    """Thigh and shank bone poses of skin markers, corrected by an artefact model.

    Parameters
    ----------
    xyz_thigh, xyz_shank : ndarray of shape (N, M, 3)
        The clusters' markers in the lab, mm, NaN where unseen.
    reference_thigh, reference_shank : int or ndarray of shape (M, 3)
        Reference postures (see `skel.mocap.correct.bone_poses`).
    ref : int
        The frame of the reference posture, where the displacement is zero.
    model : ArtefactModel, optional
        Default: the packaged population model (`DEFAULT_MODEL`).
    side : {"right", "left"}
    R_world_anat_thigh, R_world_anat_shank : ndarray of shape (3, 3), optional
        The anatomical axes (ISB) of each bone in the lab at ``ref`` (a static calibration);
        default the lab's axes (x anterior, y up, z right) as for a standing reference posture.

    Returns
    -------
    ModelFit
    """
    from .correct import bone_poses, reference_posture
    from .kinematics import knee_angles

    model = load_model() if model is None else model
    _side_sign(side)
    R_anat = {}
    for kind, R in (("thigh", R_world_anat_thigh), ("shank", R_world_anat_shank)):
        R = np.eye(3) if R is None else np.asarray(R, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0:
            raise SkelError("expected a rotation matrix (3, 3)", field=f"R_world_anat_{kind}")
        R_anat[kind] = R
    K = {"thigh": bone_poses(xyz_thigh, reference=reference_thigh, method="rigid"),
         "shank": bone_poses(xyz_shank, reference=reference_shank, method="rigid")}
    n = len(K["thigh"])
    if len(K["shank"]) != n:
        raise SkelError(f"expected the same frames for both segments, got {n} thigh and "
                        f"{len(K['shank'])} shank", field="xyz_shank")
    if not -n <= ref < n:
        raise SkelError(f"expected a frame index in [0, {n}), got {ref}", field="ref")
    for kind in SEGMENTS:
        if not np.isfinite(K[kind][ref]).all():
            raise SkelError(f"the {kind} cannot be placed in the reference frame {ref}",
                            field="ref")
    # Rigid poses about the centroid at ref: their origin is the reference cluster's centroid.
    centroids = {}
    for kind, xyz, reference in (("thigh", xyz_thigh, reference_thigh),
                                 ("shank", xyz_shank, reference_shank)):
        posture = reference_posture(np.asarray(xyz, float), reference)
        centroids[kind] = np.nanmean(posture, axis=0)
    lever = lever_mm(K["thigh"], K["shank"], ref, centroids)
    # In bone coordinates, the centroid and the anatomical axes (both fixed in the bone).
    T_cluster = {}
    for kind in SEGMENTS:
        T_bone_world = invert_transform(K[kind][ref])
        T_cluster[kind] = make_transform(T_bone_world[:3, :3] @ R_anat[kind],
                                         T_bone_world[:3, :3] @ centroids[kind]
                                         + T_bone_world[:3, 3])     # T_bone_anatc
    change = np.zeros(n)
    poses = dict(K)
    iterations = 0
    for iterations in range(1, ITERATIONS + 1):
        predicted, sd = {}, {}
        for kind in SEGMENTS:
            predicted[kind], sd[kind] = model.predict(kind, change, lever[kind], side)
            D = np.tile(np.eye(4), (n, 1, 1))
            D[:, :3, :3] = Rotation.from_rotvec(predicted[kind][:, :3], degrees=True).as_matrix()
            D[:, :3, 3] = predicted[kind][:, 3:]
            # K(n) = T_world_bone(n) T_bone_anatc D(n) T_bone_anatc^-1 (the cluster moved by D
            # over the bone, in the anatomical axes about the centroid).
            Tc = T_cluster[kind]
            poses[kind] = K[kind] @ Tc @ invert_transform(D) @ invert_transform(Tc)
        anat = [poses[k] @ T_cluster[k] for k in SEGMENTS]
        flexion = knee_angles(anat[0], anat[1], side).flexion
        new = np.nan_to_num(flexion - flexion[ref])
        moved = float(np.max(np.abs(new - change))) if n else 0.0
        change = new
        if moved < FLEXION_TOL_DEG:
            break
    known = np.isfinite(K["thigh"]).all(axis=(1, 2)) & np.isfinite(K["shank"]).all(axis=(1, 2))
    change = np.where(known, change, np.nan)
    axes = {k: (poses[k] @ T_cluster[k])[:, :3, :3] for k in SEGMENTS}
    return ModelFit(poses["thigh"], poses["shank"], change, predicted, sd, K, lever, axes,
                    iterations)


__all__ = ["DEFAULT_MODEL", "DOFS", "SEGMENTS", "ArtefactModel", "ModelFit", "TrialSlopes",
           "displacement", "fit_slopes", "learn", "learn_from_pins", "lever_mm", "load_model",
           "model_poses", "pin_displacements", "slopes_from_pins", "trial_slopes"]
