"""Calibrated pinhole cameras and the camera-rig TOML file of Pose2Sim, FreeMoCap and Anipose.

A camera follows OpenCV: ``x_camera = R x_world + t`` with ``R`` the Rodrigues vector
``rotation`` and ``t`` the ``translation``; ``matrix`` is K (3 x 3, pixels) and
``distortions`` are OpenCV's ``k1, k2, p1, p2[, k3]``. In core the translation is in mm (the
world, a "lab" frame, is in mm like everything else).

The file
--------
One section per camera (``[cam_1]``, ``[cam_2]``, ... or any name), each with ``name``, ``size``
(width, height px), ``matrix``, ``distortions``, ``rotation``, ``translation`` and ``fisheye``,
plus an optional ``[metadata]`` section. Pose2Sim writes the translation in metres (its
calibration converts the board's square size from mm to m before writing); Anipose and
FreeMoCap write it in the unit of the board's square size, which users often give in mm. So
the unit is explicit: `read_rig` reads metres unless told otherwise (``translation_unit="mm"``)
or unless ``[metadata]`` has ``translation_unit = "mm"``; `write_rig` writes metres and says so
in ``[metadata]``. Fisheye cameras are read, but the projections here are pinhole only: a
fisheye camera is refused where it is used.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import SkelError
from ..io.atomic import atomic_path

FIELDS = ("name", "size", "matrix", "distortions", "rotation", "translation")
UNITS_MM = {"m": 1000.0, "mm": 1.0}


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


BLENDER_SENSOR_WIDTH_MM = 36.0  # Blender's default sensor; any width gives the same image


def blender_camera(camera: Camera) -> dict:
    """A pinhole `Camera` in Blender's terms: ``lens_mm``, ``sensor_width_mm`` (sensor fit
    horizontal), ``shift_x``, ``shift_y`` and ``matrix_world`` (4, 4) in metres.

    Blender's camera looks down its -Z with +Y up; OpenCV's down +Z with +y down. Blender's
    image spans [0, W] x [0, H] with the optical axis at ``W/2 - shift_x W`` from the left
    and ``H/2 + shift_y W`` from the top (shifts are in units of the larger side, here W);
    OpenCV's pixel centres are at integers, half a pixel less.
    """
    K = camera.matrix
    W, H = camera.size
    if np.any(camera.distortions != 0) or abs(K[0, 1]) > 1e-9 \
            or abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0]:
        raise SkelError("expected a pinhole camera with square pixels and no distortion "
                        "(Blender renders no other)", field=camera.name)
    if W < H:
        raise SkelError(f"expected a landscape image (width >= height), got {W} x {H}",
                        field=camera.name)
    M = np.eye(4)
    M[:3, :3] = camera.R.T @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = camera.center / 1000.0
    return {"lens_mm": K[0, 0] * BLENDER_SENSOR_WIDTH_MM / W,
            "sensor_width_mm": BLENDER_SENSOR_WIDTH_MM,
            "shift_x": (W / 2 - 0.5 - K[0, 2]) / W, "shift_y": (K[1, 2] - (H / 2 - 0.5)) / W,
            "matrix_world": M}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)   # a JSON string is a TOML basic string
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise SkelError(f"cannot write {value!r} to TOML", field="rig")
        return repr(float(value))
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[ " + ", ".join(_toml_value(v) for v in value) + " ]"
    raise SkelError(f"cannot write {type(value).__name__} to TOML", field="rig")


def write_rig(path, cameras, *, overwrite: bool = False, metadata: dict | None = None) -> None:
    """Write cameras to a Pose2Sim-style TOML file (translation in metres), atomically.

    Parameters
    ----------
    path : str or os.PathLike
    cameras : sequence of Camera
    metadata : dict, optional
        Extra ``[metadata]`` entries (numbers, strings, booleans, lists of them).
    """
    path = Path(path)
    lines = []
    for i, cam in enumerate(cameras, start=1):
        lines += [f"[cam_{i}]", f"name = {_toml_value(cam.name)}",
                  f"size = {_toml_value([float(cam.size[0]), float(cam.size[1])])}",
                  f"matrix = {_toml_value([list(r) for r in cam.matrix])}",
                  f"distortions = {_toml_value(list(cam.distortions))}",
                  f"rotation = {_toml_value(list(cam.rotation))}",
                  f"translation = {_toml_value(list(cam.translation / 1000.0))}",
                  f"fisheye = {_toml_value(cam.fisheye)}", ""]
    meta = {"adjusted": False, "error": 0.0, **(metadata or {}), "translation_unit": "m"}
    lines += ["[metadata]"] + [f"{key} = {_toml_value(v)}" for key, v in meta.items()] + [""]
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")


def read_rig(path, *, translation_unit: str | None = None) -> list[Camera]:
    """Read a Pose2Sim / FreeMoCap / Anipose camera TOML file.

    Parameters
    ----------
    path : str or os.PathLike
    translation_unit : {"m", "mm"}, optional
        The unit of ``translation`` in the file; default: ``[metadata] translation_unit`` if
        present, else metres (Pose2Sim).

    Returns
    -------
    list of Camera
        In file order, translations in mm.
    """
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SkelError(f"not a readable TOML file ({' '.join(str(exc).split())})",
                        source=path) from None
    meta = data.get("metadata", {})
    unit = translation_unit or (meta.get("translation_unit", "m") if isinstance(meta, dict)
                                else "m")
    if unit not in UNITS_MM:
        raise SkelError(f"expected 'm' or 'mm', got {unit!r}", source=path,
                        field="translation_unit")
    cameras = []
    for key, section in data.items():
        if key == "metadata" or not isinstance(section, dict):
            continue
        missing = [f for f in FIELDS if f not in section]
        if missing:
            raise SkelError(f"missing {', '.join(missing)} (a camera needs "
                            f"{', '.join(FIELDS)})", source=path, field=f"[{key}]")
        try:
            cameras.append(Camera(section["name"], section["size"], section["matrix"],
                                  section["distortions"], np.ravel(section["rotation"]),
                                  np.ravel(section["translation"]) * UNITS_MM[unit],
                                  section.get("fisheye", False)))
        except SkelError as exc:
            raise SkelError(exc.reason, source=path, field=f"[{key}] {exc.field}") from None
    if not cameras:
        raise SkelError("no camera sections found (expected [cam_1] ...)", source=path)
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


__all__ = ["Camera", "read_rig", "write_rig", "relative_pose", "essential", "blender_camera"]
