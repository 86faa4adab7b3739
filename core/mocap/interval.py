"""Interval deformation: bone poses from a deforming marker cluster (Alexander & Andriacchi 2001;
paper section 2.3, eq. 2-8).

The model
---------
The cluster frame of the markers seen in frame n gives their local positions (eq. 2)::

    G(i, n) = C(n) + E(n) L(i, n)

and the unobservable bone frame gives their positions relative to the bone (eq. 3)::

    G(i, n) = P(n) + O(n) R(i, n).

Each coordinate j of each marker i follows a parametrised trajectory over the bone (eq. 6)::

    R_hat(i, j, n) = d(a_ij, n) = R_ref(i, j) + sum_k a_ijk B_k(n),      B_k(n_ref) = 0,

where R_ref is the marker layout of the reference posture in its own cluster frame. The bone
frame is *defined* as the cluster frame of the reference posture (DESIGN.md; Table 1), so the
reference posture is an observation of the bone system: the trajectory passes through R_ref at the
reference frame. The basis is pinned there (each basis function minus its value at n_ref), so this
holds exactly by construction and no constant term is free.

Given R_hat(., n) for the markers seen in frame n, E_cb(n) and C_cb(n) are its principal frame
(unit masses, centre of mass and principal axes of inertia, ascending moments, right-handed, as in
`cluster.cluster_frames`), and its local positions are (eq. 7)::

    L_hat(i, n) = E_cb(n)^T (R_hat(i, n) - C_cb(n)).

The coefficients a minimise the chi-square of eq. 8 (`scipy.optimize.least_squares`, with the
analytic Jacobian of the principal frame), unseen markers counting with weight 0. Then (eq. 5)::

    O(n) = E(n) E_cb(n)^T,     P(n) = C(n) - O(n) C_cb(n).

Signs of E_cb(n): principal axes are defined up to sign. Each axis of E_cb(n) takes the sign that
agrees with ``O_rigid(n)^T E(n)``, the rigid (Spoor & Veldpaus) estimate of E_cb; whatever signs
E(n) carries, O(n) is then the same. At the reference frame E_cb = I and C_cb = 0, so the bone
pose there is the reference cluster frame exactly.

What the data can and cannot tell (the gauge)
---------------------------------------------
L_hat depends only on the *shape* of R_hat(n): moving all modelled markers together rigidly over
the bone, R_hat(n) -> Q(n) R_hat(n) + t(n), leaves every L_hat, hence the chi-square, unchanged,
while it moves the bone estimate by Q(n)^-1. The principal-frame construction of E_cb and C_cb
fixes the frame *given* R_hat, but not this common motion of the markers over the bone: a common
rigid slide of the whole cluster cannot be told from bone motion (a limitation of every
skin-marker method; the estimate then equals the rigid fit's).

* Translation: a common translation t(n) is exactly invisible, so it is fixed by convention: the
  modelled markers' centre of mass stays fixed to the bone (sum_i a_ijk = 0), as in the rigid fit.
  The bone origin (the reference cluster's centre) is therefore placed where the rigid fit places
  it; interval deformation corrects orientation, not the common translation.
* Rotation: a common rotation whose first-order part lies in the span of the basis changes the
  modelled shape only at second order (its products with the deformation and its own curvature
  fall outside the span), so eq. 8 determines it, but weakly. With a form that represents the
  artefact exactly, several independent patterns of marker motion and a well measured reference
  posture, the minimum is sharp and the orientation error falls far below the rigid fit's. When the
  form does not match the artefact to well below the noise, when every marker follows the same
  temporal pattern (then the rotation is a function of the same variable and nearly in the span),
  when the order is high, or when the reference posture is a single noisy frame, the rotation is
  poorly determined and the estimate can be much *worse* than the rigid fit (a validation against
  video-fluoroscopy, IS4TM 2003, LNCS 2673 pp. 293-301, found the same strong dependence on the
  modelling form). `IntervalResult.orientation_sd_deg` reports how firmly the data fix the
  orientation in each frame; it measures noise, not a mismatch of the form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import legendre
from scipy.optimize import least_squares
from scipy.sparse.linalg import LinearOperator

from ..errors import SkelError
from ..geometry import fit_rigid, make_transform
from .cluster import cluster_frames, principal_frame

FORMS = ("harmonic", "poly", "flexion")


@dataclass(frozen=True)
class IntervalResult:
    """Bone poses and the fitted marker trajectories of interval deformation.

    Attributes
    ----------
    T_world_bone : ndarray of shape (N, 4, 4)
        Bone poses (eq. 5), mm; the bone frame is the cluster frame of the reference posture.
        NaN as a whole in frames with fewer than 3 markers seen (or no basis value).
    params : ndarray of shape (K, M, 3)
        a_ijk, mm: the coefficient of basis function k for coordinate j of marker i, bone frame.
    basis : ndarray of shape (N, K)
        B_k(n), the pinned basis (zero at the reference frame); NaN where undefined.
    R_ref : ndarray of shape (M, 3)
        The reference layout in the bone frame, mm.
    reference_frame : int
        n_ref, the frame at which the trajectories pass through R_ref.
    chi2 : float
        Eq. 8 at the solution (dimensionless, with the given sigma).
    residual_rms_mm : float
        RMS of L - L_hat over the seen coordinates of the frames used, mm.
    n_iterations : int
        Jacobian evaluations of the optimiser.
    success : bool
        The optimiser met a convergence criterion.
    used : ndarray of shape (N,), bool
        Frames that entered the chi-square (valid cluster frame). Other frames with at least 3
        markers get their pose from a least-squares rigid fit of R_hat(n) to G(n).
    orientation_sd_deg : ndarray of shape (N,)
        Linearised standard deviation of the bone orientation (total angle, degrees) from the
        curvature of eq. 8 and the residual level: how firmly the data fix the correction in
        each frame. Large values (comparable to the correction itself) mean the functional form
        leaves the bone orientation nearly undetermined (see the module notes); inf where the
        problem is singular, NaN in frames not used.
    message : str
        The optimiser's message.
    """

    T_world_bone: np.ndarray
    params: np.ndarray
    basis: np.ndarray
    R_ref: np.ndarray
    reference_frame: int
    chi2: float
    residual_rms_mm: float
    n_iterations: int
    success: bool
    used: np.ndarray
    orientation_sd_deg: np.ndarray
    message: str = ""

    @property
    def R_hat(self) -> np.ndarray:
        """Modelled marker positions relative to the bone, R_hat(i, n) (eq. 6), (N, M, 3) mm."""
        return self.R_ref + np.einsum("nk,kmj->nmj", self.basis, self.params)


# ---------------------------------------------------------------------------------------------
# basis functions d(a, n)

def _legendre(x: np.ndarray, x_ref: float, order: int, lo: float, hi: float) -> np.ndarray:
    """Legendre polynomials P_1..P_order of x mapped from [lo, hi] to [-1, 1], minus their value
    at x_ref (orthogonal, well conditioned columns; the constant is pinned, not free)."""
    half = 0.5 * (hi - lo)
    mid = 0.5 * (hi + lo)
    u = (x - mid) / half
    u_ref = (x_ref - mid) / half
    values = legendre.legvander(u, order)[:, 1:]
    return values - legendre.legvander(np.array([u_ref]), order)[:, 1:]


def _basis(form: str, order: int, n_ref: int, time: np.ndarray, period: float,
           flexion: np.ndarray | None, flexion_ref: float | None) -> np.ndarray:
    if form == "harmonic":
        phase = 2.0 * np.pi * (time - time[0]) / period
        h = np.arange(1, order + 1)
        angle = phase[:, None] * h
        angle_ref = angle[n_ref]
        cos = np.cos(angle) - np.cos(angle_ref)
        sin = np.sin(angle) - np.sin(angle_ref)
        return np.stack([cos, sin], axis=2).reshape(len(time), 2 * order)
    if form == "poly":
        return _legendre(time, time[n_ref], order, time[0], time[-1])
    # flexion
    finite = np.isfinite(flexion)
    lo, hi = np.min(flexion[finite]), np.max(flexion[finite])
    lo, hi = min(lo, flexion_ref), max(hi, flexion_ref)
    if hi - lo <= 0:
        raise SkelError("expected a flexion angle that varies over the trial, got a constant "
                        f"{lo:g} deg", field="flexion_deg")
    out = np.full((len(flexion), order), np.nan)
    out[finite] = _legendre(flexion[finite], flexion_ref, order, lo, hi)
    return out


# ---------------------------------------------------------------------------------------------
# the principal frame of R_hat and its derivative

def _principal_local(X: np.ndarray, w: np.ndarray, sign_ref: np.ndarray):
    """Principal frame of X (F, M, 3) with masses w (F, M) and its local coordinates (eq. 7).

    Returns V (F, 3, 3) = E_cb (columns = axes, ascending moments, right-handed, first two axes
    signed to agree with ``sign_ref``), c (F, 3) = C_cb, moments (F, 3), local (F, M, 3).
    """
    W = w.sum(axis=1)
    c = (w[:, None, :] @ X)[:, 0] / W[:, None]
    Y = X - c[:, None, :]
    S = np.swapaxes(Y * w[:, :, None], 1, 2) @ Y
    inertia = np.trace(S, axis1=1, axis2=2)[:, None, None] * np.eye(3) - S
    moments, V = np.linalg.eigh(inertia)
    flip = np.sum(V[:, :, :2] * sign_ref[:, :, :2], axis=1) < 0
    V[:, :, :2] = np.where(flip[:, None, :], -V[:, :, :2], V[:, :, :2])
    V[:, :, 2] = np.cross(V[:, :, 0], V[:, :, 1])
    local = Y @ V
    return V, c, moments, local


def _local_jacobian(V, moments, local, w):
    """d L_hat(i, a) / d X(m, b) per frame, shape (F, M, 3, M, 3).

    With u_m = V^T dX_m, first-order eigenvector perturbation gives dV = V Omega,
    Omega_aq = -sum_m w_m (u_ma l_mq + l_ma u_mq) / (lambda_q - lambda_a), and
    dL_i = u_i - mean_w(u) - Omega l_i.
    """
    F, M = w.shape
    W = w.sum(axis=1)
    gap = moments[:, None, :] - moments[:, :, None]           # lambda_q - lambda_a at [a, q]
    off = ~np.eye(3, dtype=bool)
    gamma = np.where(off, 1.0 / np.where(off, gap, 1.0), 0.0)  # (F, 3, 3), zero diagonal
    lw = local * w[:, :, None]
    # dL_ia / du_mp = (delta_im - w_m / W) delta_ap                      (centre)
    #               + delta_ap w_m sum_q gamma_aq l_iq l_mq + w_m gamma_ap l_ip l_ma   (axes)
    D = np.zeros((F, M, 3, M, 3))
    centre = np.eye(M)[None] - (w / W[:, None])[:, None, :]
    T1 = ((local[:, :, None, :] * gamma[:, None, :, :]).reshape(F, M * 3, 3)
          @ np.swapaxes(lw, 1, 2)).reshape(F, M, 3, M)
    for a in range(3):
        D[:, :, a, :, a] = centre + T1[:, :, a, :]
    D += (gamma[:, None, :, None, :] * local[:, :, None, None, :]
          * np.swapaxes(lw, 1, 2)[:, None, :, :, None])
    # du_mp / dX_mb = V_bp
    return (D.reshape(F, M * 3 * M, 3) @ np.swapaxes(V, 1, 2)).reshape(F, M, 3, M, 3)


def _axes_sensitivity(V, moments, local, w):
    """d vee(Omega) / d X(m, b) per frame, shape (F, 3, M, 3): the first-order rotation of the
    principal axes (dV = V Omega) when the points move (see `_local_jacobian`)."""
    F, M = w.shape
    out = np.zeros((F, 3, M, 3))
    eye3 = np.eye(3)
    for c, (a, q) in enumerate(((2, 1), (0, 2), (1, 0))):
        gamma = 1.0 / (moments[:, q] - moments[:, a])
        coef = -(gamma[:, None, None] * w[:, :, None]) * (
            eye3[a] * local[:, :, q, None] + eye3[q] * local[:, :, a, None])  # d/du_m (F, M, 3)
        out[:, c] = coef @ np.swapaxes(V, 1, 2)
    return out


def _orientation_sd(Jf, B, V, moments, local, w, Z, scale):
    """Per-frame linearised standard deviation (deg) of the bone orientation: the Gauss-Newton
    covariance of the coefficients, scale * (J^T J)^-1, carried through the rotation of E_cb."""
    K, Q = B.shape[1], Jf.shape[2]
    JtJ = np.einsum("fk,fl,fqr->kqlr", B, B, np.swapaxes(Jf, 1, 2) @ Jf).reshape(K * Q, K * Q)
    try:
        cov = scale * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        return np.full(len(B), np.inf)
    G = np.swapaxes(_axes_sensitivity(V, moments, local, w), 2, 3) @ Z   # (F, 3, 3, M - 1)
    G = np.swapaxes(G, 2, 3).reshape(len(B), 3, Q)
    G = (B[:, None, :, None] * G[:, :, None, :]).reshape(len(B), 3, K * Q)
    var = np.einsum("fcp,pr,fcr->f", G, cov, G)
    return np.degrees(np.sqrt(np.maximum(var, 0.0)))


# ---------------------------------------------------------------------------------------------

def _check_xyz(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise SkelError(f"expected marker positions of shape (N, M, 3), got {xyz.shape}",
                        field="xyz")
    if np.isinf(xyz).any():
        raise SkelError("expected finite positions or NaN (unseen), found infinite values",
                        field="xyz")
    if xyz.shape[1] < 4:
        raise SkelError(f"expected at least 4 markers in the cluster (3 define only a rigid "
                        f"frame, no deformation), got {xyz.shape[1]}", field="xyz")
    if xyz.shape[0] < 2:
        raise SkelError(f"expected at least 2 frames, got {xyz.shape[0]}", field="xyz")
    return xyz


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise SkelError(f"expected a positive integer, got {order!r}", field="order")
    return int(order)


def _frame_index(value, n_frames: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SkelError(f"expected a frame index (int), got {value!r}", field=name)
    index = int(value)
    if index < 0:
        index += n_frames
    if not 0 <= index < n_frames:
        raise SkelError(f"expected a frame index in [0, {n_frames}), got {value}", field=name)
    return index


def interval_poses(xyz, *, reference_frame: int | None = None,
                   reference: np.ndarray | None = None, form: str = "harmonic", order: int = 2,
                   period_s: float | None = None, time=None, flexion_deg=None,
                   reference_flexion_deg: float | None = None, basis=None, sigma=1.0,
                   equal_tol: float = 0.05, max_nfev: int | None = None) -> IntervalResult:
    """Bone poses of one segment by interval deformation (paper eq. 2-8).

    Parameters
    ----------
    xyz : ndarray of shape (N, M, 3)
        G(i, n), world positions of the segment's M >= 4 markers, mm; NaN = not seen (weight 0).
    reference_frame : int, optional
        n_ref, the frame in which the markers sit at their reference positions over the bone.
        Without ``reference`` the reference posture is this frame of ``xyz`` (all markers must be
        seen there); default the first frame in which all are seen.
    reference : ndarray of shape (M, 3) or int, optional
        World positions in the reference posture, best the mean of a static trial; the bone frame
        is their cluster frame. (An int is taken as ``reference_frame``.) If ``reference_frame``
        is not given, n_ref is the frame of ``xyz`` whose cluster shape is closest to the
        reference (smallest rigid-fit RMS). The trajectories are pinned to the reference, so its
        noise is not averaged out: with a single noisy frame as reference much of the gain over
        the rigid fit is lost.
    form : {"harmonic", "poly", "flexion"}
        d(a, n): a Fourier series of the cycle (``order`` harmonics, 2 x order coefficients per
        coordinate), a polynomial of degree ``order`` in normalised time (Legendre basis), or a
        polynomial of degree ``order`` in the knee flexion angle ``flexion_deg``.
    order : int
        Number of harmonics, or polynomial degree (>= 1).
    period_s : float, optional
        Period of the harmonic form in seconds; default the trial duration, N frame intervals
        (frame N would repeat frame 0).
    time : ndarray of shape (N,), optional
        Frame times in seconds, strictly increasing; default 0, 1, ..., N - 1 (frame units, then
        ``period_s`` cannot be given).
    flexion_deg : ndarray of shape (N,), optional
        Knee flexion angle per frame, degrees (required by ``form="flexion"``), e.g. from a first
        rigid estimate. NaN frames get no pose.
    reference_flexion_deg : float, optional
        Flexion of the reference posture; default ``flexion_deg[n_ref]``.
    basis : ndarray of shape (N, K), optional
        A functional form of one's own instead of ``form``/``order``: B_k(n) for K functions
        (e.g. muscle activations, or the temporal modes of a known artefact); they are pinned
        by subtracting their value at n_ref. NaN frames get no pose.
    sigma : float or ndarray broadcastable to (N, M, 3)
        sigma(i, j, n) of eq. 8, mm (> 0).
    equal_tol : float
        Near-equal-moment tolerance of the cluster frames (see `cluster.cluster_frames`).
    max_nfev : int, optional
        Cap on function evaluations of the optimiser (default scipy's).

    Returns
    -------
    IntervalResult

    Raises
    ------
    SkelError
        Bad shapes, fewer than 4 markers, an unknown form, ``form="flexion"`` without
        ``flexion_deg``, an order too high for the frames, or a reference posture whose frame is
        undefined.
    """
    xyz = _check_xyz(xyz)
    n_frames, n_markers = xyz.shape[:2]
    if form not in FORMS:
        raise SkelError(f"expected one of {list(FORMS)}, got {form!r}", field="form")
    order = _check_order(order)
    given = None
    if basis is not None:
        given = np.asarray(basis, dtype=float)
        if given.ndim != 2 or given.shape[0] != n_frames or given.shape[1] < 1 \
                or np.isinf(given).any():
            raise SkelError(f"expected basis values of shape ({n_frames}, K), finite or NaN, "
                            f"got shape {given.shape}", field="basis")
        form = "given"
    seen = np.isfinite(xyz).all(axis=-1)
    complete = seen.all(axis=1)

    if time is None:
        if period_s is not None:
            raise SkelError("period_s in seconds needs the frame times (time=...)",
                            field="period_s")
        time = np.arange(n_frames, dtype=float)
    else:
        time = np.asarray(time, dtype=float)
        if time.shape != (n_frames,) or not np.all(np.isfinite(time)):
            raise SkelError(f"expected {n_frames} finite times, got shape {time.shape}",
                            field="time")
        if not np.all(np.diff(time) > 0):
            raise SkelError("expected strictly increasing times (seconds)", field="time")
    if period_s is None:
        period = n_frames * float(np.median(np.diff(time)))
    else:
        period = float(period_s)
        if not (np.isfinite(period) and period > 0):
            raise SkelError(f"expected a positive period, got {period_s!r}", field="period_s")

    flexion = None
    if form == "flexion":
        if flexion_deg is None:
            raise SkelError('form="flexion" needs the knee flexion angle per frame',
                            field="flexion_deg")
        flexion = np.asarray(flexion_deg, dtype=float)
        if flexion.shape != (n_frames,) or np.isinf(flexion).any():
            raise SkelError(f"expected {n_frames} angles in degrees (NaN = unknown), got shape "
                            f"{flexion.shape}", field="flexion_deg")
        if not np.isfinite(flexion).any():
            raise SkelError("expected some finite angles, all are NaN", field="flexion_deg")

    sigma = np.asarray(sigma, dtype=float)
    try:
        sigma = np.broadcast_to(sigma, xyz.shape)
    except ValueError:
        raise SkelError(f"expected a value broadcastable to {xyz.shape}, got shape "
                        f"{sigma.shape}", field="sigma") from None
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise SkelError("expected finite, positive standard deviations (mm)", field="sigma")

    # -- the reference posture: the bone frame and R_ref
    if isinstance(reference, (int, np.integer)) and not isinstance(reference, bool):
        if reference_frame is not None and reference_frame != reference:
            raise SkelError(f"got reference={reference} and reference_frame={reference_frame}: "
                            "give the reference frame once", field="reference")
        reference_frame, reference = reference, None
    if reference is not None:
        ref_xyz = np.asarray(reference, dtype=float)
        if ref_xyz.shape != (n_markers, 3) or not np.all(np.isfinite(ref_xyz)):
            raise SkelError(f"expected finite positions of all {n_markers} markers, shape "
                            f"({n_markers}, 3), got {ref_xyz.shape}", field="reference")
    if reference_frame is not None:
        n_ref = _frame_index(reference_frame, n_frames, "reference_frame")
        if reference is None:
            if not complete[n_ref]:
                raise SkelError(f"the reference frame {n_ref} must see all {n_markers} markers, "
                                f"it sees {int(seen[n_ref].sum())}", field="reference_frame")
            ref_xyz = xyz[n_ref]
    elif reference is None:
        if not complete.any():
            raise SkelError("no frame sees all markers: give the reference posture",
                            field="reference")
        n_ref = int(np.argmax(complete))
        ref_xyz = xyz[n_ref]
    ref = principal_frame(ref_xyz, equal_tol=equal_tol)
    E_ref, C_ref = ref.axes[0], ref.centre[0]
    R_ref = (ref_xyz - C_ref) @ E_ref

    frames = cluster_frames(xyz, reference_axes=E_ref, equal_tol=equal_tol)
    T_rigid, rigid_rms = fit_rigid(R_ref, xyz)
    if reference_frame is None and reference is not None:
        candidates = complete & np.isfinite(rigid_rms)
        if not candidates.any():
            candidates = np.isfinite(rigid_rms)
        if not candidates.any():
            raise SkelError("no frame sees 3 markers", field="xyz")
        n_ref = int(np.flatnonzero(candidates)[np.argmin(rigid_rms[candidates])])

    if form == "flexion":
        if reference_flexion_deg is None:
            flexion_ref = float(flexion[n_ref])
            if not np.isfinite(flexion_ref):
                raise SkelError(f"the flexion angle at the reference frame {n_ref} is NaN: give "
                                "reference_flexion_deg", field="flexion_deg")
        else:
            flexion_ref = float(reference_flexion_deg)
            if not np.isfinite(flexion_ref):
                raise SkelError(f"expected a finite angle, got {reference_flexion_deg!r}",
                                field="reference_flexion_deg")
    else:
        flexion_ref = None
    if given is None:
        basis = _basis(form, order, n_ref, time, period, flexion, flexion_ref)
    else:
        if not np.isfinite(given[n_ref]).all():
            raise SkelError(f"the basis is NaN at the reference frame {n_ref}", field="basis")
        basis = given - given[n_ref]
    n_basis = basis.shape[1]

    used = frames.valid & np.isfinite(basis).all(axis=1)
    n_used = int(used.sum())
    if n_used == 0:
        raise SkelError("no frame has a defined cluster frame (3 markers seen, distinct "
                        "principal moments)", field="xyz")
    B = basis[used]
    rank = np.linalg.matrix_rank(B, tol=1e-8 * max(1.0, np.abs(B).max()) * len(B))
    if rank < n_basis:
        what = "the given basis" if given is not None else f"order {order} of the {form} form"
        raise SkelError(f"{what} needs {n_basis} independent basis values over the frames, "
                        f"the {n_used} usable frames give {rank}: "
                        + ("use fewer functions" if given is not None else "lower the order"),
                        field="basis" if given is not None else "order")

    # -- observations (eq. 2) and weights
    w = seen[used].astype(float)
    L = frames.local(xyz)[used]
    inv_sigma = np.where(seen[used][..., None], 1.0 / sigma[used], 0.0)
    L = np.where(seen[used][..., None], L, 0.0)
    E = frames.axes[used]
    sign_ref = np.swapaxes(T_rigid[used, :3, :3], 1, 2) @ E   # rigid estimate of E_cb
    sign_ref[~np.isfinite(sign_ref).all(axis=(1, 2))] = np.eye(3)
    n_q = (n_markers - 1) * 3
    n_obs = int(seen[used].sum()) * 3
    if n_obs < n_basis * n_q:
        raise SkelError(f"{n_obs} observed coordinates cannot determine {n_basis * n_q} "
                        "coefficients: lower the order", field="order")

    # A common translation of all modelled markers over the bone is invisible in L_hat (the
    # translational gauge, exactly flat): fix it by keeping their centre of mass fixed to the
    # bone, sum_i a_ijk = 0, as the rigid fit does. Z spans the zero-sum marker combinations.
    Z = np.linalg.svd(np.eye(n_markers) - 1.0 / n_markers)[0][:, :n_markers - 1]

    def coefficients(p):
        return np.einsum("mq,kqj->kmj", Z, p.reshape(n_basis, n_markers - 1, 3))

    def model(p):
        X = R_ref + (B @ coefficients(p).reshape(n_basis, n_markers * 3)).reshape(
            n_used, n_markers, 3)
        return X, _principal_local(X, w, sign_ref)

    n_r = n_used * n_markers * 3

    def fun(p):
        _, (_, _, _, local) = model(p)
        return ((L - local) * inv_sigma).ravel()

    def frame_jacobian(p):
        """d residual(n, i, a) / d p(q) at frame n, before the basis factor: (F, 3M, Q)."""
        _, (V, _, moments, local) = model(p)
        J = _local_jacobian(V, moments, local, w)                 # (F, M, 3, M, 3)
        J = np.swapaxes(J, 3, 4) @ Z                             # (F, M, 3, 3, M - 1)
        J = np.swapaxes(J, 3, 4) * -inv_sigma[:, :, :, None, None]
        return J.reshape(n_used, n_markers * 3, n_q)

    def jac_operator(p):
        # The Jacobian is dense (every frame sees every coefficient through the principal
        # frame) but structured: J(n) = J_frame(n) (x) B(n). Applied matrix-free, its cost is
        # linear in frames and needs no (N x 3M) x (K x Q) array.
        Jf = frame_jacobian(p)

        def matvec(v):
            dq = B @ np.reshape(v, (n_basis, n_q))
            return (Jf @ dq[:, :, None]).ravel()

        def rmatvec(g):
            h = np.reshape(g, (n_used, 1, n_markers * 3)) @ Jf
            return (B.T @ h[:, 0]).ravel()

        shape = (n_r, n_basis * n_q)
        return LinearOperator(shape, matvec=matvec, rmatvec=rmatvec, dtype=float)

    # Start from the trajectories that the local positions themselves suggest, L(n) - R_ref
    # fitted by the basis marker by marker (the deformation seen in the cluster frame): it has
    # the right shape change, and the optimiser then moves it along the weak directions.
    start = np.zeros((n_basis, n_markers, 3))
    for i in range(n_markers):
        rows = seen[used][:, i]
        if rows.sum() >= n_basis:
            start[:, i] = np.linalg.lstsq(B[rows], L[rows, i] - R_ref[i], rcond=None)[0]
    x0 = np.einsum("mq,kmj->kqj", Z, start).ravel()
    # Scale each coefficient by its Jacobian column norm (x_scale="jac" is not available for
    # a LinearOperator Jacobian).
    Jf0 = frame_jacobian(x0)
    col = np.sqrt((B ** 2).T @ (Jf0 ** 2).sum(axis=1)).ravel()
    scale = 1.0 / np.where(col > 0, col, 1.0)
    sol = least_squares(fun, x0, jac=jac_operator, method="trf", tr_solver="lsmr",
                        x_scale=scale, ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev,
                        tr_options={"atol": 1e-12, "btol": 1e-12})
    params = coefficients(sol.x)

    # -- bone poses (eq. 5)
    _, (V, c, moments, local) = model(sol.x)
    O = E @ np.swapaxes(V, 1, 2)
    P = frames.centre[used] - np.einsum("fij,fj->fi", O, c)
    T = np.full((n_frames, 4, 4), np.nan)
    T[used] = make_transform(O, P)
    rest = ~used & np.isfinite(basis).all(axis=1) & (seen.sum(axis=1) >= 3)
    if rest.any():
        R_hat_rest = R_ref + np.einsum("nk,kmj->nmj", basis[rest], params)
        T[rest] = fit_rigid(R_hat_rest, xyz[rest])[0]

    resid = (L - local)[seen[used]]
    chi2 = float(np.sum(sol.fun ** 2))
    n_params = n_basis * n_q
    sd = np.full(n_frames, np.nan)
    sd[used] = _orientation_sd(frame_jacobian(sol.x), B, V, moments, local, w, Z,
                               chi2 / max(n_obs - n_params, 1))
    return IntervalResult(
        T_world_bone=T, params=params, basis=basis, R_ref=R_ref, reference_frame=n_ref,
        chi2=chi2, residual_rms_mm=float(np.sqrt(np.mean(resid ** 2))) if resid.size else 0.0,
        n_iterations=int(sol.njev), success=bool(sol.success), used=used,
        orientation_sd_deg=sd, message=str(sol.message))


__all__ = ["IntervalResult", "interval_poses", "FORMS"]
