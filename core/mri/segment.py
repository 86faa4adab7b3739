"""Bone segmentation by seeded region growing (paper section 2.1).

From seed voxels inside a bone's marrow, the region takes the connected voxels whose intensity
lies in the seeds' robust window (median +- tolerance * 1.4826 MAD, sigma-clipped) and, with a
gradient stop, whose edge strength is below it; holes are closed and filled, and the dark cortex
is optionally added. Only voxels inside ``within`` (e.g. a registered template's dilated bone)
are considered. The steps in full: docs/mri.md.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import SkelError
from ..types import Volume

#: Window half-width in seed standard deviations (2.5 sd admits 98.8% of Gaussian marrow).
TOLERANCE = 2.5
#: Seeds used for the window's statistics (a fixed stride through more).
SEED_SAMPLE = 20000
#: Rounds of sigma clipping of the seed intensities (seeds that fell into another tissue).
CLIP_ROUNDS = 10
#: Closing radius that fills vessels and noise holes, mm.
CLOSE_MM = 1.0


def dilate_mm(mask: np.ndarray, radius_mm: float, spacing) -> np.ndarray:
    """Dilation by a ball of ``radius_mm`` (exact Euclidean distance, linear in voxels).

    scipy's, not SimpleITK's faster Maurer transform: importing SimpleITK before ezc3d breaks
    ezc3d's C3D writer in that process (both are SWIG modules; docs/limitations.md)."""
    return ndimage.distance_transform_edt(~np.asarray(mask, bool), sampling=spacing) \
        <= radius_mm


def erode_mm(mask: np.ndarray, radius_mm: float, spacing) -> np.ndarray:
    """Erosion by a ball of ``radius_mm``: voxels farther than that from the outside."""
    return ndimage.distance_transform_edt(np.asarray(mask, bool), sampling=spacing) > radius_mm


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """The mask with every background component that does not touch the border filled (the
    result of `scipy.ndimage.binary_fill_holes`, by one labelling pass instead of iterated
    dilations)."""
    mask = np.asarray(mask, bool)
    background, _ = ndimage.label(~mask)
    border = np.unique(np.concatenate([np.ravel(background[0]), np.ravel(background[-1]),
                                       np.ravel(background[:, 0]), np.ravel(background[:, -1]),
                                       np.ravel(background[:, :, 0]),
                                       np.ravel(background[:, :, -1])]))
    return mask | ~np.isin(background, border[border > 0]) & (background > 0)


def gaussian_derivatives(data: np.ndarray, spacing, sigma_vox) -> list[np.ndarray]:
    """dI/di, dI/dj, dI/dk in intensity per mm, by Gaussian derivatives of ``sigma_vox``
    voxels (a scalar or one per axis)."""
    data = np.asarray(data, np.float32)
    out = []
    for axis, step in enumerate(spacing):
        order = [0, 0, 0]
        order[axis] = 1
        out.append(ndimage.gaussian_filter(data, sigma_vox, order=order) / step)
    return out


def gradient_magnitude(data: np.ndarray, spacing, sigma_vox: float = 1.0) -> np.ndarray:
    """|grad I| in intensity per mm, Gaussian derivatives of ``sigma_vox`` voxels per axis."""
    return np.sqrt(sum(d ** 2 for d in gaussian_derivatives(data, spacing, sigma_vox)))


def _seed_voxels(seeds, volume: Volume) -> np.ndarray:
    """Seeds as integer voxel indices (N, 3); world mm (N, 3) or a boolean mask."""
    seeds = np.asarray(seeds)
    if seeds.dtype == bool:
        if seeds.shape != volume.shape:
            raise SkelError(f"expected a seed mask of the volume's shape {volume.shape}, got "
                            f"{seeds.shape}", field="seeds")
        index = np.argwhere(seeds)
    else:
        if seeds.ndim != 2 or seeds.shape[1] != 3 or not np.isfinite(seeds).all():
            raise SkelError(f"expected finite seed points (N, 3) in world mm, got shape "
                            f"{seeds.shape}", field="seeds")
        index = np.rint(volume.index(seeds)).astype(int)
        outside = np.any((index < 0) | (index >= np.array(volume.shape)), axis=1)
        if outside.any():
            first = seeds[np.flatnonzero(outside)[0]]
            raise SkelError(f"{int(outside.sum())} of {len(seeds)} seeds lie outside the volume "
                            f"(e.g. {np.round(first, 1).tolist()} mm; the volume spans "
                            f"{_extent(volume)})", field="seeds")
    if len(index) == 0:
        raise SkelError("expected at least one seed", field="seeds")
    return index


def _extent(volume: Volume) -> str:
    corners = np.array(np.meshgrid(*[[0, n - 1] for n in volume.shape], indexing="ij"))
    world = volume.world(corners.reshape(3, -1).T)
    return " x ".join(f"[{lo:.1f}, {hi:.1f}]" for lo, hi in zip(world.min(0), world.max(0))) \
        + " mm"


