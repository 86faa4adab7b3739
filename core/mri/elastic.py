"""Elastic registration of a template scan to a subject scan (paper section 2.1).

Diffeomorphic demons with symmetric (ESM) forces (Vercauteren, Pennec, Perchant & Ayache,
NeuroImage 2009), coarse to fine over a Gaussian pyramid: a dense displacement field d(u), world
mm on the fixed grid, with ``M(u - d(u)) ~ S(u)`` for the moving (template) image M already
resampled onto the grid of the fixed (subject) image S (`resample`). Fluid and diffusion
regularisation are Gaussians whose sigmas are in mm, so anisotropic voxels are handled exactly.
The update, the composition and why demons rather than optical flow: docs/mri.md.
"""

from __future__ import annotations

import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy import ndimage

from ..errors import SkelError
from ..types import Volume

# Two grids are the same when their affines agree to this, mm (float32 NIfTI headers round
# a 100 mm offset to ~1e-5 mm).
GRID_ATOL_MM = 1e-4
# Demons step bound: sigma_x = 1 voxel of the level, so |update| <= 0.5 voxel (ITK's default
# MaximumUpdateStepLength), small enough for the first-order exponential and for linearisation.
SIGMA_X_VOXELS = 1.0
# A level stops early when its mean squared residual fell by less than this fraction over the
# last STALL_WINDOW iterations: further iterations only trade residual against smoothness.
STALL_FRACTION = 1e-3
STALL_WINDOW = 5
# Slices per block when warping or differentiating a full-resolution field (bounds memory).
BLOCK_SLICES = 16


@dataclass(frozen=True)
class Deformation:
    """A dense displacement field d(u) on the fixed (subject) grid, and how it was found.

    Parameters
    ----------
    displacement_mm : ndarray of shape (I, J, K, 3), float32
        d(u) in world mm (RAS) at each voxel centre u of the fixed grid: the template point that
        lands on u is u - d(u).
    affine : ndarray of shape (4, 4)
        The fixed grid's voxel -> world (mm) matrix.
    level_spacing_mm : tuple of (3,) tuples
        Voxel size along i, j, k of every pyramid level, coarse to fine, mm.
    iterations : tuple of int
        Iterations run at each level (coarse to fine); fewer than asked when a level stalled.
    residual_before, residual_after : float
        RMS of S - M(u - d(u)) on the finest level (in the mask), normalised intensities (the
        fixed image's robust standard deviation is 1), before and after registration.
    min_jacobian, folded_fraction : float
        Minimum of det(I - grad d) and the fraction of voxels where it is <= 0, on the finest
        working grid.
    """

    displacement_mm: np.ndarray
    affine: np.ndarray
    level_spacing_mm: tuple = ()
    iterations: tuple = ()
    residual_before: float = float("nan")
    residual_after: float = float("nan")
    min_jacobian: float = float("nan")
    folded_fraction: float = float("nan")

    def __post_init__(self):
        d = np.array(self.displacement_mm, dtype=np.float32, copy=True)
        if d.ndim != 4 or d.shape[-1] != 3 or 0 in d.shape:
            raise SkelError(f"expected shape (I, J, K, 3), got {d.shape}",
                            field="Deformation.displacement_mm")
        if not np.isfinite(d).all():
            raise SkelError("expected finite displacements (mm)",
                            field="Deformation.displacement_mm")
        d.flags.writeable = False
        affine = Volume(np.zeros((1, 1, 1)), self.affine).affine  # validated like a Volume's
        object.__setattr__(self, "displacement_mm", d)
        object.__setattr__(self, "affine", affine)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.displacement_mm.shape[:3]


# --- grids ---------------------------------------------------------------------------------------

def _same_grid(a_shape, a_affine, b_shape, b_affine) -> bool:
    return tuple(a_shape) == tuple(b_shape) and np.allclose(a_affine, b_affine, rtol=0,
                                                            atol=GRID_ATOL_MM)


def _grid_error(field: str, got: Volume, shape, affine, what: str) -> SkelError:
    return SkelError(f"expected {what} (shape {tuple(shape)}, affine rows "
                     f"{np.round(affine[:3], 4).tolist()}), got shape {got.shape} and affine rows "
                     f"{np.round(got.affine[:3], 4).tolist()}", field=field)


