"""The one boundary between core's units and frames and Blender's.

core works in mm and seconds in the lab's frame; Blender is Z-up with metres as the scene unit.
Every position that goes from core into the scene passes through `lab_to_blender`, every
sampling rate through `fps_from_rate`, and every camera (core's OpenCV pinhole) through
`blender_camera`, so the conventions are changed here or nowhere.
"""

from __future__ import annotations

import math

import numpy as np

MM_PER_M = 1000.0

# R_blender_lab for each "up" axis of the lab. A Y-up lab (OpenSim TRC) becomes Z-up by +90
# degrees about X: lab Y (up) -> Blender Z, lab Z -> Blender -Y. It is a proper rotation
# (det +1), so handedness and marker chirality are kept.
_R_BLENDER_LAB = {
    "Z": np.eye(3),
    "Y": np.array([[1.0, 0.0, 0.0],
                   [0.0, 0.0, -1.0],
                   [0.0, 1.0, 0.0]]),
}
UP_AXES = tuple(_R_BLENDER_LAB)


def lab_to_blender(xyz_mm, *, up_axis: str = "Z") -> np.ndarray:
    """Lab positions in mm -> Blender world positions in metres.

    Parameters
    ----------
    xyz_mm : array_like of shape (..., 3)
        Positions in mm in the lab frame; NaN stays NaN (a gap stays a gap).
    up_axis : {"Z", "Y"}
        The lab axis that points up.

    Returns
    -------
    ndarray of shape (..., 3), float64, metres, Blender's Z-up frame.
    """
    try:
        rotation = _R_BLENDER_LAB[up_axis]
    except KeyError:
        raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}") from None
    xyz = np.asarray(xyz_mm, dtype=np.float64)
    if xyz.shape[-1:] != (3,):
        raise ValueError(f"xyz_mm must have shape (..., 3), got {xyz.shape}")
    return (xyz @ rotation.T) / MM_PER_M


def fps_from_rate(rate_hz: float) -> tuple[int, float]:
    """Blender's (fps, fps_base) for a sampling rate: fps / fps_base == rate_hz.

    Integer rates keep fps_base 1 (what every Blender user expects to see); others, such as the
    69.9 Hz of some camera systems, round fps and put the rest into fps_base.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    fps = max(1, min(32767, round(rate_hz)))
    if abs(rate_hz - fps) < 1e-6 * fps:
        return fps, 1.0
    return fps, fps / rate_hz


def blender_from_lab(up_axis: str = "Z") -> np.ndarray:
    """``T_blender_lab`` (4, 4): the rotation that puts the lab's up axis on Blender's Z."""
    try:
        rotation = _R_BLENDER_LAB[up_axis]
    except KeyError:
        raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}") from None
    T = np.eye(4)
    T[:3, :3] = rotation
    return T


def poses_to_blender(matrix_mm) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transforms in mm -> Blender's (location in m, quaternion w-first).

    Parameters
    ----------
    matrix_mm : array_like of shape (N, 4, 4)
        ``T_parent_child`` with translations in mm; a frame with NaN is NaN in both outputs.

    Returns
    -------
    location : ndarray of shape (N, 3), metres
    quaternion : ndarray of shape (N, 4), (w, x, y, z), signs made continuous over the frames
        so that Blender's per-channel interpolation never swings the long way round.
    """
    from ..core.geometry import quaternion_from_rotation

    T = np.asarray(matrix_mm, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"matrix_mm must have shape (N, 4, 4), got {T.shape}")
    known = np.isfinite(T).all(axis=(1, 2))
    location = np.full((len(T), 3), np.nan)
    quat = np.full((len(T), 4), np.nan)
    location[known] = T[known, :3, 3] / MM_PER_M
    if known.any():
        q = quaternion_from_rotation(T[known, :3, :3], scalar_first=True)
        # q and -q are the same rotation: flip each so it is on the side of the previous one.
        flips = np.r_[False, np.einsum("ij,ij->i", q[1:], q[:-1]) < 0]
        q *= np.where(np.logical_xor.accumulate(flips), -1.0, 1.0)[:, None]
        quat[known] = q
    return location, quat


BLENDER_SENSOR_WIDTH_MM = 36.0  # Blender's default sensor; any width gives the same image


def blender_camera(camera) -> dict:
    """A pinhole `skel.cameras.rig.Camera` in Blender's terms: ``lens_mm``,
    ``sensor_width_mm`` (sensor fit horizontal), ``shift_x``, ``shift_y`` and ``matrix_world``
    (4, 4) in metres, and its ``name``.

    Blender's camera looks down its -Z with +Y up; OpenCV's down +Z with +y down. Blender's
    image spans [0, W] x [0, H] with the optical axis at ``W/2 - shift_x W`` from the left
    and ``H/2 + shift_y W`` from the top (shifts are in units of the larger side, here W);
    OpenCV's pixel centres are at integers, half a pixel less.
    """
    K = np.asarray(camera.matrix)
    W, H = camera.size
    if np.any(np.asarray(camera.distortions) != 0) or abs(K[0, 1]) > 1e-9 \
            or abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0]:
        _refuse("expected a pinhole camera with square pixels and no distortion (Blender "
                "renders no other)", camera.name)
    if W < H:
        _refuse(f"expected a landscape image (width >= height), got {W} x {H}", camera.name)
    M = np.eye(4)
    M[:3, :3] = camera.R.T @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = camera.center / MM_PER_M
    return {"name": camera.name, "lens_mm": K[0, 0] * BLENDER_SENSOR_WIDTH_MM / W,
            "sensor_width_mm": BLENDER_SENSOR_WIDTH_MM,
            "shift_x": (W / 2 - 0.5 - K[0, 2]) / W, "shift_y": (K[1, 2] - (H / 2 - 0.5)) / W,
            "matrix_world": M}


def _refuse(reason: str, name: str):
    # imported here: the conversion itself needs nothing of core (a bench imports this module
    # outside the extension)
    from ..core.errors import SkelError

    raise SkelError(reason, field=name)
