"""The samples as files a user's own would be: the knee flexion study (CHAINS.npz), the shoe,
torso and face reconstructions (SHAPES.npz with their truth), and the knee MRI and marker trial
of the panel (`write_sample_data`). Generators, so the library never imports this module; the
`skel render` samples, the add-on's sample operators, the study, tests and benches do.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..geometry import invert_transform, make_transform, transform_points
from ..pipeline.chains import CHAIN_METHODS, Registration, segment_chains
from ..pipeline.render_args import SAMPLES
from ..types import ChainStudy, Shapes

# The sample reconstructions' method: the one that recovers each best on its sample scene
# (normalised 3D error at 120 frames: shoe 0.39 with Bregler against 1.15 with BMM).
SAMPLE_NRSFM = {"shoe": "bregler", "torso": "bregler", "face": "bmm"}


def sample_files(name: str, cache, *, overwrite: bool = False) -> tuple[Path, Path | None]:
    """``(file to render, ground truth or None)`` of sample ``name``, made into ``cache`` unless
    it is there already."""
    if name not in SAMPLES:
        raise SkelError(f"unknown sample {name!r}; expected one of {', '.join(SAMPLES)}",
                        field="scene")
    cache = Path(cache)
    if name == "knee_flexion":
        path, truth = cache / SAMPLE_DATA["chains"], None
        todo = overwrite or not path.is_file()
    else:
        path, truth = cache / f"{name}_SHAPES.npz", cache / f"{name}_TRUTH.npz"
        todo = overwrite or not (path.is_file() and truth.is_file())
    if not todo:
        return path, truth
    cache.mkdir(parents=True, exist_ok=True)
    if name == "knee_flexion":
        from ..io.chains import write_study

        write_study(path, knee_flexion_study(), overwrite=True)
        return path, None
    from ..io.shapes import write_shapes

    method = SAMPLE_NRSFM[name]
    estimate, true_shapes, error = sample_reconstruction(name, method=method)
    write_shapes(path, estimate, method=method, overwrite=True)
    write_shapes(truth, true_shapes, method="truth", overwrite=True)
    print(f"{name}: reconstructed with {method}, normalised 3D error {error:.3f}",
          file=sys.stderr)
    return path, truth


# What `write_sample_data` writes, relative to its folder: the inputs of every panel stage.
SAMPLE_DATA = {
    "mri_subject": "knee_mri/subject.nii.gz",
    "mri_template_scan": "knee_mri/template.nii.gz",
    "mri_template_labels": "knee_mri/template_labels.nii.gz",
    "markers": "knee_flexion/markers.c3d",
    "chains": "knee_flexion_CHAINS.npz",
}


def write_sample_data(folder, *, overwrite: bool = False) -> dict[str, Path]:
    """Write the bundled sample data into ``folder`` as a user's own files would be: a knee
    MRI with 16 gadolinium markers (subject, and a template of another shape with its labels;
    NIfTI at half the paper's in-plane resolution), the knee flexion skin-marker trial (C3D,
    its markers RTHI1-8 and RTIB1-8 where the scan's are: `write_knee_sample`) and the knee
    flexion sample's chains (CHAINS.npz).

    Files already there are kept unless ``overwrite``. Returns ``{role: path}`` (SAMPLE_DATA).
    """
    folder = Path(folder)
    paths = {role: folder / name for role, name in SAMPLE_DATA.items()}
    knee = ("mri_subject", "mri_template_scan", "mri_template_labels", "markers")
    if overwrite or not all(paths[role].is_file() for role in knee):
        write_knee_sample(folder, names={"subject": SAMPLE_DATA["mri_subject"],
                                         "template": SAMPLE_DATA["mri_template_scan"],
                                         "template_labels": SAMPLE_DATA["mri_template_labels"],
                                         "trial": SAMPLE_DATA["markers"],
                                         "truth": None},
                          overwrite=True)
    sample_files("knee_flexion", folder, overwrite=overwrite)
    return paths


# -- the knee flexion sample study (Figure 3) ---------------------------------------------------------

def bones_in_scanner(phantom) -> dict[str, np.ndarray]:
    """``T_mrglobal_true`` of the thigh and shank bone frames (`skel.synth.markers`) in a knee
    phantom's scanner: both bones turn about the femoral condyles' centre, knee extended."""
    from .markers import THIGH_LENGTH_MM

    a = phantom.params["anatomy"]
    T_mrglobal_knee = np.asarray(phantom.params["T_world_knee"], dtype=float)
    # The condyles' centre in the knee frame: the thigh's knee point and the shank origin.
    cz = a["thickness"][0] + 0.3 + a["condyle_semi"][2]
    centre = np.array([0.0, a["condyle_y"], cz])
    T_knee_shank = make_transform(_R_KNEE_ISB, centre)
    T_knee_thigh = make_transform(_R_KNEE_ISB, centre - _R_KNEE_ISB @ [0.0, -THIGH_LENGTH_MM,
                                                                         0.0])
    return {"thigh": T_mrglobal_knee @ T_knee_thigh, "shank": T_mrglobal_knee @ T_knee_shank}


# What `write_knee_sample` writes, relative to its folder.
KNEE_SAMPLE = {"subject": "subject.nii.gz", "template": "template.nii.gz",
               "template_labels": "template_labels.nii.gz", "trial": "trial.c3d",
               "truth": "truth.npz"}
# The segments of the knee sample's trial, as `skel chain --segment` takes them.
KNEE_SAMPLE_SEGMENTS = {"thigh": [f"RTHI{i}" for i in range(1, 9)],
                        "shank": [f"RTIB{i}" for i in range(1, 9)]}


def write_knee_sample(folder, *, seed: int = 0, scale: float = 0.5, rate_hz: float = 30.0,
                      duration_s: float = 4.0, max_flexion_deg: float = 60.0,
                      artefact_mm: float = 15.0, noise_mm: float = 0.3,
                      mri_folder: bool = False, names: dict | None = None,
                      overwrite: bool = False) -> dict[str, Path]:
    """A subject's own files, as `skel mri` and `skel chain` take them (`KNEE_SAMPLE`).

    The subject's knee MRI (NIfTI) with 16 gadolinium markers placed as a lab's clusters (8 on
    the thigh, 8 on the shank, `knee_phantom(marker_layout="random")`), a template scan of
    another knee with its labels, and a knee flexion trial (C3D) whose thigh and shank
    markers are those same markers on the bones (the reference posture, frame 0, is the scan's
    extended knee), named RTHI1-8 and RTIB1-8 and stored in a shuffled order. ``truth.npz``
    (for tests and benches only) holds ``T_mocapglobal_mrglobal/<segment>`` (N, 4, 4).

    With ``mri_folder``, also ``mri/``: what `skel mri` would write if it segmented perfectly
    (markers.csv of the true marker centres, PLY meshes of the true labels), for tests and
    benches that need no segmentation. ``names`` replaces `KNEE_SAMPLE`'s file names (roles to
    paths relative to ``folder``; None: not written).
    """
    from ..io import write_markers, write_volume
    from ..io.npz import write_arrays
    from ..types import Markers
    from .markers import knee_flexion
    from .mri import knee_phantom

    folder = Path(folder)
    paths = {role: folder / name for role, name in {**KNEE_SAMPLE, **(names or {})}.items()
             if name is not None}                      # a role named None is not written
    if mri_folder:
        paths["mri"] = folder / "mri"
    if not overwrite:
        there = [p for p in paths.values() if p.exists()]
        if len(there) == len(paths):
            return paths
        if there:
            raise SkelError(f"{', '.join(p.name for p in there)} exist already and the rest "
                            "do not; pass overwrite=True to write them all", source=folder)
    for path in paths.values():
        path.parent.mkdir(parents=True, exist_ok=True)
    subject = knee_phantom(seed=seed, variant="subject", scale=scale, markers=16,
                           marker_layout="random")
    template = knee_phantom(seed=seed + 1, variant="template", scale=scale)
    T_mrglobal_true = bones_in_scanner(subject)
    local = {seg: transform_points(invert_transform(T_mrglobal_true[seg]), part)
             for seg, part in (("thigh", subject.markers_mm[:8]),
                               ("shank", subject.markers_mm[8:]))}
    trial = knee_flexion(seed=seed, duration_s=duration_s, rate_hz=rate_hz,
                         max_flexion_deg=max_flexion_deg, artefact_mm=artefact_mm,
                         noise_mm=noise_mm, local=local)
    rename = {f"{seg}_{i + 1}": name for seg, names in KNEE_SAMPLE_SEGMENTS.items()
              for i, name in enumerate(names)}
    order = np.random.default_rng(seed + 100).permutation(len(trial.markers.names))
    names = [rename[trial.markers.names[i]] for i in order]
    markers = Markers(names, trial.markers.time, trial.markers.xyz[:, order])
    write_volume(paths["subject"], subject.volume, overwrite=True)
    write_volume(paths["template"], template.volume, overwrite=True)
    write_volume(paths["template_labels"], template.labels, overwrite=True)
    write_markers(paths["trial"], markers, overwrite=True)
    truth = {f"T_mocapglobal_mrglobal/{seg}":
             getattr(trial, f"T_world_{seg}").matrix @ invert_transform(T_mrglobal_true[seg])
             for seg in ("thigh", "shank")}
    if "truth" in paths:
        write_arrays(paths["truth"], {"skel_truth": np.array(1), **truth}, overwrite=True)
    if mri_folder:
        _write_true_mri_folder(paths["mri"], subject)
    return paths


def _write_true_mri_folder(folder: Path, phantom) -> None:
    from ..io import write_mesh, write_points_csv
    from ..mri.surface import mesh_from_mask
    from ..pipeline.mri import STRUCTURES

    folder.mkdir(parents=True, exist_ok=True)
    labels = phantom.labels
    for code, name in STRUCTURES.items():
        mesh = mesh_from_mask(np.asarray(labels.data) == code, labels.affine, name=name)
        write_mesh(folder / f"{name}.ply", mesh, overwrite=True)
    write_points_csv(folder / "markers.csv",
                     {f"MRI{i + 1}": xyz for i, xyz in enumerate(phantom.markers_mm)},
                     overwrite=True)


# The knee frame of skel.synth.mri (x right, y anterior, z proximal) -> ISB (x anterior,
# y proximal, z right): R_knee_isb, columns are the ISB axes in knee coordinates.
_R_KNEE_ISB = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def knee_flexion_study(**options) -> ChainStudy:
    """`knee_flexion_steps` run to the end: the study."""
    steps = knee_flexion_steps(**options)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def knee_flexion_steps(*, seed: int = 0, duration_s: float = 4.0, rate_hz: float = 30.0,
                       max_flexion_deg: float = 60.0, artefact_mm: float = 15.0,
                       noise_mm: float = 0.3, mri_scale: float = 0.5,
                       methods=CHAIN_METHODS):
    """A right knee flexing, seen by skin markers, with bone meshes from a synthetic MRI.

    The meshes are the phantom's labels (`skel.synth.mri.knee_phantom`) meshed by
    `skel.mri.surface.mesh_from_mask`: femur with its cartilage and the patella ride the thigh,
    tibia with its cartilage the shank. The true bone frames sit in the scanner so that both
    bones turn about the femoral condyles' centre; the MRI marker centres are the cluster
    markers where the true bone puts them (as if the scan had covered the clusters), and the
    anatomical frames come from landmarks on the true bones. The truth of every segment is
    ``T_world_true(t) inv(T_mrglobal_true)``.

    A generator, so that a user interface can show progress and stop between steps: it yields
    ``(what is next, steps done, steps in all)`` and returns the `ChainStudy`.
    """
    from ..mocap.anatomy import femur_frame, tibia_frame
    from ..mri.surface import mesh_from_mask
    from .markers import SHANK_LENGTH_MM, THIGH_LENGTH_MM, knee_flexion
    from .mri import knee_phantom

    for m in methods:
        if m not in CHAIN_METHODS:
            raise SkelError(f"expected methods among {CHAIN_METHODS}, got {m!r}",
                            field="methods")
    total = 3 + len(methods)
    yield "skin-marker trial", 0, total
    trial = knee_flexion(seed=seed, duration_s=duration_s, rate_hz=rate_hz,
                         max_flexion_deg=max_flexion_deg, artefact_mm=artefact_mm,
                         noise_mm=noise_mm)
    yield "knee MRI phantom", 1, total
    phantom = knee_phantom(seed=seed, scale=mri_scale, markers=0)
    T_mrglobal_true = bones_in_scanner(phantom)

    def in_mri(segment, points):
        return transform_points(T_mrglobal_true[segment], np.asarray(points, dtype=float))

    # Right leg, ISB: z to the right = lateral.
    femur = femur_frame(*in_mri("thigh", [[0, 0, 0], [0, -THIGH_LENGTH_MM, -40.0],
                                          [0, -THIGH_LENGTH_MM, 40.0]]), side="right")
    tibia = tibia_frame(*in_mri("shank", [[0, -SHANK_LENGTH_MM, -35.0],
                                          [0, -SHANK_LENGTH_MM, 35.0], [0, 0, -40.0],
                                          [0, 0, 40.0]]), side="right")
    registrations = {
        seg: Registration(frame, dict(zip(trial.segments[seg], in_mri(seg, trial.local[seg]))))
        for seg, frame in (("thigh", femur), ("shank", tibia))}
    segments = {seg: list(trial.segments[seg]) for seg in ("thigh", "shank")}
    chains = {}
    for i, m in enumerate(methods):
        yield f"correction: {m}", 2 + i, total
        chains[m] = segment_chains(trial.markers, segments, registrations, method=m)
    yield "bone and cartilage meshes", 2 + len(methods), total

    labels = phantom.labels
    parts = {"thigh": ((1, "femur"), (2, "femoral cartilage"), (5, "patella"),
                       (6, "patellar cartilage")),
             "shank": ((3, "tibia"), (4, "tibial cartilage"))}
    meshes = {seg: [mesh_from_mask(labels.data == code, labels.affine, name=name)
                    for code, name in items] for seg, items in parts.items()}
    truth = {seg: getattr(trial, f"T_world_{seg}").matrix @ invert_transform(T_mrglobal_true[seg])
             for seg in segments}
    return ChainStudy("knee_flexion", trial.markers.time, chains, meshes, truth, fixed="shank")



# -- the shape samples ----------------------------------------------------------------------------

def sample_reconstruction(name: str, *, frames: int = 120, seed: int = 0,
                          method: str = "bmm") -> tuple[Shapes, Shapes, float]:
    """The sample scene ``name`` ("shoe", "torso", "face") reconstructed from its tracks with
    the true K, aligned onto its truth: ``(estimate, truth, error)`` with Akhter's normalised
    3D error."""
    from ..nrsfm.metrics import shape_error
    from .nrsfm import K_TRUE, scene
    from ..pipeline.nrsfm import reconstruct
    from ..pipeline.shapes import align_to

    synthetic = scene(name, frames=frames, seed=seed)
    result, _ = reconstruct(synthetic.tracks, basis=K_TRUE[name], method=method)
    truth = synthetic.shapes
    estimate = align_to(result.shapes, truth)
    return estimate, truth, float(shape_error(result.shapes.points, truth.points))


__all__ = ["sample_files", "write_sample_data", "write_knee_sample", "KNEE_SAMPLE",
           "KNEE_SAMPLE_SEGMENTS", "bones_in_scanner", "knee_flexion_steps", "knee_flexion_study",
           "sample_reconstruction", "SAMPLE_DATA", "SAMPLE_NRSFM"]