def _check_transform(T, field: str) -> np.ndarray:
    if T is None:
        return np.eye(4)
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]) \
            or abs(np.linalg.det(T[:3, :3])) < 1e-12:
        raise SkelError("expected an invertible 4x4 world-mm transform with last row [0, 0, 0, 1]"
                        f", got {np.array2string(T, precision=3)}", field=field)
    return T


def _float_dtype(dtype) -> type:
    return np.float32 if dtype == np.float32 else np.float64


def resample(moving: Volume, fixed_grid: Volume, *, T_fixed_moving=None, order: int = 1,
             cval: float = 0.0) -> Volume:
    """The moving image on the fixed grid, through a rigid or affine world transform.

    The output voxel at fixed index i samples the moving image at moving index
    ``A_moving^-1 T_fixed_moving^-1 A_fixed i``: a moving point p (world mm) lies at
    ``T_fixed_moving @ p`` in the fixed world.

    Parameters
    ----------
    moving : Volume
        The image to move (template).
    fixed_grid : Volume
        Supplies the output shape and affine (its data are not used).
    T_fixed_moving : ndarray of shape (4, 4), optional
        Moving world -> fixed world, mm; identity by default.
    order : int
        Spline order, 0 (nearest: labels, keeps the dtype) to 5; 1 is trilinear.
    cval : float
        Value outside the moving image.

    Returns
    -------
    Volume
        Shape and affine of ``fixed_grid``; dtype of ``moving`` for order 0, else float32 for a
        float32 input and float64 otherwise.
    """
    if order not in range(6):
        raise SkelError(f"expected a spline order 0..5, got {order!r}", field="order")
    T = _check_transform(T_fixed_moving, "T_fixed_moving")
    M = np.linalg.inv(moving.affine) @ np.linalg.inv(T) @ fixed_grid.affine
    data = moving.data.astype(np.uint8) if moving.data.dtype == bool else moving.data
    out_dtype = data.dtype if order == 0 else _float_dtype(data.dtype)
    out = ndimage.affine_transform(data, M[:3, :3], offset=M[:3, 3],
                                   output_shape=fixed_grid.shape, output=out_dtype, order=order,
                                   mode="constant", cval=cval)
    return Volume(out.astype(bool) if moving.data.dtype == bool else out, fixed_grid.affine)


# --- the pyramid ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Level:
    shape: tuple
    scale: np.ndarray    # (3,) fixed-grid voxels per level voxel along i, j, k
    affine: np.ndarray   # (4, 4) level voxel -> world mm

    @property
    def spacing(self) -> np.ndarray:
        return np.linalg.norm(self.affine[:3, :3], axis=0)


def _level(fixed: Volume, spacing_mm: float) -> _Level:
    """A grid over the same extent as ``fixed`` with voxels of ~spacing_mm (never finer)."""
    n = np.array(fixed.shape)
    native = fixed.spacing
    target = np.maximum(spacing_mm, native)
    shape = np.where(n > 1, np.maximum(np.rint((n - 1) * native / target), 1) + 1, 1).astype(int)
    scale = np.where(shape > 1, (n - 1) / np.maximum(shape - 1, 1), 1.0)
    return _Level(tuple(int(s) for s in shape), scale, fixed.affine @ np.diag([*scale, 1.0]))


def _zoom_to(data: np.ndarray, shape) -> np.ndarray:
    """Trilinear resampling to ``shape`` with corner voxel centres aligned (as every grid of the
    pyramid is built), float32."""
    if tuple(data.shape) == tuple(shape):
        return np.asarray(data, np.float32)
    out = ndimage.zoom(np.asarray(data, np.float32), np.divide(shape, data.shape), order=1,
                       mode="nearest", grid_mode=False, output=np.float32)
    return out


def _downsample(data: np.ndarray, shape) -> np.ndarray:
    """Anti-aliased (sigma = (s - 1) / 2 voxels for a reduction by s, as skimage's resize), then
    trilinear onto ``shape``."""
    data = np.asarray(data, dtype=np.float32)
    n = np.array(data.shape)
    s = np.where(np.array(shape) > 1, (n - 1) / np.maximum(np.array(shape) - 1, 1), 1.0)
    sigma = np.maximum(0.0, (s - 1) / 2)
    if np.any(sigma > 0):
        data = ndimage.gaussian_filter(data, sigma, mode="nearest")
    return _zoom_to(data, shape)


