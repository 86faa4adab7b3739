"""CHAINS.npz: a `skel.types.ChainStudy`, the Table 1 chains of every segment for every
correction method with the meshes they carry (layout in ``docs/formats.md``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import LINKS, ChainStudy, Mesh, Poses, SegmentChain, frame_name
from .npz import load_arrays, write_arrays


def write_study(path, study: ChainStudy, *, overwrite: bool = False) -> None:
    """Write CHAINS.npz through a temporary file."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise SkelError(f"unsupported suffix {path.suffix or '(none)'!r}, expected .npz",
                        source=path)
    arrays = {"skel_chains": np.array(1), "name": np.array(study.name), "time": study.time,
              "methods": np.array(study.methods), "segments": np.array(study.segments),
              "fixed": np.array(study.fixed)}
    for method, chains in study.chains.items():
        for segment, chain in chains.items():
            for k, (_, poses) in enumerate(chain.links):
                arrays[f"link/{method}/{segment}/{k}"] = poses.matrix
    for method, angles in study.knee.items():
        for key, values in angles.items():
            arrays[f"knee/{method}/{key}"] = np.asarray(values, dtype=float)
    for segment, T in study.truth.items():
        arrays[f"truth/{segment}"] = np.asarray(T)
    for segment, meshes in study.meshes.items():
        for i, mesh in enumerate(meshes):
            arrays[f"mesh/{segment}/{i}/vertices"] = mesh.vertices
            arrays[f"mesh/{segment}/{i}/faces"] = mesh.faces
            arrays[f"mesh/{segment}/{i}/name"] = np.array(mesh.name or f"{segment} {i}")
    write_arrays(path, arrays, overwrite=overwrite)


def is_study(path) -> bool:
    """Whether ``path`` is a readable CHAINS.npz (an NPZ archive with ``skel_chains``)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return "skel_chains" in data.files
    except (OSError, ValueError):
        return False


def read_study(path) -> ChainStudy:
    """Read CHAINS.npz written by `write_study` (never unpickles)."""
    path = Path(path)
    arrays = load_arrays(path)
    if "skel_chains" not in arrays:
        raise SkelError("not a CHAINS.npz file (no 'skel_chains' entry)", source=path)
    try:
        time = arrays["time"]
        methods = [str(m) for m in arrays["methods"]]
        segments = [str(s) for s in arrays["segments"]]
        chains = {}
        for method in methods:
            chains[method] = {}
            for segment in segments:
                links = [Poses(time, arrays[f"link/{method}/{segment}/{k}"],
                               parent=frame_name(segment, target),
                               child=frame_name(segment, source))
                         for k, (_, _, source, target, _) in enumerate(LINKS)]
                chains[method][segment] = SegmentChain(segment, *links)
        meshes = {}
        for segment in segments:
            meshes[segment] = []
            i = 0
            while f"mesh/{segment}/{i}/vertices" in arrays:
                meshes[segment].append(Mesh(arrays[f"mesh/{segment}/{i}/vertices"],
                                            arrays[f"mesh/{segment}/{i}/faces"],
                                            name=str(arrays[f"mesh/{segment}/{i}/name"])))
                i += 1
        truth = {s: arrays[f"truth/{s}"] for s in segments if f"truth/{s}" in arrays}
        knee = {}
        for key in arrays:
            if key.startswith("knee/"):
                _, method, name = key.split("/", 2)
                knee.setdefault(method, {})[name] = arrays[key]
        return ChainStudy(str(arrays["name"]), time, chains, meshes, truth,
                          str(arrays["fixed"]), knee)
    except KeyError as exc:
        raise SkelError(f"entry {exc.args[0]!r} is missing", source=path) from None
    except SkelError as exc:
        raise SkelError(exc.reason, source=path, field=exc.field) from None


__all__ = ["write_study", "read_study", "is_study"]
