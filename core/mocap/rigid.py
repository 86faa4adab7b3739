"""Rigid-body baseline: the least-squares fit of Spoor & Veldpaus (1980) per frame.

The markers are assumed fixed to the bone. In every frame the rigid transform that best carries
the reference posture's markers onto the observed ones (`skel.geometry.fit_rigid`, SVD of the
weighted cross-covariance, reflection-safe) moves the bone. The bone frame itself is defined as in
the paper (section 2.3, eq. 3): coincident with the cluster frame (C, E) of eq. 2 when the subject
is at rest in the reference posture. So::

    T_world_bone(n) = T_fit(n) @ T_world_cluster(reference)

and at the reference posture ``T_world_bone`` equals the reference cluster frame (``T_fit`` is the
identity there).
"""

from __future__ import annotations

import numpy as np

from ..errors import SkelError
from ..geometry import fit_rigid
from .cluster import _check_xyz, principal_frame

# The rigid fit never uses principal axes to follow the motion; they only name the bone frame
# once, in the reference posture, and any orthonormal frame fixed there serves. So nearly equal
# moments (common for real limb clusters, e.g. 3.8% apart on an STA thigh) are accepted here;
# only exactly equal ones, where eigh's axes would not be reproducible, are refused.
REFERENCE_EQUAL_TOL = 1e-6


def _check_reference(reference, n_markers: int) -> np.ndarray:
    reference = np.asarray(reference, dtype=float)
    if reference.shape != (n_markers, 3):
        raise SkelError(f"expected the reference posture as ({n_markers}, 3) marker positions, "
                        f"got {reference.shape}", field="reference")
    if np.any(np.isinf(reference)):
        raise SkelError("expected finite positions or NaN (unseen)", field="reference")
    return reference


def rigid_poses(xyz, reference, *, masses=None):
    """Bone poses of a marker cluster by a per-frame least-squares rigid fit.

    Parameters
    ----------
    xyz : ndarray of shape (N, M, 3)
        G(i, n), observed marker positions in mm; NaN = unseen (weight 0 in that frame).
    reference : ndarray of shape (M, 3)
        The markers in the reference posture, world coordinates, mm (NaN = unseen; such a marker
        is left out of every fit).
    masses : ndarray of shape (M,) or (N, M), optional
        Non-negative weights of the markers in the fit (default ones). The bone frame is always the
        unit-mass cluster frame of the reference posture (eq. 2-3), whatever the fit weights.

    Returns
    -------
    T_world_bone : ndarray of shape (N, 4, 4)
        Bone poses, mm; NaN as a whole in frames with fewer than 3 usable (non-collinear) markers.
    rms : ndarray of shape (N,)
        Weighted root mean square fit residual, mm (NaN where undefined): how far the markers moved
        relative to each other, i.e. the part of the skin artefact a rigid fit can see.

    Raises
    ------
    SkelError
        If the shapes disagree, or the reference posture does not define a cluster frame.
    """
    xyz = _check_xyz(xyz)
    reference = _check_reference(reference, xyz.shape[1])
    T_world_ref_cluster = principal_frame(
        reference, equal_tol=REFERENCE_EQUAL_TOL).T_world_cluster()[0]
    T_fit, rms = fit_rigid(reference, xyz, weights=masses)
    return T_fit @ T_world_ref_cluster, rms


__all__ = ["rigid_poses"]
