"""Synthetic skin-marker trials with known bone motion: knee flexion-extension and gait.

Lab frame: Z up, X forward, Y to the subject's left; mm and seconds. Bone frames are ISB frames
(x anterior, y proximal, z to the subject's right); the knee is driven in the Grood & Suntay
joint coordinate system with the signs of `skel.mocap.kinematics`, so the true knee angles are
known exactly. Skin artefact in each bone frame (all optional, seeded): sliding tied to flexion,
muscle bulging, a common-mode slide and twist of the whole cluster, and jiggle after heel
strikes, plus white noise. ``artefact_mm`` is the exact peak of the systematic part on the thigh.
The artefact model in full: docs/synth.md.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..geometry import make_transform, transform_points
from ..types import Markers, Poses

THIGH_LENGTH_MM = 420.0
SHANK_LENGTH_MM = 400.0
HIP_HEIGHT_MM = 900.0
HIP_HALF_WIDTH_MM = 90.0
THIGH_RADIUS_MM = 65.0
SHANK_RADIUS_MM = 45.0
SEGMENTS = ("thigh", "shank")

# The ISB axes of a bone standing upright, in the lab: x = X (forward), y = Z (up), z = -Y (right).
R_LAB_ISB = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# Shank artefact relative to the thigh when the caller does not say: the shank has less soft
# tissue between skin and bone (Cappozzo 1996: shank artefact is about half the thigh's).
SHANK_ARTEFACT_RATIO = 0.4
SHANK_JIGGLE_RATIO = 0.6


@dataclass(frozen=True, eq=False)
class SyntheticTrial:
    """Markers and the bone motion that made them (the ground truth).

    Attributes
    ----------
    markers : Markers
        What a lab would record: clean positions plus artefact plus noise (mm).
    T_world_thigh, T_world_shank : Poses
        True ISB bone frames in the lab (see the module notes for origins).
    knee_flexion_deg : ndarray of shape (N,)
        The flexion signal that drove the knee (equal to ``knee["flexion_deg"]``).
    knee : dict of str to ndarray (N,)
        The true Grood & Suntay knee angles and translations, keyed like
        `skel.mocap.kinematics.KneeAngles.as_dict`, with the reference points
        ``params["femur_point"]`` (the knee centre in the thigh frame) and
        ``params["tibia_point"]`` (the shank origin).
    segments : dict of str to tuple of str
        Marker names of each segment ("thigh", "shank").
    clean : Markers
        The markers fixed to the bone, without artefact or noise: the reference for the paper's
        "RMS 3D reconstruction error per marker per time step".
    local : dict of str to ndarray (M, 3)
        Each segment's marker positions in its bone frame (mm).
    artefact : dict of str to ndarray (N, M, 3)
        Each segment's skin artefact (systematic part plus jiggle, without the noise) in its
        bone frame (mm): the observed markers are the bone frame applied to ``local + artefact``,
        plus noise. The exact functional form an artefact model would need.
    side : str
        "right" or "left".
    params : dict
        What made the trial: kind, seed, amplitudes (mm), cycle time, heel strikes (s), ...
    """

    markers: Markers
    T_world_thigh: Poses
    T_world_shank: Poses
    knee_flexion_deg: np.ndarray
    knee: dict = field(default_factory=dict)
    segments: dict = field(default_factory=dict)
    clean: Markers | None = None
    local: dict = field(default_factory=dict)
    artefact: dict = field(default_factory=dict)
    side: str = "right"
    params: dict = field(default_factory=dict)


# -- motion ---------------------------------------------------------------------------------------

def _side_sign(side: str) -> float:
    if side not in ("right", "left"):
        raise SkelError(f"expected 'right' or 'left', got {side!r}", field="side")
    return 1.0 if side == "right" else -1.0


def _poses(time, side, hip_position, hip_angles, knee):
    """True bone poses from hip motion and the knee's JCS angles.

    ``hip_angles`` (N, 3): flexion, adduction, internal rotation of the thigh (deg) relative to
    an upright, forward-facing pelvis. ``knee`` (N, 6): flexion, adduction, internal rotation
    (deg), medial shift, anterior drawer, distraction (mm).
    """
    s = _side_sign(side)
    # Intrinsic Z-X'-Y'' on ISB axes is the JCS; the same sequence serves the hip (flexion about
    # the pelvis's mediolateral axis first). Written with scipy, independently of the kinematics
    # module, so that tests of the one check the other.
    hip = Rotation.from_euler("ZXY", hip_angles * [1.0, s, s], degrees=True).as_matrix()
    T_world_thigh = make_transform(R_LAB_ISB @ hip, hip_position)
    R = Rotation.from_euler("ZXY", knee[:, :3] * [-1.0, s, s], degrees=True).as_matrix()
    e1 = np.broadcast_to([0.0, 0.0, 1.0], (len(time), 3))
    e3 = R[:, :, 1]
    e2 = np.cross(e3, e1)
    e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
    # Clinical translations -> components along e1, e2, e3 (medial is -z on a right knee).
    q = knee[:, 3:] * [-s, 1.0, -1.0]
    H = q[:, :1] * e1 + q[:, 1:2] * e2 + q[:, 2:] * e3
    T_thigh_shank = make_transform(R, np.array([0.0, -THIGH_LENGTH_MM, 0.0]) + H)
    return T_world_thigh, T_world_thigh @ T_thigh_shank


def _periodic(keys, phase):
    """A smooth periodic curve through ``keys`` [(phase in [0, 1), value), ...]."""
    x = np.array([k[0] for k in keys] + [1.0])
    y = np.array([k[1] for k in keys] + [keys[0][1]])
    return CubicSpline(x, y, bc_type="periodic")(np.mod(phase, 1.0))


def _bump(phase, centre, width):
    """A periodic bump of height 1 at ``centre`` (cycle fractions), about Gaussian of ``width``."""
    kappa = 1.0 / (2 * np.pi * width) ** 2
    return np.exp(kappa * (np.cos(2 * np.pi * (phase - centre)) - 1.0))


# Knee flexion in level walking (deg) at fractions of the cycle from heel strike: the loading
# response peak, extension in mid stance, the swing peak at ~72 % (Perry; Winter).
_GAIT_KNEE = ((0.0, 3.0), (0.13, 17.0), (0.40, 2.0), (0.62, 40.0), (0.72, 60.0), (0.87, 25.0))
_GAIT_HIP = ((0.0, 25.0), (0.3, 5.0), (0.52, -10.0), (0.7, 10.0), (0.87, 30.0))


@functools.lru_cache(maxsize=1)
def _gait_knee_extremes() -> tuple[float, float]:
    # The spline overshoots its key values a little; its true extremes set the scale.
    dense = _periodic(_GAIT_KNEE, np.linspace(0, 1, 20001))
    return float(dense.min()), float(dense.max())


def gait_knee_flexion(phase, low_deg: float = 0.0, high_deg: float = 60.0) -> np.ndarray:
    """Knee flexion (deg) of level walking at cycle fractions ``phase`` (0 = heel strike).

    The curve has the stance bump and the swing peak of a normal gait and spans
    ``[low_deg, high_deg]`` over a cycle (the peak is at 72 % of the cycle).
    """
    lo, hi = _gait_knee_extremes()
    shape = (_periodic(_GAIT_KNEE, phase) - lo) / (hi - lo)
    return low_deg + (high_deg - low_deg) * np.clip(shape, 0.0, 1.0)


# -- markers and artefact ------------------------------------------------------------------------

def _cluster_on_cylinder(rng, n: int, radius: float, y_range: tuple[float, float],
                         side_sign: float) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points on the antero-lateral skin of a segment, in its ISB bone frame (mm).

    Returns the points and their angle around the limb (rad, 0 anterior, positive lateral).
    """
    # Clusters sit on the front and outside of the limb, where labs place them; spreading them
    # over 150 degrees keeps the cluster well away from collinear.
    angle = np.radians(np.linspace(-60.0, 90.0, n) + rng.uniform(-8, 8, n))
    y = np.linspace(*y_range, n)[rng.permutation(n)]
    points = np.stack([radius * np.cos(angle), y, side_sign * radius * np.sin(angle)], axis=1)
    return points, angle


