"""Interval deformation: bone poses from a deforming marker cluster (Alexander & Andriacchi 2001;
paper section 2.3, eq. 2-8).

Each coordinate of each marker follows a parametrised trajectory over the bone,
``R_hat(i, j, n) = R_ref(i, j) + sum_k a_ijk B_k(n)`` with ``B_k(n_ref) = 0`` (eq. 6,
`interval_basis`); the bone frame is the cluster frame of the reference posture. The coefficients
minimise the chi-square of eq. 8 between the observed local positions and those of R_hat's
principal frame (`interval_frame`), unseen markers with weight 0; the bone pose follows by eq. 5.
A common rigid slide of the whole cluster cannot be told from bone motion: its translation is
fixed by keeping the markers' centre of mass on the bone, its rotation is only weakly determined,
which `IntervalResult.orientation_sd_deg` reports. The model, the gauge and when the method does
worse than the rigid fit: docs/mocap.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse.linalg import LinearOperator

from ..errors import SkelError
from ..geometry import fit_rigid, make_transform
from ..types import Markers
from .cluster import cluster_frames, principal_frame
from .interval_basis import FORMS, check_form, check_rank, pinned_basis
from .interval_frame import local_jacobian, orientation_sd, principal_local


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
        leaves the bone orientation nearly undetermined (docs/mocap.md); inf where the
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
# checks of what `Markers` does not know

def _as_markers(xyz, time) -> Markers:
    """The trial as `Markers` (which checks the positions' shape and values, then the times) of a
    cluster of at least 4 markers in at least 2 frames; frame units when ``time`` is None."""
    xyz = np.asarray(xyz, dtype=float)
    n_frames, n_markers = (xyz.shape + (0, 0))[:2]
    names = tuple(f"marker {i}" for i in range(n_markers))
    markers = Markers(names, np.arange(n_frames, dtype=float), xyz)
    if n_markers < 4:
        raise SkelError(f"expected at least 4 markers in the cluster (3 define only a rigid "
                        f"frame, no deformation), got {n_markers}", field="xyz")
    if n_frames < 2:
        raise SkelError(f"expected at least 2 frames, got {n_frames}", field="xyz")
    if time is None:
        return markers
    if np.shape(time) != (n_frames,):
        raise SkelError(f"expected {n_frames} finite times, got shape {np.shape(time)}",
                        field="time")
    return replace(markers, time=time)


def _period(time: np.ndarray, period_s, times_given: bool) -> float:
    if period_s is None:
        return len(time) * float(np.median(np.diff(time)))
    if not times_given:
        raise SkelError("period_s in seconds needs the frame times (time=...)",
                        field="period_s")
    period = float(period_s)
    if not (np.isfinite(period) and period > 0):
        raise SkelError(f"expected a positive period, got {period_s!r}", field="period_s")
    return period


def _flexion(form: str, flexion_deg, n_frames: int):
    if form != "flexion":
        return None
    if flexion_deg is None:
        raise SkelError('form="flexion" needs the knee flexion angle per frame',
                        field="flexion_deg")
    flexion = np.asarray(flexion_deg, dtype=float)
    if flexion.shape != (n_frames,) or np.isinf(flexion).any():
        raise SkelError(f"expected {n_frames} angles in degrees (NaN = unknown), got shape "
                        f"{flexion.shape}", field="flexion_deg")
    if not np.isfinite(flexion).any():
        raise SkelError("expected some finite angles, all are NaN", field="flexion_deg")
    return flexion


def _sigma(sigma, shape) -> np.ndarray:
    sigma = np.asarray(sigma, dtype=float)
    try:
        sigma = np.broadcast_to(sigma, shape)
    except ValueError:
        raise SkelError(f"expected a value broadcastable to {shape}, got shape "
                        f"{sigma.shape}", field="sigma") from None
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise SkelError("expected finite, positive standard deviations (mm)", field="sigma")
    return sigma


def _frame_index(value, n_frames: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SkelError(f"expected a frame index (int), got {value!r}", field=name)
    index = int(value)
    if index < 0:
        index += n_frames
    if not 0 <= index < n_frames:
        raise SkelError(f"expected a frame index in [0, {n_frames}), got {value}", field=name)
    return index


def _reference_posture(xyz, reference, reference_frame):
    """``(n_ref or None, ref_xyz)``: the reference frame (None when only the posture is given:
    it is chosen later, `_closest_frame`) and the world positions of the reference posture."""
    n_frames, n_markers = xyz.shape[:2]
    seen = np.isfinite(xyz).all(axis=-1)
    complete = seen.all(axis=1)
    if isinstance(reference, (int, np.integer)) and not isinstance(reference, bool):
        if reference_frame is not None and reference_frame != reference:
            raise SkelError(f"got reference={reference} and reference_frame={reference_frame}: "
                            "give the reference frame once", field="reference")
        reference_frame, reference = reference, None
    n_ref, ref_xyz = None, None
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
    return n_ref, ref_xyz


def _closest_frame(complete, rigid_rms) -> int:
    """The frame whose cluster shape is closest to the reference (smallest rigid-fit RMS),
    among the complete frames if any."""
    candidates = complete & np.isfinite(rigid_rms)
    if not candidates.any():
        candidates = np.isfinite(rigid_rms)
    if not candidates.any():
        raise SkelError("no frame sees 3 markers", field="xyz")
    return int(np.flatnonzero(candidates)[np.argmin(rigid_rms[candidates])])


# ---------------------------------------------------------------------------------------------
# the fit of eq. 8

class _Fit:
    """The chi-square of eq. 8 over the coefficients p of the zero-sum marker combinations, its
    frame-wise Jacobian and the matrix-free operator of the full one."""

    def __init__(self, B, R_ref, L, w, inv_sigma, sign_ref):
        self.B, self.R_ref, self.L, self.w = B, R_ref, L, w
        self.inv_sigma, self.sign_ref = inv_sigma, sign_ref
        self.n_used, self.n_basis = B.shape
        self.n_markers = len(R_ref)
        self.n_q = (self.n_markers - 1) * 3
        # A common translation of all modelled markers over the bone is invisible in L_hat (the
        # translational gauge, exactly flat): fix it by keeping their centre of mass fixed to
        # the bone, sum_i a_ijk = 0, as the rigid fit does. Z spans the zero-sum combinations.
        m = self.n_markers
        self.Z = np.linalg.svd(np.eye(m) - 1.0 / m)[0][:, :m - 1]

    def coefficients(self, p):
        return np.einsum("mq,kqj->kmj", self.Z, p.reshape(self.n_basis, self.n_markers - 1, 3))

    def model(self, p):
        X = self.R_ref + (self.B @ self.coefficients(p).reshape(
            self.n_basis, self.n_markers * 3)).reshape(self.n_used, self.n_markers, 3)
        return X, principal_local(X, self.w, self.sign_ref)

    def fun(self, p):
        _, (_, _, _, local) = self.model(p)
        return ((self.L - local) * self.inv_sigma).ravel()

    def frame_jacobian(self, p):
        """d residual(n, i, a) / d p(q) at frame n, before the basis factor: (F, 3M, Q)."""
        _, (V, _, moments, local) = self.model(p)
        J = local_jacobian(V, moments, local, self.w)            # (F, M, 3, M, 3)
        J = np.swapaxes(J, 3, 4) @ self.Z                        # (F, M, 3, 3, M - 1)
        J = np.swapaxes(J, 3, 4) * -self.inv_sigma[:, :, :, None, None]
        return J.reshape(self.n_used, self.n_markers * 3, self.n_q)

    def jac_operator(self, p):
        # The Jacobian is dense (every frame sees every coefficient through the principal
        # frame) but structured: J(n) = J_frame(n) (x) B(n). Applied matrix-free, its cost is
        # linear in frames and needs no (N x 3M) x (K x Q) array.
        Jf = self.frame_jacobian(p)
        B, n_basis, n_q = self.B, self.n_basis, self.n_q

        def matvec(v):
            dq = B @ np.reshape(v, (n_basis, n_q))
            return (Jf @ dq[:, :, None]).ravel()

        def rmatvec(g):
            h = np.reshape(g, (self.n_used, 1, self.n_markers * 3)) @ Jf
            return (B.T @ h[:, 0]).ravel()

        shape = (self.n_used * self.n_markers * 3, n_basis * n_q)
        return LinearOperator(shape, matvec=matvec, rmatvec=rmatvec, dtype=float)

    def start(self, seen):
        """The trajectories that the local positions themselves suggest, L(n) - R_ref fitted by
        the basis marker by marker (the deformation seen in the cluster frame): it has the right
        shape change, and the optimiser then moves it along the weak directions."""
        start = np.zeros((self.n_basis, self.n_markers, 3))
        for i in range(self.n_markers):
            rows = seen[:, i]
            if rows.sum() >= self.n_basis:
                start[:, i] = np.linalg.lstsq(self.B[rows], self.L[rows, i] - self.R_ref[i],
                                              rcond=None)[0]
        return np.einsum("mq,kmj->kqj", self.Z, start).ravel()

    def solve(self, x0, max_nfev):
        # Scale each coefficient by its Jacobian column norm (x_scale="jac" is not available for
        # a LinearOperator Jacobian).
        Jf0 = self.frame_jacobian(x0)
        col = np.sqrt((self.B ** 2).T @ (Jf0 ** 2).sum(axis=1)).ravel()
        scale = 1.0 / np.where(col > 0, col, 1.0)
        return least_squares(self.fun, x0, jac=self.jac_operator, method="trf",
                             tr_solver="lsmr", x_scale=scale, ftol=1e-12, xtol=1e-12,
                             gtol=1e-12, max_nfev=max_nfev,
                             tr_options={"atol": 1e-12, "btol": 1e-12})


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
    markers = _as_markers(xyz, time)
    xyz = markers.xyz
    n_frames, n_markers = xyz.shape[:2]
    form, order, given = check_form(form, order, basis, n_frames)
    period = _period(markers.time, period_s, time is not None)
    time = markers.time
    flexion = _flexion(form, flexion_deg, n_frames)
    sigma = _sigma(sigma, xyz.shape)
    seen = np.isfinite(xyz).all(axis=-1)

    # -- the reference posture: the bone frame and R_ref
    n_ref, ref_xyz = _reference_posture(xyz, reference, reference_frame)
    ref = principal_frame(ref_xyz, equal_tol=equal_tol)
    E_ref, C_ref = ref.axes[0], ref.centre[0]
    R_ref = (ref_xyz - C_ref) @ E_ref
    frames = cluster_frames(xyz, reference_axes=E_ref, equal_tol=equal_tol)
    T_rigid, rigid_rms = fit_rigid(R_ref, xyz)
    if n_ref is None:
        n_ref = _closest_frame(seen.all(axis=1), rigid_rms)
    basis = pinned_basis(form, order, n_ref, time, period, flexion, reference_flexion_deg, given)
    n_basis = basis.shape[1]

    used = frames.valid & np.isfinite(basis).all(axis=1)
    if not used.any():
        raise SkelError("no frame has a defined cluster frame (3 markers seen, distinct "
                        "principal moments)", field="xyz")
    B = basis[used]
    check_rank(B, form=form, order=order)

    # -- observations (eq. 2) and weights
    seen_used = seen[used]
    L = np.where(seen_used[..., None], frames.local(xyz)[used], 0.0)
    inv_sigma = np.where(seen_used[..., None], 1.0 / sigma[used], 0.0)
    E = frames.axes[used]
    sign_ref = np.swapaxes(T_rigid[used, :3, :3], 1, 2) @ E   # rigid estimate of E_cb
    sign_ref[~np.isfinite(sign_ref).all(axis=(1, 2))] = np.eye(3)
    fit = _Fit(B, R_ref, L, seen_used.astype(float), inv_sigma, sign_ref)
    n_obs = int(seen_used.sum()) * 3
    n_params = n_basis * fit.n_q
    if n_obs < n_params:
        raise SkelError(f"{n_obs} observed coordinates cannot determine {n_params} "
                        "coefficients: lower the order", field="order")
    sol = fit.solve(fit.start(seen_used), max_nfev)
    params = fit.coefficients(sol.x)

    # -- bone poses (eq. 5)
    _, (V, c, moments, local) = fit.model(sol.x)
    O = E @ np.swapaxes(V, 1, 2)
    P = frames.centre[used] - np.einsum("fij,fj->fi", O, c)
    T = np.full((n_frames, 4, 4), np.nan)
    T[used] = make_transform(O, P)
    rest = ~used & np.isfinite(basis).all(axis=1) & (seen.sum(axis=1) >= 3)
    if rest.any():
        R_hat_rest = R_ref + np.einsum("nk,kmj->nmj", basis[rest], params)
        T[rest] = fit_rigid(R_hat_rest, xyz[rest])[0]

    resid = (L - local)[seen_used]
    chi2 = float(np.sum(sol.fun ** 2))
    sd = np.full(n_frames, np.nan)
    sd[used] = orientation_sd(fit.frame_jacobian(sol.x), B, V, moments, local, fit.w, fit.Z,
                              chi2 / max(n_obs - n_params, 1))
    return IntervalResult(
        T_world_bone=T, params=params, basis=basis, R_ref=R_ref, reference_frame=n_ref,
        chi2=chi2, residual_rms_mm=float(np.sqrt(np.mean(resid ** 2))) if resid.size else 0.0,
        n_iterations=int(sol.njev), success=bool(sol.success), used=used,
        orientation_sd_deg=sd, message=str(sol.message))


__all__ = ["IntervalResult", "interval_poses", "FORMS"]
