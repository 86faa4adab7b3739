"""Synthetic calibrated rigs: the cameras, the images of a checkerboard they would film, and
multi-camera tracks of the deforming shoe of `skel.synth.nrsfm`.

The lab frame is Z up, mm. The cameras stand on a circle of ``radius_mm`` around the lab origin,
``height_mm`` above the floor, evenly spread over ``spread_deg`` of azimuth, each looking at a
point ``target_mm`` with a small seeded jitter of position, aim and roll, and with lens
distortion. The board "on the floor" (frame 0 of `board_poses`) lies flat at the origin, so its
frame is the lab frame: a calibration aligned to it can be compared with the truth directly.

Board images are rendered exactly, not by a renderer: for every (supersampled) pixel of the
distorted image, its ray (cv2.undistortPoints, once per camera) meets the board plane at a point
whose texture value is read with cv2.remap; supersampling by ``supersample`` and area averaging
(cv2.resize INTER_AREA) anti-alias the edges, and Gaussian noise is added.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..cameras.rig import Camera


def look_at(center, target, roll_deg: float = 0.0):
    """``(rotation vector, translation)`` of a camera at ``center`` looking at ``target`` with
    image y pointing down (towards -Z of the lab)."""
    z = np.asarray(target, float) - np.asarray(center, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])                      # rows: camera axes in the lab
    R = Rotation.from_rotvec(np.deg2rad(roll_deg) * np.array([0, 0, 1.0])).as_matrix() @ R
    return cv2.Rodrigues(R)[0].ravel(), -R @ np.asarray(center, float)


def rig(n_cameras: int = 4, *, seed: int = 0, radius_mm: float = 1500.0,
        height_mm: float = 1100.0, spread_deg: float = 270.0, target_mm=(0.0, 0.0, 100.0),
        size=(800, 600), focal_px: float = 900.0, distortion: bool = True) -> list[Camera]:
    """A fixed rig of ``n_cameras`` calibrated cameras (see the module notes)."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n_cameras):
        az = np.deg2rad(-90.0 + spread_deg * (i / max(n_cameras - 1, 1) - 0.5)) \
            if n_cameras > 1 else -np.pi / 2
        center = np.array([radius_mm * np.cos(az), radius_mm * np.sin(az), height_mm])
        center += rng.normal(0, 30, 3)
        target = np.asarray(target_mm, float) + rng.normal(0, 20, 3)
        rvec, tvec = look_at(center, target, rng.normal(0, 2))
        f = focal_px * rng.uniform(0.95, 1.05)
        K = np.array([[f, 0, size[0] / 2 + rng.normal(0, 5)],
                      [0, f * rng.uniform(0.995, 1.005), size[1] / 2 + rng.normal(0, 5)],
                      [0, 0, 1]])
        dist = np.array([rng.uniform(-0.15, -0.05), rng.uniform(0.0, 0.08),
                         rng.normal(0, 1e-3), rng.normal(0, 1e-3), 0.0]) if distortion \
            else np.zeros(5)
        cams.append(Camera(f"cam_{i + 1}", size, K, dist, rvec, tvec))
    return cams


@dataclass(frozen=True)
class BoardSpec:
    """A checkerboard: ``cols`` x ``rows`` inner corners, ``square_mm`` squares."""

    cols: int = 9
    rows: int = 6
    square_mm: float = 60.0

    def object_points(self) -> np.ndarray:
        """Inner corners (cols * rows, 3) in the board frame, row by row, mm."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_mm


def board_texture(board: BoardSpec, px_per_mm: float = 2.0, margin_squares: float = 1.0):
    """The board image (uint8) and the map mm -> texture pixel ``(scale, offset_mm)``: the
    square outside inner corner 0 (diagonally) is black, with a white margin."""
    s = board.square_mm
    lo = -s - margin_squares * s
    hi_x, hi_y = board.cols * s + margin_squares * s, board.rows * s + margin_squares * s
    w, h = int(np.ceil((hi_x - lo) * px_per_mm)), int(np.ceil((hi_y - lo) * px_per_mm))
    X = lo + (np.arange(w) + 0.5) / px_per_mm
    Y = lo + (np.arange(h) + 0.5) / px_per_mm
    a = np.floor(X / s).astype(int) + 1
    b = np.floor(Y / s).astype(int) + 1
    inside_x = (a >= 0) & (a <= board.cols)
    inside_y = (b >= 0) & (b <= board.rows)
    black = ((a[None, :] + b[:, None]) % 2 == 0) & inside_x[None] & inside_y[:, None]
    return np.where(black, 20, 235).astype(np.uint8), (px_per_mm, lo)


def board_poses(n: int, *, seed: int = 0, max_tilt_deg: float = 30.0,
                spread_mm: float = 250.0, centre_mm=(240.0, 150.0),
                raise_mm: float = 300.0) -> np.ndarray:
    """``T_lab_board`` (n, 4, 4): frame 0 flat on the floor at the origin, the others moved by up
    to ``spread_mm`` about the middle of the rig (board point ``centre_mm`` near the lab
    origin), raised by up to ``raise_mm`` and tilted by up to ``max_tilt_deg``."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        tilt = Rotation.from_rotvec(np.r_[rng.uniform(-1, 1, 2), 0]
                                    * np.deg2rad(max_tilt_deg) / np.sqrt(2))
        T[i, :3, :3] = (tilt * Rotation.from_euler("z", rng.uniform(-25, 25),
                                                   degrees=True)).as_matrix()
        T[i, :3, 3] = [rng.uniform(-spread_mm, spread_mm) - centre_mm[0],
                       rng.uniform(-spread_mm, spread_mm) - centre_mm[1],
                       rng.uniform(0, raise_mm)]
    # frame 0: T[0] = identity, corner 0 of the board at the lab origin
    return T