def _skin_axes(angle, side_sign):
    """Outward normal, axial and circumferential unit vectors at each marker, (M, 3) each."""
    normal = np.stack([np.cos(angle), np.zeros_like(angle), side_sign * np.sin(angle)], axis=1)
    axial = np.broadcast_to([0.0, 1.0, 0.0], normal.shape)
    return normal, axial, np.cross(axial, normal)


def _scale_to_peak(d, peak):
    """Scale displacements ``d`` (N, M, 3) so that the largest one is ``peak`` mm long."""
    top = np.linalg.norm(d, axis=-1).max() if d.size else 0.0
    return d * (peak / top) if top > 0 else np.zeros_like(d)


def _systematic(rng, local, angle, side_sign, closeness, flex, activation, muscle_angles,
                peak_mm, common_fraction):
    """Sliding + muscle + common-mode artefact (N, M, 3) in the bone frame, peak ``peak_mm``."""
    n_frames, m = len(flex), len(local)
    normal, axial, circ = _skin_axes(angle, side_sign)

    def tangential(scale_radial):
        # Skin slides mostly along and around the limb, and only a little in and out.
        w = rng.normal(size=(m, 3)) * [1.0, 0.8, scale_radial]
        return w[:, :1] * axial + w[:, 1:2] * circ + w[:, 2:] * normal

    gain = (0.4 + 0.6 * closeness) * rng.uniform(0.5, 1.0, m)
    v_lin, v_quad = tangential(0.2), tangential(0.2)
    slide = gain[None, :, None] * (flex[:, None, None] * v_lin
                                   + flex[:, None, None] ** 2 * v_quad)

    bulge = np.zeros((n_frames, m, 3))
    for k, centre in enumerate(muscle_angles):
        near = np.exp(2.0 * (np.cos(angle - centre) - 1.0)) * rng.uniform(0.7, 1.3, m)
        direction = normal + 0.3 * tangential(0.0)
        bulge += activation[:, k, None, None] * near[None, :, None] * direction

    individual = slide + bulge
    individual = _scale_to_peak(individual, 1.0)

    # Common mode: one slide along (mostly) the bone axis and one twist about it, driven by the
    # same flexion and muscle signals, applied to every marker alike.
    drive = 0.7 * flex + 0.3 * activation.sum(axis=1) / max(1, activation.shape[1])
    u = rng.normal(size=3) * [0.3, 1.0, 0.3]
    twist = np.radians(rng.uniform(2.0, 6.0)) * rng.choice([-1.0, 1.0])
    R_twist = Rotation.from_rotvec(np.outer(drive * twist, [0.0, 1.0, 0.0])).as_matrix()
    common = np.einsum("nij,mj->nmi", R_twist, local) - local[None] \
        + drive[:, None, None] * u[None, None, :] / np.linalg.norm(u) * 5.0
    common = _scale_to_peak(common, 1.0)

    total = (1.0 - common_fraction) * individual + common_fraction * common
    return _scale_to_peak(total, peak_mm)


