"""Chains stage: a trial and what the MRI gave -> the Table 1 chain of every segment, per method.

This is what the Blender add-on keys as parented empties (`skel_addon.scene.build_chain_study`):
for each correction method the five links of every segment (`skel.mocap.chain`), on one time
base, and the segment's meshes in MR global coordinates (mm). CHAINS.npz holds it all:

=====================================  ==========================================================
``time``                               (N,) seconds
``methods``, ``segments``              the names, in order
``link/<method>/<segment>/<k>``        (N, 4, 4) ``T_to_from`` of link k (0-4, Table 1 order), mm
``truth/<segment>``                    optional (N, 4, 4) true ``T_mocapglobal_mrglobal``, mm
``mesh/<segment>/<i>/vertices|faces``  the segment's meshes (MR global, mm); ``.../name``
``fixed``                              the segment whose frame a video holds still ("" if none)
=====================================  ==========================================================
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..io.npz import write_arrays
from ..mocap.chain import LINKS, SegmentChain, frame_name
from ..types import Markers, Mesh, Poses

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


@dataclass(frozen=True)
class ChainStudy:
    """Chains of every segment for every method, the meshes they carry, and the truth if known."""

    name: str
    time: np.ndarray
    chains: dict            # method -> segment -> SegmentChain
    meshes: dict            # segment -> list of Mesh (MR global, mm)
    truth: dict = field(default_factory=dict)   # segment -> (N, 4, 4) T_mocapglobal_mrglobal
    fixed: str = ""

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(self.chains)

    @property
    def segments(self) -> tuple[str, ...]:
        return tuple(next(iter(self.chains.values())))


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


# -- CHAINS.npz ------------------------------------------------------------------------------------

def write_study(path, study: ChainStudy, *, overwrite: bool = False) -> None:
    """Write CHAINS.npz (see the module notes) through a temporary file."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise SkelError(f"unsupported suffix {path.suffix or '(none)'!r}, expected .npz",
                        source=path)
    arrays = {"skel_chains": np.array(1), "name": np.array(study.name), "time": study.time,
              "methods": np.array(study.methods), "segments": np.array(study.segments),
              "fixed": np.array(study.fixed)}
    for method, chains in study.chains.items():
        for segment, chain in chains.items():
            for k, (_, poses) in enumerate(chain.links):
                arrays[f"link/{method}/{segment}/{k}"] = poses.matrix
    for segment, T in study.truth.items():
        arrays[f"truth/{segment}"] = np.asarray(T)
    for segment, meshes in study.meshes.items():
        for i, mesh in enumerate(meshes):
            arrays[f"mesh/{segment}/{i}/vertices"] = mesh.vertices
            arrays[f"mesh/{segment}/{i}/faces"] = mesh.faces
            arrays[f"mesh/{segment}/{i}/name"] = np.array(mesh.name or f"{segment} {i}")
    write_arrays(path, arrays, overwrite=overwrite)


def read_study(path) -> ChainStudy:
    """Read CHAINS.npz written by `write_study` (never unpickles)."""
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if "skel_chains" not in data.files:
                raise SkelError("not a CHAINS.npz file (no 'skel_chains' entry)", source=path)
            arrays = {k: data[k] for k in data.files}
    except SkelError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SkelError(f"not a readable NPZ file ({exc})", source=path) from None
    try:
        time = arrays["time"]
        methods = [str(m) for m in arrays["methods"]]
        segments = [str(s) for s in arrays["segments"]]
        chains = {}
        for method in methods:
            chains[method] = {}
            for segment in segments:
                links = {}
                for k, (_, _, source, target, _) in enumerate(LINKS):
                    links[k] = Poses(time, arrays[f"link/{method}/{segment}/{k}"],
                                     parent=frame_name(segment, target),
                                     child=frame_name(segment, source))
                chains[method][segment] = SegmentChain(segment, *(links[k] for k in range(5)))
        meshes = {}
        for segment in segments:
            meshes[segment] = []
            i = 0
            while f"mesh/{segment}/{i}/vertices" in arrays:
                meshes[segment].append(Mesh(arrays[f"mesh/{segment}/{i}/vertices"],
                                            arrays[f"mesh/{segment}/{i}/faces"],
                                            name=str(arrays[f"mesh/{segment}/{i}/name"])))
                i += 1
        truth = {s: arrays[f"truth/{s}"] for s in segments if f"truth/{s}" in arrays}
    except KeyError as exc:
        raise SkelError(f"entry {exc.args[0]!r} is missing", source=path) from None
    except SkelError as exc:
        raise SkelError(exc.reason, source=path, field=exc.field) from None
    return ChainStudy(str(arrays["name"]), time, chains, meshes, truth, str(arrays["fixed"]))


__all__ = ["CHAIN_METHODS", "Registration", "ChainStudy", "segment_chains", "write_study",
           "read_study"]
