"""MRI stage: a subject's knee scan in, its bone and cartilage labels and meshes out (`skel mri`).

The template is another knee: a scan with manual labels in the OAI codes (1 femur, 2 femoral
cartilage, 3 tibia, 4 tibial cartilage, 5 patella, 6 patellar cartilage). The steps, each in
`skel.mri`: markers (`markers`), registration of the template to the subject (`affine` and
`elastic`, or through SimpleITK `register`: whole knee, then each bone, affine and deformable)
that warps the template's labels, each bone by region growing (`segment`), its
surface (`surface`) and a rigid fit of the template's bone to it (`rigid`), and the cartilage
carried from the template and fitted to the subject's edges (`cartilage`). What each step does
and why: docs/mri.md.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy import ndimage

from ..errors import SkelError
from ..geometry import nearest_rotation
from ..types import Mesh, Volume

#: OAI label codes.
STRUCTURES = {1: "femur", 2: "femoral_cartilage", 3: "tibia", 4: "tibial_cartilage",
              5: "patella", 6: "patellar_cartilage"}
#: Each bone's cartilage.
CARTILAGE_OF = {1: 2, 3: 4, 5: 6}
#: Depth inside the warped bone where seeds are taken, mm (beyond the registration's error).
SEED_DEPTH_MM = 3.0
#: How far outside the warped bone a bone may grow, mm (the registration's expected error).
MARGIN_MM = 4.0
#: How far the bone grows from its marrow into dark cortex, mm: the subchondral plate and the
#: epiphyseal cortex of the knee are 1-2 mm thick, and partial volume with the tissue outside
#: widens the dark rim, so the upper end. (Fat is dark in fat-suppressed images too: more would
#: grow the bone into the fat around it.)
CORTEX_MM = 2.0
#: Longest cartilage ray, as a multiple of the template's thickness.
RAY_FACTOR = 2.0
#: Surface points per bone for the rigid fit (a bone's surface is ~10^4-10^5 mm^2: one point per
#: 1-5 mm^2, denser than the voxels of the coarsest scans).
RIGID_POINTS = 20000
#: An interface point of the template maps onto the subject's bone surface within this, mm.
MATCH_MM = 3.0


#: The registration check: each bone grown in the subject overlaps the template bone the
#: registration put there by at least this Dice. Growth is confined to the warped bone grown
#: by `MARGIN_MM` and seeded `SEED_DEPTH_MM` inside it, so where the registration holds the two
#: differ by the bone's surface layer of those few mm (Dice about 0.9 for a femur, 0.85 for a
#: patella); a bone placed on the wrong tissue grows little or into what is there instead.
CHECK_MIN_DICE = 0.75


def check_registration(warped: np.ndarray, bones: dict[int, np.ndarray]) -> dict:
    """Per bone the Dice of the warped template bone and the bone grown in the subject, and
    whether every bone reaches `CHECK_MIN_DICE` (``passed``) with a message naming those that
    do not."""
    from ..mri.register import BONE_NAMES

    dice = {}
    for code, grown in bones.items():
        placed = warped == code
        total = int(placed.sum()) + int(grown.sum())
        dice[BONE_NAMES[code]] = 2.0 * int((placed & grown).sum()) / total if total else 0.0
    failed = [f"{name} {value:.2f}" for name, value in dice.items() if value < CHECK_MIN_DICE]
    message = ("" if not failed else
               f"the registration failed: the template's bone and the bone grown in the "
               f"subject overlap by Dice {', '.join(failed)} (expected >= {CHECK_MIN_DICE}); "
               "look at registration_check.png (template labels over the subject at the "
               "affine and the deformable step); a template of the other knee needs "
               "--mirror-template, and a scan of another contrast than the template "
               "--registration library (mutual information)")
    return {"dice": dice, "min_dice": CHECK_MIN_DICE, "passed": not failed,
            "message": message}


@dataclass
class MriResult:
    """What `segment_knee` found, all in the subject's world mm."""

    labels: Volume
    meshes: dict[str, Mesh]
    thickness: dict[str, dict]
    thickness_maps: dict[str, tuple[np.ndarray, np.ndarray]]
    markers_mm: np.ndarray
    registration: dict = field(default_factory=dict)
    #: The template's labels on the subject's grid after the whole-knee affine ("affine") and
    #: after each bone's affine and deformable step ("deformable"), for registration_check.png.
    stages: dict = field(default_factory=dict)
    subject: Volume | None = None


def _progress(progress, step: str, done: int, total: int) -> None:
    if progress is not None:
        progress(step, done, total)


def _same_grid(a: Volume, b: Volume) -> bool:
    return a.shape == b.shape and np.allclose(a.affine, b.affine, atol=1e-4)


