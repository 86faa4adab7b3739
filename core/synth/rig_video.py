"""The textured shoe and a calibration board filmed by a rig of calibrated perspective cameras:
the scene that Blender renders (`skel_addon.rig_render`) for the calibrated markerless pipeline.

Arrays only (no bpy). Cameras (`studio_rig`) are distortion-free pinholes with square pixels in
core's convention (`skel.cameras.rig.Camera`: OpenCV, mm; the add-on converts them). The board
is a checkerboard plane at the poses of `skel.synth.cameras.board_poses` (pose 0 on the floor:
the lab frame). The shoe is the deforming shoe of `skel.synth.nrsfm` with the textured mesh of
`skel.synth.video`, linear in its coefficients, so Blender's shape keys reproduce it exactly.
Features are surface points facing at least two cameras in the first frame (within
`FACING_DEG`), thinned by farthest-point sampling; camera c tracks those facing it then, and a
feature is visible while it faces the camera within `skel.synth.nrsfm.GRAZING_DEG`. Pixel
centres are at integers (OpenCV's); texture row 0 is the bottom row of the Blender image, so a
texture pixel (x, y) is at UV ``((x + 0.5) / width, (y + 0.5) / height)``.

`object_scene` gives the same arrays for any scene of `skel.synth.video` (the torso and the
face too) filmed by one perspective camera where `skel.synth.video.video` puts its scaled
orthographic one (same scene, features and texture for the same seed; no board). Every surface
of `skel.synth.nrsfm` is linear in its coefficients (its modes are fields at full activation),
so the mesh is ``coeffs[f] @ fields`` there as well.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..cameras.rig import Camera
from ..errors import SkelError
from .cameras import BoardSpec, board_poses, board_texture, look_at
from .nrsfm import GRAZING_DEG, R_CAMERA0_WORLD, shoe
from .video import FACING_DEG, _farthest, _Surface, _textured

ALBEDO_SCALE = 0.75

@dataclass(frozen=True, eq=False)
class RigScene:
    """A rendered rig scene's content and truth (lab frame, mm; see the module notes).

    Attributes
    ----------
    cameras : list of Camera
        The true cameras (no distortion).
    board : BoardSpec or None
        None: no board (`object_scene`; ``T_lab_board`` then has no poses and the board's
        texture and extent are None).
    T_lab_board : ndarray (B, 4, 4)
        The board's pose in each image of the calibration pass.
    board_texture : ndarray of uint8 (h, w)
        The board's image; it spans ``board_extent_mm`` = (x0, y0, x1, y1) of the board frame.
    fields : ndarray (K, V, 3)
        The object mesh's basis in the object frame (mm): vertices = ``coeffs[f] @ fields``.
    faces : ndarray of int (T, 3)
    uv_map : ndarray (V, 2)
        Texture coordinates of the vertices (Blender's UV, v up).
    atlas : ndarray of float32 (h, w)
        The shoe's albedo, 0-1 (`skel.synth.video`'s atlas scaled by `ALBEDO_SCALE` so that its
        brightest patterns stay below white).
    coeffs : ndarray (F, K)
    T_lab_object : ndarray (F, 4, 4)
    xyz : ndarray (F, P, 3)
        True lab positions of the features.
    kind : ndarray of str (P,)
        "reliable" or "edge".
    tracked : ndarray of bool (C, P)
        The features each camera tracks (those facing it in the first frame).
    uv : ndarray (C, F, P, 2)
        True pixel positions.
    visible : ndarray of bool (C, F, P)
    fps : float
    name : str
        The object: "shoe", "torso" or "face".
    """

    cameras: list
    board: BoardSpec
    T_lab_board: np.ndarray
    board_texture: np.ndarray
    board_extent_mm: tuple
    fields: np.ndarray
    faces: np.ndarray
    uv_map: np.ndarray
    atlas: np.ndarray
    coeffs: np.ndarray
    T_lab_object: np.ndarray
    xyz: np.ndarray
    kind: np.ndarray
    tracked: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    fps: float = 30.0
    name: str = "shoe"

    def features(self, camera: int):
        """``(index, uv0, kind)`` of the features camera ``camera`` tracks: their indices into
        the scene's features, their pixels in the first frame, their kinds."""
        index = np.flatnonzero(self.tracked[camera])
        return index, self.uv[camera, 0, index], self.kind[index]


