"""What a file holds: the summary behind `skel info`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import read
from ..types import Markers, Mesh, Poses, Shapes, Tracks, Volume


def _gap_runs(seen: np.ndarray) -> tuple[int, int]:
    """Number of gaps (runs of unseen frames) and the longest, for a boolean (N,) array."""
    unseen = np.concatenate([[0], (~seen).astype(np.int8), [0]])
    edges = np.diff(unseen)
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    lengths = ends - starts
    return len(lengths), int(lengths.max()) if len(lengths) else 0


def describe_markers(markers: Markers) -> dict:
    seen = markers.visible
    rows = []
    for m, name in enumerate(markers.names):
        gaps, longest = _gap_runs(seen[:, m])
        rows.append({"name": name, "frames_seen": int(seen[:, m].sum()), "gaps": gaps,
                     "longest_gap_frames": longest})
    time = markers.time
    return {"kind": "markers", "frames": markers.n_frames, "rate_hz": markers.rate,
            "start_s": float(time[0]) if len(time) else None,
            "duration_s": float(time[-1] - time[0]) if len(time) else 0.0,
            "units": "mm", "markers": rows}


def describe_volume(volume: Volume) -> dict:
    from nibabel.orientations import aff2axcodes

    data = volume.data
    return {"kind": "volume", "shape": list(data.shape), "dtype": str(data.dtype),
            "spacing_mm": volume.spacing.round(6).tolist(),
            "orientation": "".join(aff2axcodes(volume.affine)),
            "origin_mm": volume.affine[:3, 3].round(4).tolist(),
            "value_range": [float(data.min()), float(data.max())],
            "units": "mm, RAS+"}


def describe_mesh(mesh: Mesh) -> dict:
    v = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
    return {"kind": "mesh", "name": mesh.name, "vertices": len(mesh.vertices),
            "faces": len(mesh.faces), "normals": mesh.normals is not None,
            "bounds_mm": mesh.bounds.round(4).tolist(), "area_mm2": float(area)}


def describe(path) -> dict:
    """Read any supported file and summarise it as a JSON-ready dict (``source`` = the path)."""
    from ..io.chains import is_study, read_study

    if str(path).lower().endswith(".npz") and is_study(path):
        study = read_study(path)
        info = {"kind": "chains", "frames": len(study.time),
                "duration_s": float(study.time[-1] - study.time[0]) if len(study.time) else 0.0,
                "segments": list(study.segments), "methods": list(study.methods),
                "meshes": {s: [m.name for m in study.meshes.get(s, [])]
                           for s in study.segments}}
        for method, knee in study.knee.items():
            flexion = knee.get("flexion_deg")
            if flexion is not None and np.isfinite(flexion).any():
                info[f"knee_flexion_deg_{method}"] = [float(np.nanmin(flexion)),
                                                      float(np.nanmax(flexion))]
        return {"source": str(Path(path)), **info}
    obj = read(path)
    if isinstance(obj, Markers):
        info = describe_markers(obj)
    elif isinstance(obj, Volume):
        info = describe_volume(obj)
    elif isinstance(obj, Mesh):
        info = describe_mesh(obj)
    elif isinstance(obj, Poses):
        info = {"kind": "poses", "transform": obj.name, "frames": len(obj.time),
                "unknown_frames": int(np.isnan(obj.matrix[:, 0, 0]).sum())}
    elif isinstance(obj, Tracks):
        info = {"kind": "tracks", "cameras": obj.n_cameras, "frames": obj.n_frames,
                "points": obj.n_points, "visible_fraction": float(obj.visible.mean())}
    elif isinstance(obj, Shapes):
        info = {"kind": "shapes", "frames": obj.points.shape[0], "points": obj.points.shape[1],
                "basis_shapes": obj.k, "poses": obj.poses is not None}
    else:  # read() only returns the containers above
        raise TypeError(f"no description for {type(obj).__name__}")
    return {"source": str(Path(path)), **info}


def format_description(info: dict) -> str:
    """The human-readable form of `describe`'s dict."""
    lines = [f"{info['source']}: {info['kind']}"]
    if info["kind"] == "markers":
        lines.append(f"  frames: {info['frames']} at {info['rate_hz']:.6g} Hz "
                     f"({info['duration_s']:.3f} s from {info['start_s'] or 0:.3f} s)")
        lines.append(f"  units: {info['units']}")
        rows = info["markers"]
        width = max([len(r["name"]) for r in rows] + [6])
        lines.append(f"  markers: {len(rows)}")
        lines.append(f"    {'name':<{width}}  {'seen':>11}  {'gaps':>4}  longest gap")
        for r in rows:
            seen = f"{r['frames_seen']}/{info['frames']}"
            lines.append(f"    {r['name']:<{width}}  {seen:>11}  {r['gaps']:>4}  "
                         f"{r['longest_gap_frames']} frames")
    else:
        for key, value in info.items():
            if key not in ("source", "kind"):
                lines.append(f"  {key}: {value}")
    return "\n".join(lines)
