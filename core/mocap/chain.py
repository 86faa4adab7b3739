"""The Table 1 chain: from the MRI scanner frame to the moving bone in the lab, per segment.

`build_segment_chain` gives the five links of one segment as a `skel.types.SegmentChain`, each
link ``T_B_A`` a `Poses` (parent B, child A, ``p_B = T_B_A @ p_A``), so that they telescope:

``T_mocapglobal_mrglobal(t) = T_global_bone(t) @ T_bone_deformed(t) @ T_deformed_mocapanat(t)
@ T_mocapanat_mranat @ T_mranat_mrglobal``

Link 2 is the least-squares rigid fit of the MRI marker centres to the static-trial markers,
each in its own modality's anatomical frame. Every link has the N frames of the moving trial
(constant links repeat their matrix); a frame with an unknown pose is NaN. The frames, the
derivation of link 2 and the Blender parenting are in ``docs/chain.md``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ..errors import SkelError
from ..geometry import fit_rigid, invert_transform
from ..types import LINKS, Markers, Poses, SegmentChain, frame_name


def _named_points(value, field: str) -> dict[str, np.ndarray]:
    """Mapping name -> (3,), a `Markers` (mean over its frames), or ``(names, (M, 3))``."""
    if isinstance(value, Markers):
        visible = value.visible
        count = visible.sum(axis=0)
        total = np.where(visible[..., None], value.xyz, 0.0).sum(axis=0)
        return {n: total[i] / count[i] for i, n in enumerate(value.names) if count[i] > 0}
    if isinstance(value, Mapping):
        items = list(value.items())
    else:
        try:
            names, xyz = value
            xyz = np.asarray(xyz, dtype=float)
            items = list(zip(names, xyz)) if xyz.ndim == 2 and len(xyz) == len(names) else None
        except (TypeError, ValueError):
            items = None
        if items is None:
            raise SkelError("expected a mapping name -> (x, y, z), Markers, or (names, (M, 3))",
                            field=field)
    out = {}
    for name, xyz in items:
        xyz = np.asarray(xyz, dtype=float)
        if xyz.shape != (3,):
            raise SkelError(f"expected a point of shape (3,) for {name!r}, got {xyz.shape}",
                            field=field)
        if np.all(np.isfinite(xyz)):
            out[str(name)] = xyz
    return out


def _single(T, field: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape == (1, 4, 4):
        T = T[0]
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SkelError(f"expected one finite transform of shape (4, 4), got {T.shape}",
                        field=field)
    try:
        Poses(np.zeros(1), T[None])  # validates rigidity
    except SkelError as exc:
        raise SkelError(exc.reason, field=field) from None
    return T


def _series(T, n: int | None, field: str) -> np.ndarray:
    if isinstance(T, Poses):
        T = T.matrix
    T = np.asarray(T, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or (n is not None and len(T) != n):
        shown = "(N, 4, 4)" if n is None else f"({n}, 4, 4)"
        raise SkelError(f"expected transforms of shape {shown}, got {T.shape}", field=field)
    return T


def _fit(source: dict, target: dict, min_markers: int, what: str):
    common = [name for name in source if name in target]
    if len(common) < min_markers:
        raise SkelError(f"{what}: expected at least {min_markers} markers in both sets, found "
                        f"{len(common)} ({common}); first set {list(source)}, second "
                        f"{list(target)}", field="markers")
    T, rms = fit_rigid(np.array([source[n] for n in common]),
                       np.array([target[n] for n in common]), min_points=min_markers)
    if not np.all(np.isfinite(T)):
        raise SkelError(f"{what}: the common markers {common} are collinear; no rigid fit",
                        field="markers")
    return T[0], float(rms[0]), tuple(common)


def build_segment_chain(segment: str, time, T_world_cluster, T_world_bone, T_mrglobal_mranat,
                        mri_markers, static_markers, *, T_static_bone=None, bone_markers=None,
                        T_static_mocapanat=None, min_markers: int = 3) -> SegmentChain:
    """The five Table 1 links of one segment.

    Parameters
    ----------
    segment : str
        Name of the segment; it qualifies the frame names.
    time : array_like of shape (N,)
        Frame times of the moving trial (s).
    T_world_cluster : array_like of shape (N, 4, 4) or Poses
        The cluster frame (C(n), E(n)) of the moving trial in the lab.
    T_world_bone : array_like of shape (N, 4, 4) or Poses
        The corrected bone pose (O(n), P(n)) from any correction method, in the same bone frame
        as ``T_static_bone``.
    T_mrglobal_mranat : array_like of shape (4, 4)
        The anatomical frame from MRI landmarks in the scanner frame (`anatomy.femur_frame`...).
    mri_markers : mapping name -> (3,), or (names, (M, 3))
        MRI-visible marker centres in the scanner frame, mm (e.g. `skel.io.read_mri_markers_csv`).
    static_markers : Markers, mapping name -> (3,), or (names, (M, 3))
        The same markers in the static trial, lab frame, mm; a `Markers` is averaged over its
        frames (NaN ignored). Markers missing from either set are left out.
    T_static_bone : array_like of shape (4, 4), optional
        The bone frame in the static trial (its cluster frame if the static trial is the
        reference posture).
    bone_markers : mapping name -> (3,), optional
        Instead of ``T_static_bone``: marker coordinates in the bone frame (the reference
        posture's cluster-local coordinates); the bone frame is fitted to the static markers.
    T_static_mocapanat : array_like of shape (4, 4), optional
        The anatomical frame from landmarks palpated in the static trial; without it the MoCap
        anatomic frame is the registered MR anatomic frame (see the module notes).
    min_markers : int
        Fewest markers accepted for a fit (at least 3, not collinear).

    Returns
    -------
    SegmentChain
    """
    time = np.asarray(time, dtype=float)
    if time.ndim != 1:
        raise SkelError(f"expected times of shape (N,), got {time.shape}", field="time")
    n = len(time)
    T_world_cluster = _series(T_world_cluster, n, "T_world_cluster")
    T_world_bone = _series(T_world_bone, n, "T_world_bone")
    T_mrglobal_mranat = _single(T_mrglobal_mranat, "T_mrglobal_mranat")
    mri = _named_points(mri_markers, "mri_markers")
    static = _named_points(static_markers, "static_markers")

    if (T_static_bone is None) == (bone_markers is None):
        raise SkelError("give exactly one of T_static_bone and bone_markers",
                        field="T_static_bone")
    if T_static_bone is not None:
        T_static_bone = _single(T_static_bone, "T_static_bone")
    else:
        T_static_bone, _, _ = _fit(_named_points(bone_markers, "bone_markers"), static,
                                   min_markers, "bone frame in the static trial")

    if T_static_mocapanat is None:
        # The MoCap anatomic frame is the MR anatomic frame where the registration puts it.
        T_static_mrglobal, _, _ = _fit(mri, static, min_markers, "MRI to static trial")
        T_static_mocapanat = T_static_mrglobal @ T_mrglobal_mranat
    else:
        T_static_mocapanat = _single(T_static_mocapanat, "T_static_mocapanat")

    # Link 2: the marker centres in each modality's anatomical frame, fitted by least squares.
    T_mranat_mrglobal = invert_transform(T_mrglobal_mranat)
    T_mocapanat_static = invert_transform(T_static_mocapanat)
    in_mranat = {k: T_mranat_mrglobal[:3, :3] @ v + T_mranat_mrglobal[:3, 3]
                 for k, v in mri.items()}
    in_mocapanat = {k: T_mocapanat_static[:3, :3] @ v + T_mocapanat_static[:3, 3]
                    for k, v in static.items()}
    T_mocapanat_mranat, rms, used = _fit(in_mranat, in_mocapanat, min_markers,
                                         "MR anatomic to MoCap anatomic")

    T_bone_mocapanat = invert_transform(T_static_bone) @ T_static_mocapanat
    T_bone_deformed = invert_transform(T_world_bone) @ T_world_cluster      # [E_cb, C_cb]
    T_deformed_mocapanat = invert_transform(T_world_cluster) @ T_world_bone @ T_bone_mocapanat

    def poses(matrix, k):
        _, _, source, target, _ = LINKS[k]
        matrix = np.array(np.broadcast_to(matrix, (n, 4, 4)))
        # A frame with an unknown pose in any factor is unknown as a whole (inversion keeps the
        # bottom row finite, which would leave a half-NaN matrix).
        matrix[np.isnan(matrix).any(axis=(1, 2))] = np.nan
        return Poses(time, matrix, parent=frame_name(segment, target),
                     child=frame_name(segment, source))

    return SegmentChain(
        segment=segment,
        T_mranat_mrglobal=poses(T_mranat_mrglobal, 0),
        T_mocapanat_mranat=poses(T_mocapanat_mranat, 1),
        T_deformed_mocapanat=poses(T_deformed_mocapanat, 2),
        T_bone_deformed=poses(T_bone_deformed, 3),
        T_mocapglobal_bone=poses(T_world_bone, 4),
        markers_used=used,
        registration_rms_mm=rms if math.isfinite(rms) else float("nan"),
    )


__all__ = ["build_segment_chain"]