def _window(data: np.ndarray, index: np.ndarray, tolerance: float) -> tuple[float, float]:
    """The intensity window from the seeds and their 26 neighbours (robust mean and sd)."""
    if len(index) > SEED_SAMPLE:               # the statistics need no more; a fixed stride
        index = index[::int(np.ceil(len(index) / SEED_SAMPLE))]
    offsets = np.array(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij")).reshape(3, -1).T
    near = (index[:, None, :] + offsets[None]).reshape(-1, 3)
    near = np.clip(near, 0, np.array(data.shape) - 1)
    values = data[tuple(near.T)].astype(float)
    keep = np.ones(values.shape, bool)
    for _ in range(CLIP_ROUNDS):
        centre = float(np.median(values[keep]))
        sd = 1.4826 * float(np.median(np.abs(values[keep] - centre)))
        if sd == 0.0:
            sd = float(np.std(values[keep]))
        if sd == 0.0:
            raise SkelError(f"the image is constant ({centre:g}) around the seeds; expected "
                            "marrow with noise and an edge", field="Volume.data")
        inside = np.abs(values - centre) <= tolerance * sd
        if np.array_equal(inside, keep) or inside.sum() < 10:
            break
        keep = inside
    return centre - tolerance * sd, centre + tolerance * sd


def grow_region(volume: Volume, seeds, *, tolerance: float = TOLERANCE,
                gradient_stop: float | None = None, use_gradient: bool = True,
                within: np.ndarray | None = None, close_mm: float = CLOSE_MM,
                cortex_mm: float = 0.0) -> np.ndarray:
    """The region grown from ``seeds`` (docs/mri.md), a boolean mask of the volume.

    Parameters
    ----------
    volume : Volume
        The scan.
    seeds : ndarray (N, 3) of world mm, or a boolean mask of the volume's shape
        Points inside the structure.
    tolerance : float
        Half-width of the intensity window in seed standard deviations.
    gradient_stop : float, optional
        Largest admitted gradient, intensity per mm; default the window width per mm.
    use_gradient : bool
        False grows on intensity alone.
    within : ndarray of bool, optional
        Voxels the region may occupy (default all).
    close_mm, cortex_mm : float
        Closing radius for hole filling, and how far to grow into darker voxels (the cortex).

    Returns
    -------
    ndarray of bool, the volume's shape.
    """
    if tolerance <= 0 or close_mm < 0 or cortex_mm < 0:
        raise SkelError(f"expected tolerance > 0, close_mm >= 0 and cortex_mm >= 0, got "
                        f"{tolerance}, {close_mm}, {cortex_mm}", field="grow_region")
    data = np.asarray(volume.data, np.float32)
    spacing = volume.spacing
    index = _seed_voxels(seeds, volume)
    low, high = _window(data, index, tolerance)
    admitted = (data >= low) & (data <= high)
    if use_gradient:
        stop = (high - low) if gradient_stop is None else float(gradient_stop)
        admitted &= gradient_magnitude(data, spacing) <= stop
    if within is not None:
        within = np.asarray(within, bool)
        if within.shape != data.shape:
            raise SkelError(f"expected a mask of shape {data.shape}, got {within.shape}",
                            field="within")
        admitted &= within
    components, _ = ndimage.label(admitted)
    # a seed on an edge moves to the nearest admitted voxel within one voxel
    near = ndimage.maximum_filter(components, size=3)
    ids = np.where(components[tuple(index.T)] > 0, components[tuple(index.T)],
                   near[tuple(index.T)])
    ids = np.unique(ids[ids > 0])
    if ids.size == 0:
        raise SkelError(f"no seed lies in an admitted voxel (window [{low:.4g}, {high:.4g}]); "
                        "expected seeds inside the structure", field="seeds")
    region = np.isin(components, ids)
    if use_gradient:
        # the Gaussian derivative reaches two voxels into each side of an edge: give back the
        # window's voxels within that reach of the region
        window = (data >= low) & (data <= high)
        if within is not None:
            window &= within
        region |= ndimage.binary_dilation(region, iterations=2) & window
    if close_mm > 0:
        # padded so that a region touching the border is not eroded from outside the grid
        pad = int(np.ceil(close_mm / spacing.min())) + 1
        closed = erode_mm(dilate_mm(np.pad(region, pad), close_mm, spacing), close_mm, spacing)
        region = closed[(slice(pad, -pad),) * 3]
    region = fill_holes(region)
    if cortex_mm > 0:
        shell = dilate_mm(region, cortex_mm, spacing)
        darker = data < low
        if within is not None:
            darker &= within
        region |= shell & darker
        region = fill_holes(region)
    return region


__all__ = ["grow_region", "fill_holes", "dilate_mm", "erode_mm", "gaussian_derivatives",
           "gradient_magnitude",
           "TOLERANCE", "CLOSE_MM"]