def _jiggle(rng, time, heel_strikes, local, angle, side_sign, peak_mm):
    """Damped skin oscillations after each heel strike (N, M, 3), peak ``peak_mm``."""
    m = len(local)
    d = np.zeros((len(time), m, 3))
    if peak_mm <= 0 or len(heel_strikes) == 0:
        return d
    normal, axial, circ = _skin_axes(angle, side_sign)
    freq = rng.uniform(10.0, 16.0) * rng.uniform(0.9, 1.1, m)
    tau = rng.uniform(0.03, 0.06)
    shared = rng.normal(size=3) * [0.5, 1.0, 0.5]
    shared /= np.linalg.norm(shared)
    own = rng.normal(size=(m, 3)) * [1.0, 0.5, 0.5]
    own = own[:, :1] * normal + own[:, 1:2] * axial + own[:, 2:] * circ
    direction = 0.5 * shared + 0.5 * own / np.linalg.norm(own, axis=1, keepdims=True)
    delay = rng.uniform(0.0, 0.01, m)
    for t0 in heel_strikes:
        dt = time[:, None] - t0 - delay[None, :]
        live = dt >= 0
        # sin starts at zero, so each burst begins without a jump.
        wave = np.where(live, np.exp(-np.where(live, dt, 0) / tau)
                        * np.sin(2 * np.pi * freq * np.where(live, dt, 0)), 0.0)
        d += wave[..., None] * direction[None]
    return _scale_to_peak(d, peak_mm)


