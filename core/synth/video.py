"""Synthetic videos of the deforming shoe, torso and face, with the true 2D position of every
feature, for the trackers of `skel.track` (paper section 3.2, Figure 4).

The surfaces, deformations and cameras are those of `skel.synth.nrsfm`; this module textures the
surface and renders it. Features facing every camera are thinned by farthest-point sampling into
well-textured ones (blobs, letters) and edge ones (1D texture: the aperture problem). Each patch
is a grid mesh projected by the scene's cameras and rasterised with a z-buffer; texture from an
atlas, Lambertian shading with a moving light, camera noise and 8-bit quantisation. Pixel centres
are at integer coordinates (OpenCV's convention). Details: docs/synth.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SkelError
from .nrsfm import NrsfmScene, _face_model, _shoe_model, _torso_model, scene

CELL_PX = 2.0  # largest mesh cell in the image at the scene's nominal scale
FACING_DEG = 60.0  # a feature must face every camera at least this well in the first frame
TEXELS_PER_PX = 2.5
GLYPHS = "SKELTRACKMOTIONBIOMECH0123456789"

# parameter domains (u0, u1, v0, v1) of each patch, as the models of skel.synth.nrsfm sample them
_DOMAINS = {"shoe": ((0.003, 0.997, 0.0, np.pi), (0.003, 0.997, -0.995, 0.995)),
            "torso": ((-np.pi, np.pi, 15.0, 435.0),),
            "face": ((-80.0, 80.0, -110.0, 90.0),)}


@dataclass(frozen=True, eq=False)
class VideoScene:
    """A rendered scene and its truth.

    Attributes
    ----------
    name : str
        "shoe", "torso" or "face".
    frames : ndarray of uint8, shape (C, F, H, W)
        The grey-level videos of the C cameras.
    uv : ndarray of shape (C, F, P, 2)
        True pixel positions of the P features in every frame, seen or not.
    visible : ndarray of bool, shape (C, F, P)
        The feature faces the camera (self-occlusion as in `skel.synth.nrsfm`).
    kind : ndarray of str, shape (P,)
        "reliable" (2D texture) or "edge" (1D texture).
    points : ndarray of shape (F, P, 3)
        True 3D positions of the features in the object frame, mm.
    scene : NrsfmScene
        The underlying scene (all its surface points; ``index`` picks the features).
    index : ndarray of int, shape (P,)
        The features' indices among the scene's points.
    fps : float
        Frame rate, frames per second.
    """

    name: str
    frames: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    kind: np.ndarray
    points: np.ndarray
    scene: NrsfmScene
    index: np.ndarray
    fps: float = 30.0

    @property
    def reliable(self) -> np.ndarray:
        return self.kind == "reliable"


def _model(sc: NrsfmScene):
    p = sc.params
    if sc.name == "shoe":
        return _shoe_model(p["bend_deg"])
    if sc.name == "torso":
        return _torso_model(p["twist_deg"], p["side_bend_mm"], p["breath_mm"])
    return _face_model(p["jaw_deg"], p["smile_mm"], p["brow_mm"])


def _farthest(rest: np.ndarray, n: int) -> np.ndarray:
    chosen = [0]
    dist = np.linalg.norm(rest - rest[0], axis=1)
    for _ in range(n - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(rest - rest[i], axis=1))
    return np.array(chosen)


def _smoothbox(x, half, soft):
    return 0.5 * (np.tanh((x + half) / soft) - np.tanh((x - half) / soft))


def _glyph(char: str, size: int = 48) -> np.ndarray:
    img = np.zeros((size, size), np.float32)
    (w, h), _ = cv2.getTextSize(char, cv2.FONT_HERSHEY_SIMPLEX, 1.4, 4)
    cv2.putText(img, char, ((size - w) // 2, (size + h) // 2), cv2.FONT_HERSHEY_SIMPLEX, 1.4,
                1.0, 4, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 1.2)


def _pattern(kind: str, s: np.ndarray, radius: float, rng, letters: bool) -> np.ndarray:
    """Albedo change at tangent-plane offsets ``s`` (..., 2) in rest-scale pixels."""
    if kind == "edge":
        angle = rng.uniform(0, np.pi)
        normal = np.array([np.cos(angle), np.sin(angle)])
        across, along = s @ normal, s @ np.array([-normal[1], normal[0]])
        return 0.28 * np.tanh(across / 1.2) * _smoothbox(along, 1.5 * radius, 1.5) \
            * _smoothbox(across, 0.8 * radius, 1.5)
    if letters:
        g = _glyph(GLYPHS[rng.integers(len(GLYPHS))])
        scale = (g.shape[0] / 2) / radius
        rot = rng.uniform(-0.3, 0.3)
        c, sn = np.cos(rot), np.sin(rot)
        x = (c * s[..., 0] - sn * s[..., 1]) * scale + g.shape[1] / 2
        y = (sn * s[..., 0] + c * s[..., 1]) * scale + g.shape[0] / 2
        val = cv2.remap(g, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                        borderValue=0.0)
        return -0.4 * val
    out = np.zeros(s.shape[:-1])
    centres = [np.zeros(2)] + [radius * 0.55 * rng.uniform(-1, 1, 2) for _ in range(5)]
    for j, centre in enumerate(centres):
        sigma = radius * rng.uniform(0.16, 0.26)
        amp = (0.3 if j == 0 else 0.22) * rng.choice([-1.0, 1.0])
        out += amp * np.exp(-np.sum((s - centre) ** 2, axis=-1) / (2 * sigma ** 2))
    return out * _smoothbox(np.linalg.norm(s, axis=-1), radius, 1.5)


class _Surface:
    """The textured grid mesh of a scene: vertices' fields, texture coordinates, the atlas."""

    def __init__(self, sc: NrsfmScene, index, kind, rng, *, scale: float | None = None):
        """``scale``: pixels per mm at which cells and patterns are sized (default: the
        scene's first camera in the first frame)."""
        model = _model(sc)
        if scale is None:
            scale = float(np.linalg.norm(sc.rotations[0, 0, 0]))  # px per mm, first frame
        where = sc.params["surface_uv"][index]
        # the scene's basis is centred on its points: the same offset applies to the mesh
        fields_pts = np.concatenate([
            model.patches[int(i)].fields(np.array([u]), np.array([v]))
            for i, u, v in where], axis=1)[:sc.k]
        offset = (fields_pts - sc.basis[:, index]).mean(axis=1)  # (K, 3)
        self.fields, self.tex, self.tris, self.inside = [], [], [], []
        rows = 0
        atlases = []
        rest_pts = sc.basis[0, index]
        nn = np.sort(np.linalg.norm(rest_pts[:, None] - rest_pts[None], axis=-1), axis=1)[:, 1]
        for i, (patch, (u0, u1, v0, v1)) in enumerate(zip(model.patches, _DOMAINS[sc.name])):
            probe_u, probe_v = np.meshgrid(np.linspace(u0, u1, 41), np.linspace(v0, v1, 41))
            f = patch.fields(probe_u.ravel(), probe_v.ravel())[0].reshape(41, 41, 3)
            mm_u = np.nanmax(np.linalg.norm(np.diff(f, axis=1), axis=-1).sum(axis=1))
            mm_v = np.nanmax(np.linalg.norm(np.diff(f, axis=0), axis=-1).sum(axis=0))
            nu = int(np.ceil(mm_u * scale / CELL_PX)) + 1
            nv = int(np.ceil(mm_v * scale / CELL_PX)) + 1
            gu, gv = np.meshgrid(np.linspace(u0, u1, nu), np.linspace(v0, v1, nv))
            with np.errstate(invalid="ignore"):
                grid = patch.fields(gu.ravel(), gv.ravel())[:sc.k] - offset[:, None]
            tu, tv = (int(np.ceil(mm_u * scale * TEXELS_PER_PX)),
                      int(np.ceil(mm_v * scale * TEXELS_PER_PX)))
            tex = np.stack([(gu.ravel() - u0) / (u1 - u0) * (tu - 1),
                            (gv.ravel() - v0) / (v1 - v0) * (tv - 1) + rows], axis=1)
            ids = np.arange(nu * nv).reshape(nv, nu)
            a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
            tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                                   np.stack([a, d, c], -1).reshape(-1, 3)])
            good = np.isfinite(grid).all(axis=(0, 2))
            tris = tris[good[tris].all(axis=1)]
            grid = np.nan_to_num(grid)
            # outward normals: the grid's tangents, oriented like the scene's
            rest = grid[0].reshape(nv, nu, 3)
            n0 = np.cross(np.gradient(rest, axis=1), np.gradient(rest, axis=0)).reshape(-1, 3)
            sign = np.sign(np.sum(n0 * (grid[0] + offset[0] - model.inside(grid[0] + offset[0])),
                                  axis=1))
            self.fields.append((grid, nu, nv, np.where(sign == 0, 1.0, sign)))
            base = sum(len(t[0][0]) for t in self.fields[:-1])
            self.tris.append(tris + base)
            self.tex.append(tex)
            # the atlas of this patch: base albedo plus each feature's pattern in mm
            atlas = np.full((tv, tu), 0.55)
            mine = np.flatnonzero(where[:, 0] == i)
            for p in mine:
                u, v = where[p, 1], where[p, 2]
                du, dv = (patch.fields(np.array([u + h]), np.array([v + k]))[0, 0]
                          - patch.fields(np.array([u - h]), np.array([v - k]))[0, 0]
                          for h, k in ((1e-5, 0), (0, 1e-5)))
                du, dv = du / 2e-5, dv / 2e-5
                e1 = du / np.linalg.norm(du)
                e2 = np.cross(np.cross(du, dv), e1)
                e2 /= np.linalg.norm(e2)
                radius = 0.4 * nn[p] * scale  # rest-scale px
                reach = 1.8 * radius / scale  # mm
                cu = (u - u0) / (u1 - u0) * (tu - 1)
                cv = (v - v0) / (v1 - v0) * (tv - 1)
                ru = reach / np.linalg.norm(du) / (u1 - u0) * (tu - 1)
                rv = reach / np.linalg.norm(dv) / (v1 - v0) * (tv - 1)
                x0, x1 = max(0, int(cu - ru)), min(tu, int(cu + ru) + 2)
                y0, y1 = max(0, int(cv - rv)), min(tv, int(cv + rv) + 2)
                if x1 <= x0 or y1 <= y0:
                    continue
                tx, ty = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
                off = ((tx - cu) / (tu - 1) * (u1 - u0))[..., None] * du \
                    + ((ty - cv) / (tv - 1) * (v1 - v0))[..., None] * dv
                s = np.stack([off @ e1, off @ e2], axis=-1) * scale
                atlas[y0:y1, x0:x1] += _pattern(kind[p], s, radius, rng, sc.name == "torso")
            atlases.append(atlas)
            rows += tv
        width = max(a.shape[1] for a in atlases)
        self.atlas = np.concatenate([np.pad(a, ((0, 0), (0, width - a.shape[1])), mode="edge")
                                     for a in atlases]).astype(np.float32)
        self.atlas = cv2.GaussianBlur(self.atlas, (0, 0), 0.5 * TEXELS_PER_PX)
        self.tex = np.concatenate(self.tex).astype(np.float32)
        self.tris = np.concatenate(self.tris)

    def frame(self, coeffs):
        """Vertices (V, 3) and unit outward normals (V, 3) for one frame's coefficients."""
        verts, normals = [], []
        for grid, nu, nv, sign in self.fields:
            x = np.einsum("k,kvj->vj", coeffs, grid)
            g = x.reshape(nv, nu, 3)
            n = np.cross(np.gradient(g, axis=1), np.gradient(g, axis=0)).reshape(-1, 3)
            n *= sign[:, None] / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            verts.append(x)
            normals.append(n)
        return np.concatenate(verts), np.concatenate(normals)


