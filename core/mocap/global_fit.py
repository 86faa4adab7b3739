"""Thigh and shank estimated together with a knee joint model (global optimisation, Lu & O'Connor
1999).

A single cluster cannot see a rigid slide of all its markers over the bone; that the thigh and the
shank meet at a knee can. Per frame, each segment's single-segment estimate (any method of
`skel.mocap.correct`) is moved by a small rigid correction about its cluster centroid, fitted over
all frames at once to the markers (or the inner method's reconstruction), a penalty on the
cluster twist, a common knee centre and, for a hinge, a common flexion axis calibrated from the
trial (`skel.mocap.joint`). The weights are stated, not fitted. `scipy.optimize.least_squares`
with a block-diagonal sparsity, linear in frames. The cost and the reasons for each weight:
docs/mocap.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import block_diag, csr_matrix
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..geometry import invert_transform
from .joint import JointCalibration, calibrate_joint

JOINTS = ("hinge", "spherical")
SIGMA_MM = {"thigh": 10.0, "shank": 5.0}
TAU_DEG = {"thigh": 4.0, "shank": 2.0}
SIGMA_KNEE_MM = 5.0
SIGMA_AXIS_DEG = 5.0


@dataclass(frozen=True)
class GlobalFit:
    """Thigh and shank poses of the global fit and what the joint model forced.

    Attributes
    ----------
    T_world_thigh, T_world_shank : ndarray of shape (N, 4, 4)
        Bone poses, mm, in the frames of the inner method (the cluster principal frame at the
        reference posture); NaN where the inner method had none.
    own : dict of str to ndarray (N, 4, 4)
        Each segment's own best fit (the inner method alone).
    calibration : JointCalibration
        Knee centre and flexion axis in both bone frames, with their residuals.
    forced_deg, forced_mm : dict of str to ndarray (N,)
        How far the joint model moved each segment from its own best fit: rotation angle (deg)
        and displacement of the cluster centroid (mm).
    knee_gap_mm, axis_gap_deg : dict of str to ndarray (N,)
        ``"own"`` and ``"global"``: distance between the knee centre carried by the thigh and by
        the shank, and angle between the flexion axes they carry.
    sigma : dict
        The weights used (mm, deg).
    cost : float
        Final value of the objective (half the sum of squared residuals).
    nfev : int
        Function evaluations of the solver.
    """

    T_world_thigh: np.ndarray
    T_world_shank: np.ndarray
    own: dict
    calibration: JointCalibration
    forced_deg: dict
    forced_mm: dict
    knee_gap_mm: dict
    axis_gap_deg: dict
    sigma: dict = field(default_factory=dict)
    cost: float = float("nan")
    nfev: int = 0


def _local_markers(posture, T_world_bone_ref):
    """Markers of the reference posture in the bone frame (M, 3)."""
    T = invert_transform(T_world_bone_ref)
    return posture @ T[:3, :3].T + T[:3, 3]


class _Problem:
    """Residuals of the global fit over the frames where both inner poses are known."""

    def __init__(self, segs, calibration, joint, sigma_knee, sigma_axis):
        self.segs = segs             # list of dicts: T0, G, w, L, g, tau (rad)
        self.c = (calibration.centre_a, calibration.centre_b)
        self.u = (calibration.axis_a, calibration.axis_b)
        self.joint = joint
        self.sigma_knee = sigma_knee
        self.sigma_axis = sigma_axis
        self.n = len(segs[0]["T0"])

    def poses(self, x):
        """(R, t) of both segments for the parameters x (n, 12)."""
        out = []
        for k, seg in enumerate(self.segs):
            w, d = x[:, 6 * k:6 * k + 3], x[:, 6 * k + 3:6 * k + 6]
            dR = Rotation.from_rotvec(w).as_matrix()
            R = dR @ seg["T0"][:, :3, :3]
            t = np.einsum("nij,nj->ni", dR, seg["T0"][:, :3, 3] - seg["g"]) + seg["g"] + d
            out.append((R, t))
        return out

    def residuals(self, x):
        x = x.reshape(self.n, 12)
        poses = self.poses(x)
        parts = []
        for (R, t), seg in zip(poses, self.segs):
            p = np.einsum("nij,mj->nmi", R, seg["L"]) + t[:, None]
            parts.append(((p - seg["G"]) * seg["w"][..., None]).reshape(self.n, -1))
        for k, seg in enumerate(self.segs):
            if "prior_axes" in seg:
                # The artefact model's prior: rotation and slide in the anatomical axes, each
                # with the model's predictive standard deviation.
                w, d = x[:, 6 * k:6 * k + 3], x[:, 6 * k + 3:6 * k + 6]
                A = seg["prior_axes"]
                parts.append(np.einsum("nji,nj->ni", A, w) / seg["prior_sd"][:, :3])
                parts.append(np.einsum("nji,nj->ni", A, d) / seg["prior_sd"][:, 3:])
            else:
                parts.append(x[:, 6 * k:6 * k + 3] / seg["tau"])
        (Ra, ta), (Rb, tb) = poses
        gap = (Ra @ self.c[0] + ta) - (Rb @ self.c[1] + tb)
        parts.append(gap / self.sigma_knee)
        if self.joint == "hinge":
            parts.append((Ra @ self.u[0] - Rb @ self.u[1]) / self.sigma_axis)
        return np.concatenate(parts, axis=1).ravel()

    def sparsity(self):
        return jacobian_sparsity(self.n, len(self.segs[0]["L"]), len(self.segs[1]["L"]),
                                 self.joint, prior_rows=6 if "prior_axes" in self.segs[0] else 3)


def jacobian_sparsity(n_frames: int, n_thigh: int, n_shank: int, joint: str = "hinge", *,
                      prior_rows: int = 3):
    """The Jacobian's structure, sparse (rows, 12 n_frames): block diagonal over frames.

    Frame n's residuals (3 per thigh marker, 3 per shank marker, 3 + 3 twist priors, or 6 + 6
    rotation and slide priors of an artefact model, 3 knee centre, 3 more for the hinge) depend
    only on its 12 unknowns (thigh rotation, translation, shank rotation, translation); markers and
    priors of one segment only on that segment's 6.
    """
    rows_a, rows_b = 3 * n_thigh, 3 * n_shank
    m = rows_a + rows_b
    p = prior_rows
    block = np.zeros((m + 2 * p + (6 if joint == "hinge" else 3), 12), dtype=bool)
    block[:rows_a, :6] = True
    block[rows_a:m, 6:] = True
    block[m:m + p, :p] = True          # priors (twist, or rotation and slide)
    block[m + p:m + 2 * p, 6:6 + p] = True
    block[m + 2 * p:] = True           # the knee couples the two segments
    return csr_matrix(block_diag([csr_matrix(block)] * n_frames, format="csr"))


def _segment(xyz, T0, posture, T_world_bone_ref, sigma, tau, virtual):
    L = _local_markers(posture, T_world_bone_ref)
    used = np.isfinite(L).all(axis=1)
    L = L[used]
    if virtual:
        G = np.einsum("nij,mj->nmi", T0[:, :3, :3], L) + T0[:, None, :3, 3]
    else:
        G = xyz[:, used]
    seen = np.isfinite(G).all(axis=2)
    count = seen.sum(axis=1)
    w = np.where(seen, 1.0 / (sigma * np.sqrt(np.maximum(count, 1)))[:, None], 0.0)
    G = np.where(seen[..., None], G, 0.0)
    g = np.einsum("nm,nmi->ni", seen, np.einsum("nij,mj->nmi", T0[:, :3, :3], L)
                  + T0[:, None, :3, 3]) / np.maximum(count, 1)[:, None]
    return {"T0": T0, "G": G, "w": w, "L": L, "g": g, "tau": tau}


def _check_sigma(value, name):
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise SkelError(f"expected a positive weight, got {value}", field=name)
    return value


def global_poses(xyz_thigh, xyz_shank, *, reference_thigh, reference_shank, inner="rigid",
                 joint="hinge", sigma_thigh_mm=SIGMA_MM["thigh"],
                 sigma_shank_mm=SIGMA_MM["shank"], tau_thigh_deg=TAU_DEG["thigh"],
                 tau_shank_deg=TAU_DEG["shank"], sigma_knee_mm=SIGMA_KNEE_MM,
                 sigma_axis_deg=SIGMA_AXIS_DEG, calibration=None, time=None,
                 **inner_options) -> GlobalFit:
    """Thigh and shank bone poses estimated together with a knee joint model.

    Parameters
    ----------
    xyz_thigh, xyz_shank : ndarray of shape (N, M, 3)
        The two clusters' markers in the lab, mm, NaN where unseen, same frames.
    reference_thigh, reference_shank : int or ndarray of shape (M, 3)
        Each segment's reference posture (see `skel.mocap.correct.bone_poses`).
    inner : str
        The single-segment method giving each segment's own best fit (any of
        `skel.mocap.correct.METHODS`); its options (``form``, ``order``, ``basis``, ...) go in
        ``inner_options``.
    joint : {"hinge", "spherical"}
        Knee model: a centre with laxity ``sigma_knee_mm``, plus for "hinge" a flexion axis with
        laxity ``sigma_axis_deg``.
    sigma_thigh_mm, sigma_shank_mm, tau_thigh_deg, tau_shank_deg, sigma_knee_mm, sigma_axis_deg
        : float
        The weights; see the module notes for why these defaults.
    calibration : JointCalibration, optional
        A knee calibration in these bone frames; default: calibrated from the inner poses.
    time : ndarray of shape (N,), optional
        Seconds, for inner methods that need it.

    Returns
    -------
    GlobalFit
    """
    from .cluster import principal_frame
    from .correct import METHODS, bone_poses, reference_posture
    from .rigid import REFERENCE_EQUAL_TOL

    if inner not in METHODS + ("model",):
        raise SkelError(f"unknown inner method {inner!r}, expected one of "
                        f"{', '.join(METHODS + ('model',))}", field="inner")
    if joint not in JOINTS:
        raise SkelError(f"unknown joint model {joint!r}, expected one of {', '.join(JOINTS)}",
                        field="joint")
    sig = {"thigh_mm": _check_sigma(sigma_thigh_mm, "sigma_thigh_mm"),
           "shank_mm": _check_sigma(sigma_shank_mm, "sigma_shank_mm"),
           "thigh_twist_deg": _check_sigma(tau_thigh_deg, "tau_thigh_deg"),
           "shank_twist_deg": _check_sigma(tau_shank_deg, "tau_shank_deg"),
           "knee_mm": _check_sigma(sigma_knee_mm, "sigma_knee_mm"),
           "axis_deg": _check_sigma(sigma_axis_deg, "sigma_axis_deg")}
    xyz = {}
    for name, value in (("xyz_thigh", xyz_thigh), ("xyz_shank", xyz_shank)):
        value = np.asarray(value, dtype=float)
        if value.ndim != 3 or value.shape[-1] != 3:
            raise SkelError(f"expected markers of shape (N, M, 3), got {value.shape}",
                            field=name)
        xyz[name] = value
    if len(xyz["xyz_thigh"]) != len(xyz["xyz_shank"]):
        raise SkelError(f"expected the same frames for both segments, got "
                        f"{len(xyz['xyz_thigh'])} thigh and {len(xyz['xyz_shank'])} shank",
                        field="xyz_shank")
    own, segs = {}, []
    model_fit = None
    if inner == "model":
        # The artefact model's poses, with its predictive scatter as the prior about them.
        from .artefact import model_poses

        model_fit = model_poses(xyz["xyz_thigh"], xyz["xyz_shank"],
                                reference_thigh=reference_thigh, reference_shank=reference_shank,
                                **inner_options)
        own = {"thigh": model_fit.T_world_thigh, "shank": model_fit.T_world_shank}
    for kind, X, ref in (("thigh", xyz["xyz_thigh"], reference_thigh),
                         ("shank", xyz["xyz_shank"], reference_shank)):
        if model_fit is None:
            own[kind] = bone_poses(X, reference=ref, method=inner, time=time, **inner_options)
        posture = reference_posture(X, ref)
        T_ref = principal_frame(posture, equal_tol=REFERENCE_EQUAL_TOL).T_world_cluster()[0]
        segs.append((X, posture, T_ref, sig[f"{kind}_mm"],
                     np.radians(sig[f"{kind}_twist_deg"])))
    if calibration is None:
        calibration = calibrate_joint(own["thigh"], own["shank"])
    known = np.isfinite(own["thigh"]).all(axis=(1, 2)) & np.isfinite(own["shank"]).all((1, 2))
    parts = []
    for kind, (X, posture, T_ref, sigma, tau) in zip(own, segs):
        part = _segment(X[known], own[kind][known], posture, T_ref, sigma, tau,
                        virtual=inner != "rigid")
        if model_fit is not None:
            # The model's pose already holds what the markers say (the rigid fit); its prior
            # replaces the marker term (no marker residuals; the centroid g stays the centre of
            # the correction) and the stated twist prior.
            part.update(L=part["L"][:0], G=part["G"][:, :0], w=part["w"][:, :0])
            sd = model_fit.predicted_sd[kind][known]
            part["prior_sd"] = np.concatenate([np.radians(sd[:, :3]), sd[:, 3:]], axis=1)
            part["prior_axes"] = model_fit.R_world_anat[kind][known]
            part["tau"] = float(np.median(part["prior_sd"][:, :3]))
            part["slide_scale"] = float(np.median(sd[:, 3:]))
        parts.append(part)
    problem = _Problem(parts, calibration, joint, sig["knee_mm"], np.radians(sig["axis_deg"]))
    # Scales of the unknowns: their prior sizes.
    scale = []
    for seg, sigma in zip(problem.segs, (sig["thigh_mm"], sig["shank_mm"])):
        scale += [seg["tau"]] * 3 + [seg.get("slide_scale", sigma)] * 3
    x_scale = np.tile(scale, problem.n)
    result = least_squares(problem.residuals, np.zeros(12 * problem.n), method="trf",
                           jac_sparsity=problem.sparsity(), x_scale=x_scale, tr_solver="lsmr",
                           xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
    fitted = problem.poses(result.x.reshape(problem.n, 12))
    out, forced_deg, forced_mm = {}, {}, {}
    for (R, t), kind, seg in zip(fitted, own, problem.segs):
        T = own[kind].copy()
        T[known, :3, :3], T[known, :3, 3] = R, t
        out[kind] = T
        deg, mm = np.zeros(len(T)), np.zeros(len(T))
        w = result.x.reshape(problem.n, 12)[:, (0 if kind == "thigh" else 6):][:, :6]
        deg[known] = np.degrees(np.linalg.norm(w[:, :3], axis=1))
        mm[known] = np.linalg.norm(w[:, 3:], axis=1)   # the centroid moves by d exactly
        deg[~known] = mm[~known] = np.nan
        forced_deg[kind], forced_mm[kind] = deg, mm
    knee_gap = {k: _knee_gap(T["thigh"], T["shank"], calibration)
                for k, T in (("own", own), ("global", out))}
    axis_gap = {k: _axis_gap(T["thigh"], T["shank"], calibration)
                for k, T in (("own", own), ("global", out))}
    return GlobalFit(out["thigh"], out["shank"], own, calibration, forced_deg, forced_mm,
                     knee_gap, axis_gap, sig, float(result.cost), int(result.nfev))


def _knee_gap(T_thigh, T_shank, cal):
    a = T_thigh[:, :3, :3] @ cal.centre_a + T_thigh[:, :3, 3]
    b = T_shank[:, :3, :3] @ cal.centre_b + T_shank[:, :3, 3]
    return np.linalg.norm(a - b, axis=1)


def _axis_gap(T_thigh, T_shank, cal):
    cos = np.einsum("ni,ni->n", T_thigh[:, :3, :3] @ cal.axis_a, T_shank[:, :3, :3] @ cal.axis_b)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


__all__ = [
    "JOINTS",
    "SIGMA_AXIS_DEG",
    "SIGMA_KNEE_MM",
    "SIGMA_MM",
    "TAU_DEG",
    "GlobalFit",
    "global_poses",
    "jacobian_sparsity",
]