def _build(*, kind, seed, rng, time, side, hip_position, hip_angles, knee, flex_norm,
           activation, heel_strikes, artefact_mm, shank_artefact_mm, jiggle_mm,
           shank_jiggle_mm, noise_mm, markers_per_segment, common_fraction, extra,
           local=None):
    given = local                 # the markers' bone-frame positions, if the caller sets them
    s = _side_sign(side)
    for value, name in ((artefact_mm, "artefact_mm"), (jiggle_mm, "jiggle_mm"),
                        (noise_mm, "noise_mm")):
        if not np.isfinite(value) or value < 0:
            raise SkelError(f"expected a finite amplitude >= 0 mm, got {value}", field=name)
    if markers_per_segment < 3:
        raise SkelError(f"expected at least 3 markers per segment, got {markers_per_segment}",
                        field="markers_per_segment")
    if not 0.0 <= common_fraction <= 1.0:
        raise SkelError(f"expected a fraction in [0, 1], got {common_fraction}",
                        field="common_fraction")
    shank_artefact_mm = SHANK_ARTEFACT_RATIO * artefact_mm if shank_artefact_mm is None \
        else float(shank_artefact_mm)
    shank_jiggle_mm = SHANK_JIGGLE_RATIO * jiggle_mm if shank_jiggle_mm is None \
        else float(shank_jiggle_mm)

    T_world_thigh, T_world_shank = _poses(time, side, hip_position, hip_angles, knee)
    n = len(time)
    layout = {
        "thigh": dict(radius=THIGH_RADIUS_MM, length=THIGH_LENGTH_MM,
                      y_range=(-0.25 * THIGH_LENGTH_MM, -0.8 * THIGH_LENGTH_MM),
                      T=T_world_thigh, peak=artefact_mm, jiggle=jiggle_mm,
                      # quadriceps in front, hamstrings behind and outside
                      muscles=(0.0, np.radians(140.0)), activation=activation["thigh"]),
        "shank": dict(radius=SHANK_RADIUS_MM, length=SHANK_LENGTH_MM,
                      y_range=(-0.2 * SHANK_LENGTH_MM, -0.75 * SHANK_LENGTH_MM),
                      T=T_world_shank, peak=shank_artefact_mm, jiggle=shank_jiggle_mm,
                      # tibialis anterior antero-laterally, triceps surae behind
                      muscles=(np.radians(40.0), np.radians(170.0)),
                      activation=activation["shank"]),
    }
    names, segments, local, artefact, observed, clean = [], {}, {}, {}, [], []
    for segment, spec in layout.items():
        if given is not None:
            points = np.asarray(given[segment], dtype=float).reshape(-1, 3)
            angle = np.arctan2(s * points[:, 2], points[:, 0])
        else:
            points, angle = _cluster_on_cylinder(rng, markers_per_segment, spec["radius"],
                                                 spec["y_range"], s)
        # The knee end of each cluster moves most: distal thigh markers, proximal shank ones.
        along = -points[:, 1] / spec["length"]
        closeness = along if segment == "thigh" else 1.0 - along
        sysd = _systematic(rng, points, angle, s, closeness, flex_norm, spec["activation"],
                           spec["muscles"], spec["peak"], common_fraction)
        jig = _jiggle(rng, time, heel_strikes, points, angle, s, spec["jiggle"])
        clean.append(transform_points(spec["T"], np.broadcast_to(points, (n,) + points.shape)))
        observed.append(transform_points(spec["T"], points[None] + sysd + jig))
        seg_names = tuple(f"{segment}_{i + 1}" for i in range(len(points)))
        names += seg_names
        segments[segment] = seg_names
        local[segment] = points
        artefact[segment] = sysd + jig
    noise = rng.normal(scale=noise_mm, size=(n, len(names), 3)) if noise_mm > 0 else 0.0
    xyz = np.concatenate(observed, axis=1) + noise
    keys = ("flexion_deg", "adduction_deg", "internal_rotation_deg", "medial_shift_mm",
            "anterior_drawer_mm", "distraction_mm")
    params = dict(kind=kind, seed=seed, side=side, artefact_mm=float(artefact_mm),
                  shank_artefact_mm=shank_artefact_mm, jiggle_mm=float(jiggle_mm),
                  shank_jiggle_mm=shank_jiggle_mm, noise_mm=float(noise_mm),
                  common_fraction=float(common_fraction),
                  heel_strikes_s=np.asarray(heel_strikes, dtype=float),
                  femur_point=(0.0, -THIGH_LENGTH_MM, 0.0), tibia_point=(0.0, 0.0, 0.0),
                  **extra)
    return SyntheticTrial(
        markers=Markers(names, time, xyz),
        T_world_thigh=Poses(time, T_world_thigh, parent="world", child="thigh"),
        T_world_shank=Poses(time, T_world_shank, parent="world", child="shank"),
        knee_flexion_deg=knee[:, 0].copy(),
        knee={k: knee[:, i].copy() for i, k in enumerate(keys)},
        segments=segments,
        clean=Markers(names, time, np.concatenate(clean, axis=1)),
        local=local,
        artefact=artefact,
        side=side,
        params=params,
    )