def rasterize(xy, depth, tris, width, height):
    """The nearest triangle at each pixel centre and its barycentric weights.

    Parameters
    ----------
    xy : ndarray of shape (V, 2)
        Vertex positions in pixels (x = column, y = row; pixel centres at integers).
    depth : ndarray of shape (V,)
        Distance along the optical axis (smaller is nearer).
    tris : ndarray of int, shape (T, 3)
        Triangles; any more than 128 pixels across is skipped (a renderer's cells are small).
    width, height : int

    Returns
    -------
    tri : ndarray of int, shape (H, W)
        Index of the visible triangle, -1 where none.
    weights : ndarray of shape (H, W, 3)
        Barycentric weights of its vertices.
    """
    a, b, c = xy[tris[:, 0]], xy[tris[:, 1]], xy[tris[:, 2]]
    lo = np.floor(np.minimum(np.minimum(a, b), c)).astype(int)
    hi = np.ceil(np.maximum(np.maximum(a, b), c)).astype(int)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    size = (hi - lo).max(axis=1) + 1
    keep = (np.abs(area) > 1e-12) & (hi >= lo).all(axis=1)
    pix, zs, ids, ws = [], [], [], []
    low = 0
    for top in (2, 3, 4, 5, 6, 8, 12, 16, 24, 32, 64, 128):
        sel = np.flatnonzero(keep & (size > low) & (size <= top))
        low = top
        if len(sel) == 0:
            continue
        oy, ox = np.mgrid[0:top, 0:top]
        px = lo[sel, 0][:, None] + ox.ravel()[None]
        py = lo[sel, 1][:, None] + oy.ravel()[None]
        A, B, C = a[sel][:, None], b[sel][:, None], c[sel][:, None]
        inv = 1.0 / area[sel][:, None]
        w0 = ((B[..., 0] - px) * (C[..., 1] - py) - (B[..., 1] - py) * (C[..., 0] - px)) * inv
        w1 = ((C[..., 0] - px) * (A[..., 1] - py) - (C[..., 1] - py) * (A[..., 0] - px)) * inv
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9) & (px <= hi[sel, 0][:, None]) \
            & (py <= hi[sel, 1][:, None])
        t_idx = np.broadcast_to(sel[:, None], px.shape)[inside]
        W = np.stack([w0[inside], w1[inside], w2[inside]], axis=1)
        zs.append(np.einsum("nj,nj->n", W, depth[tris[t_idx]]))
        pix.append(py[inside] * width + px[inside])
        ids.append(t_idx)
        ws.append(W)
    tri = np.full(height * width, -1)
    weights = np.zeros((height * width, 3))
    if pix:
        pix, zs, ids, ws = (np.concatenate(x) for x in (pix, zs, ids, ws))
        order = np.lexsort((zs, pix))
        first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
        tri[pix[first]] = ids[first]
        weights[pix[first]] = ws[first]
    return tri.reshape(height, width), weights.reshape(height, width, 3)


