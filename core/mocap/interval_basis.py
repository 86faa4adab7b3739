"""The functional forms d(a, n) of interval deformation (eq. 6): a Fourier series of the cycle,
Legendre polynomials in normalised time or in the knee flexion angle, or a basis of one's own,
each pinned to zero at the reference frame.
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import legendre

from ..errors import SkelError

FORMS = ("harmonic", "poly", "flexion")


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


def check_form(form: str, order, basis, n_frames: int):
    """``(form, order, given)``: the form ("given" with a basis of one's own), the order, and
    the given basis values (N, K) or None."""
    if form not in FORMS:
        raise SkelError(f"expected one of {list(FORMS)}, got {form!r}", field="form")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise SkelError(f"expected a positive integer, got {order!r}", field="order")
    order = int(order)
    given = None
    if basis is not None:
        given = np.asarray(basis, dtype=float)
        if given.ndim != 2 or given.shape[0] != n_frames or given.shape[1] < 1 \
                or np.isinf(given).any():
            raise SkelError(f"expected basis values of shape ({n_frames}, K), finite or NaN, "
                            f"got shape {given.shape}", field="basis")
        form = "given"
    return form, order, given


def pinned_basis(form: str, order: int, n_ref: int, time, period: float, flexion,
                 reference_flexion_deg, given) -> np.ndarray:
    """B_k(n) (N, K), zero at the reference frame n_ref; NaN where undefined."""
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
        return _basis(form, order, n_ref, time, period, flexion, flexion_ref)
    if not np.isfinite(given[n_ref]).all():
        raise SkelError(f"the basis is NaN at the reference frame {n_ref}", field="basis")
    return given - given[n_ref]


def check_rank(B: np.ndarray, *, form: str, order: int) -> None:
    """The basis values B (frames used, K) must be linearly independent."""
    n_used, n_basis = B.shape
    rank = np.linalg.matrix_rank(B, tol=1e-8 * max(1.0, np.abs(B).max()) * len(B))
    if rank < n_basis:
        given = form == "given"
        what = "the given basis" if given else f"order {order} of the {form} form"
        raise SkelError(f"{what} needs {n_basis} independent basis values over the frames, "
                        f"the {n_used} usable frames give {rank}: "
                        + ("use fewer functions" if given else "lower the order"),
                        field="basis" if given else "order")