# -- trials ---------------------------------------------------------------------------------------

def knee_flexion(*, seed: int = 0, duration_s: float = 4.0, rate_hz: float = 100.0,
                 max_flexion_deg: float = 90.0, cycles: float = 1.0,
                 artefact_mm: float = 0.0, noise_mm: float = 0.0,
                 markers_per_segment: int = 8, side: str = "right",
                 shank_artefact_mm: float | None = None, common_fraction: float = 0.4,
                 hip_flexion_deg: float = 10.0, local: dict | None = None) -> SyntheticTrial:
    """A standing knee flexion-extension with thigh and shank marker clusters.

    The knee flexes as ``max/2 (1 - cos 2 pi c t / T)``, with a little hip flexion, and tibial
    internal rotation (0.1 deg per degree of flexion, the screw-home coupling), adduction
    (0.03 deg/deg), anterior drawer (0.05 mm/deg, femoral roll-back), medial shift and
    distraction (0.01 mm/deg) coupled to it, so all six knee coordinates are exercised. There is no heel strike, hence no jiggle.

    Parameters
    ----------
    seed : int
        Seed of the marker layout, the artefact and the noise.
    duration_s, rate_hz : float
        Trial length in seconds and sampling rate in Hz.
    max_flexion_deg : float
        Peak knee flexion.
    cycles : float
        Number of flexion-extension cycles in the trial.
    artefact_mm : float
        Peak systematic skin artefact on the thigh (mm); see the module notes.
    noise_mm : float
        Standard deviation of white measurement noise on each coordinate (mm).
    markers_per_segment : int
        Markers in each cluster.
    side : {"right", "left"}
    shank_artefact_mm : float, optional
        Peak systematic artefact on the shank; ``0.4 * artefact_mm`` by default.
    common_fraction : float
        Share of the common-mode (whole-cluster) part in the systematic artefact, 0 to 1.
    hip_flexion_deg : float
        Amplitude of the hip flexion that goes with the knee motion.
    local : dict of str to (M, 3), optional
        The markers of each segment in its bone frame (mm) instead of a random cluster (e.g.
        where a scan's gadolinium markers sit); ``markers_per_segment`` is then ignored.
    """
    if not (duration_s > 0 and rate_hz > 0):
        raise SkelError(f"expected positive duration and rate, got {duration_s} s and "
                        f"{rate_hz} Hz", field="duration_s")
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * rate_hz))
    time = np.arange(n) / rate_hz
    phase = 2 * np.pi * cycles * time / duration_s
    flexion = 0.5 * max_flexion_deg * (1 - np.cos(phase))
    knee = np.stack([flexion, 0.03 * flexion, 0.1 * flexion, 0.01 * flexion, 0.05 * flexion,
                     0.01 * flexion], axis=1)
    hip_angles = np.stack([hip_flexion_deg * np.sin(phase), np.zeros(n), np.zeros(n)], axis=1)
    hip_position = np.tile([0.0, 0.0, HIP_HEIGHT_MM], (n, 1))
    cyc = phase / (2 * np.pi)
    # Quadriceps work hardest while extending out of deep flexion (second half of each cycle);
    # hamstrings and calf muscles help a little while flexing.
    activation = {"thigh": np.stack([_bump(cyc, 0.62, 0.12), 0.4 * _bump(cyc, 0.3, 0.1)], 1),
                  "shank": np.stack([0.3 * _bump(cyc, 0.7, 0.1), 0.5 * _bump(cyc, 0.35, 0.1)],
                                    1)}
    return _build(kind="knee_flexion", seed=seed, rng=rng, time=time, side=side,
                  hip_position=hip_position, hip_angles=hip_angles, knee=knee,
                  flex_norm=flexion / max_flexion_deg if max_flexion_deg else flexion * 0,
                  activation=activation, heel_strikes=(), artefact_mm=artefact_mm,
                  shank_artefact_mm=shank_artefact_mm, jiggle_mm=0.0, shank_jiggle_mm=0.0,
                  noise_mm=noise_mm, markers_per_segment=markers_per_segment,
                  common_fraction=common_fraction, local=local,
                  extra=dict(duration_s=float(duration_s), rate_hz=float(rate_hz),
                             cycles=float(cycles), max_flexion_deg=float(max_flexion_deg)))


