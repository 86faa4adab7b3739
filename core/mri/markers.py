"""Gadolinium skin markers in an MRI: centres in world mm with sub-voxel accuracy.

The markers (small spheres of Gd-DTPA doped water, far brighter than any tissue in a T1-weighted
scan) are found in three steps: candidates at the local maxima of one difference of Gaussians
(sigmas in mm, per axis); each validated on a window of 1.5 diameters (its half-level region
must not touch the window, be of a diameter in ``diameter_mm`` (`skimage.measure.regionprops`
with the voxel spacing) and of a contrast above the noise); over the region grown by one voxel,
round by its intensity-weighted principal second moments in mm, and its centre their
intensity-weighted centroid. Output
order: superior first (world z descending), ties by x then y. The steps, and why one DoG rather
than `skimage.feature.blob_dog`: docs/mri.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi
from skimage.measure import regionprops
from skimage.transform import downscale_local_mean

from ..errors import SkelError
from ..types import Volume

MIN_ROUNDNESS = 0.5      # smallest / largest principal second moment of a marker's region
MIN_CONTRAST_SIGMA = 6.0  # marker contrast over the image noise
MAX_CANDIDATES = 400


@dataclass(frozen=True, eq=False)
class MarkerDetection:
    """Markers found in a volume.

    Attributes
    ----------
    centres_mm : ndarray of shape (N, 3)
        World (RAS) centres in mm, superior first.
    radius_mm : ndarray of shape (N,)
        Equivalent-sphere radius of each marker's half-level region, mm.
    contrast : ndarray of shape (N,)
        Peak minus local background, in the volume's intensity units.
    noise_sigma : float
        The noise level estimated from the volume (same units).
    """

    centres_mm: np.ndarray
    radius_mm: np.ndarray
    contrast: np.ndarray
    noise_sigma: float


def _noise_sigma(data: np.ndarray) -> float:
    """Gaussian-equivalent noise sigma: 1.4826 MAD of the differences of neighbours along the
    first axis, over sqrt(2) (robust to edges, which are a small fraction of voxels)."""
    d = np.diff(data[:, :, :: max(1, data.shape[2] // 32)], axis=0).ravel()
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))


def _candidates(data, spacing, r_min, r_max):
    """Local maxima of the DoG, strongest first: (voxel indices (C, 3), smoothed image).

    The DoG is computed on blocks of about half the smallest marker radius (a 4 mm marker is
    still four blocks across), which on sub-millimetre scans saves most of the filtering; the
    candidates go back to the full grid, where every check and the centroid are made."""
    block = np.maximum(1, np.floor(0.5 * r_min / spacing).astype(int))
    coarse = downscale_local_mean(data, tuple(block)) if np.any(block > 1) else data
    step = spacing * block
    fine = ndi.gaussian_filter(coarse, r_min / np.sqrt(3.0) / step, mode="nearest")
    dog = fine - ndi.gaussian_filter(coarse, 1.6 * r_max / step, mode="nearest")
    size = np.maximum(3, 2 * np.round(r_min / step).astype(int) + 1)
    peaks = (dog == ndi.maximum_filter(dog, size=size, mode="nearest")) & (dog > 0)
    idx = np.argwhere(peaks)
    order = np.argsort(-dog[peaks], kind="stable")[:MAX_CANDIDATES]
    idx = np.minimum(idx[order] * block + (block - 1) // 2, np.array(data.shape) - 1)
    light = ndi.gaussian_filter(data, 0.5 * np.ones(3), mode="nearest")
    return idx, light


def _validate(data, light, affine, spacing, peak_ijk, d_range, noise):
    """The checks of step 2 and the centroid of step 3 for one candidate, or None."""
    half = np.ceil(0.75 * d_range[1] / spacing).astype(int) + 1
    lo = np.maximum(peak_ijk - half, 0)
    hi = np.minimum(peak_ijk + half + 1, data.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    win, win_light = data[box], light[box]
    background = float(np.percentile(win, 20))
    peak = float(light[tuple(peak_ijk)])
    contrast = peak - background
    if contrast < MIN_CONTRAST_SIGMA * noise:
        return None
    regions, _ = ndi.label(win_light > background + 0.5 * contrast)
    label = regions[tuple(peak_ijk - lo)]
    if label == 0:
        return None
    region = regions == label
    props = regionprops(region.astype(np.uint8), spacing=spacing)[0]
    bbox = np.array(props.bbox)
    if (bbox[:3] == 0).any() or (bbox[3:] == np.array(win.shape)).any():
        return None  # touches the window: larger than a marker or part of a bigger structure
    voxel_mm3 = abs(np.linalg.det(affine[:3, :3]))
    diameter = (6.0 * props.num_pixels * voxel_mm3 / np.pi) ** (1.0 / 3.0)
    if not (d_range[0] <= diameter <= d_range[1]):
        return None
    grown = ndi.binary_dilation(region)
    weight = np.clip(win - background, 0.0, contrast).astype(float) * grown
    # roundness from the intensity-weighted second moments in world mm: with partial volume
    # they see a sphere cut by two or three coarse slices as round (its half-level region alone
    # is then as thin as the slices), and a sheet or a rod as flat or long
    index = np.argwhere(grown)
    w = weight[grown]
    if w.sum() <= 0:
        return None
    xyz = index @ affine[:3, :3].T
    mean = np.average(xyz, axis=0, weights=w)
    cov = ((xyz - mean) * w[:, None]).T @ (xyz - mean) / w.sum()
    moments = np.linalg.eigvalsh(cov)
    if moments[0] < MIN_ROUNDNESS * moments[-1]:
        return None
    ijk = mean @ np.linalg.inv(affine[:3, :3]).T + lo
    centre = affine[:3, :3] @ ijk + affine[:3, 3]
    return centre, diameter / 2.0, contrast


def _check(volume, n, diameter_mm):
    if not isinstance(volume, Volume):
        raise SkelError(f"expected a skel.types.Volume, got {type(volume).__name__}",
                        field="volume")
    if min(volume.shape) < 3:
        raise SkelError(f"expected a 3D volume of at least 3 voxels per axis, got {volume.shape}",
                        field="volume.data")
    try:
        d_lo, d_hi = (float(v) for v in diameter_mm)
    except (TypeError, ValueError):
        raise SkelError(f"expected (smallest, largest) diameters in mm, got {diameter_mm!r}",
                        field="diameter_mm") from None
    if not (0 < d_lo < d_hi):
        raise SkelError(f"expected 0 < smallest < largest diameter (mm), got {diameter_mm}",
                        field="diameter_mm")
    if n is not None and not (isinstance(n, (int, np.integer)) and n >= 1):
        raise SkelError(f"expected a marker count >= 1 or None, got {n!r}", field="n")
    return d_lo, d_hi


def detect_markers(volume: Volume, *, n: int | None = None,
                   diameter_mm: tuple[float, float] = (4.0, 15.0)) -> MarkerDetection:
    """Bright spherical markers of a diameter in ``diameter_mm`` (docs/mri.md).

    Parameters
    ----------
    volume : Volume
        A magnitude image; markers brighter than their surroundings.
    n : int, optional
        The number of markers expected: the ``n`` of highest contrast are kept, and fewer is an
        error. None keeps every marker found.
    diameter_mm : (float, float)
        Smallest and largest marker diameter in mm.

    Returns
    -------
    MarkerDetection
        Centres in world mm, radii, contrasts, superior first.

    Raises
    ------
    SkelError
        Bad arguments; no marker found; fewer than ``n`` found (the message gives their sizes).
    """
    d_range = _check(volume, n, diameter_mm)
    data = np.asarray(volume.data, dtype=np.float32)
    spacing = volume.spacing
    noise = max(_noise_sigma(data), 1e-6 * float(np.abs(data).max()), 1e-30)
    peaks, light = _candidates(data, spacing, d_range[0] / 2.0, d_range[1] / 2.0)
    found = []
    for peak in peaks:
        hit = _validate(data, light, volume.affine, spacing, peak, d_range, noise)
        if hit is not None and all(np.linalg.norm(hit[0] - f[0]) > d_range[0] / 2 for f in found):
            found.append(hit)
    if not found:
        raise SkelError(f"no bright spherical markers of diameter {d_range[0]:g}-{d_range[1]:g} mm"
                        f" found (contrast above {MIN_CONTRAST_SIGMA:g} x noise {noise:.3g})",
                        field="volume")
    found.sort(key=lambda f: -f[2])
    if n is not None:
        if len(found) < n:
            sizes = ", ".join(f"{2 * f[1]:.1f} mm" for f in found)
            raise SkelError(f"expected {n} markers of diameter {d_range[0]:g}-{d_range[1]:g} mm, "
                            f"found {len(found)} (diameters {sizes})", field="volume")
        found = found[:n]
    centres = np.array([f[0] for f in found])
    order = np.lexsort((centres[:, 1], centres[:, 0], -centres[:, 2]))
    return MarkerDetection(centres_mm=centres[order],
                           radius_mm=np.array([found[i][1] for i in order]),
                           contrast=np.array([found[i][2] for i in order]), noise_sigma=noise)


def find_markers(volume: Volume, *, n: int | None = None,
                 diameter_mm: tuple[float, float] = (4.0, 15.0)) -> np.ndarray:
    """World (RAS, mm) centres of the gadolinium markers, shape (N, 3), superior first (ties by
    x then y). The centres of `detect_markers`, which also gives radii and contrasts."""
    return detect_markers(volume, n=n, diameter_mm=diameter_mm).centres_mm


__all__ = ["MarkerDetection", "detect_markers", "find_markers"]