def _regrid_field(v: np.ndarray, shape) -> np.ndarray:
    """A (3, ...) world-mm field onto another grid of the pyramid (trilinear; values are mm, so
    they need no scaling)."""
    return np.stack([_zoom_to(c, shape) for c in v])


# --- demons --------------------------------------------------------------------------------------

def _gradient_world(image: np.ndarray, A_inv_T: np.ndarray) -> np.ndarray:
    """grad in world mm, (3, ...): A^-T times the index gradient."""
    g = np.stack(np.gradient(image))
    return np.einsum("ab,b...->a...", A_inv_T.astype(np.float32), g)


def _to_index(v: np.ndarray, A_inv: np.ndarray) -> np.ndarray:
    return np.einsum("ab,b...->a...", A_inv.astype(np.float32), v)


def _warp_level(image, grid, offset_idx):
    return ndimage.map_coordinates(image, grid + offset_idx, order=1, mode="nearest",
                                   output=np.float32)


def _smooth(v: np.ndarray, sigma_vox, each=map) -> np.ndarray:
    if np.all(np.asarray(sigma_vox) <= 0):
        return v
    return np.stack(list(each(lambda c: ndimage.gaussian_filter(c, sigma_vox, mode="nearest"),
                              v)))


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _component_threads() -> int:
    """Threads for a field's three components (scipy.ndimage releases the GIL: 1.4-1.7x on two
    idle cores): the cores this process may use, at most 3, and one where OMP_NUM_THREADS says
    the process is one core's worth (the demo's and the test suite's workers)."""
    cores = usable_cores()
    limit = os.environ.get("OMP_NUM_THREADS", "")
    if limit.isdigit() and int(limit) > 0:
        cores = min(cores, int(limit))
    return max(1, min(3, cores))


def _det_identity_plus(grad):
    """det(I + G) for G of shape (3, 3, ...)."""
    a = grad.copy()
    for k in range(3):
        a[k, k] += 1
    return (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
            - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
            + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))


def _jacobian_of_phi(v: np.ndarray, A_inv: np.ndarray) -> np.ndarray:
    """det(I + grad v) with grad in world mm, for v of shape (3, ...)."""
    G = np.stack([np.stack(np.gradient(c)) for c in v])          # d v_c / d i_k
    G = np.einsum("ck...,kx->cx...", G, A_inv.astype(np.float32))  # d v_c / d x
    return _det_identity_plus(G)


def _demons_level(S, M, level: _Level, v, mask, *, sigma_fluid_vox, sigma_diff_vox, n_iter,
                  tick, each=map):
    """Diffeomorphic demons at one level; v (3, ...) world mm with phi(u) = u + v(u)."""
    A = level.affine[:3, :3]
    A_inv = np.linalg.inv(A)
    sigma_x2 = float((SIGMA_X_VOXELS * level.spacing.min()) ** 2)
    grid = np.indices(level.shape, dtype=np.float32)
    grad_S = _gradient_world(S, A_inv.T)
    history = []
    done = 0
    for done in range(1, n_iter + 1):
        W = _warp_level(M, grid, _to_index(v, A_inv))
        diff = S - W
        history.append(float(np.mean(diff[mask] ** 2)) if mask is not None else
                       float(np.mean(diff ** 2)))
        J = 0.5 * (grad_S + _gradient_world(W, A_inv.T))
        denom = np.sum(J * J, axis=0) + diff * diff / sigma_x2
        scale = np.divide(diff, denom, out=np.zeros_like(diff), where=denom > 1e-9)
        if mask is not None:
            scale *= mask
        w = _smooth(J * scale, sigma_fluid_vox, each)
        w_idx = _to_index(w, A_inv)
        v = w + np.stack(list(each(lambda c: _warp_level(c, grid, w_idx), v)))
        v = _smooth(v, sigma_diff_vox, each)
        tick(1)
        if len(history) > STALL_WINDOW and \
                history[-1] > (1 - STALL_FRACTION) * history[-1 - STALL_WINDOW]:
            break
    tick(n_iter - done)
    return v, done


