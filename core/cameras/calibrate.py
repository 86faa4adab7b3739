"""Rig calibration from a checkerboard or ChArUco board filmed by every camera at once.

Board detection per image, intrinsics per camera (cv2.calibrateCamera), a first rig from the
board poses of frames seen together, then bundle adjustment (scipy.optimize.least_squares) of the
camera poses, the board poses and optionally the intrinsics on the reprojection errors. The lab
frame is camera 0's, or the board's with ``origin_frame``. The steps: docs/cameras.md.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from .rig import Camera

ARUCO_DICTS = {name[5:].lower(): getattr(cv2.aruco, name) for name in dir(cv2.aruco)
               if name.startswith("DICT_")}


@dataclass(frozen=True)
class Board:
    """A calibration board.

    ``kind`` "checkerboard": ``cols`` x ``rows`` inner corners. ``kind`` "charuco": ``cols`` x
    ``rows`` squares, ``marker_mm`` the ArUco markers' side, ``dictionary`` their family.
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = "4x4_50"

    def object_points(self) -> np.ndarray:
        """Corners (N, 3) in the board frame (mm), indexed by corner id, row by row."""
        nx, ny = (self.cols, self.rows) if self.kind == "checkerboard" else \
            (self.cols - 1, self.rows - 1)
        j, i = np.mgrid[0:ny, 0:nx]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_mm
        if self.kind == "charuco":
            pts[:, :2] += self.square_mm
        return pts

    def charuco(self):
        dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICTS[self.dictionary])
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm,
                                      dictionary)


def parse_board(spec: str) -> Board:
    """``checkerboard:COLSxROWS:SQUARE_MM`` (inner corners) or
    ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT]`` (squares; DICT like 4x4_50, the default)."""
    text = str(spec).strip().lower()
    m = re.fullmatch(r"checkerboard:(\d+)x(\d+):([0-9.]+)", text)
    if m:
        cols, rows, square = int(m[1]), int(m[2]), float(m[3])
        if cols < 2 or rows < 2 or square <= 0 or cols == rows or (cols + rows) % 2 == 0:
            raise SkelError(f"expected at least 2x2 inner corners, one count odd and one even "
                            f"(so the board's orientation is unambiguous), and a positive "
                            f"square size, got {spec!r}", field="--board")
        return Board("checkerboard", cols, rows, square)
    m = re.fullmatch(r"charuco:(\d+)x(\d+):([0-9.]+):([0-9.]+)(?::(\w+))?", text)
    if m:
        cols, rows, square, marker = int(m[1]), int(m[2]), float(m[3]), float(m[4])
        dictionary = m[5] or "4x4_50"
        if dictionary not in ARUCO_DICTS:
            raise SkelError(f"unknown ArUco dictionary {dictionary!r} (e.g. 4x4_50, 5x5_100)",
                            field="--board")
        if cols < 3 or rows < 3 or not 0 < marker < square:
            raise SkelError(f"expected at least 3x3 squares and 0 < marker < square, got "
                            f"{spec!r}", field="--board")
        return Board("charuco", cols, rows, square, marker, dictionary)
    raise SkelError(f"expected 'checkerboard:COLSxROWS:SQUARE_MM' or "
                    f"'charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT]', got {spec!r}",
                    field="--board")


