"""Anatomical frames of femur and tibia from their meshes (a knee MRI), or from named landmarks.

A knee scan shows neither the hip centre nor the malleoli, so the ISB long axes (hip centre to
knee, ankle to knee) cannot be drawn from it. The frames here follow the moment-based
construction of Miranda et al. (2010, J Biomech 43:1623, "Automatic determination of
anatomical coordinate systems for three-dimensional bone models of the isolated human knee"),
which uses only the distal femur and the proximal tibia, on each bone's surface (triangle
centroids weighted by area):

* **long axis (y)**: the line through the centroids of slices of the shaft and metaphysis, the
  part of the bone in the scan away from the joint (`SHAFT_PART` of its length, less the
  `CAP_PART` where the field of view cuts the bone); proximal is away from the other bone;
* **mediolateral axis (z)**: the major principal axis of the condylar region of the femur
  (`END_PART` of its length nearest the joint) and of the tibial plateau, projected on the
  plane perpendicular to y. It replaces Miranda's cylinder fit to the femoral condyles. z
  points to the subject's right, which is ``x × y`` with x anterior, and anterior is the side of
  the patella (the scanner's anterior axis when no patella mesh is given);
* **origin**: the midpoint of the two extreme points of that region along z (the epicondyles of
  the femur, the medial and lateral rims of the plateau), the knee reference points of
  Grood & Suntay (1983).

x = y × z completes the ISB frame (x anterior, y proximal, z right), the convention of
`skel.mocap.anatomy`. The femoral shaft axis lies 5-7 deg from the mechanical (hip to knee)
axis in the frontal plane, so adduction read from these frames is about the anatomical axis.

Landmarks override the meshes (`frames_from_landmarks`): ``medial_epicondyle`` and
``lateral_epicondyle`` (with ``hip_centre`` for the ISB long axis; else the shaft axis), and
``medial_condyle`` and ``lateral_condyle`` of the tibia (with ``medial_malleolus`` and
``lateral_malleolus``; else the shaft axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import SkelError
from ..geometry import make_transform
from ..types import Mesh
from .anatomy import femur_frame, tibia_frame
from .kinematics import SIDES

#: Share of the bone's length in the scan, from the end away from the joint, whose slices give
#: the long axis: shaft and metaphysis, short of the condyles or the plateau. A knee scan shows
#: little shaft (16 mm on the sample phantom); slices of the shaft alone (0.45) put the femur's
#: axis 4-10 deg off on the phantoms, 0.65 within 3-5.5 deg (the shaft's valgus included).
SHAFT_PART = 0.65
#: Share at that end left out: where the field of view cuts the bone, the cut face is flat.
CAP_PART = 0.05
#: Share of the length nearest the joint: femoral condyles and tibial plateau.
END_PART = 0.25
#: Slices of the shaft for its axis.
SLICES = 12
#: Where no hip centre or malleolus is given, a point this far along the long axis stands for
#: it (mm; only its direction matters).
LONG_AXIS_MM = 400.0
#: The landmark names each bone takes.
FEMUR_LANDMARKS = ("hip_centre", "medial_epicondyle", "lateral_epicondyle")
TIBIA_LANDMARKS = ("medial_condyle", "lateral_condyle", "medial_malleolus", "lateral_malleolus")


@dataclass(frozen=True)
class BoneFrame:
    """``T_mrglobal_anat`` (4, 4) of one bone, the points that made it (mm) and how."""

    T_mrglobal_anat: np.ndarray
    landmarks: dict = field(default_factory=dict)
    definition: str = ""


def _surface(meshes, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Triangle centroids and areas of one or more meshes."""
    if isinstance(meshes, Mesh):
        meshes = [meshes]
    centres, areas = [], []
    for mesh in meshes:
        tri = mesh.vertices[mesh.faces]
        centres.append(tri.mean(axis=1))
        areas.append(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                          axis=1))
    c, w = np.concatenate(centres), np.concatenate(areas)
    if len(c) < 100 or w.sum() <= 0:
        raise SkelError(f"the {what} mesh has {len(c)} triangles; expected a bone surface",
                        field=what)
    return c, w


def _unit(v):
    n = np.linalg.norm(v)
    if not n > 0:
        raise SkelError("no direction: the points coincide", field="meshes")
    return v / n