def _textured(name, *, frames, cameras, reliable, edge, seed, fill, rig_deg, **options):
    """The scene of `video` and its features and textured surface: ``(sc, index, kind,
    surface, rng)``, ``rng`` the texture's stream, which `video` goes on to draw noise from."""
    n_features = reliable + edge
    if reliable < 0 or edge < 0 or n_features < 1:
        raise SkelError(f"expected non-negative counts with at least one feature, got "
                        f"{reliable} and {edge}", field="reliable, edge")
    for candidates in sorted({min(8 * n_features, 2000), 2000}):
        sc = scene(name, frames=frames, cameras=cameras, seed=seed, points=candidates,
                   self_occlusion=True, fill=fill, rig_deg=rig_deg, **options)
        # candidates: facing every camera well in the first frame
        view = np.einsum("cj,jk->ck", sc.params["R_camera_world"][:, 2],
                         sc.params["R_world_object"][0])
        facing = -view @ sc.normals[0].T  # (C, N)
        ok = np.flatnonzero((facing > np.cos(np.radians(FACING_DEG))).all(axis=0))
        if len(ok) >= n_features:
            break
    if len(ok) < n_features:
        raise SkelError(f"only {len(ok)} surface points face the camera(s); ask for fewer "
                        f"features", field="reliable, edge")
    index = ok[_farthest(sc.basis[0, ok], n_features)]
    kind = np.array(["reliable"] * reliable + ["edge"] * edge)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(7)[6])
    return sc, index, kind, _Surface(sc, index, kind, rng), rng


