"""Knee kinematics in the joint coordinate system of Grood & Suntay (1983).

Femur and tibia poses ``T_world_femur``, ``T_world_tibia`` (N, 4, 4), mm, with ISB anatomical axes
(x anterior, y proximal, z to the subject's right) or another layout given by ``axes``. The
flexion axis ``e1`` is the femur's z, the rotation axis ``e3`` the tibia's y, the floating axis
``e2 = e3 x e1 / |e3 x e1|``; ``R_femur_tibia = R_z(a) R_x(b) R_y(c)`` (scipy's intrinsic "ZXY").
Flexion, adduction (varus) and internal rotation are positive for both knees (the left knee is
the right one mirrored in z); translations are the components of the vector between the femoral
and tibial reference points along the joint axes (medial shift, anterior drawer, distraction).
Sign tables and derivations: docs/kinematics.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..geometry import make_transform
from ..types import Poses

SIDES = ("right", "left")
TRANSLATION_NAMES = ("medial_shift", "anterior_drawer", "distraction")

# Signs that turn the Cardan angles (a, b, c) and the oblique components (q1, q2, q3) into the
# clinical quantities; the left knee is the right one mirrored in z, which flips b, c and q1.
_ANGLE_SIGNS = {"right": np.array([-1.0, 1.0, 1.0]), "left": np.array([-1.0, -1.0, -1.0])}
_TRANSLATION_SIGNS = {"right": np.array([-1.0, 1.0, -1.0]), "left": np.array([1.0, 1.0, -1.0])}

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class KneeAngles:
    """Knee angles and translations in the Grood & Suntay joint coordinate system.

    Attributes
    ----------
    flexion, adduction, internal_rotation : ndarray of shape (N,)
        Degrees; flexion, adduction (varus) and internal rotation of the tibia are positive for
        both knees. NaN where a pose was unknown.
    translation : ndarray of shape (N, 3)
        mm, the columns named by `translation_names`: medial shift, anterior drawer and
        distraction of the tibia relative to the femur.
    side : str
        "right" or "left".
    """

    flexion: np.ndarray
    adduction: np.ndarray
    internal_rotation: np.ndarray
    translation: np.ndarray
    side: str
    translation_names: tuple[str, str, str] = TRANSLATION_NAMES

    @property
    def medial_shift(self) -> np.ndarray:
        return self.translation[:, 0]

    @property
    def anterior_drawer(self) -> np.ndarray:
        return self.translation[:, 1]

    @property
    def distraction(self) -> np.ndarray:
        return self.translation[:, 2]

    def as_dict(self) -> dict[str, np.ndarray]:
        """The six series by name, with their unit in the name (``flexion_deg``, ...)."""
        out = {"flexion_deg": self.flexion, "adduction_deg": self.adduction,
               "internal_rotation_deg": self.internal_rotation}
        for i, name in enumerate(self.translation_names):
            out[f"{name}_mm"] = self.translation[:, i]
        return out


def _side(side: str) -> str:
    if side not in SIDES:
        raise SkelError(f"expected 'right' or 'left', got {side!r}", field="side")
    return side


def _matrices(T, name: str) -> np.ndarray:
    if isinstance(T, Poses):
        T = T.matrix
    T = np.asarray(T, dtype=float)
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise SkelError(f"expected transforms of shape (N, 4, 4) or (4, 4), got {T.shape}",
                        field=name)
    return T


def axes_matrix(axes) -> np.ndarray:
    """The signed permutation ``M`` with ``R_world_isb = R_world_input @ M``.

    Parameters
    ----------
    axes : str or sequence of str
        The input axes pointing anterior, proximal and right, e.g. ``"x,y,z"`` (ISB, the
        default) or ``("x", "z", "-y")``.
    """
    parts = [p.strip().lower() for p in (axes.split(",") if isinstance(axes, str) else axes)]
    M = np.zeros((3, 3))
    try:
        if len(parts) != 3:
            raise KeyError
        for column, part in enumerate(parts):
            sign = -1.0 if part.startswith("-") else 1.0
            M[_AXIS_INDEX[part.lstrip("+-")], column] = sign
    except KeyError:
        raise SkelError(f"expected three signed axes such as 'x,z,-y', got {axes!r}",
                        field="axes") from None
    if not np.isclose(np.linalg.det(M), 1.0):
        raise SkelError(f"expected a right-handed axis mapping (each axis once, det +1), got "
                        f"{axes!r}", field="axes")
    return M


def _point(point, name: str) -> np.ndarray:
    if point is None:
        return np.zeros(3)
    point = np.asarray(point, dtype=float)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        raise SkelError(f"expected a finite point of shape (3,), got {point.shape}", field=name)
    return point


def knee_angles(T_world_femur, T_world_tibia, side: str, *, femur_point=None, tibia_point=None,
                axes="x,y,z") -> KneeAngles:
    """Grood & Suntay knee angles (deg) and translations (mm) from femur and tibia poses.

    Parameters
    ----------
    T_world_femur, T_world_tibia : ndarray of shape (N, 4, 4) or (4, 4), or Poses
        Anatomical frames of the femur and the tibia in the same world frame, mm. A frame that
        is NaN (pose unknown) gives NaN angles in that frame.
    side : {"right", "left"}
        Which knee; the left is mirrored so that the signs mean the same for both.
    femur_point, tibia_point : array_like of shape (3,), optional
        The reference points of the translations, in femur and tibia coordinates (mm); the
        frame origins by default. See docs/kinematics.md.
    axes : str or sequence of str
        Input axes pointing anterior, proximal and right (see `axes_matrix`); ISB by default.

    Returns
    -------
    KneeAngles
        Angles are continuous for |adduction| < 90 degrees (the JCS gimbal lock is when the
        femur's mediolateral axis and the tibia's long axis are parallel).
    """
    side = _side(side)
    Tf = _matrices(T_world_femur, "T_world_femur")
    Tt = _matrices(T_world_tibia, "T_world_tibia")
    if len(Tf) != len(Tt):
        if len(Tf) == 1 or len(Tt) == 1:
            Tf, Tt = np.broadcast_arrays(Tf, Tt)
        else:
            raise SkelError(f"expected the same number of frames, got {len(Tf)} femur and "
                            f"{len(Tt)} tibia poses", field="T_world_tibia")
    M = axes_matrix(axes)
    femur_point = _point(femur_point, "femur_point")
    tibia_point = _point(tibia_point, "tibia_point")

    R_world_femur = Tf[:, :3, :3] @ M
    R_world_tibia = Tt[:, :3, :3] @ M
    R = np.swapaxes(R_world_femur, 1, 2) @ R_world_tibia  # R_femur_tibia, ISB axes

    # R = Rz(a) Rx(b) Ry(c): scipy's intrinsic "ZXY" sequence, b in [-90, 90] degrees.
    abc = np.full((len(R), 3), np.nan)
    known = np.isfinite(R).all(axis=(1, 2))
    if known.any():
        abc[known] = Rotation.from_matrix(R[known]).as_euler("ZXY")
    angles = np.degrees(abc) * _ANGLE_SIGNS[side]

    # H in femur (ISB) coordinates, decomposed on the oblique basis (e1, e2, e3).
    p_femur = Tf[:, :3, :3] @ femur_point + Tf[:, :3, 3]
    p_tibia = Tt[:, :3, :3] @ tibia_point + Tt[:, :3, 3]
    H = np.einsum("nji,nj->ni", R_world_femur, p_tibia - p_femur)
    basis = _jcs_basis(R)
    finite = np.isfinite(basis).all(axis=(1, 2)) & np.isfinite(H).all(axis=1)
    q = np.full((len(R), 3), np.nan)
    if finite.any():
        q[finite] = np.linalg.solve(basis[finite], H[finite][..., None])[..., 0]
    translation = q * _TRANSLATION_SIGNS[side]
    return KneeAngles(flexion=angles[:, 0], adduction=angles[:, 1],
                      internal_rotation=angles[:, 2], translation=translation, side=side)


def _jcs_basis(R_femur_tibia: np.ndarray) -> np.ndarray:
    """Columns e1, e2, e3 of the joint coordinate system in femur (ISB) coordinates, (N, 3, 3)."""
    n = len(R_femur_tibia)
    e1 = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    e3 = R_femur_tibia[:, :, 1]
    e2 = np.cross(e3, e1)
    with np.errstate(invalid="ignore", divide="ignore"):
        e2 = e2 / np.linalg.norm(e2, axis=1, keepdims=True)
    return np.stack([e1, e2, e3], axis=2)


def jcs_transform(flexion, adduction, internal_rotation, translation=None, *, side: str,
                  femur_point=None, tibia_point=None) -> np.ndarray:
    """``T_femur_tibia`` (N, 4, 4) from knee angles: the exact inverse of `knee_angles`.

    Parameters
    ----------
    flexion, adduction, internal_rotation : array_like of shape (N,) or scalars
        Degrees, with the signs of `knee_angles`.
    translation : array_like of shape (N, 3) or (3,), optional
        Medial shift, anterior drawer and distraction in mm (zero by default).
    side : {"right", "left"}
    femur_point, tibia_point : array_like of shape (3,), optional
        Reference points of the translations in femur and tibia coordinates (mm).

    Returns
    -------
    T_femur_tibia : ndarray of shape (N, 4, 4)
        The tibia's ISB frame in the femur's ISB frame.
    """
    side = _side(side)
    flexion, adduction, internal_rotation = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, dtype=float)) for v in (flexion, adduction,
                                                              internal_rotation)))
    n = len(flexion)
    abc = np.stack([flexion, adduction, internal_rotation], axis=1) * _ANGLE_SIGNS[side]
    R = Rotation.from_euler("ZXY", abc, degrees=True).as_matrix()    # Rz(a) Rx(b) Ry(c)
    translation = np.zeros((n, 3)) if translation is None else np.broadcast_to(
        np.asarray(translation, dtype=float), (n, 3))
    q = translation * _TRANSLATION_SIGNS[side]
    H = np.einsum("nij,nj->ni", _jcs_basis(R), q)
    femur_point = _point(femur_point, "femur_point")
    tibia_point = _point(tibia_point, "tibia_point")
    # p_tibia_origin = femur_point + H - R tibia_point, all in femur coordinates.
    origin = femur_point + H - R @ tibia_point
    return make_transform(R, origin)


__all__ = ["KneeAngles", "knee_angles", "jcs_transform", "axes_matrix", "SIDES",
           "TRANSLATION_NAMES"]