def _grey(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def _canonical_order(grey, corners, cols, rows):
    """Checkerboard corners in one order for every view: findChessboardCorners may start at
    either end of the grid. The board's face is seen, so the grid's x (along a row) and y axes
    turn clockwise in the image (y down); and the square beyond corner 0, diagonally, is
    black (board_texture's convention and OpenCV's printed pattern, whose rows and columns
    of squares are one odd and one even)."""
    c = corners.reshape(rows, cols, 2)
    dx, dy = c[0, -1] - c[0, 0], c[-1, 0] - c[0, 0]
    if dx[0] * dy[1] - dx[1] * dy[0] > 0:   # mirrored listing: reverse each row
        c = c[:, ::-1]
    first = c[0, 0] - 0.5 * (c[0, 1] - c[0, 0]) - 0.5 * (c[1, 0] - c[0, 0])
    last = c[-1, -1] - 0.5 * (c[-1, -2] - c[-1, -1]) - 0.5 * (c[-2, -1] - c[-1, -1])

    def value(p):
        x, y = int(round(p[0])), int(round(p[1]))
        h, w = grey.shape
        return float(grey[min(max(y, 0), h - 1), min(max(x, 0), w - 1)])

    if value(first) > value(last):   # corner 0 should be at the black outer square
        c = c[::-1, ::-1]
    return c.reshape(-1, 2)


def detect(image, board: Board):
    """Board corners in one image: ``(uv (N, 2) px, ids (N,))``, or None when not found."""
    grey = _grey(image)
    if board.kind == "checkerboard":
        found, corners = cv2.findChessboardCorners(
            grey, (board.cols, board.rows),
            cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
        uv = _canonical_order(grey, corners.reshape(-1, 2), board.cols, board.rows)
        return uv.astype(float), np.arange(len(uv))
    detector = cv2.aruco.CharucoDetector(board.charuco())
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or len(ids) < 6:
        return None
    return corners.reshape(-1, 2).astype(float), ids.ravel().astype(int)


def _T(rvec, tvec):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = np.ravel(tvec)
    return T


def _average(Ts):
    rot = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = np.median(np.stack([T_[:3, 3] for T_ in Ts]), axis=0)
    return T


def _distort(xn, k):
    """OpenCV's radial-tangential model on normalised points (N, 2), k = k1 k2 p1 p2 k3."""
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    radial = 1 + k[:, 0] * r2 + k[:, 1] * r2 ** 2 + k[:, 4] * r2 ** 3
    xd = x * radial + 2 * k[:, 2] * x * y + k[:, 3] * (r2 + 2 * x * x)
    yd = y * radial + k[:, 2] * (r2 + 2 * y * y) + 2 * k[:, 3] * x * y
    return np.stack([xd, yd], axis=1)


@dataclass(frozen=True)
class Calibration:
    """Attributes
    ----------
    cameras : list of Camera
        In the lab frame (mm).
    rms_px : float
        Reprojection RMS (per coordinate pair: sqrt of the mean squared distance) after the
        bundle adjustment, pixels.
    rms_per_camera_px : ndarray (C,)
    intrinsic_rms_px : ndarray (C,)
        cv2.calibrateCamera's RMS per camera.
    T_lab_board : ndarray (F, 4, 4)
        Board pose per frame (NaN where no camera saw it).
    n_views : ndarray (C,)
        Frames in which each camera found the board.
    lab_frame : str
        What the lab frame is ("camera cam_1", "board in frame 0").
    """

    cameras: list
    rms_px: float
    rms_per_camera_px: np.ndarray
    intrinsic_rms_px: np.ndarray
    T_lab_board: np.ndarray
    n_views: np.ndarray
    lab_frame: str


def calibrate_rig(detections, board: Board, sizes, *, names=None, origin_frame: int | None = None,
                  refine_intrinsics: bool = True, k3: bool = False) -> Calibration:
    """Calibrate a fixed rig from board detections.

    Parameters
    ----------
    detections : list over cameras of list over frames of (uv, ids) or None
        From `detect`; frame f of every camera was taken at the same instant.
    board : Board
    sizes : list of (width, height)
    names : list of str, optional
    origin_frame : int, optional
        The frame in which the board lies on the floor: the lab frame is the board's frame
        then. Default: camera 0's frame.
    refine_intrinsics : bool
        Refine intrinsics and distortion in the bundle adjustment too.
    k3 : bool
        Estimate the third radial coefficient (off by default: it is poorly determined by a
        board that does not reach the image corners).
    """
    n_cam = len(detections)
    n_frames = len(detections[0])
    names = names or [f"cam_{c + 1}" for c in range(n_cam)]
    obj = board.object_points()
    flags = 0 if k3 else cv2.CALIB_FIX_K3
    Ks, dists, T_cam_board, irms, n_views = [], [], {}, [], []
    for c in range(n_cam):
        frames = [f for f in range(n_frames) if detections[c][f] is not None
                  and len(detections[c][f][1]) >= 6]
        n_views.append(len(frames))
        if len(frames) < 3:
            raise SkelError(f"the board was found in {len(frames)} images of camera "
                            f"{names[c]}; at least 3 are needed", field=names[c])
        objp = [obj[detections[c][f][1]].astype(np.float32) for f in frames]
        imgp = [detections[c][f][0].astype(np.float32).reshape(-1, 1, 2) for f in frames]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objp, imgp, tuple(sizes[c]), None,
                                                         None, flags=flags)
        irms.append(rms)
        Ks.append(K)
        dists.append(dist.ravel()[:5])
        for f, r, t in zip(frames, rvecs, tvecs):
            T_cam_board[c, f] = _T(r, t)

    # first rig: breadth first from camera 0 over cameras that saw the board together
    T_cam_ref = {0: np.eye(4)}
    while len(T_cam_ref) < n_cam:
        grown = False
        for c in range(n_cam):
            if c in T_cam_ref:
                continue
            for a in list(T_cam_ref):
                shared = [f for f in range(n_frames) if (c, f) in T_cam_board
                          and (a, f) in T_cam_board]
                if shared:
                    rel = [T_cam_board[c, f] @ np.linalg.inv(T_cam_board[a, f]) for f in shared]
                    T_cam_ref[c] = _average(rel) @ T_cam_ref[a]
                    grown = True
                    break
        if not grown:
            lost = [names[c] for c in range(n_cam) if c not in T_cam_ref]
            raise SkelError(f"cameras {', '.join(lost)} never saw the board together with the "
                            f"others, so they cannot be placed in the rig", field="detections")
    T_ref_board = np.full((n_frames, 4, 4), np.nan)
    for f in range(n_frames):
        seen = [c for c in range(n_cam) if (c, f) in T_cam_board]
        if seen:
            T_ref_board[f] = _average([np.linalg.inv(T_cam_ref[c]) @ T_cam_board[c, f]
                                       for c in seen])

    # observations
    cam_i, frame_i, pts, uvs = [], [], [], []
    for (c, f) in T_cam_board:
        uv, ids = detections[c][f]
        cam_i.append(np.full(len(ids), c))
        frame_i.append(np.full(len(ids), f))
        pts.append(obj[ids])
        uvs.append(uv)
    cam_i, frame_i = np.concatenate(cam_i), np.concatenate(frame_i)
    pts, uvs = np.concatenate(pts), np.concatenate(uvs)
    frames_used = np.unique(frame_i)
    slot = {f: i for i, f in enumerate(frames_used)}
    frame_slot = np.array([slot[f] for f in frame_i])
    n_b = len(frames_used)
    n_int = 9 if refine_intrinsics else 0

    def pose6(T):
        return np.r_[cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]]

    x0 = np.concatenate([np.concatenate([pose6(T_cam_ref[c]) for c in range(1, n_cam)] or
                                        [np.zeros(0)]),
                         np.concatenate([pose6(T_ref_board[f]) for f in frames_used]),
                         np.concatenate([np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d]
                                         for K, d in zip(Ks, dists)]) if n_int else []])
    o_b = 6 * (n_cam - 1)
    o_i = o_b + 6 * n_b

    def unpack(x):
        cam = np.zeros((n_cam, 6))
        cam[1:] = x[:o_b].reshape(-1, 6)
        brd = x[o_b:o_i].reshape(-1, 6)
        if n_int:
            intr = x[o_i:].reshape(n_cam, 9)
        else:
            intr = np.stack([np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d]
                             for K, d in zip(Ks, dists)])
        return cam, brd, intr

    def residuals(x):
        cam, brd, intr = unpack(x)
        Rb = Rotation.from_rotvec(brd[frame_slot, :3])
        Rc = Rotation.from_rotvec(cam[cam_i, :3])
        p = Rc.apply(Rb.apply(pts) + brd[frame_slot, 3:]) + cam[cam_i, 3:]
        xn = p[:, :2] / p[:, 2:3]
        k = intr[cam_i]
        xd = _distort(xn, k[:, 4:9])
        proj = xd * k[:, 0:2] + k[:, 2:4]
        return (proj - uvs).ravel()

    n_obs = len(uvs)
    sparsity = lil_matrix((2 * n_obs, len(x0)), dtype=int)
    rows = np.arange(2 * n_obs)
    obs = rows // 2
    for j in range(6):
        has_cam = cam_i[obs] > 0
        sparsity[rows[has_cam], 6 * (cam_i[obs][has_cam] - 1) + j] = 1
        sparsity[rows, o_b + 6 * frame_slot[obs] + j] = 1
    for j in range(n_int):
        sparsity[rows, o_i + 9 * cam_i[obs] + j] = 1
    if n_int and not k3:
        keep = np.ones(len(x0), bool)
        keep[o_i + 9 * np.arange(n_cam) + 8] = False    # k3 stays 0
    else:
        keep = np.ones(len(x0), bool)
    free = np.flatnonzero(keep)

    def res_free(z):
        x = x0.copy()
        x[free] = z
        return residuals(x)

    sol = least_squares(res_free, x0[free], jac_sparsity=sparsity.tocsr()[:, free],
                        method="trf", x_scale="jac", max_nfev=200,
                        # LSMR solved tightly: the problem is ill-conditioned (focal length
                        # against distance, k1 against k2) and a loose inner solve crawls
                        tr_options={"atol": 1e-14, "btol": 1e-14, "regularize": False})
    x = x0.copy()
    x[free] = sol.x
    cam, brd, intr = unpack(x)
    r = sol.fun.reshape(-1, 2)
    d2 = np.sum(r ** 2, axis=1)
    rms = float(np.sqrt(d2.mean()))
    per_cam = np.array([np.sqrt(d2[cam_i == c].mean()) for c in range(n_cam)])

    T_ref_cam_all = [np.linalg.inv(_T(cam[c, :3], cam[c, 3:])) for c in range(n_cam)]
    T_lab_ref = np.eye(4)
    if origin_frame is not None:
        if origin_frame not in slot:
            raise SkelError(f"no camera found the board in frame {origin_frame}",
                            field="origin_frame")
        b = brd[slot[origin_frame]]
        T_lab_ref = np.linalg.inv(_T(b[:3], b[3:]))
    cameras = []
    for c in range(n_cam):
        T_cam_lab = np.linalg.inv(T_lab_ref @ T_ref_cam_all[c])
        K = np.array([[intr[c, 0], 0, intr[c, 2]], [0, intr[c, 1], intr[c, 3]], [0, 0, 1]])
        cameras.append(Camera(names[c], tuple(sizes[c]), K, intr[c, 4:9],
                              cv2.Rodrigues(T_cam_lab[:3, :3])[0].ravel(), T_cam_lab[:3, 3]))
    T_lab_board = np.full((n_frames, 4, 4), np.nan)
    for f, i in slot.items():
        T_lab_board[f] = T_lab_ref @ _T(brd[i, :3], brd[i, 3:])
    lab = f"camera {names[0]}" if origin_frame is None else f"board in frame {origin_frame}"
    return Calibration(cameras, rms, per_cam, np.array(irms), T_lab_board, np.array(n_views),
                       lab)


__all__ = ["Board", "parse_board", "detect", "calibrate_rig", "Calibration"]
