"""Chains stage: a trial and what the MRI gave -> the Table 1 chain of every segment, per method.

`build_from_files` is `skel chain` and the add-on's *Build Chains*: it reads a C3D/TRC trial
and a `skel mri` folder (markers.csv, the meshes), finds which MRI marker is which skin marker
(`skel.mocap.correspond`), the bones' anatomical frames from their meshes or from landmarks
(`skel.mocap.mesh_frames`), and builds the chains of every method with the knee angles.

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
# What `skel chain` accepts: those, the knee model of skel.mocap.global_fit and the artefact
# model of skel.mocap.artefact (with the MRI's anatomical axes at the reference).
BUILD_METHODS = CHAIN_METHODS + ("global", "model")
# The meshes of `skel mri` each bone carries (file stems), the bone first.
BONE_MESHES = {"femur": ("femur", "femoral_cartilage", "patella", "patellar_cartilage"),
               "tibia": ("tibia", "tibial_cartilage")}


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
    if method == "model" or (method == "global" and options.get("inner") == "model"):
        # The artefact model works in the bones' anatomical axes at the reference: the MRI's,
        # carried to the lab by the rigid chain (the model's own poses equal it there).
        rigid = segment_chains(markers, segments, registrations, method="rigid",
                               reference=reference)
        options = {**options, "anatomical_axes": {
            seg: (rigid[seg].compose().matrix[reference]
                  @ registrations[seg].T_mrglobal_mranat)[:3, :3] for seg in segments}}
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


def parse_methods(spec) -> tuple[str, ...]:
    """``"rigid,pct"`` -> ("rigid", "pct"), each one of `BUILD_METHODS`."""
    methods = tuple(m.strip() for m in str(spec).split(",") if m.strip())
    bad = [m for m in methods if m not in BUILD_METHODS]
    if bad or not methods:
        raise SkelError(f"expected methods among {', '.join(BUILD_METHODS)}, got {spec!r}",
                        field="--methods")
    return tuple(dict.fromkeys(methods))


def bone_of(segment: str) -> str:
    """"femur" or "tibia" for a segment named as `skel.pipeline.correct` names them."""
    from .correct import FEMUR_NAMES, TIBIA_NAMES

    if segment in FEMUR_NAMES:
        return "femur"
    if segment in TIBIA_NAMES:
        return "tibia"
    raise SkelError(f"segment {segment!r}: a knee MRI gives the femur and the tibia; name the "
                    f"segments {' or '.join(FEMUR_NAMES)} and {' or '.join(TIBIA_NAMES)}",
                    field="--segment")


@dataclass
class MriFolder:
    """What `read_mri_folder` takes from a `skel mri` output folder."""

    path: object
    markers: dict                   # MRI name -> (3,) mm, scanner frame
    meshes: dict                    # file stem -> Mesh
    field_of_view: object = None    # (shape, affine) of labels.nii.gz, if there

    def inside(self, points_mm) -> np.ndarray:
        """Whether scanner points lie in the scan, a marker's radius (4 mm) from its edge;
        all True without labels.nii.gz."""
        points_mm = np.asarray(points_mm, dtype=float).reshape(-1, 3)
        if self.field_of_view is None:
            return np.ones(len(points_mm), bool)
        shape, affine = self.field_of_view
        ijk = (points_mm - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
        margin = 4.0 / np.linalg.norm(affine[:3, :3], axis=0)
        return np.all((ijk >= margin - 0.5) & (ijk <= np.array(shape) - 0.5 - margin), axis=1)


def read_mri_folder(folder) -> MriFolder:
    """markers.csv and the PLY meshes of a `skel mri` folder, checked."""
    from pathlib import Path

    from ..io import read_mesh
    from ..io.points import read_mri_markers_csv

    folder = Path(folder)
    if not folder.is_dir():
        raise SkelError("expected the output folder of `skel mri` (markers.csv, femur.ply, "
                        "tibia.ply, ...)", source=folder)
    if not (folder / "markers.csv").is_file():
        raise SkelError("no markers.csv: expected the output folder of `skel mri`",
                        source=folder)
    markers = read_mri_markers_csv(folder / "markers.csv")
    field_of_view = None
    if (folder / "labels.nii.gz").is_file():
        from ..io import read_volume

        labels = read_volume(folder / "labels.nii.gz")
        field_of_view = (labels.shape, np.asarray(labels.affine, dtype=float))
    meshes = {}
    for stems in BONE_MESHES.values():
        for stem in stems:
            if (folder / f"{stem}.ply").is_file():
                meshes[stem] = read_mesh(folder / f"{stem}.ply")
    return MriFolder(folder, markers, meshes, field_of_view)


def _pairs_from_map(marker_map: dict, segment: str, labels, mri: dict) -> dict:
    pairs = {mocap: name for mocap, name in marker_map.items() if mocap in labels}
    missing = [name for name in pairs.values() if name not in mri]
    if missing:
        raise SkelError(f"{missing} not in markers.csv (it has {', '.join(mri)})",
                        field="--marker-map")
    if len(pairs) < 3:
        raise SkelError(f"segment {segment!r}: the map names {len(pairs)} of its markers "
                        f"({labels}); expected at least 3", field="--marker-map")
    return pairs


def build_from_files(trial, mri_folder, segments: dict, *, reference: int = 0,
                     methods=BUILD_METHODS, landmarks=None, marker_map=None,
                     side: str = "right", progress=None, **options):
    """The `ChainStudy` of a trial and a `skel mri` folder, and what was found on the way.

    Parameters
    ----------
    trial : path
        The skin-marker trial (C3D or TRC).
    mri_folder : path
        What `skel mri` wrote for the same subject.
    segments : dict of str to list of str
        Marker names of the thigh (or femur) and the shank (or tibia).
    reference : int
        Frame of the trial in the posture closest to the scan's (the extended knee).
    methods : sequence of str
        Among `BUILD_METHODS`.
    landmarks : path, optional
        LANDMARKS.csv (``name,x,y,z`` in the scanner frame, mm; names in
        `skel.mocap.mesh_frames`): overrides the frames from the meshes.
    marker_map : dict, optional
        Mocap name -> MRI name (``--marker-map``): overrides the automatic correspondence.
    side : {"right", "left"}
    progress : callable, optional
        ``progress(step, done, total)``.
    options
        For the correction methods (`skel.pipeline.correct.correct`).

    Returns
    -------
    (ChainStudy, dict)
        The study, and per segment: "bone", "pairs" (mocap -> MRI name), "rms_mm" (the RMS
        residual of link 2, the MRI markers fitted to the reference posture in the
        anatomical frames), "unmatched" (markers without an MRI marker) and "frame" (how the
        anatomical frame was defined).
    """
    from pathlib import Path

    from ..io.points import read_mri_markers_csv
    from ..mocap.correspond import match_segments
    from ..mocap.mesh_frames import frames_from_landmarks, frames_from_meshes
    from ..types import ChainStudy
    from .correct import check_segments
    from .markers import load_markers

    def step(what, done, total):
        if progress is not None:
            progress(what, done, total)

    methods = tuple(methods)
    for m in methods:
        if m not in BUILD_METHODS:
            raise SkelError(f"expected methods among {', '.join(BUILD_METHODS)}, got {m!r}",
                            field="--methods")
    bones = {seg: bone_of(seg) for seg in segments}
    if sorted(bones.values()) != ["femur", "tibia"]:
        raise SkelError(f"expected one thigh (femur) and one shank (tibia) segment, got "
                        f"{', '.join(segments)}", field="--segment")
    total = 3 + len(methods)
    step("read the trial and the MRI folder", 0, total)
    markers = load_markers(trial)
    check_segments(markers, segments, trial)
    if not -len(markers.time) <= int(reference) < len(markers.time):
        raise SkelError(f"expected a frame 0-{len(markers.time) - 1}, got {reference}",
                        field="--reference")
    reference = int(reference) % len(markers.time)
    mri = read_mri_folder(mri_folder)
    for bone in ("femur", "tibia"):
        if bone not in mri.meshes and landmarks is None:
            raise SkelError(f"no {bone}.ply: the anatomical frames need the bone meshes (or "
                            "--landmarks)", source=mri.path)

    step("which MRI marker is which skin marker", 1, total)
    posture = {seg: {n: markers.select([n]).xyz[reference, 0] for n in labels}
               for seg, labels in segments.items()}
    found = {}
    if marker_map:
        for seg, labels in segments.items():
            found[seg] = (_pairs_from_map(marker_map, seg, labels, mri.markers), None)
    else:
        for seg, match in match_segments(posture, mri.markers, inside=mri.inside).items():
            found[seg] = (match.pairs, match)

    step("anatomical frames", 2, total)
    frames = {}
    if "femur" in mri.meshes and "tibia" in mri.meshes:
        frames = frames_from_meshes(mri.meshes["femur"], mri.meshes["tibia"],
                                    patella=mri.meshes.get("patella"), side=side)
    if landmarks is not None:
        named = read_mri_markers_csv(landmarks)
        try:
            frames.update(frames_from_landmarks(named, side=side, mesh_frames=frames))
        except SkelError as exc:
            raise SkelError(exc.reason, source=Path(landmarks), field=exc.field) from None
    for bone in ("femur", "tibia"):
        if bone not in frames:
            raise SkelError(f"no {bone}.ply and no {bone} landmarks in the file",
                            source=Path(landmarks))
    registrations = {seg: Registration(frames[bones[seg]].T_mrglobal_anat,
                                       {mocap: mri.markers[name]
                                        for mocap, name in found[seg][0].items()})
                     for seg in segments}

    chains, knee = {}, {}
    femur = next(s for s, b in bones.items() if b == "femur")
    tibia = next(s for s, b in bones.items() if b == "tibia")
    for i, method in enumerate(methods):
        step(f"chains: {method}", 3 + i, total)
        chains[method] = segment_chains(markers, segments, registrations, method=method,
                                        reference=reference, side=side, **options)
        knee[method] = chain_knee_angles(chains[method], registrations, femur, tibia, side)
    meshes = {seg: [mri.meshes[stem] for stem in BONE_MESHES[bones[seg]] if stem in mri.meshes]
              for seg in segments}
    study = ChainStudy(Path(trial).stem, markers.time, chains, meshes, fixed=tibia, knee=knee)
    report = {seg: {"bone": bones[seg], "pairs": found[seg][0],
                    "rms_mm": chains[methods[0]][seg].registration_rms_mm,
                    "unmatched": found[seg][1].unmatched if found[seg][1] else (),
                    "frame": frames[bones[seg]].definition}
              for seg in segments}
    step("done", total, total)
    return study, report


def chain_knee_angles(chains: dict, registrations: dict, femur: str, tibia: str,
                      side: str) -> dict:
    """Grood & Suntay angles and translations of the MRI anatomical frames carried to the lab by
    each segment's chain: ``T_world_anat(t) = compose(t) @ T_mrglobal_mranat``."""
    from ..mocap.kinematics import knee_angles

    T = {seg: chains[seg].compose().matrix @ registrations[seg].T_mrglobal_mranat
         for seg in (femur, tibia)}
    return knee_angles(T[femur], T[tibia], side).as_dict()


__all__ = ["CHAIN_METHODS", "BUILD_METHODS", "Registration", "segment_chains", "write_study",
           "read_study", "build_from_files", "read_mri_folder", "parse_methods",
           "chain_knee_angles", "bone_of"]
