"""Elastic registration of a template knee to a subject on real anatomy (OAI manual labels).

The OAI label maps (160x384x384, 0.7x0.365x0.365 mm) have no intensities, so each is turned into
a crude image here: a DESS-like intensity per tissue (cartilage bright, marrow intermediate, the
rest a soft background), blurred by a Gaussian point spread of 0.5 mm (about the in-plane voxel
size of the scan) and given Gaussian noise of 3% of the cartilage signal. The subject's contrast
differs from the template's (other tissue intensities), so the intensity normalisation is
exercised. The realistic semi-synthetic generator is a separate part of the project; this one is
only meant to make the label geometry visible to the registration.

Pre-alignment (the rigid surface registration is another part): centroid and principal axes of
the bone voxels (femur, tibia, patella, and bone lesions) in world mm; of the axis sign choices
with det +1 the one closest to the identity, because both scans are sagittal knee scans in the
same scanner frame.

Then diffeomorphic demons with the library defaults (4 levels, finest 1 mm, sigmas of one voxel:
reasoning in skel.mri.elastic, nothing chosen for these files), the template labels warped with
order 0, and Dice per label before and after. Two cases: another knee (9014797 -> 9099363,
baseline visits) and the same knee at another visit (9014797, 00m -> 72m).
"""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from common import report
from skel.io import read_volume
from skel.mri.elastic import jacobian_determinant, register_elastic, resample, warp_volume
from skel.types import Volume

DATA = Path(os.environ.get("SKEL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
            ) / "knee_labels_oai"
LABELS = {1: "femur", 2: "fem_cart", 3: "tibia", 4: "tib_cart", 5: "patella", 6: "pat_cart"}
BONES = (1, 3, 5, 7, 8, 9)  # 7-9 mark bone marrow lesions (inside bone) where present
N_CODES = 10
PSF_SIGMA_MM = 0.5
NOISE = 0.03
# Intensity of background, bone, cartilage (labels 0, bone, cartilage) for each scan.
CONTRAST = {"template": (0.25, 0.45, 0.90), "subject": (0.20, 0.50, 0.80)}


def _image(labels: Volume, contrast, seed: int) -> Volume:
    background, bone, cartilage = contrast
    lut = np.array([background, bone, cartilage, bone, cartilage, bone, cartilage, bone, bone,
                    bone], np.float32)
    image = lut[np.asarray(labels.data, np.intp)]
    image = ndimage.gaussian_filter(image, PSF_SIGMA_MM / labels.spacing)
    image += np.random.default_rng(seed).normal(scale=NOISE, size=image.shape).astype(np.float32)
    return Volume(image, labels.affine)


def _bone_frame(labels: Volume):
    """Centroid (3,) and principal axes (3, 3 columns, by decreasing variance) of the bones."""
    ijk = np.argwhere(np.isin(labels.data, BONES))
    xyz = labels.world(ijk)
    centre = xyz.mean(axis=0)
    w, axes = np.linalg.eigh(np.cov((xyz - centre).T))
    return centre, axes[:, ::-1]


def _prealign(template: Volume, subject: Volume) -> np.ndarray:
    """T_subject_template from the bones' centroids and principal axes."""
    c_t, E_t = _bone_frame(template)
    c_s, E_s = _bone_frame(subject)
    best = None
    for signs in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]):
        R = (E_s * signs) @ E_t.T
        if best is None or np.trace(R) > np.trace(best):
            best = R
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = best, c_s - best @ c_t
    return T


def _dice(a: np.ndarray, b: np.ndarray) -> dict:
    counts = np.bincount(a.astype(np.intp).ravel() * N_CODES + b.astype(np.intp).ravel(),
                         minlength=N_CODES ** 2).reshape(N_CODES, N_CODES)
    return {f"dice_{name}": float(2 * counts[k, k] / (counts[k].sum() + counts[:, k].sum()))
            for k, name in LABELS.items()}


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _case(name: str, template_file: str, subject_file: str) -> list[dict]:
    t_labels = read_volume(DATA / template_file)
    s_labels = read_volume(DATA / subject_file)
    t_image = _image(t_labels, CONTRAST["template"], seed=1)
    s_image = _image(s_labels, CONTRAST["subject"], seed=2)
    rows = [{"case": name, "stage": "scanner frame", **_dice(
        resample(t_labels, s_labels, order=0).data, s_labels.data)}]
    T = _prealign(t_labels, s_labels)
    moving = resample(t_image, s_image, T_fixed_moving=T)
    labels_on_fixed = resample(t_labels, s_labels, T_fixed_moving=T, order=0)
    rows.append({"case": name, "stage": "pre-aligned", **_dice(labels_on_fixed.data,
                                                               s_labels.data)})
    start = time.perf_counter()
    deformation = register_elastic(moving, s_image)
    seconds = time.perf_counter() - start
    start = time.perf_counter()
    warped = warp_volume(labels_on_fixed, deformation, order=0)
    warp_seconds = time.perf_counter() - start
    det = jacobian_determinant(deformation)
    rows.append({"case": name, "stage": "elastic", **_dice(warped.data, s_labels.data)})
    for row in rows:
        row.update({"register_s": float("nan"), "warp_labels_s": float("nan"),
                    "folded_fraction": float("nan"), "min_det": float("nan"),
                    "residual": float("nan"), "peak_mb": float("nan")})
    rows[-1].update({"register_s": seconds, "warp_labels_s": warp_seconds,
                     "folded_fraction": float(np.mean(det <= 0)), "min_det": float(det.min()),
                     "residual": f"{deformation.residual_before:.3f}->"
                                 f"{deformation.residual_after:.3f}",
                     "peak_mb": _peak_mb()})
    rows[-1]["iterations"] = "/".join(map(str, deformation.iterations))
    rows[-1]["finest_mm"] = "x".join(f"{s:.2f}" for s in deformation.level_spacing_mm[-1])
    for row in rows[:-1]:
        row["iterations"], row["finest_mm"] = "", ""
    return rows


def main() -> None:
    rows = _case("other knee", "9014797_00m_labels.nii.gz", "9099363_00m_labels.nii.gz")
    rows += _case("same knee, 72m", "9014797_00m_labels.nii.gz", "9014797_72m_labels.nii.gz")
    report("mri_elastic", "Demons registration of OAI knees (labels -> crude images), Dice per "
           "label", rows, psf_sigma_mm=PSF_SIGMA_MM, noise=NOISE, contrast=CONTRAST)


if __name__ == "__main__":
    main()