def check_inputs(subject: Volume, template: Volume, template_labels: Volume) -> None:
    """Refuse what the pipeline cannot use, naming the argument."""
    for name, volume in (("SUBJECT", subject), ("--template-scan", template)):
        data = np.asarray(volume.data)
        if float(data.max()) == float(data.min()):
            raise SkelError(f"the volume is constant ({float(data.min()):g}); expected an MRI "
                            "scan", field=name)
    if not _same_grid(template, template_labels):
        raise SkelError(f"expected the labels on the template scan's grid (shape "
                        f"{template.shape}), got shape {template_labels.shape} and another "
                        "affine", field="--template-labels")
    labels = np.asarray(template_labels.data)
    if not np.issubdtype(labels.dtype, np.integer) and not np.all(labels == np.round(labels)):
        raise SkelError("expected integer label codes", field="--template-labels")
    if labels.min() < 0 or labels.max() > 255:
        raise SkelError(f"expected label codes 0-255 (OAI: 1-6 structures, 7-9 lesions), got "
                        f"{labels.min():g}..{labels.max():g}", field="--template-labels")
    present = set(np.unique(labels).astype(int).tolist())
    missing = [f"{code} ({STRUCTURES[code]})" for code in STRUCTURES if code not in present]
    if missing:
        raise SkelError(f"the template has no {', '.join(missing)}; expected the OAI codes 1-6",
                        field="--template-labels")


def structure_codes(labels: Volume) -> Volume:
    """The labels with codes above 6 (the OAI maps' bone lesions, inside bones) given to the
    nearest structure (1-6), so that lesions do not punch holes into the bones."""
    data = np.asarray(labels.data).astype(np.uint8)
    other = data > max(STRUCTURES)
    if other.any():
        _, index = ndimage.distance_transform_edt(other | (data == 0), return_indices=True)
        data = np.where(other, data[tuple(index)], data)
    return Volume(data, labels.affine)


def rigid_part(T: np.ndarray, centre) -> np.ndarray:
    """The rigid transform nearest an affine one about ``centre`` (mm): the rotation of the
    polar decomposition, and the translation that carries ``centre`` where the affine does."""
    R = nearest_rotation(T[:3, :3])
    centre = np.asarray(centre, float)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, T[:3, :3] @ centre + T[:3, 3] - R @ centre
    return out


def grow_bone(subject: Volume, warped: np.ndarray, others: np.ndarray) -> np.ndarray:
    """One bone by region growing from the warped template bone (docs/mri.md, step 3)."""
    from ..mri.segment import dilate_mm, grow_region
    from ..mri.surface import crop_box

    if not warped.any():
        raise SkelError("the registered template leaves no voxel of this bone in the subject",
                        field="--template-labels")
    spacing = subject.spacing
    # everything happens within the warped bone's box, grown by the margin and the filters' reach
    reach = int(np.ceil((MARGIN_MM + CORTEX_MM) / spacing.min())) + 4
    box = crop_box(warped, margin=reach)
    start = np.array([b.start for b in box])
    affine = np.array(subject.affine, float)
    affine[:3, 3] = affine[:3, :3] @ start + affine[:3, 3]
    local = Volume(np.asarray(subject.data)[box], affine)
    warped, others = warped[box], others[box]
    depth = ndimage.distance_transform_edt(warped, sampling=spacing)   # mm to the outside
    seeds = depth >= min(SEED_DEPTH_MM, 0.5 * float(depth.max()))
    within = dilate_mm(warped, MARGIN_MM, spacing) & ~others
    region = np.zeros(subject.shape, bool)
    region[box] = grow_region(local, seeds, within=within, cortex_mm=CORTEX_MM)
    return region


def _intensity_registration(template, template_labels, subject, progress, total):
    """Skel's own: the intensity least-squares affine (`skel.mri.affine`) and demons of the
    whole knee (`skel.mri.elastic`), for scans of one contrast. Per bone (T, deformation), the
    label stages and the record."""
    from ..mri.affine import register_affine
    from ..mri.elastic import register_elastic, resample, warp_volume

    T_subject_template, affine_cost = register_affine(template, subject, return_cost=True)
    moving = resample(template, subject, T_fixed_moving=T_subject_template, order=1)
    labels_moving = resample(template_labels, subject, T_fixed_moving=T_subject_template,
                             order=0)
    _progress(progress, "elastic registration", 2, total)
    deformation = register_elastic(moving, subject)
    warped = np.asarray(warp_volume(labels_moving, deformation, order=0).data).astype(np.uint8)
    record = {"T_subject_template": T_subject_template.tolist(), "affine_cost": affine_cost,
              "folded_fraction": float(deformation.folded_fraction),
              "min_jacobian": float(deformation.min_jacobian)}
    stages = {"affine": np.asarray(labels_moving.data).astype(np.uint8), "deformable": warped}
    return {code: (T_subject_template, deformation) for code in CARTILAGE_OF}, stages, record