def _normalise(M: np.ndarray, S: np.ndarray, mask, how: str):
    """Robust z-score of S (median, 1.4826 MAD), M matched to S by histogram or z-score."""
    if how == "histogram":
        from skimage.exposure import match_histograms
        M = match_histograms(M, S).astype(np.float32)
    sel = (lambda x: x[mask]) if mask is not None else (lambda x: x.ravel())

    def zscore(x, ref):
        centre = float(np.median(sel(ref)))
        spread = 1.4826 * float(np.median(np.abs(sel(ref) - centre)))
        if spread <= 1e-12 * max(1.0, abs(centre)):
            spread = float(np.std(sel(ref)))  # mostly one value (e.g. background): fall back
        return ((x - centre) / max(spread, 1e-12)).astype(np.float32)

    if how == "none":
        return M.astype(np.float32), S.astype(np.float32)
    return (zscore(M, S) if how == "histogram" else zscore(M, M)), zscore(S, S)


def _iterations(iterations, levels: int) -> tuple[int, ...]:
    if iterations is None:
        return tuple(min(60, 20 * 2 ** (levels - 1 - k)) for k in range(levels))
    if np.isscalar(iterations):
        iterations = (iterations,) * levels
    iterations = tuple(iterations)
    if len(iterations) != levels or not all(
            isinstance(n, (int, np.integer)) and n >= 0 for n in iterations):
        raise SkelError(f"expected {levels} non-negative integers (coarse to fine), got "
                        f"{iterations!r}", field="iterations")
    return tuple(int(n) for n in iterations)


def _check_options(levels, spacing_mm, sigma_fluid_mm, sigma_diffusion_mm, normalize):
    if not isinstance(levels, (int, np.integer)) or levels < 1:
        raise SkelError(f"expected a positive integer, got {levels!r}", field="levels")
    for name, value, low in (("spacing_mm", spacing_mm, 0.0), ("sigma_fluid_mm", sigma_fluid_mm,
                             -1.0), ("sigma_diffusion_mm", sigma_diffusion_mm, -1.0)):
        if not np.isfinite(value) or value <= low or value < 0:
            raise SkelError(f"expected a {'positive' if low == 0 else 'non-negative'} length in"
                            f" mm, got {value!r}", field=name)
    if normalize not in ("histogram", "zscore", "none"):
        raise SkelError(f"expected 'histogram', 'zscore' or 'none', got {normalize!r}",
                        field="normalize")