def _perpendicular(v, axis):
    return v - np.dot(v, axis) * axis


def _shaft_axis(c, w, u, shaft_is_high: bool, what: str) -> np.ndarray:
    """Direction of the line through the centroids of shaft slices, signed like ``u``."""
    for _ in range(3):                     # re-slice along the refined axis
        h = c @ u
        lo, hi = h.min(), h.max()
        length = hi - lo
        if shaft_is_high:
            a, b = hi - SHAFT_PART * length, hi - CAP_PART * length
        else:
            a, b = lo + CAP_PART * length, lo + SHAFT_PART * length
        edges = np.linspace(a, b, SLICES + 1)
        centroids, weights = [], []
        for s0, s1 in zip(edges[:-1], edges[1:]):
            inside = (h >= s0) & (h < s1)
            if w[inside].sum() > 0:
                centroids.append(np.average(c[inside], axis=0, weights=w[inside]))
                weights.append(w[inside].sum())
        if len(centroids) < 3:
            raise SkelError(f"the {what} mesh has too little shaft in the scan for its long "
                            "axis; give landmarks", field=what)
        centroids, weights = np.array(centroids), np.array(weights)
        mean = np.average(centroids, axis=0, weights=weights)
        _, _, vt = np.linalg.svd((centroids - mean) * np.sqrt(weights)[:, None])
        new = vt[0] if np.dot(vt[0], u) > 0 else -vt[0]
        if np.dot(new, u) < np.cos(np.radians(30.0)):
            raise SkelError(f"the {what} shaft runs {np.degrees(np.arccos(np.dot(new, u))):.0f} "
                            "deg from the line between the bones; is it a knee?", field=what)
        u = new
    return u


def _end_axis(c, w, u, end_is_high: bool, right) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Major principal axis (towards ``right``) of the end region projected perpendicular to u,
    and the region's two extreme points along it (low, high)."""
    h = c @ u
    lo, hi = h.min(), h.max()
    cut = hi - END_PART * (hi - lo) if end_is_high else lo + END_PART * (hi - lo)
    region = h >= cut if end_is_high else h <= cut
    p, pw = c[region], w[region]
    flat = p - np.outer(p @ u, u)
    mean = np.average(flat, axis=0, weights=pw)
    cov = ((flat - mean) * pw[:, None]).T @ (flat - mean) / pw.sum()
    values, vectors = np.linalg.eigh(cov)
    d = _unit(_perpendicular(vectors[:, -1], u))
    if np.dot(d, right) < 0:
        d = -d
    t = p @ d
    # the extremes: the mean of the surface within 1 mm of each end (a vertex alone is noisy)
    low = np.average(p[t <= t.min() + 1.0], axis=0, weights=pw[t <= t.min() + 1.0])
    high = np.average(p[t >= t.max() - 1.0], axis=0, weights=pw[t >= t.max() - 1.0])
    return d, low, high


def _frame(origin, y, z):
    z = _unit(_perpendicular(z, y))
    return make_transform(np.stack([np.cross(y, z), y, z], axis=1), origin)


