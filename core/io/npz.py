"""Skel containers in NumPy ``.npz`` archives, without pickle.

Each archive holds ``skel_kind`` (the container's type name), ``skel_version`` and one array per
field; text is stored as fixed-width unicode arrays, optional fields are left out when None, and a
``Shapes``' poses are stored under ``poses.*``. Reading never unpickles (``allow_pickle=False``):
an archive holding object arrays is refused. Archives are not compressed (writing and reading
100,000-frame trajectories stays fast).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import Markers, Mesh, Poses, Shapes, Tracks, Volume
from .atomic import atomic_path

SKEL_VERSION = 1

_KINDS = {cls.__name__: cls for cls in (Volume, Mesh, Markers, Poses, Tracks, Shapes)}


def _line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _poses_arrays(poses: Poses, prefix: str = "") -> dict:
    return {f"{prefix}time": poses.time, f"{prefix}matrix": poses.matrix,
            f"{prefix}parent": np.array(poses.parent), f"{prefix}child": np.array(poses.child)}


def _arrays(obj) -> dict:
    if isinstance(obj, Volume):
        return {"data": obj.data, "affine": obj.affine}
    if isinstance(obj, Mesh):
        out = {"vertices": obj.vertices, "faces": obj.faces, "name": np.array(obj.name)}
        if obj.normals is not None:
            out["normals"] = obj.normals
        return out
    if isinstance(obj, Markers):
        return {"names": np.array(obj.names, dtype=str).reshape(-1), "time": obj.time,
                "xyz": obj.xyz}
    if isinstance(obj, Poses):
        return _poses_arrays(obj)
    if isinstance(obj, Tracks):
        if obj.cameras is not None:
            raise SkelError("camera models cannot be stored in NPZ yet (only cameras=None)",
                            field="Tracks.cameras")
        out = {"uv": obj.uv, "visible": obj.visible}
        if obj.time is not None:
            out["time"] = obj.time
        return out
    if isinstance(obj, Shapes):
        out = {"points": obj.points, "basis": obj.basis, "coeffs": obj.coeffs}
        if obj.poses is not None:
            out.update(_poses_arrays(obj.poses, "poses."))
        return out
    raise SkelError(f"expected a Skel container ({', '.join(_KINDS)}), got {type(obj).__name__}")


def write_npz(path: Path, obj, *, overwrite: bool = False) -> None:
    """Write any container of ``skel.types`` to ``path`` (an uncompressed ``.npz``)."""
    try:
        arrays = _arrays(obj)
    except SkelError as exc:
        raise SkelError(exc.reason, source=path, field=exc.field) from None
    arrays["skel_kind"] = np.array(type(obj).__name__)
    arrays["skel_version"] = np.array(SKEL_VERSION)
    with atomic_path(path, overwrite=overwrite) as tmp:
        # An open file, not a name: np.savez would append ".npz" to other suffixes.
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def write_arrays(path, arrays: dict, *, overwrite: bool = False) -> None:
    """Plain named arrays (the layouts of TRACKS, SHAPES, POINTS files) to an uncompressed
    ``.npz``, through a temporary file."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise SkelError(f"unsupported suffix {path.suffix or '(none)'!r}, expected .npz",
                        source=path)
    with atomic_path(path, overwrite=overwrite) as tmp:
        # An open file, not a name: np.savez would append ".npz" to other suffixes.
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def known_extras(path, extra: dict | None, allowed: dict, kind: str) -> dict:
    """``extra`` as a dict, refused if it names an array that ``kind`` files do not document
    (``allowed``: name -> description)."""
    extra = dict(extra or {})
    unknown = sorted(set(extra) - set(allowed))
    if unknown:
        raise SkelError(f"unknown {kind} arrays {unknown}; expected some of {list(allowed)}",
                        source=path, field="extra")
    return extra


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` archive, never unpickling; a damaged or foreign file, or one
    holding object arrays, is a SkelError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file" if not path.exists() else "expected a file, got a folder",
                        source=path)
    with open(path, "rb") as f:
        magic = f.read(4)
    if not magic:
        raise SkelError("empty file, expected a Skel NPZ archive", source=path)
    if magic != b"PK\x03\x04":
        raise SkelError("not an NPZ archive (expected a zip file)", source=path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except ValueError as exc:
        if "pickle" in str(exc):
            # numpy refuses object arrays without unpickling them; say so plainly.
            raise SkelError("holds object arrays, refused (loading them would unpickle Python "
                            "objects; save plain numeric arrays)",
                            source=path) from None
        raise SkelError(f"not a readable NPZ archive ({_line(exc)})", source=path) from None
    except Exception as exc:   # zipfile alone raises half a dozen types on damaged archives
        raise SkelError(f"not a readable NPZ archive ({_line(exc)})", source=path) from None
    return arrays


def read_npz(path: Path):
    """Read a container written by :func:`write_npz`; its type is given by ``skel_kind``."""
    arrays = load_arrays(path)

    def need(key: str) -> np.ndarray:
        if key not in arrays:
            raise SkelError(f"missing array {key!r} (has {sorted(arrays)})", source=path,
                            field=key)
        return arrays[key]

    def text(key: str) -> str:
        value = need(key)
        if value.dtype.kind != "U" or value.ndim != 0:
            raise SkelError(f"expected a unicode string, got {value.dtype} of shape "
                            f"{value.shape}", source=path, field=key)
        return str(value)

    kind = text("skel_kind")
    version = need("skel_version")
    if version.ndim or version.dtype.kind not in "iu":
        raise SkelError(f"expected an integer, got {version!r}", source=path, field="skel_version")
    if int(version) > SKEL_VERSION:
        raise SkelError(f"written by a newer Skel (version {int(version)}, this one reads up to "
                        f"{SKEL_VERSION})", source=path, field="skel_version")
    if kind not in _KINDS:
        raise SkelError(f"unknown kind {kind!r}, expected one of {list(_KINDS)}", source=path,
                        field="skel_kind")

    def poses(prefix: str = "") -> Poses:
        return Poses(need(f"{prefix}time"), need(f"{prefix}matrix"), text(f"{prefix}parent"),
                     text(f"{prefix}child"))

    try:
        if kind == "Volume":
            return Volume(need("data"), need("affine"))
        if kind == "Mesh":
            return Mesh(need("vertices"), need("faces"), arrays.get("normals"), text("name"))
        if kind == "Markers":
            names = need("names")
            if names.dtype.kind != "U" or names.ndim != 1:
                raise SkelError(f"expected a 1-D unicode array, got {names.dtype} of shape "
                                f"{names.shape}", source=path, field="names")
            return Markers(tuple(str(n) for n in names), need("time"), need("xyz"))
        if kind == "Poses":
            return poses()
        if kind == "Tracks":
            return Tracks(need("uv"), need("visible"), None, arrays.get("time"))
        return Shapes(need("points"), need("basis"), need("coeffs"),
                      poses("poses.") if "poses.time" in arrays else None)
    except SkelError as exc:
        if exc.source is None:
            raise SkelError(exc.reason, source=path, field=exc.field) from None
        raise