def register_elastic(moving: Volume, fixed: Volume, *, levels: int = 4, spacing_mm: float = 1.0,
                     sigma_fluid_mm: float = 1.0, sigma_diffusion_mm: float = 1.0,
                     iterations: int | Sequence[int] | None = None, mask=None,
                     normalize: str = "histogram",
                     progress: Callable[[int, int], None] | None = None) -> Deformation:
    """Diffeomorphic demons, coarse to fine: d(u) with M(u - d(u)) ~ S(u).

    Parameters
    ----------
    moving : Volume
        The template image M, already on the fixed grid (:func:`resample` with the rigid or
        affine pre-alignment).
    fixed : Volume
        The subject image S.
    levels : int
        Pyramid levels; level k (0 = coarsest) has voxels of ``spacing_mm * 2**(levels-1-k)``
        (never finer than the scan along an axis). Default 4: the coarsest voxel (8 mm) is about
        the displacement left between two knees after a rigid pre-alignment (bone sizes differ
        by ~10% over 50-80 mm), where the demons linearisation still holds.
    spacing_mm : float
        Voxel size of the finest level. 1 mm keeps a 160x384x384 knee scan to ~2 M voxels per
        level (a few seconds per pass on 2 cores) and is below the 2-3 mm cartilage thickness.
    sigma_fluid_mm, sigma_diffusion_mm : float
        Gaussian sigmas of the update (fluid) and of the field (diffusion) at the finest level, mm;
        at coarser levels they grow with the voxel size (constant in voxels, as in ITK).
        Defaults: one voxel of the finest level each (ITK's demons defaults). More diffusion
        biases the field: each smoothing scales a field component of wavelength L by
        exp(-2 pi^2 sigma^2 / L^2) and the forces must restore it every iteration.
    iterations : int or sequence of int, optional
        Maximum iterations per level, coarse to fine (a level stops when its residual stalls).
        Default 20 at the finest level, doubling per coarser level (8x cheaper each) up to 60.
    mask : ndarray of bool, shape of the fixed grid, optional
        Where image forces act and where the residual is measured (e.g. the dilated bones).
    normalize : {'histogram', 'zscore', 'none'}
        Intensity normalisation between the scans: M's histogram matched to S's then both robust
        z-scored by S's median and MAD (default; template and subject contrast differ), or each
        z-scored by its own median and MAD, or none.
    progress : callable(done, total), optional
        Called after every iteration; ``total`` is the sum of ``iterations``.

    Returns
    -------
    Deformation
        The field on the fixed grid, with its diagnostics.

    Raises
    ------
    SkelError
        If ``moving`` is not on the fixed grid, the mask does not fit, or an option is invalid.
    """
    if not _same_grid(moving.shape, moving.affine, fixed.shape, fixed.affine):
        raise _grid_error("moving", moving, fixed.shape, fixed.affine,
                          "the moving image on the fixed grid (resample it first)")
    _check_options(levels, spacing_mm, sigma_fluid_mm, sigma_diffusion_mm, normalize)
    n_iter = _iterations(iterations, levels)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != fixed.shape or mask.dtype != bool:
            raise SkelError(f"expected a boolean array of shape {fixed.shape}, got "
                            f"{mask.dtype} {mask.shape}", field="mask")
    total, done = sum(n_iter), [0]

    def tick(n):
        done[0] += n
        if progress is not None and n:
            progress(done[0], total)

    grids = [_level(fixed, spacing_mm * 2 ** (levels - 1 - k)) for k in range(levels)]
    finest = grids[-1]
    mask_f = None if mask is None else _downsample(mask, finest.shape) > 0.5
    M_f, S_f = _normalise(_downsample(moving.data, finest.shape),
                          _downsample(fixed.data, finest.shape), mask_f, normalize)
    v = np.zeros((3, *grids[0].shape), np.float32)
    ran = []
    # the three components of each smoothing and warp in threads: the same operations, so the
    # same field, whatever the number of threads
    with ThreadPoolExecutor(_component_threads()) as pool:
        for k, level in enumerate(grids):
            v = _regrid_field(v, level.shape)
            S, M = _downsample(S_f, level.shape), _downsample(M_f, level.shape)
            m = None if mask_f is None else _downsample(mask_f, level.shape) > 0.5
            factor = 2 ** (levels - 1 - k)
            v, n = _demons_level(S, M, level, v, m, tick=tick, n_iter=n_iter[k], each=pool.map,
                                 sigma_fluid_vox=sigma_fluid_mm * factor / level.spacing,
                                 sigma_diff_vox=sigma_diffusion_mm * factor / level.spacing)
            ran.append(n)
    A_inv = np.linalg.inv(finest.affine[:3, :3])
    sel = (lambda x: x[mask_f]) if mask_f is not None else (lambda x: x)
    grid = np.indices(finest.shape, dtype=np.float32)
    before = float(np.sqrt(np.mean(sel(S_f - M_f) ** 2)))
    after = float(np.sqrt(np.mean(sel(S_f - _warp_level(M_f, grid, _to_index(v, A_inv))) ** 2)))
    det = _jacobian_of_phi(v, A_inv)
    del grid, M_f, S_f
    d = -_regrid_field(v, fixed.shape)
    return Deformation(np.moveaxis(d, 0, -1), fixed.affine,
                       level_spacing_mm=tuple(tuple(float(s) for s in g.spacing) for g in grids),
                       iterations=tuple(ran), residual_before=before, residual_after=after,
                       min_jacobian=float(det.min()), folded_fraction=float(np.mean(det <= 0)))


# --- using the field -----------------------------------------------------------------------------

def _blocks(n: int):
    for a in range(0, n, BLOCK_SLICES):
        yield a, min(n, a + BLOCK_SLICES)