def gait(*, seed: int = 0, cycles: int = 3, cycle_s: float = 1.0, rate_hz: float = 100.0,
         flexion_range_deg: tuple[float, float] = (0.0, 60.0), speed_mm_s: float = 1300.0,
         artefact_mm: float = 15.0, noise_mm: float = 0.5, jiggle_mm: float = 3.0,
         markers_per_segment: int = 8, side: str = "right",
         shank_artefact_mm: float | None = None, shank_jiggle_mm: float | None = None,
         common_fraction: float = 0.4) -> SyntheticTrial:
    """Level walking: periodic knee and hip motion, clusters on thigh and shank, skin artefact.

    The knee follows a normal gait curve (`gait_knee_flexion`: loading response bump, mid-stance
    extension, swing peak at 72 % of the cycle) spanning ``flexion_range_deg``; the hip flexes
    from +30 to -10 deg, with small adduction and rotation; the knee's adduction, internal
    rotation and translations are coupled to flexion and phase. Heel strikes are at the start
    of every cycle (t = k * cycle_s) and trigger the skin jiggle. The hip centre progresses along
    X at ``speed_mm_s`` (0 for a treadmill) with vertical and lateral oscillation.

    Parameters
    ----------
    seed : int
        Seed of the marker layout, the artefact and the noise.
    cycles : int
        Number of gait cycles; frames cover ``cycles * cycle_s`` seconds.
    cycle_s, rate_hz : float
        Stride time in seconds (about 1 s) and sampling rate in Hz.
    flexion_range_deg : (float, float)
        Smallest and largest knee flexion over the cycle.
    speed_mm_s : float
        Walking speed.
    artefact_mm, shank_artefact_mm : float
        Peak systematic artefact on thigh and shank (mm); the shank's defaults to 0.4 times
        the thigh's.
    jiggle_mm, shank_jiggle_mm : float
        Peak skin jiggle on thigh and shank (mm); the shank's defaults to 0.6 times the thigh's.
    noise_mm : float
        Standard deviation of the white noise per coordinate (mm).
    markers_per_segment : int
    side : {"right", "left"}
    common_fraction : float
        Share of the common-mode part in the systematic artefact, 0 to 1.
    """
    if not (cycle_s > 0 and rate_hz > 0 and cycles >= 1):
        raise SkelError(f"expected positive cycle time, rate and cycles, got {cycle_s} s, "
                        f"{rate_hz} Hz, {cycles} cycles", field="cycle_s")
    low, high = (float(v) for v in flexion_range_deg)
    if not high > low:
        raise SkelError(f"expected (low, high) with high > low, got {flexion_range_deg}",
                        field="flexion_range_deg")
    s = _side_sign(side)
    rng = np.random.default_rng(seed)
    n = int(round(cycles * cycle_s * rate_hz))
    time = np.arange(n) / rate_hz
    p = time / cycle_s  # cycles since the first heel strike
    flexion = gait_knee_flexion(p, low, high)
    two_pi_p = 2 * np.pi * p
    knee = np.stack([
        flexion,
        1.0 + 2.0 * np.sin(two_pi_p),                 # adduction: a little varus in stance
        -3.0 + 0.2 * flexion,                         # internal rotation with flexion
        0.5 * np.sin(two_pi_p),                       # medial shift
        0.05 * flexion,                               # anterior drawer with roll-back
        0.5 + 0.5 * np.cos(2 * np.pi * (p - 0.75)),   # distraction, most in swing (unloaded)
    ], axis=1)
    hip_angles = np.stack([_periodic(_GAIT_HIP, p), 4.0 * np.cos(2 * np.pi * (p - 0.15)),
                           3.0 * np.sin(two_pi_p)], axis=1)
    hip_position = np.stack([
        speed_mm_s * time + 10.0 * np.sin(4 * np.pi * p),
        -s * HIP_HALF_WIDTH_MM + 15.0 * np.sin(two_pi_p),
        HIP_HEIGHT_MM + 12.0 * np.cos(4 * np.pi * p)], axis=1)
    activation = {
        # quadriceps: loading response and end of swing; hamstrings: terminal swing
        "thigh": np.stack([_bump(p, 0.07, 0.06) + 0.3 * _bump(p, 0.9, 0.05),
                           _bump(p, 0.93, 0.06)], axis=1),
        # tibialis anterior: after heel strike and in swing; triceps surae: late stance
        "shank": np.stack([_bump(p, 0.03, 0.04) + 0.5 * _bump(p, 0.75, 0.08),
                           _bump(p, 0.45, 0.08)], axis=1),
    }
    heel_strikes = np.arange(cycles) * cycle_s
    return _build(kind="gait", seed=seed, rng=rng, time=time, side=side,
                  hip_position=hip_position, hip_angles=hip_angles, knee=knee,
                  flex_norm=(flexion - low) / (high - low), activation=activation,
                  heel_strikes=heel_strikes, artefact_mm=artefact_mm,
                  shank_artefact_mm=shank_artefact_mm, jiggle_mm=jiggle_mm,
                  shank_jiggle_mm=shank_jiggle_mm, noise_mm=noise_mm,
                  markers_per_segment=markers_per_segment, common_fraction=common_fraction,
                  extra=dict(cycle_s=float(cycle_s), cycles=int(cycles), rate_hz=float(rate_hz),
                             speed_mm_s=float(speed_mm_s),
                             flexion_range_deg=(low, high)))


