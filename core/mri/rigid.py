"""Rigid surface registration of a template bone to the subject's (paper section 2.1).

Point-to-plane ICP: each outer iteration pairs the moving points with their nearest fixed points
(k-d tree; normals must agree, distances under an adaptive gate) and solves the weighted
point-to-plane least squares about the pairs' centroid by Levenberg-Marquardt
(`scipy.optimize.least_squares`, analytic Jacobian), with Huber or Cauchy weights recomputed per
outer iteration (IRLS). ``init="moments"`` races the identity and the 24 principal-axes
alignments (`moment_starts`) on a subset; the winner is refined on a subset, then on all points.
Why LM with IRLS rather than a robust loss: docs/mri.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..geometry import left_jacobian

# Six parameters need at least six independent point-to-plane equations.
MIN_POINTS = 6
# Normals are checked to be unit within this: float32 round trips are ~1e-7, a normal that was
# never normalised is off by far more.
UNIT_TOL = 1e-3
# Huber's 95%-efficiency constant and Cauchy's, in units of the robust residual sigma.
HUBER_K = 1.345
CAUCHY_K = 2.385
# MAD -> sigma for Gaussian residuals.
MAD_TO_SIGMA = 1.4826
# The distance gate is GATE_MEDIANS x the median nearest-neighbour distance of the
# normal-compatible pairs (Zhang 1994's adaptive gate), never below GATE_SPACINGS x the fixed
# cloud's point spacing: a well-registered point is at most about one spacing from its nearest
# neighbour, and the floor keeps sampling alone from rejecting true pairs.
GATE_MEDIANS = 3.0
GATE_SPACINGS = 3.0
# The race and the cost history truncate squared residuals at this fraction of the fixed cloud's
# RMS radius: large against noise and sampling (< 1 mm), small against the misfit of a wrong start
# (tens of mm on a bone), so it ranks starts by overlap and fit alike.
TRUNCATE_RADII = 0.1
# Sizes of the coarse levels: the race runs on RACE_POINTS moving against RACE_FIXED_POINTS fixed
# points for RACE_ITERATIONS iterations, the winner is refined on COARSE_POINTS moving points
# against all fixed ones, then on all. A few thousand points determine 6 parameters to far below
# the target accuracy, and nearest-neighbour queries far from a surface are costly (a k-d tree
# prunes little there), so the far-off iterations run on few points; the last level uses all.
RACE_POINTS = 300
RACE_FIXED_POINTS = 3000
RACE_ITERATIONS = 4
COARSE_POINTS = 5000
# The coarse level only has to hand the last level a start inside its basin: it stops at this
# multiple of the final step tolerance.
COARSE_TOL_FACTOR = 10.0
# ICP also stops when its step has not come below its smallest so far for STALL_ITERATIONS
# iterations: a converging iteration's steps shrink, while on two different bones (template and
# subject) the adaptive gate can leave it cycling between two poses, each one's pairs choosing the
# other, with steps of one size, which no step tolerance ends (it ran to max_iter on every bone
# of the OAI knees).
STALL_ITERATIONS = 5
# A sigma of residuals below this (mm) counts as zero: noise-free data.
SIGMA_FLOOR_MM = 1e-9
# LM stops when an iteration lowers the cost by less than this fraction. Near the solution the
# cost is N sigma^2 (noise) and a pose error delta adds ~N delta^2, so 1e-8 stops at
# delta ~ 1e-4 sigma: far inside any accuracy that matters, and after 2 evaluations, not 3.
FTOL = 1e-8


@dataclass(frozen=True)
class RigidFit:
    """The result of `register_rigid`.

    Attributes
    ----------
    T_fixed_moving : ndarray of shape (4, 4)
        Rigid transform, mm: ``fixed ~ T_fixed_moving @ moving`` (column vectors).
    rms_mm : float
        Point-to-plane root mean square residual of the inlier pairs at the solution, mm.
    inlier_fraction : float
        Fraction of the moving points paired (normal-compatible, inside the gate, kept by the trim).
    n_iterations : int
        Outer ICP iterations of the refinement, all levels (the race not counted).
    converged : bool
        Whether the estimated distance to the ICP fixed point fell below ``tol_mm``.
    history : tuple of float
        Cost per outer iteration of the refinement: mean over the moving points in use of the
        squared point-to-plane residual truncated at ``TRUNCATE_RADII`` x the fixed RMS radius
        (unpaired points count as truncated), mm^2.
    start : str
        The initialisation that won ("identity", "T_init", "moments+x-y-z" ...).
    """

    T_fixed_moving: np.ndarray
    rms_mm: float
    inlier_fraction: float
    n_iterations: int
    converged: bool
    history: tuple
    start: str


# --- input checks -------------------------------------------------------------------------------

def _check_points(points, name: str) -> np.ndarray:
    try:
        arr = np.array(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SkelError(f"expected an (N, 3) array of numbers, got {type(points).__name__} "
                        f"({exc})", field=name) from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise SkelError(f"expected shape (N, 3), got {arr.shape}", field=name)
    if len(arr) < MIN_POINTS:
        raise SkelError(f"expected at least {MIN_POINTS} points (6 parameters), got {len(arr)}",
                        field=name)
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=1)))
        raise SkelError(f"expected finite values, found {bad} rows with NaN or infinity",
                        field=name)
    return arr


def _check_cloud(points, normals, name: str) -> tuple[np.ndarray, np.ndarray]:
    points = _check_points(points, f"{name}_mm")
    normals = _check_points(normals, f"{name}_normals")
    if normals.shape != points.shape:
        raise SkelError(f"expected one normal per point, shape {points.shape}, got "
                        f"{normals.shape}", field=f"{name}_normals")
    err = np.abs(np.linalg.norm(normals, axis=1) - 1.0)
    if err.max() > UNIT_TOL:
        raise SkelError(f"expected unit normals (within {UNIT_TOL}), "
                        f"{np.count_nonzero(err > UNIT_TOL)} are not (worst length error "
                        f"{err.max():.3g})", field=f"{name}_normals")
    return points, normals


def _check_transform(T) -> np.ndarray:
    T = np.array(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SkelError(f"expected a finite (4, 4) rigid transform, got shape {T.shape}",
                        field="T_init")
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or abs(np.linalg.det(R) - 1) > 1e-5
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-12):
        raise SkelError("expected a rigid transform (orthonormal rotation, det +1, last row "
                        "0 0 0 1)", field="T_init")
    return T


# --- rotations ----------------------------------------------------------------------------------

def point_to_plane(x, y, normals, base):
    """Point-to-plane residuals and their analytic Jacobian for the 6 parameters ``x``.

    r_i = n_i . (R(w) y_i + base_i + tau), with x = (w, tau), y_i = p_i - c and
    base_i = c - q_i. With ``R(w + d) ~ exp(J_l d) R(w)``, dr_i/dw = (R y_i x n_i)^T J_l(w) and
    dr_i/dtau = n_i^T.

    Parameters
    ----------
    x : ndarray of shape (6,)
        Rotation vector (rad) then translation (mm).
    y, normals, base : ndarray of shape (N, 3)
        Centred moving points, fixed normals and centre-minus-fixed points, mm.

    Returns
    -------
    r : ndarray of shape (N,)
        Residuals, mm.
    J : ndarray of shape (N, 6)
        dr/dx.
    """
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    Ry = y @ R.T
    r = np.einsum("ij,ij->i", normals, Ry + base + x[3:])
    J = np.empty((len(y), 6))
    cross = np.empty_like(Ry)  # Ry x n, written out: np.cross is slow on (N, 3)
    cross[:, 0] = Ry[:, 1] * normals[:, 2] - Ry[:, 2] * normals[:, 1]
    cross[:, 1] = Ry[:, 2] * normals[:, 0] - Ry[:, 0] * normals[:, 2]
    cross[:, 2] = Ry[:, 0] * normals[:, 1] - Ry[:, 1] * normals[:, 0]
    J[:, :3] = cross @ left_jacobian(x[:3])
    J[:, 3:] = normals
    return r, J


def _lm_step(p, normals, q, sqrt_u):
    """The rigid increment (R, t) minimising the weighted point-to-plane cost, by LM.

    The weights enter as sqrt(u_i) n_i (the residual is linear in n_i). The problem is nearly
    linear in the 6 parameters, so LM stops after 1-2 Jacobians on the relative cost test
    (``FTOL``); the step test (``xtol``) is relative to |x|, which tends to 0 as ICP converges,
    so it is left tight and the cost test decides.
    """
    c = p.mean(axis=0)
    y, base, weighted = p - c, c - q, normals * sqrt_u[:, None]
    cache = {}

    def evaluate(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = point_to_plane(x, y, weighted, base)
        return cache[key]

    sol = least_squares(lambda x: evaluate(x)[0], np.zeros(6), jac=lambda x: evaluate(x)[1],
                        method="lm", ftol=FTOL, xtol=1e-10, gtol=1e-12, max_nfev=20)
    R = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    step = np.eye(4)
    step[:3, :3] = R
    step[:3, 3] = c + sol.x[3:] - R @ c
    return step, sol.nfev


# --- correspondences, weights, cost --------------------------------------------------------------

@dataclass
class _Fixed:
    """The fixed cloud with its k-d tree and the scales derived from it."""

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    spacing_mm: float
    truncate_mm: float

    @classmethod
    def build(cls, points, normals, rng, size=None):
        """The fixed cloud, or a random subset of ``size`` of its points (a coarse level)."""
        if size is not None and size < len(points):
            sub = rng.choice(len(points), size, replace=False)
            points, normals = points[sub], normals[sub]
        tree = cKDTree(points, leafsize=32, balanced_tree=False)  # builds 3x faster, same queries
        probe = points[rng.choice(len(points), min(len(points), 2000), replace=False)]
        spacing = float(np.median(tree.query(probe, k=2)[0][:, 1]))
        radius = float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0))**2, axis=1))))
        return cls(points, normals, tree, spacing, TRUNCATE_RADII * radius)


def _pairs(fixed: _Fixed, p, n_moving, cos_max, gate_mm):
    """Nearest fixed point of each moving point; mask of the pairs kept, and residuals."""
    d, idx = fixed.tree.query(p, distance_upper_bound=gate_mm, workers=-1)
    found = np.isfinite(d)
    idx = np.where(found, idx, 0)
    normals = fixed.normals[idx]
    compatible = found & (np.einsum("ij,ij->i", normals, n_moving) > cos_max)
    r = np.einsum("ij,ij->i", normals, p - fixed.points[idx])
    return idx, compatible, d, r


def _robust_sqrt_weights(r, loss, f_scale_mm):
    if loss == "linear":
        return np.ones_like(r)
    if f_scale_mm is None:
        sigma = max(MAD_TO_SIGMA * float(np.median(np.abs(r))), SIGMA_FLOOR_MM)
        f_scale_mm = (HUBER_K if loss == "huber" else CAUCHY_K) * sigma
    a = np.abs(r) / f_scale_mm
    if loss == "huber":
        u = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1.0))
    else:  # cauchy
        u = 1.0 / (1.0 + a * a)
    return np.sqrt(u)


def _truncated_cost(r, ok, d, g):
    """Mean over the points of min(r^2, g^2), unpaired ones (or farther than g) counting g^2."""
    paired = ok & (d <= g)
    return float(np.mean(np.where(paired, np.minimum(r * r, g * g), g * g)))


# --- ICP ----------------------------------------------------------------------------------------

@dataclass
class _Options:
    cos_max: float
    loss: str
    f_scale_mm: float | None
    trim: float | None
    tol_mm: float


def _select(fixed: _Fixed, p, n, opt: _Options, gate_mm):
    """Pairs of the moving points p (normals n) with the fixed cloud, gated and trimmed.

    Returns the fixed index, the mask of kept pairs, distances, point-to-plane residuals (mm) and
    the updated gate (mm).
    """
    # query a little beyond the last gate, so that the gate can also grow again
    idx, ok, d, r = _pairs(fixed, p, n, opt.cos_max, 2.0 * gate_mm)
    if np.count_nonzero(ok) >= MIN_POINTS:
        gate_mm = max(GATE_MEDIANS * float(np.median(d[ok])), GATE_SPACINGS * fixed.spacing_mm)
        ok &= d <= gate_mm
    if opt.trim is not None and np.count_nonzero(ok) > MIN_POINTS:
        keep = max(MIN_POINTS, int(opt.trim * np.count_nonzero(ok)))
        ok &= np.abs(r) <= np.sort(np.abs(r[ok]))[keep - 1]
    return idx, ok, d, r, gate_mm


def _moved(T, points, normals):
    return points @ T[:3, :3].T + T[:3, 3], normals @ T[:3, :3].T


def _remaining_mm(moved_mm, last_moved_mm):
    """Distance to the fixed point of a linearly converging iteration, from its last two steps.

    Steps shrinking by rho per iteration leave sum_k moved rho^k = moved rho / (1 - rho) to go;
    rho = moved / last_moved. With one step only, rho = 1/2 is assumed (remaining = moved);
    steps that do not shrink leave an unbounded remainder.
    """
    if last_moved_mm is None:
        return moved_mm
    if not last_moved_mm > 0:
        return 0.0 if moved_mm == 0 else np.inf
    rho = moved_mm / last_moved_mm
    return moved_mm * rho / (1.0 - rho) if rho < 1.0 else np.inf


def _icp(fixed: _Fixed, p0, n0, T, opt: _Options, max_iter, gate_mm):
    """Outer ICP loop from T on the moving points p0 (normals n0).

    Returns T, the iterations run, whether the estimated distance to the ICP fixed point fell
    below ``opt.tol_mm`` (see `_remaining_mm`), the cost per
    iteration, the last gate, and the pair mask and residuals the last step was computed from.
    """
    extent = float(np.max(np.linalg.norm(p0 - p0.mean(axis=0), axis=1)))
    history, converged, it, ok, r, last_moved = [], False, 0, None, None, None
    steps = []
    for it in range(1, max_iter + 1):
        p, n = _moved(T, p0, n0)
        idx, ok, d, r, gate_mm = _select(fixed, p, n, opt, gate_mm)
        history.append(_truncated_cost(r, ok, d, fixed.truncate_mm))
        if np.count_nonzero(ok) < MIN_POINTS:
            break
        sqrt_u = _robust_sqrt_weights(r[ok], opt.loss, opt.f_scale_mm)
        step, _ = _lm_step(p[ok], fixed.normals[idx[ok]], fixed.points[idx[ok]], sqrt_u)
        T = step @ T
        # largest displacement of a moving point: |(R - I) c + t| + ||R - I|| max |p - c|
        c = p.mean(axis=0)
        moved = np.linalg.norm(step[:3, :3] @ c + step[:3, 3] - c) \
            + np.linalg.norm(step[:3, :3] - np.eye(3), 2) * extent
        if _remaining_mm(moved, last_moved) < opt.tol_mm:
            converged = True
            break
        last_moved = moved
        steps.append(moved)
        if len(steps) > STALL_ITERATIONS and \
                min(steps[-STALL_ITERATIONS:]) >= min(steps[:-STALL_ITERATIONS]):
            break                           # cycling (see STALL_ITERATIONS)
    return T, it, converged, history, gate_mm, ok, r


# --- initialisation -----------------------------------------------------------------------------

def _principal_axes(points):
    """Centroid and right-handed principal axes (columns, ascending moments) of a cloud."""
    c = points.mean(axis=0)
    X = points - c
    _, axes = np.linalg.eigh(X.T @ X / len(X))
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return c, axes


def _proper_signed_permutations():
    """The 24 rotations of the cube (scipy's octahedral group): ``(perm, signs, S)`` with
    ``S[i, perm[i]] = signs[i]``; the diagonal ones first, then by permutation and signs."""
    out = []
    for S in np.rint(Rotation.create_group("O").as_matrix()):
        perm = tuple(int(j) for j in np.argmax(np.abs(S), axis=1))
        signs = tuple(float(S[i, j]) for i, j in enumerate(perm))
        out.append((perm, signs, S + 0.0))
    out.sort(key=lambda e: (e[0] != (0, 1, 2), e[0], tuple(-v for v in e[1])))
    return out


def moment_starts(moving_mm, fixed_mm):
    """Starts that align centroids and principal axes of inertia (unit masses).

    With principal axes E_m, E_f (columns) and centroids c_m, c_f, every start is
    R = E_f S E_m^T, t = c_f - R c_m, for S one of the 24 proper signed permutations: the 4 sign
    choices of well-separated moments, and the axis swaps that matter when two moments are nearly
    equal (bones often have two: femur and tibia in a knee field of view differ by ~25%) or when a
    partial overlap changes the order of the moments.

    Returns
    -------
    list of (str, ndarray of shape (4, 4))
        Name and ``T_fixed_moving`` of each start; the 4 sign choices of the sorted axes first.
    """
    c_m, E_m = _principal_axes(moving_mm)
    c_f, E_f = _principal_axes(fixed_mm)
    starts = []
    for perm, signs, S in _proper_signed_permutations():
        R = E_f @ S @ E_m.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c_f - R @ c_m
        name = "moments" + "".join(("+" if s > 0 else "-") + "xyz"[k]
                                   for k, s in zip(perm, signs))
        starts.append((name, T))
    return starts


def _race(fixed_pts, fixed_normals, moving, normals, starts, opt, rng):
    """Run each start a few ICP iterations on subsets; the name and T with the lowest cost."""
    fixed = _Fixed.build(fixed_pts, fixed_normals, rng, RACE_FIXED_POINTS)
    sub = rng.choice(len(moving), min(len(moving), RACE_POINTS), replace=False)
    p, n = moving[sub], normals[sub]
    gate = np.inf
    best = None
    g = fixed.truncate_mm
    for name, T0 in starts:
        T, *_ = _icp(fixed, p, n, T0, opt, RACE_ITERATIONS, gate)
        _, ok, d, r = _pairs(fixed, *_moved(T, p, n), opt.cos_max, g)
        cost = _truncated_cost(r, ok, d, g)
        if best is None or cost < best[0]:
            best = (cost, name, T)
    return best[1], best[2]


# --- public -------------------------------------------------------------------------------------

def initial_alignment(moving_mm, moving_normals, fixed_mm, fixed_normals, *,
                      max_normal_angle_deg: float = 60.0, seed: int = 0):
    """The start ``init="moments"`` refines: the identity and the 24 moment alignments, each
    run RACE_ITERATIONS Huber ICP iterations on RACE_POINTS moving against RACE_FIXED_POINTS
    fixed points, ranked by the truncated cost of `RigidFit.history`.

    Returns
    -------
    name : str
        The winning start ("identity" or "moments..." as in `moment_starts`).
    T_fixed_moving : ndarray of shape (4, 4)
        Where its race ended; pass it as ``T_init`` to `register_rigid` (or to another ICP).
    """
    moving, n_moving = _check_cloud(moving_mm, moving_normals, "moving")
    fixed, n_fixed = _check_cloud(fixed_mm, fixed_normals, "fixed")
    opt = _Options(np.cos(np.radians(max_normal_angle_deg)), "huber", None, None, 0.0)
    return _race(fixed, n_fixed, moving, n_moving, [("identity", np.eye(4))]
                 + moment_starts(moving, fixed), opt, np.random.default_rng(seed))


def register_rigid(moving_mm, moving_normals, fixed_mm, fixed_normals, *, init: str = "moments",
                   max_iter: int = 50, loss: str = "huber", f_scale_mm: float | None = None,
                   trim: float | None = None, T_init=None, max_normal_angle_deg: float = 60.0,
                   tol_mm: float = 1e-3, seed: int = 0) -> RigidFit:
    """Rigid transform carrying a moving surface onto a fixed one (point-to-plane ICP, LM).

    Model: fixed_j ~ R moving_i + t for the pairs (i, j) of nearest neighbours, minimising
    sum_i rho(n_j . (R p_i + t - q_j)) over rotation R and translation t, rho a robust loss.

    Parameters
    ----------
    moving_mm, moving_normals : ndarray of shape (N, 3)
        Template surface points (mm) and their outward unit normals.
    fixed_mm, fixed_normals : ndarray of shape (M, 3)
        Subject surface points (mm) and their outward unit normals. May cover only part of the
        moving surface (and vice versa): pairs are gated.
    init : {"moments", "identity"}
        How to start when ``T_init`` is not given; see `moment_starts`. ``"moments"`` races the
        identity and the 24 moment alignments on a subset and keeps the lowest truncated cost.
    max_iter : int
        Outer iterations per refinement level (coarse, then all points).
    loss : {"huber", "cauchy", "linear"}
        Robust loss, applied by iteratively reweighted LM.
    f_scale_mm : float, optional
        Scale of the loss, mm. Default: re-estimated every iteration as 1.345 (Huber) or 2.385
        (Cauchy) x 1.4826 x the median absolute residual (95% efficiency under Gaussian noise).
    trim : float in (0, 1], optional
        Keep only this fraction of the gated pairs, those with the smallest residual (trimmed
        ICP, for a known fraction of overlap).
    T_init : ndarray of shape (4, 4), optional
        Start here (``init`` is then ignored).
    max_normal_angle_deg : float
        Pairs whose normals differ by more are rejected.
    tol_mm : float
        Converged when the distance still to go to the ICP fixed point, estimated from how the
        last two steps shrank (largest displacement of a moving point), is below this, mm
        (default 1 um, far below any MRI voxel; the coarse level stops at 10 x this).
    seed : int
        Seed of the random subsets (the result is deterministic for a seed).

    Returns
    -------
    RigidFit

    Raises
    ------
    SkelError
        If a cloud is not (N, 3), has fewer than 6 points or non-finite values, its normals do not
        match it or are not unit, an option is unknown, or ``T_init`` is not rigid.
    """
    moving, n_moving = _check_cloud(moving_mm, moving_normals, "moving")
    fixed_pts, n_fixed = _check_cloud(fixed_mm, fixed_normals, "fixed")
    if loss not in ("huber", "cauchy", "linear"):
        raise SkelError(f"expected 'huber', 'cauchy' or 'linear', got {loss!r}", field="loss")
    if init not in ("moments", "identity"):
        raise SkelError(f"expected 'moments' or 'identity', got {init!r}", field="init")
    if trim is not None and not 0.0 < trim <= 1.0:
        raise SkelError(f"expected a fraction in (0, 1], got {trim}", field="trim")
    if f_scale_mm is not None and not f_scale_mm > 0:
        raise SkelError(f"expected a positive scale in mm, got {f_scale_mm}", field="f_scale_mm")
    if int(max_iter) < 1:
        raise SkelError(f"expected at least 1 iteration, got {max_iter}", field="max_iter")
    if not 0.0 < max_normal_angle_deg <= 180.0:
        raise SkelError(f"expected an angle in (0, 180] degrees, got {max_normal_angle_deg}",
                        field="max_normal_angle_deg")
    opt = _Options(np.cos(np.radians(max_normal_angle_deg)), loss, f_scale_mm, trim, tol_mm)
    rng = np.random.default_rng(seed)
    fixed = _Fixed.build(fixed_pts, n_fixed, rng)

    if T_init is not None:
        start, T = "T_init", _check_transform(T_init)
    elif init == "identity":
        start, T = "identity", np.eye(4)
    else:
        # its own generator, so that T_init=initial_alignment(...) reproduces this path
        start, T = _race(fixed_pts, n_fixed, moving, n_moving, [("identity", np.eye(4))]
                         + moment_starts(moving, fixed_pts), opt, np.random.default_rng(seed))

    # k-d tree (leaf) order: neighbouring queries touch neighbouring nodes, ~25% faster queries
    order = cKDTree(moving, leafsize=32, balanced_tree=False).indices
    moving, n_moving = moving[order], n_moving[order]
    history, n_iter, gate = [], 0, np.inf
    levels = [COARSE_POINTS] if len(moving) > 2 * COARSE_POINTS else []
    for size in levels + [len(moving)]:
        last = size == len(moving)
        sub = slice(None) if last else rng.choice(len(moving), size, replace=False)
        level = opt if last else replace(opt, tol_mm=COARSE_TOL_FACTOR * tol_mm)
        T, it, converged, h, gate, ok, r = _icp(fixed, moving[sub], n_moving[sub], T, level,
                                                int(max_iter), gate)
        history += h
        n_iter += it

    if not converged or ok is None:  # else the last step moved nothing by more than tol_mm
        _, ok, _, r, _ = _select(fixed, *_moved(T, moving, n_moving), opt, gate)
    rms = float(np.sqrt(np.mean(r[ok] ** 2))) if ok.any() else float("nan")
    return RigidFit(T, rms, float(np.mean(ok)), n_iter, bool(converged), tuple(history), start)


def surface_points(vertices, faces, n: int, *, seed: int = 0):
    """``n`` points sampled uniformly by area on a triangle mesh, with its face normals.

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
        mm.
    faces : ndarray of shape (F, 3)
        Counter-clockwise seen from outside, so that the normals point outward.
    n : int
        Number of points.
    seed : int
        Seed of the sampling.

    Returns
    -------
    points_mm, normals : ndarray of shape (n, 3)
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False)
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise SkelError("expected a mesh with a positive area", field="faces")
    points, face = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(points), np.asarray(mesh.face_normals[face])


__all__ = ["RigidFit", "initial_alignment", "moment_starts", "point_to_plane", "register_rigid",
           "surface_points"]
