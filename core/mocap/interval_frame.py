"""The principal frame of interval deformation's modelled markers (eq. 7), its first-order
derivative with respect to the markers, and the linearised uncertainty of the bone orientation
it implies. Derivation: docs/mocap.md.
"""

from __future__ import annotations

import numpy as np


def principal_local(X: np.ndarray, w: np.ndarray, sign_ref: np.ndarray):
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


def local_jacobian(V, moments, local, w):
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
    principal axes (dV = V Omega) when the points move (see `local_jacobian`)."""
    F, M = w.shape
    out = np.zeros((F, 3, M, 3))
    eye3 = np.eye(3)
    for c, (a, q) in enumerate(((2, 1), (0, 2), (1, 0))):
        gamma = 1.0 / (moments[:, q] - moments[:, a])
        coef = -(gamma[:, None, None] * w[:, :, None]) * (
            eye3[a] * local[:, :, q, None] + eye3[q] * local[:, :, a, None])  # d/du_m (F, M, 3)
        out[:, c] = coef @ np.swapaxes(V, 1, 2)
    return out


def orientation_sd(Jf, B, V, moments, local, w, Z, scale):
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
