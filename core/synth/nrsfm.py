"""Synthetic non-rigid scenes with known ground truth for the image-based factorisations
(`skel.nrsfm`): a shoe, a torso and a face, as in the paper's Table 2.

Each scene is a surface of P points deforming in a K-dimensional linear space
(``points[f] = sum_k coeffs[f, k] basis[k]`` exactly, ``basis[0]`` the rest shape), moving rigidly
with large rotations, seen by one or two scaled orthographic cameras with the conventions of
`skel.nrsfm.common`: the centred, noise-free measurement matrix of one camera has rank 3K. Object
frame in mm, x forward, y left, z up; modes ordered by size. Self-occlusion, random and block
missing entries and pixel noise are optional and seeded in independent streams, so turning them
on does not change the geometry. The shapes, modes and cameras: docs/synth.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..types import Shapes, Tracks

SCENES = ("shoe", "torso", "face")
IMAGE_SIZE = (640, 480)
GRAZING_DEG = 80.0  # a surface seen more obliquely than this from its normal is not tracked
DISTANCE_RADII = 20.0  # camera distance in object radii (it sets the depth-dependent scale)
MAX_POINTS = 2000
_STEP = 1e-5  # parameter step of the finite-difference tangents


@dataclass(frozen=True, eq=False)
class NrsfmScene:
    """Image tracks of a deforming object and the truth that made them.

    Attributes
    ----------
    name : str
        "shoe", "torso" or "face".
    uv : ndarray of shape (C, F, P, 2)
        Pixel positions (x right, y down), NaN where unseen.
    visible : ndarray of shape (C, F, P), bool
        Which entries were seen.
    points : ndarray of shape (F, P, 3)
        The true shape of each frame in the object frame (mm), centred on its centroid.
    basis : ndarray of shape (K, P, 3)
        The true basis shapes (mm): ``basis[0]`` the rest shape, the others the deformation
        modes at full activation (zero mean each).
    coeffs : ndarray of shape (F, K)
        ``points[f] = coeffs[f] @ basis`` exactly; ``coeffs[:, 0] = 1``.
    rotations : ndarray of shape (C, F, 2, 3)
        True scaled orthographic camera rows (pixels per mm): orthogonal, of equal norm, the
        first two rows of a proper rotation times the scale.
    translations : ndarray of shape (C, F, 2)
        Image position of the object-frame origin (the shape's centroid), pixels.
    k : int
        True number of basis shapes.
    image_size : (int, int)
        Width and height of the images, pixels.
    normals : ndarray of shape (F, P, 3)
        True outward unit surface normals in the object frame, per frame.
    params : dict
        What made it: the arguments, the mode names, the world-to-camera rotations
        ``R_camera_world`` (C, 3, 3), the object's rotations ``R_world_object`` (F, 3, 3) and
        positions ``position_mm`` (F, 3), ``distance_mm``, ``focal_px``, the occlusion blocks,
        the visible fraction and ``surface_uv`` (P, 3): each point's patch index and surface
        parameters (u, v), from which `skel.synth.video` textures and renders the surface.
    """

    name: str
    uv: np.ndarray
    visible: np.ndarray
    points: np.ndarray
    basis: np.ndarray
    coeffs: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    k: int
    image_size: tuple = IMAGE_SIZE
    normals: np.ndarray | None = None
    params: dict = field(default_factory=dict)

    @property
    def tracks(self) -> Tracks:
        """The observed tracks as a `skel.types.Tracks` (its sizes: ``n_cameras``, ...)."""
        return Tracks(self.uv, self.visible)

    @property
    def shapes(self) -> Shapes:
        """The true shapes as a `skel.types.Shapes`."""
        return Shapes(self.points, self.basis, self.coeffs)

    def reproject(self) -> np.ndarray:
        """The true, noise-free image positions (C, F, P, 2) of every point, seen or not."""
        return _project(self.rotations, self.points, self.translations)


# -- surfaces -------------------------------------------------------------------------------------
#
# A scene's surface is one or more patches. A patch draws candidate parameters (u, v) and maps
# them to its fields (M, N, 3): the rest positions and the displacement of each deformation mode
# at full activation. The fields are smooth in (u, v), so the tangents of the deformed surface,
# and hence its normals, are the same linear combination of the fields' tangents.


@dataclass(frozen=True)
class _Patch:
    sample: Callable  # (rng, n) -> (u, v)
    domain_area: float  # area of the parameter domain the samples cover
    fields: Callable  # (u, v) -> (M, N, 3)


@dataclass(frozen=True)
class _Model:
    patches: tuple
    inside: Callable  # rest points (N, 3) -> a point inside the object near each
    courses: Callable  # (t (F,), rng) -> coefficients of the modes (F, M - 1)
    modes: tuple  # names of the modes
    facing_yaw_deg: float  # yaw of the object in the world that faces camera 0
    default_points: int


def _pair(y, y0, sigma):
    """Two Gaussians at +-y0 (a symmetric pair of features without a kink at y = 0)."""
    return np.exp(-((y - y0) / sigma) ** 2) + np.exp(-((y + y0) / sigma) ** 2)


def _odd_pair(y, y0, sigma):
    """The antisymmetric pair: +1 near +y0, -1 near -y0."""
    return np.exp(-((y - y0) / sigma) ** 2) - np.exp(-((y + y0) / sigma) ** 2)


def _bumps(t, rng, n, width, amplitude):
    """A smooth activation in [0, 1]: ``n`` Gaussian bumps, one in each n-th of the sequence."""
    centres = (np.arange(n) + rng.uniform(0.25, 0.75, n)) / n
    sigmas = rng.uniform(*width, n) / n
    amps = rng.uniform(*amplitude, n)
    c = np.sum(amps[:, None] * np.exp(-0.5 * ((t[None] - centres[:, None]) /
                                              sigmas[:, None]) ** 2), axis=0)
    return c / max(1.0, float(c.max()))


SHOE_LENGTH_MM = 280.0
SHOE_JOINT = 0.70  # toe joint, fraction of the length from the heel
SHOE_PIVOT_HEIGHT_MM = 8.0


def _shoe_model(bend_deg: float) -> _Model:
    L = SHOE_LENGTH_MM
    half_width = CubicSpline([0, 0.15, 0.4, 0.7, 0.88, 1.0], [30, 34, 37, 50, 46, 40])
    height = CubicSpline([0, 0.15, 0.35, 0.55, 0.75, 0.9, 1.0],
                         [100, 104, 92, 70, 50, 40, 36])
    theta = np.radians(bend_deg)
    gain = bend_deg / 35.0  # the bulge and the creases scale with the bend
    xj = L * (SHOE_JOINT - 0.5)
    pivot = np.array([xj, 0.0, SHOE_PIVOT_HEIGHT_MM])
    axis = np.array([0.0, -1.0, 0.0])  # the toes bend up

    def frame(s):
        x = L * (s - 0.5)
        yc = 12.0 * s ** 2 - 6.0  # the forefoot turns in a little (a right shoe)
        w = half_width(s) * np.sqrt(np.clip(1 - (2 * s - 1) ** 2, 0, None))  # round in plan
        h = height(s) * np.clip(1 - (2 * s - 1) ** 4, 0, None) ** 0.25  # steep heel and toe
        zb = 12.0 * np.clip((s - 0.75) / 0.25, 0, None) ** 3  # toe spring
        return x, yc, w, h, zb

    def bending(rest):
        d = rest - pivot
        weight = 0.5 * (1 + np.tanh((rest[:, 0] - xj) / 12.0))[:, None]
        first = np.cross(axis, d)
        second = np.cross(axis, first)
        return weight * np.sin(theta) * first, weight * (1 - np.cos(theta)) * second

    def upper(s, phi):
        x, yc, w, h, zb = frame(s)
        box = 1 + 0.12 * np.sin(2 * phi) ** 2
        cy, sz = np.cos(phi) * box, np.sin(phi) * box
        rest = np.stack([x, yc + w * cy, zb + h * sz], axis=-1)
        first, second = bending(rest)
        near = np.exp(-((x - xj) / 30.0) ** 2)
        inward = -np.stack([np.zeros_like(cy), cy, sz], axis=-1) / np.hypot(cy, sz)[:, None]
        bulge = -gain * 8.0 * (np.sin(2 * phi) ** 2 * near)[:, None] * inward
        ripple = np.exp(-((x - xj + 10) / 25.0) ** 2) * (0.5 + 0.5 * np.cos(2 * np.pi * (x - xj)
                                                                             / 15.0))
        crease = gain * 8.0 * (ripple * np.sin(phi))[:, None] * inward
        return np.stack([rest, first + bulge, second + crease])

    def sole(s, t):
        x, yc, w, h, zb = frame(s)
        rest = np.stack([x, yc + t * w, zb], axis=-1)
        first, second = bending(rest)
        spread = np.zeros_like(rest)
        spread[:, 1] = gain * 4.0 * t * np.exp(-((x - xj) / 30.0) ** 2)
        return np.stack([rest, first + spread, second])

    def sample_upper(rng, n):
        return rng.uniform(0.003, 0.997, n), rng.uniform(0, np.pi, n)

    def sample_sole(rng, n):
        return rng.uniform(0.003, 0.997, n), rng.uniform(-0.995, 0.995, n)

    def inside(rest):
        ref = np.zeros_like(rest)
        ref[:, 0] = np.clip(rest[:, 0], -L / 2 + 40, L / 2 - 40)
        ref[:, 2] = 35.0
        return ref

    def courses(t, rng):
        bend = theta * _bumps(t, rng, 3, (0.10, 0.14), (0.8, 1.0))
        return np.stack([np.sin(bend) / np.sin(theta),
                         (1 - np.cos(bend)) / (1 - np.cos(theta))], axis=1)

    return _Model(patches=(_Patch(sample_upper, 0.994 * np.pi, upper),
                           _Patch(sample_sole, 0.994 * 1.99, sole)),
                  inside=inside, courses=courses,
                  modes=("toe bend (first order) + upper bulge",
                         "toe bend (second order) + vamp creases"),
                  facing_yaw_deg=0.0, default_points=100)


TORSO_HEIGHT_MM = 450.0


def _torso_model(twist_deg: float, side_bend_mm: float, breath_mm: float) -> _Model:
    H = TORSO_HEIGHT_MM
    knots = [0, 100, 200, 300, 380, 450]
    half_width = CubicSpline(knots, [135, 138, 150, 165, 172, 155])
    half_depth = CubicSpline(knots, [95, 92, 98, 108, 100, 85])
    twist = np.radians(twist_deg)
    curvature = 2 * side_bend_mm / H ** 2
    coupled = np.radians(6.0) * side_bend_mm / 50.0  # axial rotation coupled to side bending

    def wrap(a):
        return np.angle(np.exp(1j * a))

    def surface(phi, z):
        box = 1 + 0.08 * np.sin(2 * phi) ** 2
        bulge = (8.0 * (np.exp(-(wrap(phi - 0.5) / 0.35) ** 2)
                        + np.exp(-(wrap(phi + 0.5) / 0.35) ** 2)) * np.exp(-((z - 330) / 45) ** 2)
                 + 10.0 * (np.exp(-(wrap(phi - np.pi + 0.6) / 0.35) ** 2)
                           + np.exp(-(wrap(phi - np.pi - 0.6) / 0.35) ** 2))
                 * np.exp(-((z - 340) / 50) ** 2))
        x = (half_depth(z) * box + bulge) * np.cos(phi)
        y = (half_width(z) * box + bulge) * np.sin(phi)
        rest = np.stack([x, y, z], axis=-1)
        zeros = np.zeros_like(z)
        spin = np.stack([-y, x, zeros], axis=-1)  # z x r
        frac = z / H
        folds = np.stack([zeros, zeros, 6.0 * twist_deg / 25.0 * np.sin(2 * phi)
                          * np.sin(np.pi * frac)], axis=-1)
        # the lumbar spine turns little, the thoracic spine most
        mode_twist = twist * (frac ** 2 * (3 - 2 * frac))[:, None] * spin + folds
        bend = np.stack([zeros, curvature * z ** 2 / 2, -curvature * z * y], axis=-1)
        mode_side = bend + coupled * (frac ** 2)[:, None] * spin
        ribs = np.exp(-((z - 300) / 90.0) ** 2)
        front = 0.5 * (1 + np.cos(phi))
        chest = breath_mm * ribs * (0.4 + 0.6 * front)
        belly = 0.6 * breath_mm * np.exp(-((z - 100) / 70.0) ** 2) * front ** 2
        mode_breath = np.stack([(chest + belly) * np.cos(phi), 0.7 * chest * np.sin(phi),
                                0.4 * breath_mm * ribs], axis=-1)
        return np.stack([rest, mode_twist, mode_side, mode_breath])

    def sample(rng, n):
        return rng.uniform(-np.pi, np.pi, n), rng.uniform(15.0, H - 15.0, n)

    def inside(rest):
        ref = np.zeros_like(rest)
        ref[:, 2] = rest[:, 2]
        return ref

    def courses(t, rng):
        nu = rng.uniform([1.2, 0.7, 4.0], [1.6, 1.0, 6.0])
        phase = rng.uniform(0, 2 * np.pi, 3)
        wave = 2 * np.pi * nu[None] * t[:, None] + phase[None]
        return np.stack([np.sin(wave[:, 0]), np.sin(wave[:, 1]),
                         0.5 * (1 - np.cos(wave[:, 2]))], axis=1)

    return _Model(patches=(_Patch(sample, 2 * np.pi * (H - 30.0), surface),), inside=inside,
                  courses=courses, modes=("axial twist + jersey folds",
                                          "lateral bending + coupled rotation", "breathing"),
                  facing_yaw_deg=-90.0, default_points=100)


def _face_model(jaw_deg: float, smile_mm: float, brow_mm: float) -> _Model:
    jaw = np.radians(jaw_deg)
    pivot_x, pivot_z = -30.0, -5.0  # the jaw joints, in front of the ears
    mouth_z = -52.0

    def half_width(z):
        a = (z + 10.0) / 100.0
        return 70.0 * (1 + 0.12 * a) * np.sqrt(np.clip(1 - a ** 2, 0, None))

    def surface(y, z):
        skull = np.sqrt(1 - (y / 84.0) ** 2 - (z / 125.0) ** 2)
        x = 95.0 * skull
        x = x + 22.0 * np.exp(-(y / (9.0 + 0.12 * np.clip(25 - z, 0, None))) ** 2) \
            * np.exp(-((z + 14.0) / 17.0) ** 2)                                  # nose
        x = x - 9.0 * _pair(y, 32.0, 16.0) * np.exp(-((z - 22.0) / 10.0) ** 2)   # eye sockets
        x = x + 4.0 * _pair(y, 30.0, 22.0) * np.exp(-((z - 38.0) / 7.0) ** 2)    # brow ridge
        x = x + 5.0 * np.exp(-(y / 22.0) ** 2 - ((z - mouth_z) / 9.0) ** 2)      # lips
        x = x + 7.0 * np.exp(-(y / 25.0) ** 2 - ((z + 92.0) / 14.0) ** 2)        # chin
        x = x + 5.0 * _pair(y, 42.0, 18.0) * np.exp(-((z + 15.0) / 18.0) ** 2)   # cheeks
        rest = np.stack([x, y, z], axis=-1)
        below = 0.5 * (1 - np.tanh((z - mouth_z) / 5.0))
        lower = np.exp(-((z + 40.0) / 30.0) ** 2)
        mode_jaw = np.stack([jaw * below * (z - pivot_z), -0.08 * jaw_deg / 15.0 * y * lower,
                             -jaw * below * (x - pivot_x)], axis=-1)
        corners = _pair(y, 26.0, 16.0) * np.exp(-((z - mouth_z) / 16.0) ** 2)
        out = _odd_pair(y, 26.0, 16.0) * np.exp(-((z - mouth_z) / 16.0) ** 2)
        cheeks = _pair(y, 42.0, 18.0) * np.exp(-((z + 18.0) / 18.0) ** 2)
        cheeks_out = _odd_pair(y, 42.0, 18.0) * np.exp(-((z + 18.0) / 18.0) ** 2)
        mode_smile = smile_mm * np.stack([-0.4 * corners + 0.15 * cheeks,
                                          0.8 * out + 0.1 * cheeks_out,
                                          0.6 * corners + 0.3 * cheeks], axis=-1)
        brows = np.exp(-((z - 40.0) / 14.0) ** 2)
        forehead = np.exp(-((z - 62.0) / 22.0) ** 2)
        rise = brows + 0.5 * forehead
        slope = -95.0 * z / 125.0 ** 2 / skull  # the skin slides up along the curved forehead
        mode_brow = brow_mm * np.stack([
            slope * rise + 0.15 * np.cos(2 * np.pi * (z - 60.0) / 11.0) * forehead,
            0.2 * (y / 40.0) * brows, rise], axis=-1)
        return np.stack([rest, mode_jaw, mode_smile, mode_brow])

    def sample(rng, n):
        z = rng.uniform(-110.0, 90.0, 2 * n)
        y = rng.uniform(-80.0, 80.0, 2 * n)
        keep = np.abs(y) < 0.995 * half_width(z)
        y, z = y[keep][:n], z[keep][:n]
        return y, z

    def inside(rest):
        return np.broadcast_to([-120.0, 0.0, 0.0], rest.shape)

    def courses(t, rng):
        return np.stack([_bumps(t, rng, 3, (0.10, 0.20), (0.6, 1.0)) for _ in range(3)], axis=1)

    # one patch: its domain area only scales the candidates' weights
    return _Model(patches=(_Patch(sample, 200.0 * 160.0, surface),), inside=inside,
                  courses=courses, modes=("jaw open", "smile", "brow raise"),
                  facing_yaw_deg=-90.0, default_points=80)


# -- sampling -------------------------------------------------------------------------------------

def _tangents(patch: _Patch, u, v):
    h = _STEP
    du = (patch.fields(u + h, v) - patch.fields(u - h, v)) / (2 * h)
    dv = (patch.fields(u, v + h) - patch.fields(u, v - h)) / (2 * h)
    return du, dv


def _layout(model: _Model, n_points: int, rng):
    """Fields (M, P, 3) and tangents at ``n_points`` points spread evenly over the surface:
    area-uniform candidates, then farthest-point sampling on the rest shape. Also returns the
    surface parameters of each point, (P, 3): patch index, u, v."""
    n_raw = max(4000, 40 * n_points)
    groups = []
    for patch in model.patches:
        u, v = patch.sample(rng, n_raw)
        du, dv = _tangents(patch, u, v)
        area = np.linalg.norm(np.cross(du[0], dv[0]), axis=-1)
        # the surface area each candidate stands for
        groups.append((patch, u, v, area * patch.domain_area / len(u)))
    top = max(float(g[3].max()) for g in groups)
    fields, du_all, dv_all, where = [], [], [], []
    for index, (patch, u, v, weight) in enumerate(groups):
        keep = rng.random(len(u)) < weight / top
        fields.append(patch.fields(u[keep], v[keep]))
        where.append(np.stack([np.full(int(keep.sum()), float(index)), u[keep], v[keep]], 1))
        du, dv = _tangents(patch, u[keep], v[keep])
        du_all.append(du)
        dv_all.append(dv)
    fields = np.concatenate(fields, axis=1)
    du_all = np.concatenate(du_all, axis=1)
    dv_all = np.concatenate(dv_all, axis=1)
    where = np.concatenate(where)
    rest = fields[0]
    if len(rest) < n_points:
        raise SkelError(f"could not place {n_points} points on the surface (got "
                        f"{len(rest)} candidates)", field="points")
    chosen = [int(rng.integers(len(rest)))]
    dist = np.linalg.norm(rest - rest[chosen[0]], axis=1)
    for _ in range(n_points - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(rest - rest[i], axis=1))
    chosen = np.array(chosen)
    fields, du_all, dv_all = fields[:, chosen], du_all[:, chosen], dv_all[:, chosen]
    where = where[chosen]
    # outward orientation, fixed per point from the rest shape
    n0 = np.cross(du_all[0], dv_all[0])
    sign = np.sign(np.sum(n0 * (fields[0] - model.inside(fields[0])), axis=1))
    sign[sign == 0] = 1.0
    return fields, du_all, dv_all, sign, where


# -- cameras and motion ---------------------------------------------------------------------------

# World to camera 0: image x = world X, image y = -world Z (down), optical axis = world +Y.
R_CAMERA0_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _camera_rotations(cameras: int, rig_deg: float, rig_elevation_deg: float) -> np.ndarray:
    R = [R_CAMERA0_WORLD]
    if cameras == 2:
        # camera 1: camera 0 turned about the world vertical, then pitched down about its x axis
        Q = Rotation.from_euler("z", rig_deg, degrees=True).as_matrix() @ R_CAMERA0_WORLD.T
        Q = Q @ Rotation.from_euler("x", -rig_elevation_deg, degrees=True).as_matrix()
        R.append(Q.T)
    return np.array(R)


def _project(rotations, points, translations):
    return np.einsum("cfij,fpj->cfpi", rotations, points) + translations[:, :, None, :]


def _smooth_motion(t, rng, facing_yaw_deg, rotation_deg, tilt_deg):
    nu = rng.uniform([1.0, 1.5, 0.6], [1.3, 2.2, 1.0])
    phase = rng.uniform(0, 2 * np.pi, 3)
    wave = np.sin(2 * np.pi * nu[None] * t[:, None] + phase[None])
    angles = np.stack([facing_yaw_deg + rotation_deg * wave[:, 0], tilt_deg * wave[:, 1],
                       0.5 * tilt_deg * wave[:, 2]], axis=1)
    R = Rotation.from_euler("ZXY", angles, degrees=True).as_matrix()
    nu_p = rng.uniform([0.5, 0.7, 0.9], [0.7, 1.0, 1.3])
    phase_p = rng.uniform(0, 2 * np.pi, 3)
    wander = np.sin(2 * np.pi * nu_p[None] * t[:, None] + phase_p[None]) * [1.0, 1.0, 0.25]
    return R, wander, angles


# -- checks ---------------------------------------------------------------------------------------

def _integer(value, name, minimum, maximum=None):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum \
            or (maximum is not None and value > maximum):
        span = f"an integer >= {minimum}" if maximum is None else \
            f"an integer from {minimum} to {maximum}"
        raise SkelError(f"expected {span}, got {value!r}", field=name)
    return int(value)


def _number(value, name, low, high, *, low_open=False, high_open=False):
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = np.nan
    if isinstance(value, bool) or not np.isfinite(x) or x < low or x > high \
            or (low_open and x == low) or (high_open and x == high):
        span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise SkelError(f"expected a number in {span}, got {value!r}", field=name)
    return x


# -- the scenes -----------------------------------------------------------------------------------

def _make(name: str, model: _Model, *, k_max: int, k, seed, frames, points, cameras, noise_px,
          missing, self_occlusion, block_frames, block_points, rotation_deg, tilt_deg, rig_deg,
          rig_elevation_deg, fill, image_size, extra) -> NrsfmScene:
    k = k_max if k is None else _integer(k, "k", 1, k_max)
    points = model.default_points if points is None else points
    n_points = _integer(points, "points", 3, MAX_POINTS)
    n_frames = _integer(frames, "frames", 2)
    cameras = _integer(cameras, "cameras", 1, 2)
    seed = _integer(seed, "seed", 0)
    noise_px = _number(noise_px, "noise_px", 0.0, np.inf)
    missing = _number(missing, "missing", 0.0, 1.0, high_open=True)
    block_frames = _number(block_frames, "block_frames", 0.0, 1.0, high_open=True)
    block_points = _number(block_points, "block_points", 0.0, 1.0, high_open=True)
    rotation_deg = _number(rotation_deg, "rotation_deg", 0.0, 180.0)
    tilt_deg = _number(tilt_deg, "tilt_deg", 0.0, 90.0)
    rig_deg = _number(rig_deg, "rig_deg", -180.0, 180.0)
    rig_elevation_deg = _number(rig_elevation_deg, "rig_elevation_deg", -60.0, 60.0)
    fill = _number(fill, "fill", 0.0, 1.0, low_open=True)
    try:
        width, height = (int(v) for v in image_size)
    except (TypeError, ValueError):
        width = height = 0
    if width < 16 or height < 16:
        raise SkelError(f"expected (width, height) in pixels, at least 16 each, got "
                        f"{image_size!r}", field="image_size")
    if not isinstance(self_occlusion, (bool, np.bool_)):
        raise SkelError(f"expected True or False, got {self_occlusion!r}",
                        field="self_occlusion")

    layout_rng, motion_rng, course_rng, noise_rng, occlusion_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5))

    # shapes: the model's fields at the chosen points, centred
    fields, du, dv, sign, where = _layout(model, n_points, layout_rng)
    basis = fields[:k] - fields[:k].mean(axis=1, keepdims=True)
    t = np.linspace(0.0, 1.0, n_frames)
    coeffs = np.ones((n_frames, k))
    coeffs[:, 1:] = model.courses(t, course_rng)[:, :k - 1]
    shape_points = np.einsum("fk,kpj->fpj", coeffs, basis)
    normals = np.cross(np.einsum("fk,kpj->fpj", coeffs, du[:k]),
                       np.einsum("fk,kpj->fpj", coeffs, dv[:k])) * sign[None, :, None]
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)

    # motion and cameras
    R_object, wander, angles = _smooth_motion(t, motion_rng, model.facing_yaw_deg, rotation_deg,
                                              tilt_deg)
    R_camera = _camera_rotations(cameras, rig_deg, rig_elevation_deg)
    radius = float(np.linalg.norm(shape_points, axis=-1).max())
    distance = DISTANCE_RADII * radius
    scale0 = fill * 0.5 * min(width, height) / radius
    focal = scale0 * distance
    centre_px = np.array([width / 2.0, height / 2.0])
    size = np.array([width, height], dtype=float)
    amplitude = 0.25 * radius  # the object's wander, shrunk if it would leave the image
    for attempt in range(12):
        position = amplitude * wander if attempt < 11 else 0.0 * wander
        p_camera = np.einsum("cij,fj->cfi", R_camera, position)
        p_camera[..., 2] += distance
        scale = focal / p_camera[..., 2]  # (C, F)
        rotations = scale[..., None, None] * np.einsum("cij,fjk->cfik", R_camera,
                                                       R_object)[:, :, :2]
        translations = centre_px + scale[..., None] * p_camera[..., :2]
        clean = _project(rotations, shape_points, translations)
        if np.all((clean >= 0) & (clean <= size)):
            break
        amplitude *= 0.6

    # what is seen
    visible = np.ones((cameras, n_frames, n_points), dtype=bool)
    if self_occlusion:
        # optical axis of each camera in the object frame: the third row of R_camera @ R_object
        view = np.einsum("cj,fjk->cfk", R_camera[:, 2], R_object)
        facing = -np.einsum("cfk,fpk->cfp", view, normals)
        visible &= facing > np.cos(np.radians(GRAZING_DEG))
    if missing > 0:
        visible &= occlusion_rng.random(visible.shape) >= missing
    blocks = []
    if block_frames > 0 and block_points > 0:
        run = max(1, int(round(block_frames * n_frames)))
        group_size = max(1, int(round(block_points * n_points)))
        for c in range(cameras):
            start = int(occlusion_rng.integers(0, n_frames - run + 1))
            centre = int(occlusion_rng.integers(n_points))
            group = np.argsort(np.linalg.norm(basis[0] - basis[0][centre], axis=1),
                               kind="stable")[:group_size]
            visible[c, start:start + run, group] = False
            blocks.append(dict(camera=c, frames=(start, start + run), points=np.sort(group)))
    uv = clean + noise_rng.normal(scale=noise_px, size=clean.shape) if noise_px > 0 \
        else clean.copy()
    uv[~visible] = np.nan

    params = dict(name=name, seed=seed, frames=n_frames, points=n_points, k=k,
                  k_max=k_max, modes=model.modes[:k - 1], cameras=cameras,
                  noise_px=noise_px, missing=missing, self_occlusion=bool(self_occlusion),
                  block_frames=block_frames, block_points=block_points,
                  rotation_deg=rotation_deg, tilt_deg=tilt_deg, rig_deg=rig_deg,
                  rig_elevation_deg=rig_elevation_deg, fill=fill,
                  R_camera_world=R_camera, R_world_object=R_object,
                  euler_ZXY_deg=angles, position_mm=np.array(position, dtype=float),
                  distance_mm=distance, focal_px=focal, radius_mm=radius, blocks=blocks,
                  visible_fraction=float(visible.mean()), surface_uv=where, **extra)
    return NrsfmScene(name=name, uv=uv, visible=visible, points=shape_points, basis=basis,
                      coeffs=coeffs, rotations=rotations, translations=translations, k=k,
                      image_size=(width, height), normals=normals, params=params)


_COMMON_DOC = """
    k : int, optional
        Number of basis shapes, 1 (rigid) to the scene's K (the default); the largest modes
        are kept.
    seed : int
        Seed of the point layout, motion, deformation time courses, noise and occlusion.
    frames : int
        Number of frames (at least 2); the motion and deformation cover the same course
        whatever the number.
    points : int, optional
        Number of surface points P (3 to `MAX_POINTS`).
    cameras : {1, 2}
        One camera, or two on a fixed rig.
    noise_px : float
        Standard deviation of the Gaussian pixel noise per coordinate.
    missing : float
        Fraction of entries lost at random, in [0, 1).
    self_occlusion : bool
        Hide the points whose normal faces away from the camera.
    block_frames, block_points : float
        Block occlusion in each camera: a run of this fraction of the frames for a group of
        this fraction of the points, each in [0, 1) (both nonzero to have one).
    rotation_deg, tilt_deg : float
        Amplitudes of the turn about the vertical and of the tilt (the roll is half the tilt).
    rig_deg, rig_elevation_deg : float
        Camera 1 relative to camera 0: turn about the vertical, and how much more it looks down.
    fill : float
        Object radius in the image as a fraction of half the image height, in (0, 1].
    image_size : (int, int)
        Width and height in pixels.

    Returns
    -------
    NrsfmScene
"""


def _common(options):
    defaults = dict(k=None, seed=0, frames=300, points=None, cameras=1, noise_px=0.0,
                    missing=0.0, self_occlusion=False, block_frames=0.0, block_points=0.0,
                    rotation_deg=70.0, tilt_deg=20.0, rig_deg=85.0, rig_elevation_deg=10.0,
                    fill=0.75, image_size=IMAGE_SIZE)
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise SkelError(f"unknown option {unknown[0]!r}; expected one of "
                        f"{', '.join(sorted(defaults))} or the scene's own", field=unknown[0])
    return {**defaults, **options}


def shoe(*, bend_deg: float = 35.0, **options) -> NrsfmScene:
    """A shoe bending at the toe joint through three push-offs (K = 3, 100 points).

    Parameters
    ----------
    bend_deg : float
        Peak bend of the forefoot about the toe joint, in (0, 90] degrees (the toe tip then
        moves by about 84 sin(bend) mm); the upper's bulge (8 mm), the sole's splay (4 mm) and
        the creases (8 mm) scale with it.
    """
    bend_deg = _number(bend_deg, "bend_deg", 0.0, 90.0, low_open=True)
    return _make("shoe", _shoe_model(bend_deg), k_max=3, extra=dict(bend_deg=bend_deg),
                 **_common(options))


def torso(*, twist_deg: float = 25.0, side_bend_mm: float = 50.0, breath_mm: float = 20.0,
          **options) -> NrsfmScene:
    """A torso in a jersey twisting, bending sideways and breathing (K = 4, 100 points).

    Parameters
    ----------
    twist_deg : float
        Peak axial rotation of the shoulders against the pelvis, in (0, 90].
    side_bend_mm : float
        Peak sideways shift of the shoulders in lateral bending, mm, > 0.
    breath_mm : float
        Peak outward motion of the front of the chest in breathing, mm, > 0.
    """
    twist_deg = _number(twist_deg, "twist_deg", 0.0, 90.0, low_open=True)
    side_bend_mm = _number(side_bend_mm, "side_bend_mm", 0.0, 200.0, low_open=True)
    breath_mm = _number(breath_mm, "breath_mm", 0.0, 60.0, low_open=True)
    return _make("torso", _torso_model(twist_deg, side_bend_mm, breath_mm), k_max=4,
                 extra=dict(twist_deg=twist_deg, side_bend_mm=side_bend_mm,
                            breath_mm=breath_mm), **_common(options))


def face(*, jaw_deg: float = 15.0, smile_mm: float = 12.0, brow_mm: float = 8.0,
         **options) -> NrsfmScene:
    """A face opening the jaw, smiling and raising the brows (K = 4, 80 points).

    Parameters
    ----------
    jaw_deg : float
        Peak jaw opening, in (0, 40] degrees (the chin then moves about 2 mm per degree).
    smile_mm : float
        Peak motion of the mouth corners in a smile, mm, > 0.
    brow_mm : float
        Peak rise of the brows, mm, > 0.
    """
    jaw_deg = _number(jaw_deg, "jaw_deg", 0.0, 40.0, low_open=True)
    smile_mm = _number(smile_mm, "smile_mm", 0.0, 40.0, low_open=True)
    brow_mm = _number(brow_mm, "brow_mm", 0.0, 40.0, low_open=True)
    return _make("face", _face_model(jaw_deg, smile_mm, brow_mm), k_max=4,
                 extra=dict(jaw_deg=jaw_deg, smile_mm=smile_mm, brow_mm=brow_mm),
                 **_common(options))


for _f in (shoe, torso, face):
    if _f.__doc__:  # not under python -OO
        _f.__doc__ = _f.__doc__.rstrip() + _COMMON_DOC

K_TRUE = {"shoe": 3, "torso": 4, "face": 4}
_MAKERS = {"shoe": shoe, "torso": torso, "face": face}


def scene(name: str, **options) -> NrsfmScene:
    """The scene ``name`` ("shoe", "torso" or "face") with the given options (see each)."""
    if name not in _MAKERS:
        raise SkelError(f"unknown scene {name!r}; expected one of {', '.join(SCENES)}",
                        field="name")
    return _MAKERS[name](**options)


__all__ = ["NrsfmScene", "scene", "shoe", "torso", "face", "SCENES", "K_TRUE", "IMAGE_SIZE",
           "GRAZING_DEG", "MAX_POINTS", "R_CAMERA0_WORLD"]
