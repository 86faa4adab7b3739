"""Calibrated pinhole cameras, as in Pose2Sim, FreeMoCap and Anipose rig files.

A camera follows OpenCV: ``x_camera = R x_world + t`` with ``R`` the Rodrigues vector
``rotation`` and ``t`` the ``translation``; ``matrix`` is K (3 x 3, pixels) and
``distortions`` are OpenCV's ``k1, k2, p1, p2[, k3]``. In core the translation is in mm (the
world, a "lab" frame, is in mm like everything else). The rig TOML file is read and written by
`skel.io.rig` (metres in the file); `read_rig` and `write_rig` here give and take cameras.
Fisheye cameras are read, but the projections here are pinhole only: a fisheye camera is
refused where it is used.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SkelError
from ..io import rig as rig_io

FIELDS = rig_io.FIELDS


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera (OpenCV model, extrinsics world -> camera, mm).

    Parameters
    ----------
    name : str
    size : (int, int)
        Image width and height, pixels.
    matrix : ndarray of shape (3, 3)
        Intrinsic matrix K, pixels.
    distortions : ndarray of shape (4,) or (5,)
        OpenCV ``k1, k2, p1, p2[, k3]``.
    rotation : ndarray of shape (3,)
        Rodrigues vector of ``R_camera_world``.
    translation : ndarray of shape (3,)
        ``t`` of ``x_camera = R x_world + t``, mm.
    fisheye : bool
    """

    name: str
    size: tuple
    matrix: np.ndarray
    distortions: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    fisheye: bool = False

    def __post_init__(self):
        def arr(value, field, shape):
            try:
                a = np.array(value, dtype=float)
            except (TypeError, ValueError):
                raise SkelError(f"expected numbers, got {value!r}", field=field) from None
            if a.shape not in shape or not np.all(np.isfinite(a)):
                raise SkelError(f"expected finite numbers of shape {' or '.join(map(str, shape))}"
                                f", got shape {a.shape}", field=field)
            a.flags.writeable = False
            object.__setattr__(self, field, a)

        arr(self.matrix, "matrix", [(3, 3)])
        arr(self.distortions, "distortions", [(4,), (5,), (8,)])
        arr(self.rotation, "rotation", [(3,)])
        arr(self.translation, "translation", [(3,)])
        size = np.asarray(self.size)
        if size.shape != (2,) or not np.all(size > 0) or not np.all(size == np.round(size)):
            raise SkelError(f"expected [width, height] positive integers, got {self.size!r}",
                            field="size")
        object.__setattr__(self, "size", (int(size[0]), int(size[1])))
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "fisheye", bool(self.fisheye))

    @property
    def R(self) -> np.ndarray:
        """``R_camera_world`` (3, 3)."""
        return cv2.Rodrigues(self.rotation)[0]

    @property
    def T_camera_world(self) -> np.ndarray:
        """(4, 4) rigid transform world -> camera, mm."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.translation
        return T

    @property
    def center(self) -> np.ndarray:
        """The camera centre in the world, mm."""
        return -self.R.T @ self.translation

    def _pinhole(self):
        if self.fisheye:
            raise SkelError("fisheye cameras are not supported here (pinhole only)",
                            field=self.name)

    def project(self, points) -> np.ndarray:
        """Pixels (..., 2) of world points (..., 3) mm, with distortion (cv2.projectPoints)."""
        self._pinhole()
        points = np.asarray(points, dtype=float)
        flat = np.ascontiguousarray(points.reshape(-1, 3))
        if len(flat) == 0:                  # OpenCV returns None for no points
            return np.zeros(points.shape[:-1] + (2,))
        uv, _ = cv2.projectPoints(flat, self.rotation, self.translation, self.matrix,
                                  self.distortions)
        return uv.reshape(points.shape[:-1] + (2,))

    def normalized(self, uv) -> np.ndarray:
        """Undistorted normalised image coordinates (..., 2) of pixels (..., 2)
        (cv2.undistortPoints); NaN stays NaN."""
        self._pinhole()
        uv = np.asarray(uv, dtype=float)
        flat = uv.reshape(-1, 1, 2)
        out = np.full(flat.shape, np.nan)
        ok = np.isfinite(flat).all(axis=(1, 2))
        if ok.any():
            out[ok] = cv2.undistortPointsIter(
                np.ascontiguousarray(flat[ok]), self.matrix, self.distortions, None, None,
                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10))
        return out.reshape(uv.shape)

    def replace(self, **changes) -> "Camera":
        fields = {f: getattr(self, f) for f in FIELDS + ("fisheye",)}
        fields.update(changes)
        return Camera(**fields)


def write_rig(path, cameras, *, overwrite: bool = False, metadata: dict | None = None) -> None:
    """Write cameras to a Pose2Sim-style TOML file (`skel.io.rig.write_rig`: translation in
    metres), atomically.

    Parameters
    ----------
    path : str or os.PathLike
    cameras : sequence of Camera
    metadata : dict, optional
        Extra ``[metadata]`` entries (numbers, strings, booleans, lists of them).
    """
    rig_io.write_rig(path, [{f: getattr(c, f) for f in FIELDS + ("fisheye",)} for c in cameras],
                     overwrite=overwrite, metadata=metadata)


def read_rig(path, *, translation_unit: str | None = None) -> list[Camera]:
    """The cameras of a Pose2Sim / FreeMoCap / Anipose camera TOML file, in file order,
    translations in mm (`skel.io.rig.read_rig` reads the file and says what ``translation_unit``
    means)."""
    cameras = []
    for key, fields in rig_io.read_rig(path, translation_unit=translation_unit):
        try:
            cameras.append(Camera(**fields))
        except SkelError as exc:
            raise SkelError(exc.reason, source=path, field=f"[{key}] {exc.field}") from None
    return cameras


def relative_pose(a: Camera, b: Camera):
    """``(R_b_a, t_b_a)``: camera a's coordinates to camera b's."""
    R = b.R @ a.R.T
    return R, b.translation - R @ a.translation


def essential(a: Camera, b: Camera) -> np.ndarray:
    """Essential matrix with ``x_b^T E x_a = 0`` for normalised coordinates."""
    R, t = relative_pose(a, b)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


__all__ = ["Camera", "read_rig", "write_rig", "relative_pose", "essential"]