def _library_registration(template, template_labels, subject, progress, total):
    """SimpleITK's (`skel.mri.register`): mutual information for the whole knee and each bone,
    then demons on the template re-rendered in the subject's contrast."""
    from ..mri.register import register_knee

    knee = register_knee(template, template_labels, subject,
                         progress=lambda step: _progress(progress, f"registration: {step}", 1,
                                                         total))
    _progress(progress, "warping labels", 2, total)
    stages = {"affine": knee.warp_labels(template_labels, subject, stage="affine"),
              "deformable": knee.warp_labels(template_labels, subject)}
    per_bone = {code: (bone.T_subject_template, bone.deformation)
                for code, bone in knee.bones.items()}
    return per_bone, stages, knee.record()


#: How the template is registered to the subject: "intensity", Skel's own intensity least
#: squares and demons (one contrast; the default while it is the better on the OAI knees), or
#: "library", SimpleITK's mutual information and demons on a re-rendered template.
REGISTRATIONS = ("intensity", "library")


def segment_knee(subject: Volume, template: Volume, template_labels: Volume, *,
                 markers: int | None = None, mirror_template: bool = False,
                 registration: str = "intensity",
                 progress: Callable[[str, int, int], None] | None = None) -> MriResult:
    """Bones, cartilage and markers of ``subject`` (docs/mri.md).

    Parameters
    ----------
    subject, template : Volume
        The two scans (any grids; world mm, RAS).
    template_labels : Volume
        The template's labels in the OAI codes, on the template's grid.
    markers : int, optional
        How many gadolinium markers to expect (an error if fewer are found); None finds what is
        there (possibly none).
    mirror_template : bool
        The template is the other knee (left for right): reflect it left-right first. (The
        intensity cost of the pre-alignment cannot tell the sides apart: on two OAI knees it
        differed by 0.2% between a knee and its mirror image.)
    registration : str
        One of `REGISTRATIONS`.
    progress : callable, optional
        ``progress(step, done, total)``.
    """
    from ..mri.cartilage import (carry_interface, find_outer_surface, interface, onto_surface,
                                 shell_mask, thickness_summary)
    from ..mri.affine import mirrored
    from ..mri.rigid import register_rigid, surface_points
    from ..mri.surface import mask_volume_mm3, mesh_from_mask

    if registration not in REGISTRATIONS:
        raise SkelError(f"expected one of {', '.join(REGISTRATIONS)}, got {registration!r}",
                        field="--registration")
    check_inputs(subject, template, template_labels)
    template_labels = structure_codes(template_labels)
    total = 6
    # markers first: a scan without the expected markers fails before the long work
    _progress(progress, "markers", 0, total)
    markers_mm = _markers(subject, markers)
    _progress(progress, "registration", 1, total)
    if mirror_template:                    # the template is the other knee
        template, template_labels = mirrored(template), mirrored(template_labels)
    method = registration
    if method == "library":
        per_bone, stages, registration = _library_registration(template, template_labels,
                                                               subject, progress, total)
    else:
        per_bone, stages, registration = _intensity_registration(template, template_labels,
                                                                 subject, progress, total)
    registration.update(method=method, template_mirrored=bool(mirror_template))
    warped = stages["deformable"]

    _progress(progress, "bones", 3, total)
    labels = np.zeros(subject.shape, np.uint8)
    bones = {}
    for code in CARTILAGE_OF:
        mask = grow_bone(subject, warped == code, labels > 0)      # earlier bones excluded
        labels[mask & (labels == 0)] = code
        bones[code] = labels == code
    registration["check"] = check_registration(warped, bones)

    _progress(progress, "surfaces", 4, total)
    meshes, rigid = {}, {}
    template_meshes = {}
    for code in CARTILAGE_OF:
        meshes[STRUCTURES[code]] = mesh_from_mask(bones[code], subject.affine,
                                                  name=STRUCTURES[code])
        template_meshes[code] = mesh_from_mask(np.asarray(template_labels.data) == code,
                                               template.affine, name=STRUCTURES[code])
        source, target = template_meshes[code], meshes[STRUCTURES[code]]
        fit = register_rigid(*surface_points(source.vertices, source.faces, RIGID_POINTS),
                             *surface_points(target.vertices, target.faces, RIGID_POINTS),
                             T_init=rigid_part(per_bone[code][0],
                                               source.vertices.mean(axis=0)))
        rigid[STRUCTURES[code]] = {"rms_mm": float(fit.rms_mm),
                                   "inlier_fraction": float(fit.inlier_fraction),
                                   "T_subject_template": np.asarray(fit.T_fixed_moving).tolist()}
    registration["rigid"] = rigid

    _progress(progress, "cartilage", 5, total)
    any_bone = labels > 0
    thickness, maps = {}, {}
    for code, cart in CARTILAGE_OF.items():
        name = STRUCTURES[cart]
        points, normals, prior = interface(template_meshes[code],
                                           np.asarray(template_labels.data) == cart, template)
        if len(points) == 0:
            raise SkelError(f"the template's {name} touches no {STRUCTURES[code]} surface",
                            field="--template-labels")
        carried, carried_normals = carry_interface(points, normals, *per_bone[code])
        inner, inner_normals, prior = onto_surface(
            carried, carried_normals, meshes[STRUCTURES[code]], prior, match_mm=MATCH_MM,
            lateral_mm=float(template.spacing.max()))
        if len(inner) == 0:                 # the check below says so; the rest is kept
            check = registration["check"]
            check["passed"] = False
            check["message"] = (check["message"] + "; " if check["message"] else
                                "the registration failed: ") + (
                f"no {name} interface point of the template reached the subject's "
                f"{STRUCTURES[code]} within {MATCH_MM} mm")
            continue
        outer = find_outer_surface(subject, inner, inner_normals, prior,
                                   max_mm=RAY_FACTOR * float(np.percentile(prior, 99)))
        shell = shell_mask(subject, inner, inner_normals, outer.thickness_mm,
                           outside=~any_bone & (labels == 0))
        labels[shell] = cart
        maps[name] = (inner, outer.thickness_mm)
        summary = thickness_summary(outer.thickness_mm)
        summary["volume_mm3"] = mask_volume_mm3(shell, subject.affine)
        summary["edges_found"] = float(np.mean(outer.found))
        thickness[name] = summary
        if shell.any():
            meshes[name] = mesh_from_mask(shell, subject.affine, name=name)

    _progress(progress, "done", total, total)
    return MriResult(labels=Volume(labels, subject.affine), meshes=meshes, thickness=thickness,
                     thickness_maps=maps, markers_mm=markers_mm, registration=registration,
                     stages=stages, subject=subject)