def frames_from_meshes(femur, tibia, *, patella=None, side: str = "right") -> dict[str, BoneFrame]:
    """``{"femur": BoneFrame, "tibia": BoneFrame}`` from the bone meshes (module notes).

    Parameters
    ----------
    femur, tibia : Mesh or list of Mesh
        The bones in the scanner frame (mm).
    patella : Mesh, optional
        Gives the anterior direction; without it, the scanner's +y (RAS anterior) does.
    side : {"right", "left"}
        Names the epicondyles and condyles medial or lateral.
    """
    if side not in SIDES:
        raise SkelError(f"expected 'right' or 'left', got {side!r}", field="side")
    cf, wf = _surface(femur, "femur")
    ct, wt = _surface(tibia, "tibia")
    mean_f = np.average(cf, axis=0, weights=wf)
    mean_t = np.average(ct, axis=0, weights=wt)
    u0 = _unit(mean_f - mean_t)                     # proximal
    y_f = _shaft_axis(cf, wf, u0, True, "femur")
    y_t = _shaft_axis(ct, wt, u0, False, "tibia")
    if patella is not None:
        cp, wp = _surface(patella, "patella")
        towards = np.average(cp, axis=0, weights=wp) - mean_f
        anterior_source = "the patella"
    else:
        towards = np.array([0.0, 1.0, 0.0])
        anterior_source = "the scanner's anterior axis"
    frames = {}
    lateral_high = side == "right"                   # z (right) is lateral on a right knee
    for bone, c, w, y, high in (("femur", cf, wf, y_f, False), ("tibia", ct, wt, y_t, True)):
        anterior = _unit(_perpendicular(towards, y))
        z, low_pt, high_pt = _end_axis(c, w, y, high, np.cross(anterior, y))
        lateral, medial = (high_pt, low_pt) if lateral_high else (low_pt, high_pt)
        origin = 0.5 * (low_pt + high_pt)
        names = ("medial_epicondyle", "lateral_epicondyle") if bone == "femur" \
            else ("medial_condyle", "lateral_condyle")
        region = "condyles" if bone == "femur" else "tibial plateau"
        frames[bone] = BoneFrame(
            _frame(origin, y, z), {names[0]: medial, names[1]: lateral},
            f"{bone}: y the shaft axis (slice centroids), z the major principal axis of the "
            f"{region}, anterior towards {anterior_source} (Miranda et al. 2010, moments)")
    return frames


def frames_from_landmarks(landmarks: dict, *, side: str = "right",
                          mesh_frames: dict | None = None) -> dict[str, BoneFrame]:
    """Frames of the bones whose mediolateral landmarks are given (module notes); the long
    axis of a bone without its distal (hip) landmarks comes from ``mesh_frames``."""
    named = {k.lower(): np.asarray(v, float) for k, v in landmarks.items()}
    unknown = [k for k in named if k not in FEMUR_LANDMARKS + TIBIA_LANDMARKS]
    if unknown:
        raise SkelError(f"unknown landmark(s) {unknown}; expected among "
                        f"{', '.join(FEMUR_LANDMARKS + TIBIA_LANDMARKS)}", field="landmarks")
    out = {}
    pairs = {"femur": ("medial_epicondyle", "lateral_epicondyle"),
             "tibia": ("medial_condyle", "lateral_condyle")}
    for bone, (med, lat) in pairs.items():
        given = [n for n in (med, lat) if n in named]
        if not given:
            continue
        if len(given) == 1:
            raise SkelError(f"{given[0]} without its partner: give both {med} and {lat}",
                            field="landmarks")
        used = {med: named[med], lat: named[lat]}
        if bone == "femur":
            if "hip_centre" in named:
                hip, how = named["hip_centre"], "the hip centre"
            else:
                hip, how = _long_axis_point(bone, mesh_frames, +1.0, used), "the shaft axis"
            used["hip_centre"] = hip
            T = femur_frame(hip, named[med], named[lat], side=side)
        else:
            have = [n for n in ("medial_malleolus", "lateral_malleolus") if n in named]
            if len(have) == 2:
                im = [named["medial_malleolus"], named["lateral_malleolus"]]
                how = "the malleoli"
                used.update(medial_malleolus=im[0], lateral_malleolus=im[1])
            elif have:
                raise SkelError(f"{have[0]} without its partner", field="landmarks")
            else:
                point = _long_axis_point(bone, mesh_frames, -1.0, used)
                im, how = [point, point], "the shaft axis"
            T = tibia_frame(im[0], im[1], named[med], named[lat], side=side)
        out[bone] = BoneFrame(T, used, f"{bone}: landmarks {', '.join(used)}; long axis "
                                       f"through {how} (Grood & Suntay 1983; Wu et al. 2002)")
    return out


def _long_axis_point(bone, mesh_frames, sign, used):
    if not mesh_frames or bone not in mesh_frames:
        raise SkelError(f"the {bone}'s long axis needs its mesh or its "
                        f"{'hip_centre' if bone == 'femur' else 'malleoli'}", field="landmarks")
    mid = 0.5 * sum(used.values())
    return mid + sign * LONG_AXIS_MM * mesh_frames[bone].T_mrglobal_anat[:3, 1]


__all__ = ["BoneFrame", "frames_from_meshes", "frames_from_landmarks", "FEMUR_LANDMARKS",
           "TIBIA_LANDMARKS"]
