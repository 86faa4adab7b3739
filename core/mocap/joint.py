"""Functional joint calibration from the trial itself: SCoRE centre and SARA axis.

A point fixed in both segments lands on the same place of the lab in every frame,
``R_a(n) c_a + t_a(n) = R_b(n) c_b + t_b(n)`` (SCoRE, Ehrig et al. 2006), linear in
``(c_a, c_b)``; a hinge axis fixed in both points the same way, ``R_a(n) u_a = R_b(n) u_b``
(SARA, Ehrig et al. 2007), the smallest right singular vector of the same stacked system. The
knee's centre is barely located along its flexion axis, so it is the maximum a posteriori
solution under a Gaussian prior about a stated guess. Derivation: docs/mocap.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SkelError

# A functional calibration needs the joint to move: below this spread of the relative rotation
# (far below any gait or flexion trial) the centre and axis are noise.
MIN_RANGE_DEG = 5.0
# Below a micrometre of residual the poses are noise-free for any lab; the floor keeps the data's
# weight finite there, low enough that round-off along a hinge's axis (about N * 1e-16 in A^T A)
# stays far below the prior's information (1 / prior_sd^2).
VARIANCE_FLOOR_MM2 = 1e-6


@dataclass(frozen=True)
class JointCalibration:
    """A joint centre and hinge axis fixed in two segments, with how well the trial fits them.

    Attributes
    ----------
    centre_a, centre_b : ndarray of shape (3,)
        The joint centre in segment a's and segment b's frame, mm.
    axis_a, axis_b : ndarray of shape (3,)
        The unit hinge (flexion) axis in a's and b's frame, same sense in the lab.
    centre_rms_mm : float
        RMS over frames of the gap ``|T_a c_a - T_b c_b|`` (mm): 0 for a perfect spherical joint
        seen by perfect poses.
    axis_rms_deg : float
        RMS over frames of the angle between ``R_a u_a`` and ``R_b u_b`` (deg): 0 for a hinge.
    along_axis_sd_mm : float
        Posterior standard deviation of ``c_a`` along ``u_a`` (mm): how well the trial's
        ab/adduction and rotation locate the centre along the flexion axis (near the prior's
        ``prior_sd_mm`` when they do not).
    range_deg : float
        Largest angle of the relative rotation from its first frame, deg.
    frames : int
        Frames used (both poses known).
    """

    centre_a: np.ndarray
    centre_b: np.ndarray
    axis_a: np.ndarray
    axis_b: np.ndarray
    centre_rms_mm: float
    axis_rms_deg: float
    along_axis_sd_mm: float
    range_deg: float
    frames: int


def _pairs(T_world_a, T_world_b):
    Ta = np.asarray(T_world_a, dtype=float)
    Tb = np.asarray(T_world_b, dtype=float)
    for name, T in (("T_world_a", Ta), ("T_world_b", Tb)):
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise SkelError(f"expected poses of shape (N, 4, 4), got {T.shape}", field=name)
    if len(Ta) != len(Tb):
        raise SkelError(f"expected the same frames, got {len(Ta)} and {len(Tb)} poses",
                        field="T_world_b")
    known = np.isfinite(Ta).all(axis=(1, 2)) & np.isfinite(Tb).all(axis=(1, 2))
    if known.sum() < 3:
        raise SkelError(f"expected at least 3 frames with both poses known, got "
                        f"{int(known.sum())}", field="T_world_a")
    Ta, Tb = Ta[known], Tb[known]
    R_rel = np.swapaxes(Ta[:, :3, :3], 1, 2) @ Tb[:, :3, :3]
    cos = (np.einsum("ij,nij->n", R_rel[0], R_rel) - 1) / 2   # trace(R0^T R) = 1 + 2 cos
    range_deg = float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())
    if range_deg < MIN_RANGE_DEG:
        raise SkelError(f"the joint moves {range_deg:.2g} deg in this trial; a functional "
                        f"calibration needs at least {MIN_RANGE_DEG:g} deg of motion",
                        field="T_world_b")
    A = np.concatenate([Ta[:, :3, :3], -Tb[:, :3, :3]], axis=2)   # (N, 3, 6)
    b = Tb[:, :3, 3] - Ta[:, :3, 3]                                 # (N, 3)
    return Ta, Tb, A, b, range_deg


def sara_axis(T_world_a, T_world_b):
    """The hinge axis fixed in both segments (SARA), unit vectors ``(u_a, u_b)``.

    Returns
    -------
    axis_a, axis_b : ndarray of shape (3,)
        Unit axes in a's and b's frames; the sign makes the largest component of ``axis_a``
        positive (an axis has no sense of its own).
    rms_deg : float
        RMS angle between the axis carried by a and by b over the frames.
    """
    Ta, Tb, A, _, _ = _pairs(T_world_a, T_world_b)
    v = np.linalg.svd(A.reshape(-1, 6), full_matrices=False)[2][-1]
    u_a, u_b = v[:3] / np.linalg.norm(v[:3]), v[3:] / np.linalg.norm(v[3:])
    if u_a[np.argmax(np.abs(u_a))] < 0:
        u_a, u_b = -u_a, -u_b
    cos = np.einsum("nij,j,nik,k->n", Ta[:, :3, :3], u_a, Tb[:, :3, :3], u_b)
    rms = float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(cos, -1, 1))) ** 2)))
    return u_a, u_b, rms


def score_centre(T_world_a, T_world_b, *, prior=None, prior_sd_mm: float = 50.0):
    """The joint centre fixed in both segments (SCoRE), with a weak prior along a hinge axis.

    Parameters
    ----------
    T_world_a, T_world_b : ndarray of shape (N, 4, 4)
        Poses of the two segments, mm; frames where either is NaN are left out.
    prior : ndarray of shape (6,), optional
        The guess ``c0 = (c_a, c_b)`` (mm); default the midpoint of the two origins in the lab,
        averaged over frames in each segment's frame.
    prior_sd_mm : float
        Standard deviation of the prior, mm. 50 mm is half a knee's width: the guess is known to
        lie within the joint, no better.

    Returns
    -------
    centre_a, centre_b : ndarray of shape (3,)
    rms_mm : float
        RMS over frames of the gap between the centre carried by a and by b.
    covariance : ndarray of shape (6, 6)
        Posterior covariance of ``(c_a, c_b)``, mm^2.
    """
    Ta, Tb, A, b, _ = _pairs(T_world_a, T_world_b)
    if not prior_sd_mm > 0:
        raise SkelError(f"expected a positive standard deviation, got {prior_sd_mm}",
                        field="prior_sd_mm")
    if prior is None:
        mid = (Ta[:, :3, 3] + Tb[:, :3, 3]) / 2
        prior = np.concatenate([
            np.einsum("nji,nj->i", Ta[:, :3, :3], mid - Ta[:, :3, 3]) / len(Ta),
            np.einsum("nji,nj->i", Tb[:, :3, :3], mid - Tb[:, :3, 3]) / len(Tb)])
    prior = np.asarray(prior, dtype=float)
    if prior.shape != (6,) or not np.isfinite(prior).all():
        raise SkelError(f"expected a finite (6,) guess (c_a, c_b), got {prior.shape}",
                        field="prior")
    A2, b2 = A.reshape(-1, 6), b.reshape(-1)
    # The data's own residual variance (least squares, minimum norm) weighs them against the
    # prior (which then acts only where the data say nothing).
    c_ls = np.linalg.lstsq(A2, b2, rcond=None)[0]
    dof = max(len(b2) - 6, 1)
    var = max(float(np.sum((A2 @ c_ls - b2) ** 2)) / dof, VARIANCE_FLOOR_MM2)
    # The posterior mode as one whitened least-squares problem (SVD: the normal equations would
    # square a condition number of up to 1e6 between the data and the prior).
    M = np.vstack([A2 / np.sqrt(var), np.eye(6) / prior_sd_mm])
    y = np.concatenate([b2 / np.sqrt(var), prior / prior_sd_mm])
    _, sv, Vt = np.linalg.svd(M, full_matrices=False)
    c = np.linalg.lstsq(M, y, rcond=None)[0]
    covariance = (Vt.T / sv ** 2) @ Vt
    gap = np.linalg.norm((A @ c) - b, axis=1)
    return c[:3], c[3:], float(np.sqrt(np.mean(gap ** 2))), covariance


def calibrate_joint(T_world_a, T_world_b, *, prior=None,
                    prior_sd_mm: float = 50.0) -> JointCalibration:
    """Functional calibration of a joint between segments a and b: SCoRE centre + SARA axis.

    See the module notes for the model. Raises `SkelError` when fewer than 3 frames have both
    poses or the joint moves less than ``MIN_RANGE_DEG``.
    """
    c_a, c_b, centre_rms, covariance = score_centre(T_world_a, T_world_b, prior=prior,
                                                    prior_sd_mm=prior_sd_mm)
    u_a, u_b, axis_rms = sara_axis(T_world_a, T_world_b)
    _, _, _, _, range_deg = _pairs(T_world_a, T_world_b)
    along = float(np.sqrt(u_a @ covariance[:3, :3] @ u_a))   # sd of c_a along the axis
    frames = int((np.isfinite(np.asarray(T_world_a, float)).all(axis=(1, 2))
                  & np.isfinite(np.asarray(T_world_b, float)).all(axis=(1, 2))).sum())
    return JointCalibration(c_a, c_b, u_a, u_b, centre_rms, axis_rms, along, range_deg, frames)


__all__ = ["MIN_RANGE_DEG", "JointCalibration", "calibrate_joint", "sara_axis", "score_centre"]