def _mesh(surface: _Surface):
    """The mesh of ``surface`` as `RigScene` holds it: ``fields, uv_map, atlas``."""
    fields = np.concatenate([g[0] for g in surface.fields], axis=1)     # (K, V, 3)
    h, w = surface.atlas.shape
    uv_map = (surface.tex + 0.5) / np.array([w, h])
    return fields, uv_map, np.clip(surface.atlas * ALBEDO_SCALE, 0.0, 1.0)


def studio_rig(n_cameras: int = 3, *, seed: int = 0, size=(640, 480), focal_px: float = 1000.0,
               radius_mm: float = 1000.0, height_mm: float = 650.0, spread_deg: float = 100.0,
               target_mm=(0.0, 0.0, 120.0)) -> list[Camera]:
    """``n_cameras`` pinhole cameras (no distortion, square pixels) on an arc of ``spread_deg``
    in front of the origin (-Y side), ``radius_mm`` away and ``height_mm`` up, aimed at
    ``target_mm`` with a small seeded jitter of position, aim, roll, focal length and principal
    point."""
    if not 1 <= n_cameras <= 8:
        raise SkelError(f"expected 1 to 8 cameras, got {n_cameras}", field="cameras")
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n_cameras):
        frac = i / (n_cameras - 1) - 0.5 if n_cameras > 1 else 0.0
        az = np.deg2rad(-90.0 + spread_deg * frac)
        center = np.array([radius_mm * np.cos(az), radius_mm * np.sin(az), height_mm])
        center += rng.normal(0, 20, 3)
        target = np.asarray(target_mm, float) + rng.normal(0, 10, 3)
        rvec, tvec = look_at(center, target, rng.normal(0, 2))
        f = focal_px * rng.uniform(0.97, 1.03)
        K = np.array([[f, 0, size[0] / 2 - 0.5 + rng.normal(0, 4)],
                      [0, f, size[1] / 2 - 0.5 + rng.normal(0, 4)],
                      [0, 0, 1]])
        cams.append(Camera(f"cam_{i + 1}", size, K, np.zeros(5), rvec, tvec))
    return cams


def rig_scene(cameras=None, *, frames: int = 150, reliable: int = 30, edge: int = 80,
              board: BoardSpec = BoardSpec(9, 6, 30.0), board_images: int = 16, seed: int = 0,
              height_mm: float = 150.0, fps: float = 30.0,
              motion_frames: int | None = None) -> RigScene:
    """The scene of the module notes for ``cameras`` (default `studio_rig`): the first
    ``frames`` frames of the shoe's motion played over ``motion_frames`` (default ``frames``;
    more frames of the same motion mean less motion per frame)."""
    cameras = studio_rig() if cameras is None else list(cameras)
    n_features = reliable + edge
    motion_frames = frames if motion_frames is None else int(motion_frames)
    if frames < 2 or n_features < 1 or board_images < 1 or motion_frames < frames:
        raise SkelError(f"expected at least 2 frames, 1 feature, 1 board image and "
                        f"motion_frames >= frames, got {frames}, {n_features}, {board_images} "
                        f"and {motion_frames}", field="rig_scene")
    sc = shoe(frames=motion_frames, points=min(max(10 * n_features, 500), 2000), seed=seed,
              self_occlusion=True)
    R = sc.params["R_world_object"][:frames]
    pos = sc.params["position_mm"][:frames] * 3.0 + np.array([0.0, 0.0, height_mm])
    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, pos
    xyz = np.einsum("fij,fpj->fpi", R, sc.points[:frames]) + pos[:, None]
    normals = np.einsum("fij,fpj->fpi", R, sc.normals[:frames])
    centers = np.stack([c.center for c in cameras])
    ray = centers[:, None, None] - xyz[None]                     # (C, F, N, 3)
    cosine = np.sum(ray * normals[None], axis=-1) / np.linalg.norm(ray, axis=-1)
    facing0 = cosine[:, 0] > np.cos(np.deg2rad(FACING_DEG))      # (C, N)
    ok = np.flatnonzero(facing0.sum(axis=0) >= min(2, len(cameras)))
    if len(ok) < n_features:
        raise SkelError(f"only {len(ok)} surface points face two cameras; ask for fewer "
                        f"features", field="reliable, edge")
    index = ok[_farthest(sc.basis[0, ok], n_features)]
    kind = np.array(["reliable"] * reliable + ["edge"] * edge)
    distance = np.linalg.norm(centers - pos[0], axis=1)
    scale = float(np.mean([c.matrix[0, 0] for c in cameras] / distance))   # px per mm
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(7)[6])
    surface = _Surface(sc, index, kind, rng, scale=scale)
    fields, uv_map, atlas = _mesh(surface)
    texture, (px_per_mm, lo) = board_texture(board, px_per_mm=4.0)
    extent = (lo, lo, lo + texture.shape[1] / px_per_mm, lo + texture.shape[0] / px_per_mm)
    centre = (board.cols - 1) * board.square_mm / 2, (board.rows - 1) * board.square_mm / 2
    T_lab_board = board_poses(board_images, seed=seed, spread_mm=100.0, centre_mm=centre,
                              raise_mm=200.0)
    pts = xyz[:, index]
    uv = np.stack([c.project(pts) for c in cameras])
    visible = cosine[:, :, index] > np.cos(np.deg2rad(GRAZING_DEG))
    return RigScene(cameras=cameras, board=board, T_lab_board=T_lab_board,
                    board_texture=texture, board_extent_mm=extent, fields=fields,
                    faces=surface.tris, uv_map=uv_map, atlas=atlas,
                    coeffs=sc.coeffs[:frames], T_lab_object=T, xyz=pts, kind=kind,
                    tracked=facing0[:, index], uv=uv, visible=visible, fps=fps)