def video(name: str, *, frames: int = 300, cameras: int = 1, reliable: int = 30,
          edge: int = 80, seed: int = 0, lighting: float = 0.25, noise: float = 1.0,
          fill: float = 0.9, fps: float = 30.0, rig_deg: float = 40.0,
          **options) -> VideoScene:
    """Render the scene ``name`` ("shoe", "torso", "face") as grey-level video.

    Parameters
    ----------
    name : str
    frames : int
        Number of frames F.
    cameras : {1, 2}
    reliable, edge : int
        Numbers of well-textured and of 1D-textured features.
    seed : int
        Seed of the scene (`skel.synth.nrsfm.scene`), the textures and the noise.
    lighting : float
        Relative amplitude of the light's dimming, in [0, 0.5]; the light also turns by
        ``60 * lighting / 0.25`` degrees.
    noise : float
        Standard deviation of the camera noise, grey levels.
    fill : float
        Object radius as a fraction of half the image height.
    fps : float
        Frame rate of the video, frames per second.
    rig_deg : float
        With two cameras, the turn of camera 1 from camera 0 about the vertical (the features
        must face both cameras in the first frame).
    **options
        Passed to `skel.synth.nrsfm.scene` (rotation_deg, tilt_deg, the scene's own).

    Returns
    -------
    VideoScene
    """
    if not 0 <= lighting <= 0.5:
        raise SkelError(f"expected a number in [0, 0.5], got {lighting!r}", field="lighting")
    sc, index, kind, surface, rng = _textured(name, frames=frames, cameras=cameras,
                                              reliable=reliable, edge=edge, seed=seed,
                                              fill=fill, rig_deg=rig_deg, **options)
    width, height = sc.image_size
    t = np.linspace(0.0, 1.0, frames)
    turn = np.radians(60.0 * lighting / 0.25) * np.sin(2 * np.pi * 0.8 * t)
    light = np.stack([np.sin(turn), -0.5 * np.ones_like(t), -np.cos(turn)], axis=1)
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    gain = 1.0 - lighting * (0.5 - 0.5 * np.cos(2 * np.pi * 1.3 * t))
    out = np.empty((cameras, frames, height, width), np.uint8)
    R_cam, R_obj = sc.params["R_camera_world"], sc.params["R_world_object"]
    yy, xx = np.mgrid[0:height, 0:width]
    background = (60 + 30 * yy / height).astype(np.float32)
    for f in range(frames):
        verts, normals = surface.frame(sc.coeffs[f])
        for c in range(cameras):
            xy = verts @ sc.rotations[c, f].T + sc.translations[c, f]
            R = R_cam[c] @ R_obj[f]
            depth = verts @ R[2]
            n_cam = normals @ R.T
            shade = 0.5 + 0.5 * np.clip(n_cam @ light[f], 0, None)
            # back faces are hidden anyway (closed surfaces) or seen from behind (openings)
            front = surface.tris[(n_cam[surface.tris, 2] < 0.2).any(axis=1)]
            tri, w = rasterize(xy, depth, front, width, height)
            seen = tri >= 0
            corners = front[tri[seen]]
            tex = np.einsum("nj,njd->nd", w[seen], surface.tex[corners])
            mapx = np.full((height, width), -10.0, np.float32)
            mapy = np.full((height, width), -10.0, np.float32)
            mapx[seen], mapy[seen] = tex[:, 0], tex[:, 1]
            albedo = cv2.remap(surface.atlas, mapx, mapy, cv2.INTER_LINEAR)
            img = background.copy()
            img[seen] = 255.0 * albedo[seen] * np.einsum("nj,nj->n", w[seen],
                                                         shade[corners]) * gain[f]
            img += rng.normal(scale=noise, size=img.shape) if noise > 0 else 0.0
            out[c, f] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    uv = sc.reproject()[:, :, index]
    return VideoScene(name=name, frames=out, uv=uv, visible=sc.visible[:, :, index], kind=kind,
                      points=sc.points[:, index], scene=sc, index=index, fps=fps)