def render_board(camera: Camera, T_lab_board, board: BoardSpec, *, supersample: int = 3,
                 noise: float = 2.0, seed: int = 0, _rays=None) -> np.ndarray:
    """Grey image (uint8, height x width) of the board at ``T_lab_board`` seen by ``camera``."""
    texture, (scale, lo) = board_texture(board)
    rays = _rays if _rays is not None else camera_rays(camera, supersample)
    T_cam_board = camera.T_camera_world @ T_lab_board
    H = T_cam_board[:3][:, [0, 1, 3]]                  # board (X, Y, 1) -> camera ray
    q = rays @ np.linalg.inv(H).T                      # rays -> board plane (homogeneous)
    behind = (q[..., 2] <= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        bx = (q[..., 0] / q[..., 2] - lo) * scale - 0.5
        by = (q[..., 1] / q[..., 2] - lo) * scale - 0.5
    bx[behind | ~np.isfinite(bx)] = -1e6
    by[behind | ~np.isfinite(by)] = -1e6
    big = cv2.remap(texture, bx.astype(np.float32), by.astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=110)
    img = cv2.resize(big.astype(np.float32), camera.size, interpolation=cv2.INTER_AREA)
    img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def camera_rays(camera: Camera, supersample: int = 3) -> np.ndarray:
    """Undistorted rays (h*s, w*s, 3) (normalised, z = 1) through the supersampled pixels."""
    w, h = camera.size
    s = supersample
    u = (np.arange(w * s) + 0.5) / s - 0.5
    v = (np.arange(h * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    x = camera.normalized(np.stack([uu, vv], axis=-1))
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def board_images(cameras, T_lab_board, board: BoardSpec, *, supersample: int = 3,
                 noise: float = 2.0, seed: int = 0) -> list[list[np.ndarray]]:
    """``images[c][f]``: every camera's image of every board pose."""
    out = []
    for c, cam in enumerate(cameras):
        rays = camera_rays(cam, supersample)
        out.append([render_board(cam, T, board, supersample=supersample, noise=noise,
                                 seed=seed + 1000 * c + f, _rays=rays)
                    for f, T in enumerate(T_lab_board)])
    return out


@dataclass(frozen=True, eq=False)
class RigTracks:
    """Projected tracks of a deforming object in a calibrated rig, with the truth.

    Attributes
    ----------
    cameras : list of Camera
    uv : ndarray (C, F, P, 2)
        Pixels, NaN where unseen; in camera c, track j is the true point ``order[c, j]``.
    visible : ndarray (C, F, P), bool
    order : ndarray (C, P), int
        The true point of each track (camera 0 unshuffled unless ``shuffle_all``).
    xyz : ndarray (F, P, 3)
        True lab positions (mm) in the true point order.
    scene : NrsfmScene
        The object-frame truth (basis, coefficients).
    """

    cameras: list
    uv: np.ndarray
    visible: np.ndarray
    order: np.ndarray
    xyz: np.ndarray
    scene: object


def shoe_tracks(cameras, *, frames: int = 200, points: int = 60, seed: int = 0,
                noise_px: float = 0.0, missing: float = 0.0, self_occlusion: bool = True,
                shuffle: bool = True, height_mm: float = 150.0) -> RigTracks:
    """The synthetic shoe (`skel.synth.nrsfm.shoe`) placed in the lab and projected through
    ``cameras`` with distortion; per camera a point is unseen when its surface faces away
    (more than 80 deg from the ray) or at random (``missing``); seeded Gaussian pixel noise; the
    tracks of cameras 1.. are in a random order."""
    from .nrsfm import GRAZING_DEG, shoe

    scene = shoe(frames=frames, points=points, seed=seed)
    R = scene.params["R_world_object"]
    pos = scene.params["position_mm"] * 3.0 + np.array([0.0, 0.0, height_mm])
    xyz = np.einsum("fij,fpj->fpi", R, scene.points) + pos[:, None, :]
    normals = np.einsum("fij,fpj->fpi", R, scene.normals)
    rng = np.random.default_rng(seed + 17)
    n_cam = len(cameras)
    uv = np.full((n_cam, frames, points, 2), np.nan)
    vis = np.ones((n_cam, frames, points), bool)
    order = np.tile(np.arange(points), (n_cam, 1))
    for c, cam in enumerate(cameras):
        p = cam.project(xyz)
        if self_occlusion:
            ray = cam.center - xyz
            cosine = np.sum(ray * normals, axis=-1) / np.linalg.norm(ray, axis=-1)
            vis[c] &= cosine > np.cos(np.deg2rad(GRAZING_DEG))
        if missing > 0:
            vis[c] &= rng.random(vis[c].shape) >= missing
        p = p + rng.normal(0, noise_px, p.shape) if noise_px > 0 else p
        if shuffle and c > 0:
            order[c] = rng.permutation(points)
        uv[c] = np.where(vis[c][..., None], p, np.nan)[:, order[c]]
        vis[c] = vis[c][:, order[c]]
    return RigTracks(list(cameras), uv, vis, order, xyz, scene)


__all__ = ["rig", "BoardSpec", "board_poses", "board_images", "render_board", "board_texture",
           "shoe_tracks", "RigTracks", "look_at", "camera_rays"]
