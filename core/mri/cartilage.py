"""Cartilage: the outer surface by a Gaussian prior on the edge along each normal (section 2.1).

The model (the paper's "Gaussian probability distribution function" and modified Canny step)
-------------------------------------------------------------------------------------------
The template's inner cartilage surface (the bone-cartilage interface) and its outward normals are
carried into the subject by the registration. Along the ray ``p(s) = x_i + s n_i`` of each inner
point, ``0 <= s <= s_max``, the edge strength is the directional derivative of the subject's
Gaussian-smoothed image, ``e(s) = |grad I(p(s)) . n_i|`` (or only its falling or rising part).
Only local maxima of e along the ray count (non-maximum suppression, Canny's step in 1D). Each is
weighted by the prior that the outer surface lies where the template's did::

    w(s) = exp(-(s - t_i)^2 / (2 sigma_i^2)),    sigma_i = t_i / 3,

with t_i the template's thickness at that point, and the outer surface is at the maximum of
``w(s) e(s)`` over the suppressed maxima. A ray without any maximum (no edge, e.g. cartilage in
contact with cartilage and no contrast between) keeps the prior thickness and is flagged.
Positions along the ray are refined to sub-sample precision by a parabola through the maximum
and its neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import SkelError
from ..types import Volume
from .segment import gaussian_derivatives

#: Gaussian derivative scale, in voxels of the finest axis.
EDGE_SIGMA_VOX = 1.0
POLARITIES = ("both", "falling", "rising")


@dataclass(frozen=True)
class OuterSurface:
    """Result of `find_outer_surface`.

    Attributes
    ----------
    outer_mm : ndarray (N, 3)
        Outer cartilage surface points, world mm.
    thickness_mm : ndarray (N,)
        Distance from the inner point along its normal, mm.
    edge : ndarray (N,)
        Edge strength at the chosen point, intensity per mm (0 where no edge was found).
    found : ndarray of bool (N,)
        Whether an edge was found (else the prior thickness is kept).
    """

    outer_mm: np.ndarray
    thickness_mm: np.ndarray
    edge: np.ndarray
    found: np.ndarray


def _gradient_along_rays(volume: Volume, rays_mm: np.ndarray, sigma_vox: float) -> np.ndarray:
    """The image gradient (intensity per mm, world axes) at points (M, 3), by cubic-spline
    interpolation of the Gaussian derivatives (linear interpolation would lock edge maxima to
    voxel centres), computed on the points' bounding box only."""
    index = volume.index(rays_mm)
    margin = int(np.ceil(4 * sigma_vox)) + 3                          # the filters' reach
    lo = np.maximum(np.floor(index.min(axis=0)).astype(int) - margin, 0)
    hi = np.minimum(np.ceil(index.max(axis=0)).astype(int) + margin + 1, volume.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    spacing = volume.spacing
    fields = gaussian_derivatives(np.asarray(volume.data)[box], spacing,
                                  sigma_vox * spacing.min() / spacing)   # isotropic in mm
    local = np.stack([ndimage.map_coordinates(f, (index - lo).T, order=3, mode="nearest")
                      for f in fields], axis=-1)                     # d/di, d/dj, d/dk per mm
    # index-axis derivatives per mm -> world axes: the affine's unit column directions
    axes = np.asarray(volume.affine, float)[:3, :3] / spacing
    return local @ axes.T


def _check(inner_mm, normals, prior_mm):
    inner = np.asarray(inner_mm, float)
    normals = np.asarray(normals, float)
    if inner.ndim != 2 or inner.shape[1] != 3 or normals.shape != inner.shape:
        raise SkelError(f"expected inner points and normals of shape (N, 3), got "
                        f"{inner.shape} and {normals.shape}", field="inner_mm")
    prior = np.broadcast_to(np.asarray(prior_mm, float), inner.shape[:1]).copy()
    if not (np.isfinite(inner).all() and np.isfinite(normals).all()):
        raise SkelError("expected finite inner points and normals", field="inner_mm")
    length = np.linalg.norm(normals, axis=1)
    if np.any(np.abs(length - 1) > 1e-3):
        raise SkelError("expected unit normals", field="normals")
    if not (np.isfinite(prior).all() and np.all(prior > 0)):
        raise SkelError("expected positive prior thickness (template thickness, mm)",
                        field="prior_mm")
    return inner, normals / length[:, None], prior


def find_outer_surface(volume: Volume, inner_mm, normals, prior_mm, *, max_mm=None,
                       polarity: str = "both", sigma_vox: float = EDGE_SIGMA_VOX) -> OuterSurface:
    """The outer cartilage surface along the normals of the inner one (module notes).

    Parameters
    ----------
    volume : Volume
        The subject's scan.
    inner_mm, normals : ndarray (N, 3)
        Inner cartilage surface points (world mm) and outward unit normals, in the subject.
    prior_mm : float or ndarray (N,)
        The template's thickness at each point, mm (mean and 3 sd of the prior).
    max_mm : float, optional
        Ray length; default twice the largest prior thickness.
    polarity : {"both", "falling", "rising"}
        Which edges count: any, intensity falling outward (bright cartilage into dark, as in
        fat-suppressed SPGR), or rising (into brighter fluid).
    sigma_vox : float
        Gaussian derivative scale in voxels of the finest axis.
    """
    if polarity not in POLARITIES:
        raise SkelError(f"expected one of {POLARITIES}, got {polarity!r}", field="polarity")
    inner, normals, prior = _check(inner_mm, normals, prior_mm)
    step = 0.25 * float(volume.spacing.min())
    length = 2.0 * float(prior.max()) if max_mm is None else float(max_mm)
    s = np.arange(0.0, length + step / 2, step)                      # (S,)
    rays = inner[:, None, :] + s[None, :, None] * normals[:, None, :]  # (N, S, 3)
    gradient = _gradient_along_rays(volume, rays.reshape(-1, 3), sigma_vox)
    along = np.einsum("nsa,na->ns", gradient.reshape(rays.shape), normals)
    edge = {"both": np.abs(along), "falling": np.maximum(-along, 0.0),
            "rising": np.maximum(along, 0.0)}[polarity]
    # non-maximum suppression along the ray (ends excluded)
    peak = np.zeros_like(edge, bool)
    peak[:, 1:-1] = (edge[:, 1:-1] > edge[:, :-2]) & (edge[:, 1:-1] >= edge[:, 2:]) \
        & (edge[:, 1:-1] > 0)
    sigma = prior / 3.0
    weight = np.exp(-0.5 * ((s[None, :] - prior[:, None]) / sigma[:, None]) ** 2)
    score = np.where(peak, weight * edge, 0.0)
    best = np.argmax(score, axis=1)
    rows = np.arange(len(best))
    found = score[rows, best] > 0
    # sub-sample position: a parabola through the peak and its neighbours
    lo, mid, hi = (edge[rows, np.clip(best + d, 0, len(s) - 1)] for d in (-1, 0, 1))
    curvature = lo - 2 * mid + hi
    safe = np.where(curvature < 0, curvature, -1.0)
    shift = np.where(found & (curvature < 0), 0.5 * (lo - hi) / safe, 0.0)
    thickness = np.where(found, s[best] + np.clip(shift, -0.5, 0.5) * step, prior)
    return OuterSurface(outer_mm=inner + thickness[:, None] * normals, thickness_mm=thickness,
                        edge=np.where(found, edge[rows, best], 0.0), found=found)


def shell_mask(grid: Volume, inner_mm, normals, thickness_mm, *, outside=None) -> np.ndarray:
    """Voxels of the cartilage shell: within the normal extent of the nearest inner point.

    A voxel centre x belongs when its nearest inner point i has ``0 < (x - x_i) . n_i <= t_i``
    and x lies within one voxel (the largest side) of the normal line through x_i, so that the
    shell ends where the inner surface ends instead of spilling sideways from its border;
    ``outside`` (e.g. not bone) restricts it.
    """
    inner, normals, thickness = _check(inner_mm, normals, thickness_mm)
    spacing = grid.spacing
    reach = float(thickness.max()) + float(spacing.max())
    # candidate voxels: the inner points' bounding box grown by the reach
    index = grid.index(inner)
    pad = np.ceil(reach / spacing).astype(int) + 1
    lo = np.maximum(np.floor(index.min(axis=0)).astype(int) - pad, 0)
    hi = np.minimum(np.ceil(index.max(axis=0)).astype(int) + pad + 1, grid.shape)
    # only voxels within the reach of an inner point (a distance transform of the voxels that
    # hold one) go to the k-d tree
    seeded = np.zeros(tuple(hi - lo), bool)
    cell = np.clip(np.rint(index).astype(int) - lo, 0, hi - lo - 1)
    seeded[tuple(cell.T)] = True
    close = ndimage.distance_transform_edt(~seeded, sampling=spacing) \
        <= reach + float(spacing.max())
    voxels = np.argwhere(close) + lo
    centres = grid.world(voxels)
    distance, nearest = cKDTree(inner).query(centres, distance_upper_bound=reach)
    near = np.isfinite(distance)
    offset = centres[near] - inner[nearest[near]]
    along = np.einsum("ij,ij->i", offset, normals[nearest[near]])
    lateral = np.linalg.norm(offset - along[:, None] * normals[nearest[near]], axis=1)
    keep = np.zeros(len(centres), bool)
    keep[np.flatnonzero(near)] = (along > 0) & (along <= thickness[nearest[near]]) \
        & (lateral <= float(spacing.max()))
    mask = np.zeros(grid.shape, bool)
    mask[tuple(voxels[keep].T)] = True
    if outside is not None:
        mask &= np.asarray(outside, bool)
    return mask


def thickness_summary(thickness_mm) -> dict:
    """Mean, SD and percentiles (5, 25, 50, 75, 95) of a thickness map, mm."""
    t = np.asarray(thickness_mm, float)
    t = t[np.isfinite(t)]
    if t.size == 0:
        raise SkelError("expected at least one finite thickness", field="thickness_mm")
    p = np.percentile(t, [5, 25, 50, 75, 95])
    return {"mean_mm": float(t.mean()), "sd_mm": float(t.std(ddof=1)) if t.size > 1 else 0.0,
            **{f"p{q}_mm": float(v) for q, v in zip((5, 25, 50, 75, 95), p)}}


__all__ = ["find_outer_surface", "shell_mask", "thickness_summary", "OuterSurface", "POLARITIES"]