def warp_volume(moving_on_fixed: Volume, deformation: Deformation, *, order: int = 1) -> Volume:
    """M(u - d(u)): the pre-aligned template warped into the subject.

    Parameters
    ----------
    moving_on_fixed : Volume
        The template on the fixed grid (the grid of ``deformation``).
    deformation : Deformation
    order : int
        Spline order; 0 for labels (keeps the dtype), 1 trilinear (default).

    Returns
    -------
    Volume
        On the fixed grid; values beyond the grid are those of its nearest border voxel.
    """
    if not _same_grid(moving_on_fixed.shape, moving_on_fixed.affine, deformation.shape,
                      deformation.affine):
        raise _grid_error("moving_on_fixed", moving_on_fixed, deformation.shape,
                          deformation.affine, "the deformation's (fixed) grid")
    if order not in range(6):
        raise SkelError(f"expected a spline order 0..5, got {order!r}", field="order")
    data = moving_on_fixed.data
    is_bool = data.dtype == bool
    data = data.astype(np.uint8) if is_bool else data
    out_dtype = data.dtype if order == 0 else _float_dtype(data.dtype)
    source = data
    if order > 1:
        source = ndimage.spline_filter(data, order, output=np.float64, mode="nearest")
    A_inv = np.linalg.inv(deformation.affine[:3, :3]).astype(np.float32)
    out = np.empty(data.shape, out_dtype)
    for a, b in _blocks(data.shape[0]):
        grid = np.indices((b - a, *data.shape[1:]), dtype=np.float32)
        grid[0] += a
        d = deformation.displacement_mm[a:b]
        coords = grid - np.einsum("ab,...b->a...", A_inv, d)
        out[a:b] = ndimage.map_coordinates(source, coords, order=order, mode="nearest",
                                           prefilter=False, output=out_dtype)
    return Volume(out.astype(bool) if is_bool else out, moving_on_fixed.affine)


def _check_points(points, field: str) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise SkelError(f"expected finite points of shape (N, 3) in mm, got {p.shape}",
                        field=field)
    return p


class _Sampler:
    """Trilinear d at world points, nearest border value beyond the grid, from a contiguous
    copy of the field's components on the box of voxels the points can reach: their bounding
    box grown by ``reach_mm`` (clipped to the grid, so the border values are the grid's).
    Sampling a component of the (I, J, K, 3) field directly would copy all of it per call."""

    def __init__(self, deformation: Deformation, points_mm: np.ndarray, reach_mm: float):
        A = np.asarray(deformation.affine, float)
        self.A_inv = np.linalg.inv(A[:3, :3])
        self.origin = A[:3, 3]
        d = deformation.displacement_mm
        shape = np.array(d.shape[:3])
        ijk = (points_mm - self.origin) @ self.A_inv.T
        pad = reach_mm / np.linalg.norm(A[:3, :3], axis=0) + 2
        lo = np.clip(np.floor(ijk.min(axis=0) - pad).astype(int), 0, shape - 1)
        hi = np.clip(np.ceil(ijk.max(axis=0) + pad).astype(int) + 1, lo + 1, shape)
        self.lo = lo
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        self.fields = [np.ascontiguousarray(d[box + (c,)]) for c in range(3)]

    def __call__(self, points_mm: np.ndarray) -> np.ndarray:
        ijk = ((points_mm - self.origin) @ self.A_inv.T - self.lo).T
        return np.stack([ndimage.map_coordinates(f, ijk, order=1, mode="nearest")
                         for f in self.fields], axis=1)


def _max_displacement_mm(deformation: Deformation) -> float:
    d = deformation.displacement_mm
    return float(np.sqrt(np.max(np.einsum("...c,...c->...", d, d)))) if d.size else 0.0