def object_scene(name: str, *, frames: int = 150, reliable: int = 30, edge: int = 80,
                 seed: int = 0, fill: float = 0.9, fps: float = 30.0,
                 motion_frames: int | None = None, **options) -> RigScene:
    """The scene ``name`` ("shoe", "torso", "face") of `skel.synth.video.video` with
    ``frames=motion_frames`` (default ``frames``) and the same ``reliable``, ``edge``,
    ``seed``, ``fill`` and ``options``, filmed by one perspective camera (module notes); its
    first ``frames`` frames.

    The camera, ``cam_1``, is `skel.synth.video`'s camera 0 made a pinhole: it looks along the
    lab's +Y from ``distance_mm`` away, with the focal length (px) and the image size of the
    scene and its principal point at the image centre; the object moves as in the scene
    (``T_lab_object`` = its rotation and position, mm). Features, kinds and texture are those
    of `video` for the same arguments; truth is the pinhole projection of the features, visible
    while they face the camera within `skel.synth.nrsfm.GRAZING_DEG`.
    """
    motion_frames = frames if motion_frames is None else int(motion_frames)
    if frames < 2 or motion_frames < frames:
        raise SkelError(f"expected at least 2 frames and motion_frames >= frames, got {frames} "
                        f"and {motion_frames}", field="frames, motion_frames")
    sc, index, kind, surface, _ = _textured(name, frames=motion_frames, cameras=1,
                                            reliable=reliable, edge=edge, seed=seed, fill=fill,
                                            rig_deg=40.0, **options)
    width, height = sc.image_size
    focal, distance = sc.params["focal_px"], sc.params["distance_mm"]
    K = np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])
    camera = Camera("cam_1", (width, height), K, np.zeros(5),
                    cv2.Rodrigues(R_CAMERA0_WORLD)[0].ravel(), np.array([0.0, 0.0, distance]))
    R, pos = sc.params["R_world_object"][:frames], sc.params["position_mm"][:frames]
    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, pos
    xyz = np.einsum("fij,fpj->fpi", R, sc.points[:frames, index]) + pos[:, None]
    normals = np.einsum("fij,fpj->fpi", R, sc.normals[:frames, index])
    ray = camera.center - xyz
    cosine = np.sum(ray * normals, axis=-1) / np.linalg.norm(ray, axis=-1)     # (F, P)
    fields, uv_map, atlas = _mesh(surface)
    return RigScene(cameras=[camera], board=None, T_lab_board=np.zeros((0, 4, 4)),
                    board_texture=None, board_extent_mm=None, fields=fields,
                    faces=surface.tris, uv_map=uv_map, atlas=atlas,
                    coeffs=sc.coeffs[:frames], T_lab_object=T, xyz=xyz, kind=kind,
                    tracked=(cosine[0] > np.cos(np.deg2rad(FACING_DEG)))[None],
                    uv=camera.project(xyz)[None],
                    visible=(cosine > np.cos(np.deg2rad(GRAZING_DEG)))[None], fps=fps,
                    name=name)


__all__ = ["RigScene", "studio_rig", "rig_scene", "object_scene"]
