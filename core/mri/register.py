"""Registration of a labelled template scan to a subject's knee scan, through SimpleITK.

Rigid, then affine, of the whole knee by Mattes mutual information (any two contrasts), from
several flexion starts; then each bone on its own (a translation search, then affine, the metric
confined to the bone); then the template re-rendered in the subject's contrast from its labels
and a diffeomorphic demons field per bone. What each step does and why: docs/mri.md.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import ndimage

from ..errors import SkelError
from ..io.itk import F, F4, sitk, to_image, transform_to_ras
from ..types import Volume
from .elastic import Deformation, usable_cores

#: OAI codes: each bone and its cartilage.
BONES = {1: 2, 3: 4, 5: 6}
#: The grid of the whole-knee and per-bone affine steps, mm (isotropic; coarser than any knee
#: scan's voxel, fine enough for the 2-3 mm cortex and 40 mm patella that carry the metric).
AFFINE_MM = 2.0
#: Starting flexion of the template about the left-right axis, degrees: the rigid step converges
#: within about 15 degrees, and two knees in the scanner differ by up to 30.
START_FLEXION_DEG = (-30.0, -15.0, 0.0, 15.0, 30.0)
#: Histogram bins of Mattes mutual information (Mattes et al. 2003; ITK's examples use 32-50).
BINS = 32
#: The whole knee's metric on this share of the working grid's voxels (random, seeded). Every
#: voxel gave a better whole-knee affine on the OAI knees (femur Dice 0.87 against 0.81) but
#: on the real DESS knee an affine stretched 1.7x along the limb; the per-bone steps use every
#: voxel of their masks (with a quarter, the patella's refinement wandered off by 5-20 mm).
WHOLE_SAMPLING = 0.25
#: Threads of the mutual-information steps: ITK sums a metric over threads in no fixed order,
#: and the optimiser carries the rounding on (two runs of one case on 2 threads gave the real
#: DESS knee 5,598 and 9,137 mm^3 of femoral cartilage); one thread repeats to the last digit,
#: at 1.7x the time of those steps. (The registration method's own thread setting does not
#: reach its metric, so the global default is set around them; demons, resampling and
#: smoothing keep every core: each voxel is computed on its own.)
METRIC_THREADS = 1
#: Per bone: the template bone and its cartilage grown by this is where the metric is taken, mm
#: (the surrounding fat, fluid and cortex carry the edges).
BONE_CONTEXT_MM = 6.0
#: Per bone: translations searched around the whole-knee affine, mm and step (the patella
#: moves 10-20 mm along the femur between a straight and a flexed knee).
SEARCH_MM, SEARCH_STEP_MM = 20.0, 5.0
#: The searched bone's metric: fewer bins (a steadier estimate from its few thousand voxels).
SEARCH_BINS = 16
#: The bones searched so: the patella, whose place on the femur changes most with flexion
#: (femur and tibia carry most of the whole knee's metric, so its affine holds them).
SEARCHED = (5,)
#: Demons: the grids, coarse to fine (mm), iterations per level, and the Gaussian regularisation
#: of the field (sigma, mm): a field smooth over a cartilage thickness and a cortex.
DEMONS_MM = (2.0, 1.0)
DEMONS_ITERATIONS = (60, 30)
DEMONS_SIGMA_MM = 1.5
#: Tissues of the rendered template: the cortex is a bone's outer layer of this, mm (the
#: subchondral plate and the epiphyseal cortex are 1-2 mm), and joint fluid the background
#: within this of cartilage, mm.
CORTEX_MM, FLUID_MM = 1.5, 1.0
#: Bins of the subject's intensity histogram the tissue signals are read from.
HISTOGRAM_BINS = 64
#: The box of a bone's deformable step: its template bone and cartilage grown by this, mm.
BONE_BOX_MM = 12.0


@dataclass
class BoneRegistration:
    """One bone of the template carried into the subject (world mm, RAS).

    ``T_subject_template`` (4, 4) is the bone's affine (template world -> subject world), and
    ``deformation`` the demons field on a box of the subject around the bone, relative to it
    (`skel.mri.elastic.Deformation`: the template point T^-1 (u - d(u)) lands on u).
    """

    code: int
    T_subject_template: np.ndarray
    deformation: Deformation
    transform: object = None            # SimpleITK: subject (LPS) -> template (LPS), for warping
    metric: dict = field(default_factory=dict)


@dataclass
class KneeRegistration:
    """What `register_knee` found."""

    T_subject_template: np.ndarray      # the whole knee's affine
    bones: dict[int, BoneRegistration]
    metric: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)

    def record(self) -> dict:
        """Plain numbers for registration.json (docs/formats.md)."""
        bones = {}
        for code, bone in self.bones.items():
            bones[_NAMES[code]] = {"T_subject_template": np.asarray(bone.T_subject_template)
                                   .tolist(), **_plain(bone.metric)}
        return {"T_subject_template": np.asarray(self.T_subject_template).tolist(),
                "metric": _plain(self.metric), "bones": bones,
                "seconds": {k: round(v, 3) for k, v in self.seconds.items()}}

    def warp_labels(self, template_labels: Volume, subject: Volume, *, stage: str = "deformable"
                    ) -> np.ndarray:
        """The template's labels on the subject's grid (uint8): each bone and its cartilage by
        the bone's own transform, at ``stage`` "affine" (whole knee), "bone" (per-bone affine)
        or "deformable" (per-bone affine and demons)."""
        s = sitk()
        moving = to_image(template_labels, np.uint8)
        reference = to_image(Volume(np.zeros(subject.shape, np.uint8), subject.affine))
        if stage == "affine":
            tx = _affine_itk(np.linalg.inv(self.T_subject_template))
            return _array(s.Resample(moving, reference, tx, s.sitkNearestNeighbor, 0,
                                     s.sitkUInt8))
        out = np.zeros(subject.shape, np.uint8)
        for code, bone in self.bones.items():
            tx = bone.transform if stage == "deformable" else \
                _affine_itk(np.linalg.inv(bone.T_subject_template))
            warped = _array(s.Resample(moving, reference, tx, s.sitkNearestNeighbor, 0,
                                       s.sitkUInt8))
            mine = ((warped == code) | (warped == BONES[code])) & (out == 0)
            out[mine] = warped[mine]
        return out


# --- SimpleITK helpers ---------------------------------------------------------------------------

def _array(image) -> np.ndarray:
    return sitk().GetArrayFromImage(image).transpose(2, 1, 0)


def _affine_itk(T_moving_fixed: np.ndarray):
    """An ITK AffineTransform of a RAS 4 x 4 map (fixed world -> moving world)."""
    s = sitk()
    T = F4 @ np.asarray(T_moving_fixed, float) @ F4
    tx = s.AffineTransform(3)
    tx.SetMatrix(T[:3, :3].ravel().tolist())
    tx.SetTranslation(T[:3, 3].tolist())
    return tx


def _ras(tx) -> np.ndarray:
    """A SimpleITK affine (or Euler) transform, LPS fixed -> moving, as a RAS 4 x 4."""
    s = sitk()
    a = s.AffineTransform(3)
    a.SetMatrix(tx.GetMatrix())
    a.SetTranslation(tx.GetTranslation())
    a.SetCenter(tx.GetCenter())
    return transform_to_ras(a.GetMatrix(), a.GetTranslation(), a.GetCenter())


def _working(image, mm: float):
    """``image`` smoothed (a Gaussian of half the new voxel, against aliasing) and resampled on
    an isotropic grid of ``mm`` over the same box, float32."""
    s = sitk()
    spacing = np.asarray(image.GetSpacing())
    sigma = [float(max(0.5 * (mm - h), 1e-3)) for h in spacing]
    smooth = s.SmoothingRecursiveGaussian(s.Cast(image, s.sitkFloat32), sigma)
    size = [int(max(1, round(n * h / mm))) for n, h in zip(image.GetSize(), spacing)]
    return s.Resample(smooth, size, s.Transform(), s.sitkLinear, image.GetOrigin(),
                      [mm] * 3, image.GetDirection(), 0.0, s.sitkFloat32)


def _method(*, shrink=(2, 1), smooth_mm=(2.0, 1.0), iterations=100, sampling=1.0,
            learning_rate=1.0, seed=7, bins=BINS):
    s = sitk()
    R = s.ImageRegistrationMethod()
    R.SetMetricAsMattesMutualInformation(bins)
    if sampling < 1:
        R.SetMetricSamplingStrategy(R.RANDOM)
        R.SetMetricSamplingPercentage(sampling, seed)
    R.SetInterpolator(s.sitkLinear)
    R.SetOptimizerAsRegularStepGradientDescent(
        learningRate=learning_rate, minStep=1e-3, numberOfIterations=iterations,
        relaxationFactor=0.6, gradientMagnitudeTolerance=1e-8)
    R.SetOptimizerScalesFromPhysicalShift()
    R.SetShrinkFactorsPerLevel(list(shrink))
    R.SetSmoothingSigmasPerLevel(list(smooth_mm))
    R.SmoothingSigmasAreSpecifiedInPhysicalUnitsOn()
    return R


def _run(R, fixed, moving, initial):
    """Execute ``R`` from ``initial``; the optimised transform and the final metric value."""
    s = sitk()
    R.SetInitialTransform(initial, inPlace=False)
    out = R.Execute(fixed, moving)
    if out.GetName() == "CompositeTransform":
        out = s.CompositeTransform(out).GetNthTransform(0)
    kind = {"Euler3DTransform": s.Euler3DTransform, "AffineTransform": s.AffineTransform,
            "TranslationTransform": s.TranslationTransform}[out.GetName()]
    return kind(out), float(R.GetMetricValue())


def _metric(fixed, moving, transform, moving_mask, bins) -> float:
    """Mattes MI of ``moving`` through ``transform`` on ``fixed`` over the fixed voxels that land
    in ``moving_mask`` (all of them, no optimisation): lower is better, 0 is no information."""
    s = sitk()
    R = s.ImageRegistrationMethod()
    R.SetMetricAsMattesMutualInformation(bins)
    R.SetInterpolator(s.sitkLinear)
    R.SetMetricMovingMask(moving_mask)
    R.SetInitialTransform(transform, inPlace=False)
    return float(R.MetricEvaluate(fixed, moving))


# --- the whole knee ------------------------------------------------------------------------------

def _whole_knee(fixed, moving):
    """Rigid from each flexion start (coarse), the best refined, then affine."""
    s = sitk()
    centred = s.CenteredTransformInitializer(
        fixed, moving, s.Euler3DTransform(), s.CenteredTransformInitializerFilter.MOMENTS)
    starts = []
    for deg in START_FLEXION_DEG:
        start = s.Euler3DTransform(centred)
        start.SetRotation(np.radians(deg), 0.0, 0.0)       # about x: left-right in LPS and RAS
        tx, value = _run(_method(shrink=(2,), smooth_mm=(2.0,), iterations=60,
                                       sampling=WHOLE_SAMPLING), fixed, moving,
                         start)
        starts.append((value, deg, tx))
    value, deg, best = min(starts, key=lambda t: t[0])
    rigid, rigid_value = _run(_method(shrink=(2, 1), smooth_mm=(2.0, 1.0),
                                      sampling=WHOLE_SAMPLING), fixed, moving, best)
    affine = s.AffineTransform(3)
    affine.SetMatrix(rigid.GetMatrix())
    affine.SetTranslation(rigid.GetTranslation())
    affine.SetCenter(rigid.GetCenter())
    affine, affine_value = _run(_method(shrink=(2, 1), smooth_mm=(1.0, 0.0),
                                        sampling=WHOLE_SAMPLING), fixed, moving, affine)
    return affine, {"start_flexion_deg": deg,
                    "starts": {f"{d:+.0f}": v for v, d, _ in starts},
                    "rigid": rigid_value, "affine": affine_value}


# --- each bone -----------------------------------------------------------------------------------

def _dilate(mask_image, mm: float):
    s = sitk()
    radius = [int(np.ceil(mm / h)) for h in mask_image.GetSpacing()]
    return s.BinaryDilate(mask_image, radius, s.sitkBall)


def _bone_affine(fixed, moving, labels, whole, code):
    """The bone's affine, from the whole knee's: for a searched bone (the patella) a
    translation search first; then rigid about the bone's centre, then affine, by mutual
    information with a moving mask alone (every position is scored on the fixed voxels that
    land in it: with a fixed mask as well, Mattes' intensity range and samples change with the
    position, and on the OAI knees the search then went astray)."""
    s = sitk()
    searched = code in SEARCHED
    mine = s.Resample((labels == code) | (labels == BONES[code]), moving, s.Transform(),
                      s.sitkNearestNeighbor)
    # the patella's bone alone: with its cartilage or surroundings (tendons, fat pad) far
    # positions of the search scored better on the OAI knees; its marrow and cortex peak at
    # its place
    mask = (s.Resample(labels == code, moving, s.Transform(), s.sitkNearestNeighbor)
            if searched else _dilate(mine, BONE_CONTEXT_MM))
    reach = SEARCH_MM if searched else 0.0
    around = s.Resample(_dilate(mask, reach + 2 * AFFINE_MM), fixed, whole,
                        s.sitkNearestNeighbor)
    if not _array(around).any():
        raise SkelError(f"the whole-knee registration puts the template's {_NAMES[code]} "
                        "outside the subject's field of view", field="SUBJECT")
    start, t = s.AffineTransform(whole), np.zeros(3)
    bins = SEARCH_BINS if searched else BINS
    if searched:
        # exhaustive translations, coarse then fine about the best: fixed x -> whole(x + t),
        # on the working grid itself (smoothed further, the patella blurs into the trochlea)
        for radius, step in ((SEARCH_MM, SEARCH_STEP_MM), (SEARCH_STEP_MM, SEARCH_STEP_MM / 2)):
            shift = s.TranslationTransform(3, t.tolist())
            R = s.ImageRegistrationMethod()
            R.SetMetricAsMattesMutualInformation(bins)
            R.SetMetricMovingMask(mask)
            R.SetInterpolator(s.sitkLinear)
            n = int(round(radius / step))
            R.SetOptimizerAsExhaustive([n, n, n], stepLength=step)
            R.SetOptimizerScales([1.0, 1.0, 1.0])
            R.SetMovingInitialTransform(whole)
            R.SetInitialTransform(shift, inPlace=True)
            R.Execute(fixed, moving)
            t = np.asarray(shift.GetOffset())
        A = np.asarray(whole.GetMatrix()).reshape(3, 3)
        start.SetTranslation((np.asarray(whole.GetTranslation()) + A @ t).tolist())
    start_value = _metric(fixed, moving, start, mask, bins)
    # rigid about the bone's centre where the start puts it (fixed x -> start(rigid(x))),
    # then affine; a searched bone starts within the search's step: the working grid alone
    centre_moving = _centre(mine)
    centre = np.asarray(start.GetInverse().TransformPoint(centre_moving))
    rigid = s.Euler3DTransform()
    rigid.SetCenter(centre.tolist())
    shrink, smooth = ((1,), (0.0,)) if searched else ((2, 1), (1.0, 0.0))
    R = _method(shrink=shrink, smooth_mm=smooth, learning_rate=0.5, bins=bins)
    R.SetMetricMovingMask(mask)
    R.SetMovingInitialTransform(start)
    rigid, rigid_value = _run(R, fixed, moving, rigid)
    R = _method(shrink=shrink, smooth_mm=smooth, learning_rate=0.5, bins=bins)
    R.SetMetricMovingMask(mask)
    affine, value = _run(R, fixed, moving, _compose(start, rigid))
    moved = float(np.linalg.norm(np.asarray(affine.GetInverse().TransformPoint(centre_moving))
                                 - centre))
    # a searched bone's refinement may not leave the searched optimum: beyond the search's
    # step it found another place, which the search had scored worse
    kept = not (searched and moved > SEARCH_STEP_MM)
    metric = {"start": start_value, "search_mm": (F @ t).tolist(), "rigid": rigid_value,
              "affine": value, "refinement_moved_mm": moved, "refinement_kept": kept}
    return (affine if kept else start), metric


def _centre(mask_image) -> list[float]:
    """The physical centroid of a mask image (LPS mm)."""
    s = sitk()
    stats = s.LabelShapeStatisticsImageFilter()
    stats.Execute(s.Cast(mask_image, s.sitkUInt8))
    return list(stats.GetCentroid(1))


def _compose(outer, inner):
    """One AffineTransform for x -> outer(inner(x)) (both affine or rigid)."""
    s = sitk()

    def parts(tx):
        A = np.asarray(tx.GetMatrix(), float).reshape(3, 3)
        c = np.asarray(tx.GetCenter(), float)
        return A, np.asarray(tx.GetTranslation(), float) + c - A @ c

    A1, b1 = parts(outer)
    A2, b2 = parts(inner)
    out = s.AffineTransform(3)
    out.SetMatrix((A1 @ A2).ravel().tolist())
    out.SetTranslation((A1 @ b2 + b1).tolist())
    return out


# --- the template in the subject's contrast ------------------------------------------------------

def tissue_classes(template_labels: Volume) -> np.ndarray:
    """The template split into tissues whose signal the subject's scan tells (int8 on the
    template grid): 1-6 the OAI structures; 11, 13, 15 the outer `CORTEX_MM` of each bone
    (cortex, dark in fat-suppressed and DESS scans); 20 background within `FLUID_MM` of
    cartilage (joint fluid); 0 other background."""
    from .surface import crop_box

    labels = np.asarray(template_labels.data).astype(np.int8)
    spacing = template_labels.spacing
    out = labels.copy()
    reach = int(np.ceil(max(CORTEX_MM, FLUID_MM) / spacing.min())) + 1
    for code in BONES:
        bone = labels == code
        if not bone.any():
            continue
        box = crop_box(bone, margin=reach)
        depth = ndimage.distance_transform_edt(bone[box], sampling=spacing)
        out[box][bone[box] & (depth <= CORTEX_MM)] = 10 + code
    cartilage = np.isin(labels, list(BONES.values()))
    if cartilage.any():
        box = crop_box(cartilage, margin=reach)
        near = ndimage.distance_transform_edt(~cartilage[box], sampling=spacing) <= FLUID_MM
        out[box][near & (labels[box] == 0)] = 20
    return out


def rerender(template: Volume, classes: np.ndarray, subject: np.ndarray,
             carried: np.ndarray) -> Volume:
    """The template with each tissue's signal read off the subject (docs/mri.md).

    ``carried`` holds the tissue classes (`tissue_classes`) carried by the affine map onto
    the subject's voxels ``subject`` (same shape; -1 where no class lands). A class's signal
    is the intensity most over-represented under it (the peak of h_c^2 / h, h the subject's
    histogram there and h_c the class's): a thin class misplaced by a voxel or two still peaks
    at its own signal, where its median would not. The plain background keeps the template's
    texture, its intensities mapped onto the subject's background by matching quantiles. A
    class the subject's field of view misses gets the subject's median.
    """
    S = np.asarray(subject, np.float32)
    T = np.asarray(template.data, np.float32)
    inside = S[carried >= 0]
    if inside.size == 0:
        raise SkelError("the template lands outside the subject's field of view",
                        field="SUBJECT")
    lo, hi = np.percentile(inside, [0.5, 99.5])
    edges = np.linspace(lo, max(hi, lo + 1e-6), HISTOGRAM_BINS + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    h_all = ndimage.gaussian_filter1d(np.histogram(inside, edges)[0].astype(float), 1.0)
    signal = np.full(int(classes.max()) + 1, np.median(inside), np.float32)    # class -> value
    for c in np.unique(classes[classes > 0]):
        under = S[carried == c]
        if under.size >= 20:
            h_c = ndimage.gaussian_filter1d(np.histogram(under, edges)[0].astype(float), 1.0)
            signal[c] = centres[int(np.argmax(h_c ** 2 / (h_all + 1e-9)))]
    out = signal[classes]
    background = classes == 0
    under = S[carried == 0]
    if under.size >= 20 and background.any():
        q = np.linspace(0, 100, 101)
        out[background] = np.interp(T[background], np.percentile(T[background], q),
                                    np.percentile(under, q))
    else:
        out[background] = np.median(inside)
    return Volume(out, template.affine)


# --- the deformable step -------------------------------------------------------------------------

def _crop_reference(subject: Volume, corners_mm: np.ndarray, mm: float):
    """An isotropic ITK grid of ``mm``, axis-aligned with the subject's grid, over the box of
    world points ``corners_mm`` (N, 3) clipped to the subject's field of view; None if the box
    misses it."""
    s = sitk()
    ijk = subject.index(corners_mm)
    lo = np.maximum(np.floor(ijk.min(axis=0)), 0)
    hi = np.minimum(np.ceil(ijk.max(axis=0)), np.array(subject.shape) - 1)
    if np.any(hi <= lo):
        return None
    A = np.asarray(subject.affine, float)
    spacing = subject.spacing
    size = [int(max(2, np.ceil((h - l) * sp / mm) + 1)) for l, h, sp in zip(lo, hi, spacing)]
    origin_ras = A[:3, :3] @ lo + A[:3, 3]
    image = s.Image(size, s.sitkFloat32)
    image.SetSpacing([mm] * 3)
    image.SetOrigin((F @ origin_ras).tolist())
    image.SetDirection((F @ (A[:3, :3] / spacing)).ravel().tolist())
    return image


def _standardise(image, ref):
    """``image`` in units of the robust spread of ``ref`` (median 0, 1.4826 MAD = 1)."""
    s = sitk()
    a = s.GetArrayViewFromImage(ref)
    med = float(np.median(a))
    mad = float(np.median(np.abs(a - med))) * 1.4826 or 1.0
    return s.Cast((s.Cast(image, s.sitkFloat32) - med) / mad, s.sitkFloat32)


def _demons(fixed_image, moving_image, reference, *, levels_mm=DEMONS_MM,
            iterations=DEMONS_ITERATIONS, sigma_mm=DEMONS_SIGMA_MM):
    """Diffeomorphic demons (symmetric forces; Vercauteren et al. 2009), coarse to fine: the
    levels but the last on isotropic grids of ``levels_mm`` over ``reference``'s box, the last
    on ``reference`` itself. The displacement field image (LPS mm) on ``reference``'s grid, and
    the RMS residual before and after (intensities standardised by the fixed image's)."""
    s = sitk()
    field_image = None
    residual = {}
    for level, (mm, n) in enumerate(zip(levels_mm, iterations)):
        grid = reference if level == len(levels_mm) - 1 else _regrid(reference, mm)
        f = s.Resample(fixed_image, grid, s.Transform(), s.sitkLinear, 0.0, s.sitkFloat32)
        m = s.Resample(moving_image, grid, s.Transform(), s.sitkLinear, 0.0, s.sitkFloat32)
        f, m = _standardise(f, f), _standardise(m, f)
        if level == len(levels_mm) - 1:                   # both residuals on the finest grid
            residual["before"] = _rms(f, m)
        demons = s.DiffeomorphicDemonsRegistrationFilter()
        demons.SetNumberOfIterations(int(n))
        demons.SetSmoothDisplacementField(True)
        demons.SetStandardDeviations(float(sigma_mm))       # mm: the filter uses image spacing
        demons.SetUseGradientType(demons.Symmetric)
        demons.SetMaximumUpdateStepLength(0.5)               # voxels, ITK's default
        if field_image is None:
            field_image = demons.Execute(f, m)
        else:
            init = s.Resample(field_image, grid, s.Transform(), s.sitkLinear, 0.0,
                              s.sitkVectorFloat64)
            field_image = demons.Execute(f, m, init)
    warped = s.Resample(m, f, s.DisplacementFieldTransform(s.Image(field_image)),
                        s.sitkLinear, 0.0, s.sitkFloat32, True)    # nearest value beyond the grid
    residual["after"] = _rms(f, warped)
    return field_image, residual


def _rms(a, b) -> float:
    s = sitk()
    return float(np.sqrt(np.mean((s.GetArrayViewFromImage(a).astype(float)
                                  - s.GetArrayViewFromImage(b)) ** 2)))


def register_deformable(moving_on_fixed: Volume, fixed: Volume, *, levels_mm=DEMONS_MM,
                        iterations=DEMONS_ITERATIONS, sigma_mm=DEMONS_SIGMA_MM) -> Deformation:
    """The demons field of ``moving_on_fixed`` (already on the fixed grid, same contrast)
    onto ``fixed``, as a `Deformation` on the fixed grid (the last level is that grid)."""
    from .elastic import jacobian_determinant

    if moving_on_fixed.shape != fixed.shape or not np.allclose(moving_on_fixed.affine,
                                                               fixed.affine, atol=1e-4):
        raise SkelError("expected the moving image on the fixed image's grid",
                        field="moving_on_fixed")
    if len(levels_mm) != len(iterations) or not levels_mm:
        raise SkelError(f"expected one iteration count per level, got {len(iterations)} for "
                        f"{len(levels_mm)} levels", field="iterations")
    if not sigma_mm > 0:
        raise SkelError(f"expected a positive sigma (mm), got {sigma_mm}", field="sigma_mm")
    f, m = to_image(fixed, np.float32), to_image(moving_on_fixed, np.float32)
    field_image, residual = _demons(f, m, f, levels_mm=levels_mm, iterations=iterations,
                                    sigma_mm=sigma_mm)
    return _with_stats(_deformation(field_image), residual, levels_mm, iterations,
                       jacobian_determinant)


def _with_stats(deformation, residual, levels_mm, iterations, jacobian_determinant):
    det = jacobian_determinant(deformation)
    last = np.linalg.norm(deformation.affine[:3, :3], axis=0)      # the last level's grid
    return Deformation(deformation.displacement_mm, deformation.affine,
                       level_spacing_mm=tuple((float(mm),) * 3 for mm in levels_mm[:-1])
                       + (tuple(float(h) for h in last),),
                       iterations=tuple(int(n) for n in iterations),
                       residual_before=residual["before"], residual_after=residual["after"],
                       min_jacobian=float(det.min()), folded_fraction=float(np.mean(det <= 0)))


def _regrid(reference, mm: float):
    s = sitk()
    size = [int(max(2, round(n * h / mm))) for n, h in zip(reference.GetSize(),
                                                           reference.GetSpacing())]
    image = s.Image(size, s.sitkFloat32)
    image.SetSpacing([mm] * 3)
    image.SetOrigin(reference.GetOrigin())
    image.SetDirection(reference.GetDirection())
    return image


def _deformation(field_image) -> Deformation:
    """The demons field (LPS, subject point x -> template point x + D(x)) as a Skel
    Deformation (RAS, d = -D) on the field's grid."""
    from ..io.itk import image_affine

    s = sitk()
    D = s.GetArrayFromImage(field_image).transpose(2, 1, 0, 3)         # [i, j, k, xyz] LPS
    d = -(D @ F)                                                        # RAS, d = -D
    return Deformation(d.astype(np.float32), image_affine(field_image))


# --- all of it -----------------------------------------------------------------------------------

def register_knee(template: Volume, template_labels: Volume, subject: Volume, *,
                  progress: Callable[[str], None] | None = None) -> KneeRegistration:
    """The template's bones carried into the subject (docs/mri.md, "Registration").

    Parameters
    ----------
    template, template_labels : Volume
        The template's scan and its labels (OAI codes, same grid); any contrast.
    subject : Volume
        The subject's scan.
    progress : callable, optional
        ``progress(step)`` at each step.
    """
    from .elastic import jacobian_determinant

    s = sitk()
    s.ProcessObject.SetGlobalDefaultNumberOfThreads(max(1, usable_cores()))
    seconds = {}
    clock = time.perf_counter()

    def tick(name):
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = now - clock
        clock = now
        if progress is not None:
            progress(name)

    fixed = _working(to_image(subject, np.float32), AFFINE_MM)
    moving = _working(to_image(template, np.float32), AFFINE_MM)
    labels = to_image(template_labels, np.uint8)
    tick("working grids")
    with _threads(METRIC_THREADS):
        whole, metric = _whole_knee(fixed, moving)
    T_subject_template = np.linalg.inv(_ras(whole))
    tick("whole knee")
    classes = tissue_classes(template_labels)
    classes_image = to_image(Volume((classes + 1).astype(np.uint8), template.affine))
    subject_image = to_image(subject, np.float32)
    bones = {}
    for code in BONES:
        with _threads(METRIC_THREADS):
            affine, bone_metric = _bone_affine(fixed, moving, labels, whole, code)
        T_bone = np.linalg.inv(_ras(affine))
        tick(f"bone {code} affine")
        # the bone's box in the subject: its template bone and cartilage's box, grown, carried
        mine = np.argwhere(np.isin(np.asarray(template_labels.data), (code, BONES[code])))
        lo, hi = template_labels.world(mine).min(0), template_labels.world(mine).max(0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        corners = corners + BONE_BOX_MM * np.sign(corners - 0.5 * (lo + hi))
        corners = corners @ T_bone[:3, :3].T + T_bone[:3, 3]
        reference = _crop_reference(subject, corners, DEMONS_MM[-1])
        if reference is None:
            raise SkelError(f"the registered template puts its {_NAMES[code]} outside the "
                            "subject's field of view", field="SUBJECT")
        fixed_box = s.Resample(subject_image, reference, s.Transform(), s.sitkLinear, 0.0,
                               s.sitkFloat32)
        carried = _array(s.Resample(classes_image, reference, affine, s.sitkNearestNeighbor,
                                    0, s.sitkUInt8)).astype(np.int16) - 1
        local = rerender(template, classes, _array(fixed_box), carried)
        moving_box = s.Resample(to_image(local, np.float32), reference, affine,
                                s.sitkLinear, 0.0, s.sitkFloat32)
        field_image, residual = _demons(fixed_box, moving_box, reference)
        deformation = _with_stats(_deformation(field_image), residual, DEMONS_MM,
                                  DEMONS_ITERATIONS, jacobian_determinant)
        transform = s.CompositeTransform([affine, s.DisplacementFieldTransform(field_image)])
        bone_metric.update(residual_before=residual["before"], residual_after=residual["after"],
                           min_jacobian=deformation.min_jacobian,
                           folded_fraction=deformation.folded_fraction)
        bones[code] = BoneRegistration(code, T_bone, deformation, transform, bone_metric)
        tick(f"bone {code} deformable")
    return KneeRegistration(T_subject_template, bones, metric, seconds)


BONE_NAMES = _NAMES = {1: "femur", 3: "tibia", 5: "patella"}


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    return value



@contextmanager
def _threads(n: int):
    """SimpleITK's default thread count set to ``n`` within the block."""
    s = sitk()
    before = s.ProcessObject.GetGlobalDefaultNumberOfThreads()
    s.ProcessObject.SetGlobalDefaultNumberOfThreads(n)
    try:
        yield
    finally:
        s.ProcessObject.SetGlobalDefaultNumberOfThreads(before)


__all__ = ["register_knee", "register_deformable", "KneeRegistration", "BoneRegistration",
           "rerender",
           "tissue_classes", "BONES", "BONE_NAMES"]
