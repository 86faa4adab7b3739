"""One entry point for every skin-motion correction method, with one convention for its output.

Whatever the method, the bone frame is the cluster's principal frame in the reference posture
(the paper: "the bone embedded coordinate system is defined as being coincident with the
cluster coordinate system when the subject is at rest in the reference posture"), so the poses
of different methods can be compared frame by frame and swapped in the Table 1 chain.
"""

from __future__ import annotations

import numpy as np

from ..errors import SkelError

METHODS = ("rigid", "pct", "pct-mass", "interval", "factor")
# Estimates two segments together (thigh and shank with a knee model): skel.mocap.global_fit.
PAIR_METHODS = ("global",)


def reference_posture(xyz: np.ndarray, reference) -> np.ndarray:
    """The reference marker positions (M, 3): a frame index into ``xyz`` or given positions."""
    if isinstance(reference, (int, np.integer)):
        if not -len(xyz) <= reference < len(xyz):
            raise SkelError(f"expected a frame index in [0, {len(xyz)}), got {reference}",
                            field="reference")
        posture = xyz[reference]
    else:
        posture = np.asarray(reference, dtype=float)
    if posture.shape != xyz.shape[1:]:
        raise SkelError(f"expected {xyz.shape[1]} marker positions (M, 3), got shape "
                        f"{posture.shape}", field="reference")
    seen = np.isfinite(posture).all(axis=1)
    if seen.sum() < 3:
        raise SkelError(f"the reference posture shows {int(seen.sum())} markers; at least 3 "
                        "are needed (choose a frame where the cluster is complete)",
                        field="reference")
    return posture


def bone_poses(xyz, *, reference, method: str = "rigid", time=None, form: str = "harmonic",
               order: int = 2, period_s=None, flexion_deg=None, basis: int = 2) -> np.ndarray:
    """Bone poses ``T_world_bone (N, 4, 4)`` of one segment's marker cluster.

    Parameters
    ----------
    xyz : ndarray of shape (N, M, 3)
        The segment's markers in the lab, mm; NaN where unseen (weight 0 in every method).
    reference : int or ndarray of shape (M, 3)
        The reference posture: a frame of ``xyz`` or marker positions from a static trial.
    method : {"rigid", "pct", "pct-mass", "interval", "factor"}
        Spoor & Veldpaus least squares; the point cluster technique with unit masses or with
        mass redistribution; interval deformation (eq. 3-8); homogeneous factorisation with
        ``basis`` shapes (eq. 15-21).
    time : ndarray of shape (N,), optional
        Seconds; needed by ``interval``.
    form, order, period_s, flexion_deg
        The functional form of the interval deformation and its order; the cycle time of
        ``form="harmonic"`` (default: the trial's duration); ``flexion_deg (N,)`` for
        ``form="flexion"``.
    basis : int
        K, the number of basis shapes of ``factor``.

    Returns
    -------
    T_world_bone : ndarray of shape (N, 4, 4)
        NaN in frames where the method could not place the bone (too few markers).
    """
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim != 3 or xyz.shape[-1] != 3:
        raise SkelError(f"expected markers of shape (N, M, 3), got {xyz.shape}", field="xyz")
    if method in PAIR_METHODS:
        raise SkelError(f"{method!r} estimates a thigh and a shank together; call "
                        "skel.mocap.global_fit.global_poses with both clusters", field="method")
    if method not in METHODS:
        raise SkelError(f"unknown method {method!r}, expected one of {', '.join(METHODS)}",
                        field="method")
    posture = reference_posture(xyz, reference)
    if method == "rigid":
        from .rigid import rigid_poses
        return rigid_poses(xyz, posture)[0]
    if method in ("pct", "pct-mass"):
        from .pct import pct_poses
        return pct_poses(xyz, posture, redistribute=method == "pct-mass")[0]
    if method == "interval":
        from .interval import interval_poses
        # interval_poses checks the form and its arguments itself.
        if time is None:
            time = np.arange(len(xyz), dtype=float)
        result = interval_poses(xyz, reference=posture, form=form, order=order,
                                period_s=period_s, time=np.asarray(time, float),
                                flexion_deg=flexion_deg)
        return result.T_world_bone
    from ..nrsfm.homogeneous import homogeneous_factorization
    from .rigid import REFERENCE_EQUAL_TOL
    from .cluster import principal_frame
    # The factorisation's object frame is placed on the reference posture's cluster frame at
    # the frame of xyz that is (or is closest to) the reference posture.
    T_world_cluster_ref = principal_frame(posture, equal_tol=REFERENCE_EQUAL_TOL) \
        .T_world_cluster()[0]
    ref = int(reference) if isinstance(reference, (int, np.integer)) else int(np.nanargmin(
        np.nanmean(np.linalg.norm(xyz - posture, axis=-1), axis=1)))
    result = homogeneous_factorization(xyz, k=basis, mask=np.isfinite(xyz).all(axis=-1),
                                       too_few="nan", reference_frame=ref % len(xyz),
                                       reference_pose=T_world_cluster_ref)
    return result.T_world_object