@dataclass(frozen=True, eq=False)
class PlaneVideo:
    """A textured plane under a known affine motion: trajectories of exact rank 3.

    Attributes
    ----------
    frames : ndarray of uint8, shape (F, H, W)
    uv : ndarray of shape (F, P, 2)
        True positions of the features.
    kind : ndarray of str, shape (P,)
        "reliable" (2D texture) or "edge" (inside the disc of 1D texture).
    affine : ndarray of shape (F, 2, 3)
        ``x_f = affine[f] @ [x_0, y_0, 1]``.
    """

    frames: np.ndarray
    uv: np.ndarray
    kind: np.ndarray
    affine: np.ndarray


def _cosines(rng, n, low, high, dims=2):
    k = rng.uniform(2 * np.pi / high, 2 * np.pi / low, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    direction = np.stack([np.cos(angle), np.sin(angle)], 1) if dims == 2 else None
    return k, direction, rng.uniform(0, 2 * np.pi, n), rng.uniform(0.5, 1.0, n)


def plane(*, frames: int = 30, size: int = 200, reliable: int = 12, edge: int = 6,
          turn_deg: float = 30.0, shift_px: float = 12.0, seed: int = 0,
          noise: float = 0.0, occluder: tuple | None = None) -> PlaneVideo:
    """A small video of a plane textured with smooth random cosines (2D texture), with a disc
    of 1D texture (parallel stripes) in the middle, turning by up to ``turn_deg`` about the image
    centre, zooming by up to 10 % and shifting by up to ``shift_px``.

    The image is the texture evaluated exactly at the inverse-mapped pixel centres (no
    resampling), so ``uv`` is exact. Reliable features are the best corners of the first frame
    outside the disc; edge features lie on a circle inside it, well within the 1D texture.
    ``occluder = (first_frame, x, y, half)`` paints a flat square, fixed in the image, from that
    frame on (an occlusion).
    """
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, frames)
    theta = np.radians(turn_deg) * np.sin(np.pi * t)
    zoom = 1 + 0.1 * np.sin(2 * np.pi * t)
    centre = np.array([size / 2, size / 2])
    shift = shift_px * np.stack([np.sin(2 * np.pi * t), 0.5 - 0.5 * np.cos(np.pi * t)], 1)
    R = np.stack([np.stack([np.cos(theta), -np.sin(theta)], -1),
                  np.stack([np.sin(theta), np.cos(theta)], -1)], -2) * zoom[:, None, None]
    offset = centre + shift - R @ centre
    affine = np.concatenate([R, offset[..., None]], axis=-1)
    k2, d2, p2, a2 = _cosines(rng, 24, 5.0, 24.0)
    k1, _, p1, a1 = _cosines(rng, 6, 8.0, 20.0, dims=1)
    stripe = np.array([np.cos(0.4), np.sin(0.4)])
    radius = 0.3 * size

    def texture(u):                       # (..., 2) texture coordinates -> grey level
        two = np.tensordot(u, d2.T * k2, axes=1) + p2
        two = (a2 * np.cos(two)).sum(-1) / np.sqrt(len(k2))
        one = (a1 * np.cos(np.multiply.outer((u - centre) @ stripe, k1) + p1)).sum(-1) \
            / np.sqrt(len(k1))
        r = np.linalg.norm(u - centre, axis=-1)
        w = 0.5 * (1 - np.tanh((r - radius) / 3.0))
        return 128 + 45 * (w * one + (1 - w) * two)

    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    pix = np.stack([xx, yy], -1)
    out = np.empty((frames, size, size), np.uint8)
    for f in range(frames):
        inv = np.linalg.inv(affine[f, :, :2])
        u = (pix - affine[f, :, 2]) @ inv.T
        img = texture(u) + (rng.normal(scale=noise, size=(size, size)) if noise else 0.0)
        if occluder is not None and f >= occluder[0]:
            _, ox, oy, h = occluder
            img[int(oy - h):int(oy + h + 1), int(ox - h):int(ox + h + 1)] = 60.0
        out[f] = np.clip(np.rint(img), 0, 255)
    corners = cv2.goodFeaturesToTrack(out[0], 200, 0.01, 12, blockSize=7).reshape(-1, 2)
    keep = (np.linalg.norm(corners - centre, axis=1) > radius + 12) \
        & (corners.min(axis=1) > 25) & (corners.max(axis=1) < size - 25)
    corners = corners[keep][:reliable].astype(float)
    if len(corners) < reliable:
        raise SkelError(f"found only {len(corners)} corners; ask for fewer", field="reliable")
    angles = np.linspace(0, 2 * np.pi, edge, endpoint=False) + 0.3
    edges = centre + 0.45 * radius * np.stack([np.cos(angles), np.sin(angles)], 1)
    x0 = np.concatenate([corners, edges])
    uv = np.einsum("fij,pj->fpi", affine[:, :, :2], x0) + affine[:, None, :, 2]
    kind = np.array(["reliable"] * len(corners) + ["edge"] * edge)
    return PlaneVideo(frames=out, uv=uv, kind=kind, affine=affine)


def write_video(path, frames: np.ndarray, fps: float = 30.0) -> None:
    """Write grey frames (F, H, W) uint8 losslessly (FFV1 in AVI) for `skel track`."""
    frames = np.asarray(frames)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps,
                             (frames.shape[2], frames.shape[1]), False)
    if not writer.isOpened():
        raise SkelError("cannot open a video writer (FFV1)", source=path)
    for frame in frames:
        writer.write(frame)
    writer.release()


__all__ = ["VideoScene", "video", "PlaneVideo", "plane", "rasterize", "write_video", "CELL_PX",
           "FACING_DEG"]