def _markers(subject: Volume, expected: int | None) -> np.ndarray:
    """Gadolinium marker centres; none is not an error unless some were expected."""
    from ..mri.markers import find_markers

    try:
        return np.asarray(find_markers(subject, n=expected), float).reshape(-1, 3)
    except SkelError:
        if expected:
            raise
        return np.zeros((0, 3))


def write_outputs(out_dir, result: MriResult, *, overwrite: bool = False) -> list[Path]:
    """DIR/labels.nii.gz, a PLY and an STL per structure, thickness.csv, thickness_maps.npz
    (per cartilage ``<name>_points`` (N, 3) mm on the bone and ``<name>_mm`` (N,) thickness
    there), markers.csv, registration.json and registration_check.png, written into a temporary folder beside DIR and
    renamed, so DIR is never half-written."""
    from ..io import write_mesh, write_points_csv, write_volume
    from ..io.mri import write_registration, write_thickness_csv, write_thickness_maps

    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise SkelError("exists already; pass --overwrite to replace it", source=out_dir)
    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    if not parent.is_dir():
        raise SkelError(f"folder {parent} does not exist", source=out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=parent))
    try:
        write_volume(tmp / "labels.nii.gz", result.labels)
        for name, mesh in result.meshes.items():
            write_mesh(tmp / f"{name}.ply", mesh)
            write_mesh(tmp / f"{name}.stl", mesh)
        write_thickness_csv(tmp / "thickness.csv", result.thickness)
        write_thickness_maps(tmp / "thickness_maps.npz", result.thickness_maps)
        write_points_csv(tmp / "markers.csv", {f"MRI{i + 1}": xyz
                                               for i, xyz in enumerate(result.markers_mm)})
        write_registration(tmp / "registration.json", result.registration)
        if result.stages and result.subject is not None:
            try:                         # matplotlib: the `skel` command has it, Blender not
                from .mri_check import write_check_png
            except ImportError:
                pass
            else:
                write_check_png(tmp / "registration_check.png", result.subject, result.stages)
        os.chmod(tmp, 0o755)
        if out_dir.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".old", dir=parent))
            old.rmdir()
            out_dir.rename(old)
            try:
                tmp.rename(out_dir)
            except BaseException:
                old.rename(out_dir)                          # put the previous one back
                raise
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return sorted(out_dir.iterdir())


__all__ = ["segment_knee", "write_outputs", "check_registration",
           "REGISTRATIONS",
           "CHECK_MIN_DICE", "check_inputs", "structure_codes",
           "MriResult", "STRUCTURES", "CARTILAGE_OF"]
