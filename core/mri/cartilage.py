"""Cartilage: the template's interface carried into the subject, and the outer surface by a
Gaussian prior on the edge along each normal (paper section 2.1).

`interface` marches rays along the template bone's normals through its cartilage mask (where the
cartilage starts and ends); `carry_interface` takes those points through the registration, and
`onto_surface` onto the subject's bone vertices. `find_outer_surface` picks, along each normal,
the edge maximum (non-maximum suppressed directional derivative) weighted by a Gaussian about the
template's thickness; `shell_mask` labels the voxels between. The model: docs/mri.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import SkelError
from ..types import Mesh, Volume
from .elastic import warp_normals, warp_points
from .segment import dilate_mm, gaussian_derivatives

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
    """The outer cartilage surface along the normals of the inner one (docs/mri.md).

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
    close = dilate_mm(seeded, reach + float(spacing.max()), spacing)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    if outside is not None:                 # the rest would be dropped below: no query
        close &= np.asarray(outside, bool)[box]
    voxels = np.argwhere(close) + lo
    centres = grid.world(voxels)
    distance, nearest = cKDTree(inner).query(centres, distance_upper_bound=reach,
                                              workers=-1)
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


def interface(bone: Mesh, cartilage: np.ndarray, grid: Volume, max_mm: float = 8.0):
    """The bone vertices that carry cartilage, and its thickness along their normals (mm).

    Along each outward vertex normal the cartilage mask is sampled (nearest voxel, steps of a
    quarter of the finest voxel): a vertex is on the interface when cartilage starts within one
    voxel of it; the thickness is where it ends. Returns (points (N, 3), normals, thickness)."""
    step = 0.25 * float(grid.spacing.min())
    s = np.arange(0.0, max_mm, step)
    # only vertices with cartilage within two voxels can start a run within one voxel
    near = ndimage.binary_dilation(cartilage, iterations=2)
    candidate = ndimage.map_coordinates(near.astype(np.uint8), grid.index(bone.vertices).T,
                                        order=0, mode="constant").astype(bool)
    vertices, normals = bone.vertices[candidate], bone.normals[candidate]
    rays = vertices[:, None, :] + s[None, :, None] * normals[:, None, :]
    index = grid.index(rays.reshape(-1, 3))
    inside = ndimage.map_coordinates(cartilage.astype(np.uint8), index.T, order=0,
                                     mode="constant").reshape(rays.shape[:2]).astype(bool)
    start_limit = int(np.ceil(float(grid.spacing.max()) / step))
    starts = inside[:, :start_limit + 1].any(axis=1)
    first = np.argmax(inside, axis=1)
    # end of the first run of cartilage along the ray
    after = np.where(np.arange(len(s))[None, :] >= first[:, None], ~inside, False)
    end = np.where(after.any(axis=1), np.argmax(after, axis=1), len(s) - 1)
    thickness = s[end]
    # a ray that never leaves the cartilage (tangent to it) measures nothing
    keep = starts & (thickness > step) & after.any(axis=1)
    return vertices[keep], normals[keep], thickness[keep]


def carry_interface(points, normals, T, deformation):
    """Interface points and normals (N, 3) of the template into the subject: the pre-alignment
    ``T`` (4, 4, ``T_subject_template``), then the elastic ``deformation``."""
    moved = points @ T[:3, :3].T + T[:3, 3]
    turned = normals @ np.linalg.inv(T[:3, :3])          # normals go by the inverse transpose
    turned /= np.linalg.norm(turned, axis=1, keepdims=True)
    warped = warp_points(moved, deformation)
    return warped, warp_normals(moved, turned, deformation, warped_points_mm=warped)


def onto_surface(carried, carried_normals, bone: Mesh, prior, *, match_mm: float,
                 lateral_mm: float):
    """The subject's bone vertices under the carried interface: each vertex whose nearest
    carried point is within ``match_mm``, off its normal line by at most ``lateral_mm`` (the
    carried points' spacing, so the interface does not grow sideways) and with a normal within
    60 deg of its own takes that point's prior thickness (the subject's interface is then as
    dense as its own mesh, whatever the template's resolution). Returns the vertices, their
    normals and their prior thickness."""
    distance, nearest = cKDTree(carried).query(bone.vertices, distance_upper_bound=match_mm,
                                               workers=-1)
    hit = np.isfinite(distance)
    vertex, source = np.flatnonzero(hit), nearest[hit]
    offset = carried[source] - bone.vertices[vertex]
    along = np.einsum("ij,ij->i", offset, bone.normals[vertex])
    lateral = np.linalg.norm(offset - along[:, None] * bone.normals[vertex], axis=1)
    agree = (np.einsum("ij,ij->i", bone.normals[vertex], carried_normals[source]) > 0.5) \
        & (lateral <= lateral_mm)
    vertex, source = vertex[agree], source[agree]
    return bone.vertices[vertex], bone.normals[vertex], prior[source]


def thickness_summary(thickness_mm) -> dict:
    """Mean, SD and percentiles (5, 25, 50, 75, 95) of a thickness map, mm."""
    t = np.asarray(thickness_mm, float)
    t = t[np.isfinite(t)]
    if t.size == 0:
        raise SkelError("expected at least one finite thickness", field="thickness_mm")
    p = np.percentile(t, [5, 25, 50, 75, 95])
    return {"mean_mm": float(t.mean()), "sd_mm": float(t.std(ddof=1)) if t.size > 1 else 0.0,
            **{f"p{q}_mm": float(v) for q, v in zip((5, 25, 50, 75, 95), p)}}


__all__ = ["find_outer_surface", "shell_mask", "thickness_summary", "interface", "carry_interface",
           "onto_surface", "OuterSurface", "POLARITIES"]