def warp_points(points_mm, deformation: Deformation, *, tol_mm: float = 1e-3,
                max_iter: int = 100) -> np.ndarray:
    """Template points into the subject: the u with u - d(u) = p, by u <- p + d(u).

    The iteration is a contraction where |grad d| < 1, i.e. where the map u -> u - d(u) is
    invertible; it starts from u = p.

    Parameters
    ----------
    points_mm : ndarray of shape (N, 3)
        Points in the pre-aligned template space (template world mapped by T_fixed_moving), mm.
    deformation : Deformation
    tol_mm : float
        Stop when no point moves more than this in an iteration.
    max_iter : int

    Returns
    -------
    ndarray of shape (N, 3)
        The points in the subject, mm. A RuntimeWarning names the points that did not converge
        (left at their last iterate).
    """
    p = _check_points(points_mm, "points_mm")
    u = p.copy()
    active = np.ones(len(p), bool)
    if not len(p):
        return u
    # every iterate u = p + d(u) lies within max |d| of its point
    sample = _Sampler(deformation, p, _max_displacement_mm(deformation))
    for _ in range(max_iter):
        if not active.any():
            break
        new = p[active] + sample(u[active])
        step = np.linalg.norm(new - u[active], axis=1)
        u[active] = new
        active[np.flatnonzero(active)[step <= tol_mm]] = False
    if active.any():
        warnings.warn(f"warp_points: {int(active.sum())} of {len(p)} points did not converge to "
                      f"{tol_mm} mm in {max_iter} iterations (the field is not invertible there?)"
                      f"; first indices {np.flatnonzero(active)[:5].tolist()}", RuntimeWarning,
                      stacklevel=2)
    return u


def _grad_d(deformation: Deformation, points_mm: np.ndarray) -> np.ndarray:
    """grad d at world points, (N, 3, 3) with [n, c, k] = d d_c / d x_k, central differences of
    one mean voxel (the slope of the trilinear interpolant)."""
    h = float(np.mean(np.linalg.norm(deformation.affine[:3, :3], axis=0)))
    G = np.empty((len(points_mm), 3, 3))
    if not len(points_mm):
        return G
    sample = _Sampler(deformation, points_mm, h)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        G[:, :, k] = (sample(points_mm + e) - sample(points_mm - e)) / (2 * h)
    return G


def warp_normals(points_mm, normals, deformation: Deformation, *,
                 warped_points_mm=None) -> np.ndarray:
    """Template surface normals carried into the subject.

    The point map psi: p -> u is the inverse of phi(u) = u - d(u), so its Jacobian is
    (I - grad d(u))^-1 and normals go by its inverse transpose, n' ~ (I - grad d(u))^T n,
    renormalised (tangents stay orthogonal to normals).

    Parameters
    ----------
    points_mm, normals : ndarray of shape (N, 3)
        Template points (pre-aligned space, mm) and their normals (any non-zero length).
    deformation : Deformation
    warped_points_mm : ndarray of shape (N, 3), optional
        ``warp_points(points_mm, deformation)`` if already computed.

    Returns
    -------
    ndarray of shape (N, 3)
        Unit normals in the subject.
    """
    p = _check_points(points_mm, "points_mm")
    n = _check_points(normals, "normals")
    if n.shape != p.shape:
        raise SkelError(f"expected one normal per point, shape {p.shape}, got {n.shape}",
                        field="normals")
    u = warp_points(p, deformation) if warped_points_mm is None else \
        _check_points(warped_points_mm, "warped_points_mm")
    if u.shape != p.shape:
        raise SkelError(f"expected shape {p.shape}, got {u.shape}", field="warped_points_mm")
    J_phi = np.eye(3) - _grad_d(deformation, u)
    out = np.einsum("nkc,nk->nc", J_phi, n)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    if np.any(length <= 1e-12):
        raise SkelError("expected non-zero normals (a zero normal or a folded field)",
                        field="normals")
    return out / length


def jacobian_determinant(deformation: Deformation) -> np.ndarray:
    """det(I - grad d) on the fixed grid, the local volume ratio of u -> u - d(u).

    <= 0 means folding (not invertible); the template's volume near u is det times the subject's.
    Gradients are central differences in world mm (one-sided at the grid border).

    Returns
    -------
    ndarray of shape (I, J, K), float32
    """
    d = deformation.displacement_mm
    A_inv = np.linalg.inv(deformation.affine[:3, :3])
    n = d.shape[0]
    out = np.empty(d.shape[:3], np.float32)
    for a, b in _blocks(n):
        lo, hi = max(a - 1, 0), min(b + 1, n)
        v = -np.moveaxis(d[lo:hi], -1, 0)   # phi = Id + v
        if hi - lo < 2:                      # a single slice: no gradient along i
            v = np.concatenate([v, v], axis=1)
        det = _jacobian_of_phi(v, A_inv)
        out[a:b] = det[a - lo:a - lo + (b - a)]
    return out


__all__ = ["Deformation", "jacobian_determinant", "register_elastic", "resample",
           "warp_normals", "warp_points", "warp_volume"]
