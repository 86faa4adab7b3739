"""Synthetic knee MRI with ground truth: a protocol phantom and a semi-synthetic DESS from labels.

`knee_phantom` is an analytic knee in the protocol of the paper's section 3.1 (3D SPGR with fat
saturation) with bones, cartilage, skin and gadolinium markers, and its true labels, marker
centres and cartilage thicknesses; `dess_from_labels` paints DESS intensities onto a manual label
map. Image model: piecewise constant tissue signal blurred by the point spread, times a smooth
coil bias, plus complex Gaussian noise, magnitude (Rician). Units mm, world RAS+ as
`skel.types.Volume`. The protocol and image model: docs/synth.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial.transform import Rotation

from ..errors import SkelError
from ..types import Volume

# OAI label codes (the manual label maps of ../shared/data/knee_labels_oai).
FEMUR, FEMORAL_CARTILAGE, TIBIA, TIBIAL_CARTILAGE, PATELLA, PATELLAR_CARTILAGE = 1, 2, 3, 4, 5, 6
BONES = (FEMUR, TIBIA, PATELLA)
CARTILAGES = (FEMORAL_CARTILAGE, TIBIAL_CARTILAGE, PATELLAR_CARTILAGE)

# The paper's protocol (section 3.1): in-plane matrix 256 (superior-inferior, the readout) by 160
# (anterior-posterior) over 160 x 120 mm; 128 sagittal slices of 1.3 mm (right-left).
PROTOCOL_MATRIX = (256, 160, 128)
PROTOCOL_FOV_MM = (160.0, 120.0, 128 * 1.3)

# Relative signal of fat-saturated 3D SPGR (TR 60 ms, TE 5 ms, flip 40 deg): T1-weighted with fat
# suppressed, so hyaline cartilage is the brightest tissue, fatty marrow and fat are dark-
# intermediate and dark, synovial fluid (long T1) is intermediate, cortex gives no signal, and
# Gd-DTPA doped water (T1 of a few tens of ms) is far brighter than any tissue.
SPGR_FATSAT = dict(air=0.0, skin=0.40, fat=0.08, muscle=0.30, fluid=0.50, cartilage=1.0,
                   marrow=0.45, cortex=0.05, housing=0.0, marker=2.5)

# Relative signal of water-excitation DESS (OAI: TR 16.3 ms, TE 4.7 ms, flip 25 deg): T2/T1
# weighted, so fluid is brightest, cartilage bright, marrow (fat suppressed) intermediate-dark,
# muscle intermediate-dark, fat dark, cortex no signal.
DESS_WE = dict(fat=0.08, muscle=0.25, fluid=1.0, cartilage=0.70, marrow=0.35, cortex=0.04)

# Gaussian FWHM = 2 sqrt(2 ln 2) sigma.
FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))


@dataclass(frozen=True, eq=False)
class KneePhantom:
    """A synthetic knee MRI and its ground truth.

    Attributes
    ----------
    volume : Volume
        Magnitude intensities, float32, on the protocol grid (arbitrary units, cartilage 1.0).
    labels : Volume
        uint8 OAI codes on the same grid, by which tissue holds each voxel centre: 0 background
        (soft tissue, fluid, markers, air), 1 femur, 2 femoral cartilage, 3 tibia, 4 tibial
        cartilage, 5 patella, 6 patellar cartilage.
    markers_mm : ndarray of shape (M, 3)
        True centres of the gadolinium spheres in world mm, in the order they were placed
        (thigh first, then shank).
    thickness_mm : dict of int to float
        Nominal (built) cartilage thickness per cartilage label, mm.
    params : dict
        What made the phantom: seed, variant, scale, grid, anatomy, contrast, noise, bias.
    """

    volume: Volume
    labels: Volume
    markers_mm: np.ndarray
    thickness_mm: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


# -- image model shared by both generators --------------------------------------------------------

def _ramp(d_mm: np.ndarray, width_mm: float) -> np.ndarray:
    """Occupancy of a voxel whose centre is ``d_mm`` outside a surface (negative inside): a linear
    ramp over one voxel width, the box-filter partial volume of a locally flat edge."""
    return np.clip(0.5 - d_mm / width_mm, 0.0, 1.0, dtype=np.float32)


def _paint(image: np.ndarray, occupancy: np.ndarray, value) -> None:
    """In place: ``image = (1 - occupancy) image + occupancy value`` (a tissue on top)."""
    image += occupancy * (np.asarray(value, np.float32) - image)


def _psf_sigma_vox(spacing_mm: np.ndarray, psf_mm: float | None) -> np.ndarray:
    """Gaussian sigma per axis in voxels for a point spread of FWHM ``psf_mm`` (None: one voxel)."""
    fwhm_mm = spacing_mm if psf_mm is None else np.full(3, float(psf_mm))
    return fwhm_mm / FWHM_PER_SIGMA / spacing_mm


def _bias_field(shape, amplitude: float, rng) -> np.ndarray:
    """``1 + amplitude * p(u, v, w)``, float32: ``p`` a random quadratic in the voxel coordinates
    scaled to [-1, 1] over the grid, with max |p| = 1 on the grid (so the field spans 1 +- b)."""
    u, v, w = (np.linspace(-1.0, 1.0, n, dtype=np.float32) for n in shape)
    c = rng.normal(size=9).astype(np.float32)
    # p = c0 u + c1 v + c2 w + c3 u^2 + c4 v^2 + c5 w^2 + c6 uv + c7 vw + c8 uw, built from
    # three 2D planes so that only two full-size additions are needed.
    uv = (c[0] * u + c[3] * u * u)[:, None] + (c[1] * v + c[4] * v * v)[None] \
        + c[6] * np.outer(u, v)
    vw = (c[2] * w + c[5] * w * w)[None] + c[7] * np.outer(v, w)
    uw = c[8] * np.outer(u, w)
    p = uv[:, :, None] + vw[None]
    p += uw[:, None, :]
    p -= np.float32(0.5 * (p.max() + p.min()))
    p *= np.float32(amplitude / max(float(np.abs(p).max()), 1e-12))
    p += np.float32(1.0)
    return p


def _rician(signal: np.ndarray, sigma: float, rng) -> np.ndarray:
    """``|signal + n_re + i n_im|`` with independent N(0, sigma^2) channels, float32."""
    out = rng.standard_normal(signal.shape, dtype=np.float32)
    out *= np.float32(sigma)
    out += signal
    np.square(out, out=out)
    im = rng.standard_normal(signal.shape, dtype=np.float32)
    im *= np.float32(sigma)
    np.square(im, out=im)
    out += im
    del im
    np.sqrt(out, out=out)
    return out


def _upsample_linear(coarse: np.ndarray, shape) -> np.ndarray:
    """Linear interpolation of a coarse grid onto ``shape``, axis by axis (corners aligned)."""
    out = coarse
    for axis, n in enumerate(shape):
        m = out.shape[axis]
        pos = np.linspace(0.0, m - 1.0, n)
        i0 = np.clip(np.floor(pos).astype(int), 0, max(m - 2, 0))
        i1 = np.minimum(i0 + 1, m - 1)
        w1 = (pos - i0).astype(np.float32)
        bshape = [1, 1, 1]
        bshape[axis] = n
        w1 = w1.reshape(bshape)
        a = np.take(out, i0, axis=axis)
        a += w1 * (np.take(out, i1, axis=axis) - a)
        out = a
    return out


def _smooth_field(shape, spacing_mm, correlation_mm: float, rng) -> np.ndarray:
    """A smooth random field of zero mean and unit standard deviation, float32: white noise on a
    grid of ``correlation_mm / 2`` blurred by a Gaussian of sigma ``correlation_mm / 2`` (two
    coarse voxels), then interpolated linearly onto ``shape``."""
    step = correlation_mm / 2.0
    coarse_shape = [max(4, int(np.ceil(n * s / step)) + 1) for n, s in zip(shape, spacing_mm)]
    noise = ndi.gaussian_filter(rng.standard_normal(coarse_shape).astype(np.float32), 2.0,
                                mode="wrap")
    noise -= noise.mean()
    noise /= max(float(noise.std()), 1e-12)
    return _upsample_linear(noise, shape)


def _check_noise(snr: float, bias: float, psf_mm) -> None:
    if not snr > 0:
        raise SkelError(f"expected a positive signal-to-noise ratio (np.inf: no noise), got {snr}",
                        field="snr")
    if not (0.0 <= bias < 1.0):
        raise SkelError(f"expected a bias amplitude in [0, 1) (fraction of the signal), got "
                        f"{bias}", field="bias")
    if psf_mm is not None and not (np.isfinite(psf_mm) and psf_mm >= 0):
        raise SkelError(f"expected a point-spread FWHM >= 0 mm or None (one voxel), got {psf_mm}",
                        field="psf_mm")


def _acquire(signal: np.ndarray, spacing_mm, *, snr: float, bias: float, psf_mm, reference: float,
             rng) -> np.ndarray:
    """Point spread, bias, Rician noise (the module's image model) applied to a tissue signal."""
    sigma_vox = _psf_sigma_vox(np.asarray(spacing_mm, float), psf_mm)
    if np.any(sigma_vox > 0):
        signal = ndi.gaussian_filter(signal, sigma_vox, truncate=3.0, mode="nearest")
    if bias > 0:
        signal *= _bias_field(signal.shape, bias, rng)
    if np.isfinite(snr):
        signal = _rician(signal, reference / snr, rng)
    return signal.astype(np.float32, copy=False)


# -- semi-synthetic DESS from a label map ---------------------------------------------------------

def _integer_labels(labels: Volume) -> np.ndarray:
    if not isinstance(labels, Volume):
        raise SkelError(f"expected a skel.types.Volume of OAI label codes, got "
                        f"{type(labels).__name__}", field="labels")
    data = labels.data
    if data.dtype.kind not in "iub":
        rounded = np.rint(data)
        if not np.array_equal(rounded, data):
            raise SkelError("expected integer label codes 0-6, got non-integer values",
                            field="labels.data")
        data = rounded
    lo, hi = int(data.min()), int(data.max())
    if lo < 0 or hi > 6:
        raise SkelError(f"expected OAI label codes 0-6 (1 femur ... 6 patellar cartilage), got "
                        f"values in [{lo}, {hi}]", field="labels.data")
    return data.astype(np.uint8, copy=False)


def _box(mask: np.ndarray, half_vox, filter1d, mode: str) -> np.ndarray:
    """A separable minimum or maximum filter by a box of half-sizes ``half_vox``."""
    out = mask.view(np.uint8)
    for axis, h in enumerate(half_vox):
        if h > 0:
            out = filter1d(out, 2 * h + 1, axis=axis, mode=mode)
    return out.astype(bool)


def _erode_box(mask: np.ndarray, half_vox) -> np.ndarray:
    """Binary erosion by a box of half-sizes ``half_vox``."""
    return _box(mask, half_vox, ndi.minimum_filter1d, "nearest")


def _dilate_box(mask: np.ndarray, half_vox) -> np.ndarray:
    """Binary dilation by a box of half-sizes ``half_vox``."""
    return _box(mask, half_vox, ndi.maximum_filter1d, "constant")


def _soft_background(lab: np.ndarray, spacing_mm, rng, contrast: dict) -> np.ndarray:
    """Muscle and fat of the label-0 region, float32 on the full grid.

    On a coarse grid (about 2 mm): ``near`` = the tissue indicator (labels > 0) blurred by a
    Gaussian of sigma 4 mm, in [0, 1]; ``f`` a smooth random field (correlation 12 mm). The muscle
    fraction ``clip(0.6 + 0.3 f - 0.5 near, 0, 1)`` makes the surroundings of the bones darker
    (capsule, fat pads, ligaments) and the far field a random mix of muscle and fat.
    """
    factor = [max(1, int(round(2.0 / s))) for s in spacing_mm]
    coarse_shape = [int(np.ceil(n / f)) for n, f in zip(lab.shape, factor)]
    pad = [(0, c * f - n) for c, f, n in zip(coarse_shape, factor, lab.shape)]
    tissue = np.pad(lab > 0, pad, mode="edge").reshape(
        coarse_shape[0], factor[0], coarse_shape[1], factor[1], coarse_shape[2], factor[2])
    tissue = tissue.mean(axis=(1, 3, 5), dtype=np.float32)
    coarse_mm = np.asarray(spacing_mm) * factor
    near = ndi.gaussian_filter(tissue, 4.0 / coarse_mm, mode="nearest")
    f = _smooth_field(coarse_shape, coarse_mm, 12.0, rng)
    muscle = np.clip(0.6 + 0.3 * f - 0.5 * near, 0.0, 1.0)
    coarse = contrast["fat"] + (contrast["muscle"] - contrast["fat"]) * muscle
    return _upsample_linear(coarse.astype(np.float32), lab.shape)


def _joint_fluid(lab: np.ndarray, spacing_mm, width_mm: float) -> np.ndarray:
    """Background voxels within ``width_mm`` (box) of femoral cartilage and of tibial or patellar
    cartilage: the synovial film where the cartilages meet."""
    fluid = np.zeros(lab.shape, bool)
    cart = np.isin(lab, CARTILAGES)
    if not cart.any():
        return fluid
    half = [max(1, int(round(width_mm / s))) for s in spacing_mm]
    lo = np.maximum(np.argwhere(cart).min(axis=0) - half, 0)
    hi = np.argwhere(cart).max(axis=0) + np.asarray(half) + 1
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    sub = lab[box]
    near_f = _dilate_box(sub == FEMORAL_CARTILAGE, half)
    near_tp = _dilate_box((sub == TIBIAL_CARTILAGE) | (sub == PATELLAR_CARTILAGE), half)
    fluid[box] = (sub == 0) & near_f & near_tp
    return fluid


def dess_from_labels(labels: Volume, *, seed: int = 0, snr: float = 20.0, bias: float = 0.2,
                     psf_mm: float | None = None) -> Volume:
    """A semi-synthetic water-excitation DESS scan of a manual label map.

    Tissue signal (`DESS_WE`, fluid 1.0): femoral, tibial and patellar cartilage 0.7; bone marrow
    0.35 with a dark cortical rim 0.04 of about 1.5 mm inside each bone's boundary (a box erosion,
    so 1.5 mm along the voxel axes, up to 2.6 mm diagonally; under the cartilage it is the
    subchondral plate); a joint-fluid film 1.0 on background voxels within 1 mm of femoral and of
    tibial or patellar cartilage; elsewhere muscle (0.25) and fat (0.08) mixed by a soft pattern
    darker near the bones (see `_soft_background`). Then the module's image model: point spread,
    bias ``1 +- bias``, Rician noise of sigma ``0.7 / snr`` (snr is the cartilage's).

    Parameters
    ----------
    labels : Volume
        OAI label codes 0-6 (any integer or integer-valued dtype); grid and affine are kept.
    seed : int
        Seeds the soft-tissue pattern, the bias polynomial and the noise.
    snr : float
        Cartilage signal over the noise sigma of each channel; ``np.inf`` for no noise. OAI DESS
        cartilage SNR is of the order of 20.
    bias : float
        Amplitude b of the multiplicative field (0 <= b < 1): intensities vary by +-b.
    psf_mm : float or None
        FWHM of the Gaussian point spread in mm (isotropic); None for one voxel along each axis;
        0 for none.

    Returns
    -------
    Volume
        float32 magnitude intensities on the labels' grid and affine.
    """
    lab = _integer_labels(labels)
    _check_noise(snr, bias, psf_mm)
    spacing = labels.spacing
    rng = np.random.default_rng(seed)
    c = DESS_WE
    image = _soft_background(lab, spacing, rng, c)
    lut = np.array([0.0, c["marrow"], c["cartilage"], c["marrow"], c["cartilage"], c["marrow"],
                    c["cartilage"]], np.float32)
    tissue = lab > 0
    image[tissue] = lut[lab[tissue]]
    bone = np.isin(lab, BONES)
    half = [max(1, int(round(1.5 / s))) for s in spacing]
    image[bone & ~_erode_box(bone, half)] = c["cortex"]
    del bone
    image[_joint_fluid(lab, spacing, 1.0)] = c["fluid"]
    image = _acquire(image, spacing, snr=snr, bias=bias, psf_mm=psf_mm,
                     reference=c["cartilage"], rng=rng)
    return Volume(image, labels.affine)


# -- the protocol phantom -------------------------------------------------------------------------
# Knee frame (mm): x lateral (right), y anterior, z superior, origin in the joint space between
# the femoral and tibial cartilage; the knee is extended. ``T_world_knee`` places it in the scanner.

def _ellipsoid_sdf(p, centre, semi) -> np.ndarray:
    """Approximate signed distance (mm) to an axis-aligned ellipsoid, ``k0 (k0 - 1) / k1`` with
    ``k0 = |q / r|``, ``k1 = |q / r^2|`` (exact on the surface, first-order accurate near it)."""
    k0 = np.zeros_like(p[0])
    k1 = np.zeros_like(p[0])
    for a in range(len(centre)):
        q = p[a] - np.float32(centre[a])
        k0 += (q / np.float32(semi[a])) ** 2
        k1 += (q / np.float32(semi[a] ** 2)) ** 2
    np.sqrt(k0, out=k0)
    np.sqrt(k1, out=k1)
    return k0 * (k0 - 1.0) / np.maximum(k1, np.float32(1e-6))


def _cylinder_sdf(p, point, axis, radius, *, below=None, above=None) -> np.ndarray:
    """Signed distance to the cylinder of ``radius`` about the line ``point + s axis``, cut at
    axial positions ``s = below`` and/or ``s = above`` (flat caps; exact away from the rims)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    q = [p[a] - np.float32(point[a]) for a in range(3)]
    s = q[0] * np.float32(axis[0]) + q[1] * np.float32(axis[1]) + q[2] * np.float32(axis[2])
    radial = np.sqrt(sum((q[a] - s * np.float32(axis[a])) ** 2 for a in range(3)))
    d = radial - np.float32(radius)
    if below is not None:
        d = np.maximum(d, np.float32(below) - s)
    if above is not None:
        d = np.maximum(d, s - np.float32(above))
    return d


def _plateau_sdf(p, centre, semi_xy, half_height, rounding) -> np.ndarray:
    """Signed distance to an elliptic slab with rounded rim: flat top at ``centre z + half``."""
    e = _ellipsoid_sdf(p[:2], centre[:2], semi_xy) + np.float32(rounding)
    v = np.abs(p[2] - np.float32(centre[2])) - np.float32(half_height - rounding)
    out = np.sqrt(np.maximum(e, 0) ** 2 + np.maximum(v, 0) ** 2) + np.minimum(np.maximum(e, v), 0)
    return out - np.float32(rounding)


def _smooth_union(a, b, k_mm) -> np.ndarray:
    """Polynomial smooth minimum of two distances (blend radius ``k_mm``): a bone's flare."""
    h = np.clip(0.5 + 0.5 * (b - a) / np.float32(k_mm), 0.0, 1.0)
    return b + (a - b) * h - np.float32(k_mm) * h * (1.0 - h)


_BASE = {
    # size factor, femoral shaft valgus (deg), condyles: half spacing, y, semi-axes; metaphysis:
    # y, height above the condyles' bottom, semi-axes; tibia: plateau semi-axes, y, half height;
    # patella semi-axes; cartilage thickness femoral, tibial, patellar (mm); skin ellipse semi
    # axes and centre y; T_world_knee rotation (xyz Euler deg) and translation (mm).
    "subject": dict(size=1.0, valgus_deg=5.0, condyle_dx=21.0, condyle_y=-8.0,
                    condyle_semi=(13.0, 28.0, 22.0), meta_y=-6.0, meta_dz=36.0,
                    meta_semi=(36.0, 24.0, 30.0), plateau_semi=(38.0, 26.0), plateau_y=-4.0,
                    plateau_half=10.0, patella_semi=(21.0, 10.0, 23.0), patella_dz=36.0,
                    thickness=(2.2, 1.9, 2.6), skin_semi=(52.0, 50.0), skin_y=-2.0,
                    euler_deg=(0.0, 0.0, 0.0), shift_mm=(0.0, 0.0, 0.0)),
    "template": dict(size=1.07, valgus_deg=8.0, condyle_dx=23.0, condyle_y=-9.0,
                     condyle_semi=(12.0, 26.0, 20.0), meta_y=-7.0, meta_dz=33.0,
                     meta_semi=(33.0, 22.0, 27.0), plateau_semi=(35.0, 24.0), plateau_y=-5.0,
                     plateau_half=9.0, patella_semi=(19.0, 9.0, 21.0), patella_dz=40.0,
                     thickness=(2.6, 2.3, 2.8), skin_semi=(56.0, 48.0), skin_y=-4.0,
                     euler_deg=(4.0, 0.0, 6.0), shift_mm=(3.0, -2.0, 2.0)),
}
GAP_MM = 0.6          # synovial film between opposing cartilage surfaces at contact
FLUID_MM = 1.0        # fluid where both cartilage surfaces are within this distance
CORTEX_MM = 1.5       # cortical shell / subchondral plate
SKIN_MM = 1.5
SUBCUTIS_MM = 4.0     # fat-suppressed subcutaneous fat
MARKER_RADIUS_MM = 4.0   # Gd-DTPA sphere (8 mm diameter)
HOUSING_MM = 1.0         # plastic shell, no signal, between the gadolinium and the skin


def _anatomy(variant: str, rng) -> dict:
    """The variant's base shape, jittered by the seed (size 3 %, angles 1.5 deg, thickness
    0.1 mm), with every length scaled by the size factor."""
    a = dict(_BASE[variant])
    size = a.pop("size") * (1.0 + 0.03 * rng.uniform(-1, 1))
    for key in ("condyle_dx", "condyle_y", "meta_y", "meta_dz", "plateau_y", "plateau_half",
                "patella_dz"):
        a[key] = a[key] * size
    for key in ("condyle_semi", "meta_semi", "plateau_semi", "patella_semi"):
        a[key] = tuple(v * size for v in a[key])
    a["valgus_deg"] += 1.5 * rng.uniform(-1, 1)
    a["euler_deg"] = tuple(v + 1.5 * rng.uniform(-1, 1) for v in a["euler_deg"])
    a["thickness"] = tuple(float(np.clip(t + 0.1 * rng.uniform(-1, 1), 1.5, 3.0))
                           for t in a["thickness"])
    a["size"] = size
    return a


def _femur_sdf(p, a) -> np.ndarray:
    tf = a["thickness"][0]
    bottom = GAP_MM / 2 + tf
    cz = bottom + a["condyle_semi"][2]
    d = _ellipsoid_sdf(p, (a["condyle_dx"], a["condyle_y"], cz), a["condyle_semi"])
    d = np.minimum(d, _ellipsoid_sdf(p, (-a["condyle_dx"], a["condyle_y"], cz),
                                     a["condyle_semi"]))
    meta_z = bottom + a["meta_dz"]
    d = _smooth_union(d, _ellipsoid_sdf(p, (0.0, a["meta_y"], meta_z), a["meta_semi"]), 6.0)
    v = np.radians(a["valgus_deg"])
    shaft = _cylinder_sdf(p, (0.0, a["meta_y"], meta_z), (np.sin(v), 0.0, np.cos(v)),
                          14.0 * a["size"], below=0.0)
    return _smooth_union(d, shaft, 8.0)


def _tibia_sdf(p, a) -> np.ndarray:
    top = -(GAP_MM / 2 + a["thickness"][1])
    h = a["plateau_half"]
    centre = (0.0, a["plateau_y"], top - h)
    d = _plateau_sdf(p, centre, a["plateau_semi"], h, 3.0)
    shaft = _cylinder_sdf(p, (0.0, a["plateau_y"] - 2.0, top - h), (0, 0, 1), 13.0 * a["size"],
                          above=0.0)
    return _smooth_union(d, shaft, 10.0)


def _patella_centre(a) -> tuple[float, float, float]:
    """Behind the patella: the femur's anterior surface at the patella's height (found along y),
    then the trochlear cartilage, the film and the patellar cartilage."""
    z = GAP_MM / 2 + a["thickness"][0] + a["patella_dz"]
    y = np.arange(0.0, 80.0, 0.01, dtype=np.float32)
    line = (np.zeros_like(y), y, np.full_like(y, z))
    front = float(y[np.flatnonzero(_femur_sdf(line, a) < 0).max()])
    ty = front + a["thickness"][0] + GAP_MM + a["thickness"][2] + a["patella_semi"][1]
    return 0.0, ty, z


def _cartilage_regions(p, a, patella_centre):
    """Boolean masks of the articular areas: distal and posterior condyles plus the trochlea
    facing the patella; the two tibial plateaus (not the rim or the spines); the patella's back."""
    cz = GAP_MM / 2 + a["thickness"][0] + a["condyle_semi"][2]
    top_patella = patella_centre[2] + a["patella_semi"][2]
    femoral = (p[2] < cz) | ((p[1] > a["condyle_y"] + 12.0) & (p[2] < top_patella))
    top = -(GAP_MM / 2 + a["thickness"][1])
    rx, ry = (0.85 * s for s in a["plateau_semi"])
    tibial = (p[2] > top - 2.0) & ((p[0] / rx) ** 2 + ((p[1] - a["plateau_y"]) / ry) ** 2 < 1) \
        & (np.abs(p[0]) > 4.0 * a["size"])
    patellar = p[1] < patella_centre[1] - 0.3 * a["patella_semi"][1]
    return femoral, tibial, patellar


def _marker_centres_knee(a, n: int, rng) -> np.ndarray:
    """``n`` markers on the skin ellipse: the thigh's half above the joint (rows 38 and 58 mm),
    the shank's below (-38, -58), spread over the front from -75 to 75 deg off anterior, each
    jittered by 5 deg and 3 mm; the sphere sits on its housing, on the skin, along the normal."""
    ex, ey = a["skin_semi"]
    out = []
    for segment, count in ((1.0, (n + 1) // 2), (-1.0, n // 2)):
        angles = np.linspace(-75.0, 75.0, count) if count > 1 else np.zeros(count)
        for i, theta in enumerate(np.radians(angles + 5.0 * rng.uniform(-1, 1, count))):
            z = segment * (38.0 if i % 2 == 0 else 58.0) + 3.0 * rng.uniform(-1, 1)
            skin = np.array([ex * np.sin(theta), a["skin_y"] + ey * np.cos(theta), z])
            normal = np.array([np.sin(theta) / ex, np.cos(theta) / ey, 0.0])
            out.append(skin + (MARKER_RADIUS_MM + HOUSING_MM) * normal / np.linalg.norm(normal))
    return np.array(out).reshape(n, 3)


def _distinct_moments(points, fraction: float = 0.1) -> bool:
    p = np.asarray(points) - np.mean(points, axis=0)
    moments = np.linalg.eigvalsh(p.T @ p)
    return bool(np.min(np.diff(moments)) >= fraction * moments[-1])


def _marker_centres_random(a, n: int, rng) -> np.ndarray:
    """``n`` markers as a lab places a cluster: the thigh's half (first) at random heights 35-65
    mm above the joint line, the shank's below, at random angles -80 to 80 deg off anterior;
    no two closer than 20 mm, and principal moments at least 10% of the largest apart (the
    point cluster technique needs them distinct). Asymmetric, so that each constellation has
    one rigid match."""
    ex, ey = a["skin_semi"]
    out = []
    for segment, count in ((1.0, (n + 1) // 2), (-1.0, n // 2)):
        placed, tries = [], 0
        while len(placed) < count or (count >= 3 and not _distinct_moments(placed)):
            tries += 1
            if len(placed) == count or tries > 200:        # start again: unusable or jammed
                placed, tries = [], 0
            theta, z = np.radians(rng.uniform(-80.0, 80.0)), segment * rng.uniform(35.0, 65.0)
            skin = np.array([ex * np.sin(theta), a["skin_y"] + ey * np.cos(theta), z])
            normal = np.array([np.sin(theta) / ex, np.cos(theta) / ey, 0.0])
            centre = skin + (MARKER_RADIUS_MM + HOUSING_MM) * normal / np.linalg.norm(normal)
            if all(np.linalg.norm(centre - p) >= 20.0 for p in placed):
                placed.append(centre)
        out += placed
    return np.array(out).reshape(n, 3)


def _protocol_grid(scale: float) -> tuple[tuple[int, int, int], np.ndarray]:
    """Shape and affine: i superior (readout), j anterior, k right (sagittal slices); the centre
    of the field of view at the world origin."""
    shape = tuple(max(8, int(round(n * scale))) for n in PROTOCOL_MATRIX)
    spacing = np.array(PROTOCOL_FOV_MM) / shape
    affine = np.zeros((4, 4))
    affine[2, 0], affine[1, 1], affine[0, 2], affine[3, 3] = spacing[0], spacing[1], spacing[2], 1
    affine[:3, 3] = -affine[:3, :3] @ ((np.array(shape) - 1) / 2.0)
    return shape, affine


def _knee_coordinates(shape, affine, T_world_knee):
    """Knee-frame coordinates (x, y, z) of every voxel centre, three float32 arrays."""
    axes = [np.arange(n, dtype=np.float64) for n in shape]
    R, t = T_world_knee[:3, :3], T_world_knee[:3, 3]
    M = R.T @ affine[:3, :3]           # knee = R^T (A ijk + a - t)
    offset = R.T @ (affine[:3, 3] - t)
    out = []
    for row in range(3):
        parts = [(M[row, a] * axes[a]).astype(np.float32).reshape(
            [-1 if b == a else 1 for b in range(3)]) for a in range(3)]
        out.append(parts[0] + parts[1] + parts[2] + np.float32(offset[row]))
    return tuple(out)


def _outer_shape(axis: int, n: int, s: int) -> list[int]:
    shape = [1] * 6
    shape[2 * axis], shape[2 * axis + 1] = n, s
    return shape


def _paint_markers(image, affine, centres_mm, contrast, supersample: int = 4) -> None:
    """Housing then gadolinium spheres, with partial volume from ``supersample``^3 points per
    voxel (the exact box-filter occupancy to 1/supersample of a voxel)."""
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    inv = np.linalg.inv(affine)
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    outer = MARKER_RADIUS_MM + HOUSING_MM
    for c in centres_mm:
        ijk = inv[:3, :3] @ c + inv[:3, 3]
        half = np.ceil(outer / spacing) + 1
        lo = np.maximum(np.floor(ijk - half).astype(int), 0)
        hi = np.minimum(np.ceil(ijk + half).astype(int) + 1, image.shape)
        # sample points of voxel (i, j, k), shape (ni, s, nj, s, nk, s), in world mm
        idx = [np.add.outer(np.arange(a0, b0), sub).reshape(_outer_shape(ax, b0 - a0, len(sub)))
               for ax, (a0, b0) in enumerate(zip(lo, hi))]
        r2 = sum((sum(affine[row, ax] * idx[ax] for ax in range(3)) + affine[row, 3] - c[row]) ** 2
                 for row in range(3))
        r = np.sqrt(r2)
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        for radius, value in ((outer, contrast["housing"]), (MARKER_RADIUS_MM,
                                                             contrast["marker"])):
            occ = (r < radius).mean(axis=(1, 3, 5)).astype(np.float32)
            _paint(image[box], occ, value)


def knee_phantom(*, seed: int = 0, variant: str = "subject", scale: float = 1.0,
                 markers: int = 8, marker_layout: str = "rows", snr: float = 25.0,
                 bias: float = 0.2, psf_mm: float | None = None) -> KneePhantom:
    """A synthetic knee MRI in the paper's protocol, with its labels and marker centres.

    Anatomy (knee frame, extended knee): femur = two condyle ellipsoids smoothly joined to a
    metaphysis ellipsoid and a shaft cylinder (with a valgus tilt); tibia = a flat elliptic
    plateau with a rounded rim joined to a shaft; patella = a flattened ellipsoid in front of the
    trochlea. Cartilage shells of 1.5-3 mm (``thickness_mm``) over the distal and posterior
    condyles and the trochlea, the two tibial plateaus and the patella's back, 0.6 mm apart at
    contact with a synovial film between; a 1.5 mm dark cortex inside each bone; an elliptic skin
    envelope (skin 1.5 mm, fat 4 mm, then muscle mixed with fat by a smooth random field); and
    ``markers`` gadolinium spheres (8 mm, on a 1 mm plastic housing) on the skin around the knee.

    Contrast `SPGR_FATSAT`; partial volume from an occupancy ramp over one voxel (the geometric
    mean of the spacing) for the anatomy and 4x4x4 supersampling for the markers; then the
    module's image model (point spread, bias, Rician noise of sigma ``1 / snr``).

    Parameters
    ----------
    seed : int
        Seeds the shape jitter, marker placement, texture, bias and noise.
    variant : {"subject", "template"}
        Two base shapes: the template is ~7 % larger, with other condyle spacing and proportions,
        more valgus, other cartilage thicknesses and another pose in the scanner.
    scale : float
        Grid factor: ``round(256 scale) x round(160 scale) x round(128 scale)`` voxels over the
        same field of view (0.5 gives a fast, coarse phantom).
    markers : int
        Number of gadolinium markers, 0-16.
    marker_layout : {"rows", "random"}
        "rows": two rows on each side of the joint, spread evenly over the front (the thigh's
        mirror the shank's); "random": a lab's clusters, random and asymmetric (the first half
        on the thigh).
    snr, bias, psf_mm
        As in `dess_from_labels`; ``snr`` is the cartilage's.

    Returns
    -------
    KneePhantom
    """
    if variant not in _BASE:
        raise SkelError(f"expected one of {sorted(_BASE)}, got {variant!r}", field="variant")
    if not (0.1 <= scale <= 2.0):
        raise SkelError(f"expected a grid scale in [0.1, 2], got {scale}", field="scale")
    if not (isinstance(markers, (int, np.integer)) and 0 <= markers <= 16):
        raise SkelError(f"expected 0-16 markers, got {markers!r}", field="markers")
    if marker_layout not in ("rows", "random"):
        raise SkelError(f"expected 'rows' or 'random', got {marker_layout!r}",
                        field="marker_layout")
    _check_noise(snr, bias, psf_mm)
    rng = np.random.default_rng(seed)
    a = _anatomy(variant, rng)
    T_world_knee = np.eye(4)
    T_world_knee[:3, :3] = Rotation.from_euler("xyz", a["euler_deg"], degrees=True).as_matrix()
    T_world_knee[:3, 3] = a["shift_mm"]
    shape, affine = _protocol_grid(scale)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    width = float(np.prod(spacing) ** (1 / 3))
    p = _knee_coordinates(shape, affine, T_world_knee)
    patella = _patella_centre(a)
    d_fem, d_tib = _femur_sdf(p, a), _tibia_sdf(p, a)
    d_pat = _ellipsoid_sdf(p, patella, a["patella_semi"])
    regions = _cartilage_regions(p, a, patella)
    t_f, t_t, t_p = a["thickness"]
    c = SPGR_FATSAT

    d_skin = _ellipsoid_sdf(p[:2], (0.0, a["skin_y"]), a["skin_semi"])
    image = np.zeros(shape, np.float32)
    _paint(image, _ramp(d_skin, width), c["skin"])
    _paint(image, _ramp(d_skin + SKIN_MM, width), c["fat"])
    mix = np.clip(0.55 + 0.35 * _smooth_field(shape, spacing, 15.0, rng), 0.0, 1.0)
    _paint(image, _ramp(d_skin + SKIN_MM + SUBCUTIS_MM, width),
           c["fat"] + (c["muscle"] - c["fat"]) * mix)
    del mix, d_skin
    film = np.minimum(np.maximum(d_fem - t_f, d_tib - t_t), np.maximum(d_fem - t_f, d_pat - t_p))
    _paint(image, _ramp(film - FLUID_MM, width), c["fluid"])
    del film
    labels = np.zeros(shape, np.uint8)
    for d, t, region, code in ((d_fem, t_f, regions[0], FEMORAL_CARTILAGE),
                               (d_tib, t_t, regions[1], TIBIAL_CARTILAGE),
                               (d_pat, t_p, regions[2], PATELLAR_CARTILAGE)):
        _paint(image, _ramp(d - t, width) * region, c["cartilage"])
        labels[(d >= 0) & (d < t) & region] = code
    for d, code in ((d_fem, FEMUR), (d_tib, TIBIA), (d_pat, PATELLA)):
        _paint(image, _ramp(d, width), c["cortex"])
        _paint(image, _ramp(d + CORTEX_MM, width), c["marrow"])
        labels[d < 0] = code
    del p, d_fem, d_tib, d_pat, regions
    place = _marker_centres_knee if marker_layout == "rows" else _marker_centres_random
    centres_knee = place(a, int(markers), rng)
    markers_mm = centres_knee @ T_world_knee[:3, :3].T + T_world_knee[:3, 3]
    _paint_markers(image, affine, markers_mm, c)
    image = _acquire(image, spacing, snr=snr, bias=bias, psf_mm=psf_mm,
                     reference=c["cartilage"], rng=rng)
    thickness = {FEMORAL_CARTILAGE: t_f, TIBIAL_CARTILAGE: t_t, PATELLAR_CARTILAGE: t_p}
    params = dict(seed=seed, variant=variant, scale=scale, shape=shape,
                  spacing_mm=spacing.tolist(), snr=snr, bias=bias, psf_mm=psf_mm,
                  contrast=dict(c), anatomy=a, patella_centre_knee_mm=patella,
                  T_world_knee=T_world_knee.tolist(), marker_radius_mm=MARKER_RADIUS_MM,
                  housing_mm=HOUSING_MM, gap_mm=GAP_MM, cortex_mm=CORTEX_MM)
    return KneePhantom(volume=Volume(image, affine), labels=Volume(labels, affine),
                       markers_mm=markers_mm, thickness_mm=thickness, params=params)


__all__ = ["KneePhantom", "knee_phantom", "dess_from_labels", "SPGR_FATSAT", "DESS_WE",
           "PROTOCOL_MATRIX", "PROTOCOL_FOV_MM"]