def table3_datasets(n: int = 20, seed: int = 0) -> list[SyntheticTrial]:
    """The synthetic data sets of the paper's Table 3 (section 3.4): ``n`` gait trials.

    Each is three gait cycles of thigh and shank clusters (8 markers each) "contaminated with
    systematic and random error to mimic the muscle deformation, skin sliding, skin jiggling":
    per data set, drawn from ``seed``: thigh artefact peak 10-25 mm, shank 30-60 % of it, jiggle
    2-5 mm (shank 40-70 % of it), noise 0.3-1 mm, stride 0.95-1.15 s, knee flexion from 0-5 to
    55-65 deg, common-mode share 0.3-0.5, alternately right and left legs.
    """
    if n < 1:
        raise SkelError(f"expected at least one data set, got {n}", field="n")
    rng = np.random.default_rng(seed)
    children = np.random.SeedSequence(seed).spawn(n)
    trials = []
    for i, child in enumerate(children):
        thigh = rng.uniform(10.0, 25.0)
        jiggle = rng.uniform(2.0, 5.0)
        trials.append(gait(
            seed=int(child.generate_state(1)[0]), cycles=3, cycle_s=rng.uniform(0.95, 1.15),
            flexion_range_deg=(rng.uniform(0.0, 5.0), rng.uniform(55.0, 65.0)),
            artefact_mm=thigh, shank_artefact_mm=thigh * rng.uniform(0.3, 0.6),
            jiggle_mm=jiggle, shank_jiggle_mm=jiggle * rng.uniform(0.4, 0.7),
            noise_mm=rng.uniform(0.3, 1.0), common_fraction=rng.uniform(0.3, 0.5),
            side="right" if i % 2 == 0 else "left"))
    return trials


def artefact_modes(artefact: np.ndarray, rel: float = 1e-9) -> np.ndarray:
    """The temporal modes of a known artefact (N, M, 3), e.g. ``trial.artefact["thigh"]``: the
    left singular vectors of its change since frame 0 above ``rel`` of the largest singular
    value, (N, r). As an interval-deformation basis they are the exact functional form."""
    U, S, _ = np.linalg.svd((artefact - artefact[0]).reshape(len(artefact), -1),
                            full_matrices=False)
    return U[:, S > rel * S[0]]


def knee_flexion_trial(*, seed: int = 0, duration_s: float = 4.0,
                       rate_hz: float = 100.0, **options) -> Markers:
    """The markers of `knee_flexion` alone (the sample scene `knee_markers`)."""
    return knee_flexion(seed=seed, duration_s=duration_s, rate_hz=rate_hz, **options).markers


def gait_trial(*, seed: int = 0, **options) -> Markers:
    """The markers of `gait` alone (for a sample scene recipe)."""
    return gait(seed=seed, **options).markers


__all__ = ["SyntheticTrial", "artefact_modes", "knee_flexion", "knee_flexion_trial", "gait",
           "gait_trial", "gait_knee_flexion", "table3_datasets", "THIGH_LENGTH_MM", "SHANK_LENGTH_MM",
           "HIP_HEIGHT_MM", "SEGMENTS", "R_LAB_ISB"]
