"""Chains stage: a trial and what the MRI gave -> the Table 1 chain of every segment, per method.

This is what the Blender add-on keys as parented empties (`skel_addon.scene.build_chain_study`):
for each correction method the five links of every segment (`skel.mocap.chain`), on one time
base, and the segment's meshes in MR global coordinates (mm): a `skel.types.ChainStudy`, which
`skel.io.chains` stores as CHAINS.npz (`write_study` and `read_study` are re-exported here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SkelError
from ..io.chains import read_study, write_study  # noqa: F401 (re-exported: the add-on's names)
from ..types import Markers

# The correction methods the add-on offers (skel.mocap.correct.METHODS minus the variant).
CHAIN_METHODS = ("rigid", "pct", "interval", "factor")


@dataclass(frozen=True)
class Registration:
    """What the MRI tells about one segment: its anatomical frame and its marker centres.

    ``T_mrglobal_mranat`` (4, 4) mm, e.g. `skel.mocap.anatomy.femur_frame` of MRI landmarks;
    ``mri_markers`` name -> (3,) mm, marker centres in the scanner frame.
    """

    T_mrglobal_mranat: np.ndarray
    mri_markers: dict


def segment_chains(markers: Markers, segments: dict, registrations: dict, *,
                   method: str = "rigid", reference: int = 0, **options) -> dict:
    """The Table 1 chain of each segment with the bone poses of ``method``.

    The static trial is frame ``reference`` of ``markers`` (the reference posture), so the
    bone frame there is the cluster frame of that posture, as `skel.mocap.correct` defines it.

    Parameters
    ----------
    markers : Markers
        The moving trial (mm).
    segments : dict of str to list of str
        Marker names of each segment.
    registrations : dict of str to Registration
        For each segment, the MRI side of the chain.
    method : str
        A correction method of `skel.pipeline.correct.correct`; ``options`` go to it.
    reference : int
        Frame of the reference posture.

    Returns
    -------
    dict of str to SegmentChain
    """
    from ..mocap.chain import build_segment_chain
    from ..mocap.cluster import cluster_frames, principal_frame
    from ..mocap.rigid import REFERENCE_EQUAL_TOL
    from .correct import correct

    missing = [s for s in segments if s not in registrations]
    if missing:
        raise SkelError(f"no MRI registration for segment(s) {missing}", field="registrations")
    result = correct(markers, segments, reference=str(int(reference)), method=method, **options)
    chains = {}
    for name, labels in segments.items():
        cluster = markers.select(labels)
        posture = cluster.xyz[reference]
        T_static_bone = principal_frame(posture, equal_tol=REFERENCE_EQUAL_TOL) \
            .T_world_cluster()[0]
        frames = cluster_frames(cluster.xyz, reference_axes=T_static_bone[:3, :3])
        reg = registrations[name]
        chains[name] = build_segment_chain(
            name, markers.time, frames.T_world_cluster(), result.poses[name].matrix,
            reg.T_mrglobal_mranat, reg.mri_markers, dict(zip(labels, posture)),
            T_static_bone=T_static_bone)
    return chains


__all__ = ["CHAIN_METHODS", "Registration", "segment_chains", "write_study",
           "read_study"]
