"""The camera-rig TOML file of Pose2Sim, FreeMoCap and Anipose (layout in ``docs/formats.md``).

One section per camera with ``name``, ``size``, ``matrix``, ``distortions``, ``rotation``,
``translation`` and ``fisheye``, plus ``[metadata]``. The translation's unit is explicit:
`read_rig` reads metres (Pose2Sim) unless told otherwise or unless ``[metadata]`` says
``translation_unit = "mm"`` (Anipose and FreeMoCap write the board's unit), and returns mm;
`write_rig` writes metres and says so. `skel.cameras.rig` turns the sections into cameras.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from ..errors import SkelError
from .atomic import atomic_path

FIELDS = ("name", "size", "matrix", "distortions", "rotation", "translation")
UNITS_MM = {"m": 1000.0, "mm": 1.0}


def _plain(value):
    """A value tomli_w can write: numpy scalars and arrays to Python numbers and lists."""
    if isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise SkelError(f"cannot write {value!r} to TOML", field="rig")
        return float(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    raise SkelError(f"cannot write {type(value).__name__} to TOML", field="rig")


def write_rig(path, cameras, *, overwrite: bool = False, metadata: dict | None = None) -> None:
    """Write camera sections ``[cam_1]``, ... (translation in metres) and ``[metadata]``,
    atomically.

    Parameters
    ----------
    path : str or os.PathLike
    cameras : sequence of dict
        Each with the `FIELDS` and ``fisheye``; ``size`` (width, height) px, ``matrix`` (3, 3)
        px, ``distortions`` OpenCV's, ``rotation`` a Rodrigues vector, ``translation`` mm.
    metadata : dict, optional
        Extra ``[metadata]`` entries (numbers, strings, booleans, lists of them).
    """
    import tomli_w

    document = {}
    for i, cam in enumerate(cameras, start=1):
        document[f"cam_{i}"] = {
            "name": str(cam["name"]), "size": [float(cam["size"][0]), float(cam["size"][1])],
            "matrix": _plain(np.asarray(cam["matrix"], float)),
            "distortions": _plain(np.asarray(cam["distortions"], float)),
            "rotation": _plain(np.asarray(cam["rotation"], float)),
            "translation": _plain(np.asarray(cam["translation"], float) / 1000.0),
            "fisheye": bool(cam.get("fisheye", False))}
    meta = {"adjusted": False, "error": 0.0, **(metadata or {}), "translation_unit": "m"}
    document["metadata"] = {key: _plain(value) for key, value in meta.items()}
    text = tomli_w.dumps(document)
    with atomic_path(Path(path), overwrite=overwrite) as tmp:
        tmp.write_text(text, encoding="utf-8")


def read_rig(path, *, translation_unit: str | None = None) -> list[tuple[str, dict]]:
    """``[(section name, fields), ...]`` of a rig TOML in file order, the translation in mm.

    Parameters
    ----------
    path : str or os.PathLike
    translation_unit : {"m", "mm"}, optional
        The unit of ``translation`` in the file; default: ``[metadata] translation_unit`` if
        present, else metres (Pose2Sim).
    """
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SkelError(f"not a readable TOML file ({' '.join(str(exc).split())})",
                        source=path) from None
    meta = data.get("metadata", {})
    unit = translation_unit or (meta.get("translation_unit", "m") if isinstance(meta, dict)
                                else "m")
    if unit not in UNITS_MM:
        raise SkelError(f"expected 'm' or 'mm', got {unit!r}", source=path,
                        field="translation_unit")
    sections = []
    for key, section in data.items():
        if key == "metadata" or not isinstance(section, dict):
            continue
        missing = [f for f in FIELDS if f not in section]
        if missing:
            raise SkelError(f"missing {', '.join(missing)} (a camera needs "
                            f"{', '.join(FIELDS)})", source=path, field=f"[{key}]")
        fields = {f: section[f] for f in FIELDS}
        fields["rotation"] = np.ravel(section["rotation"])
        try:
            fields["translation"] = np.ravel(section["translation"]) * UNITS_MM[unit]
        except (TypeError, ValueError):
            fields["translation"] = section["translation"]      # the camera names the field
        fields["fisheye"] = section.get("fisheye", False)
        sections.append((key, fields))
    if not sections:
        raise SkelError("no camera sections found (expected [cam_1] ...)", source=path)
    return sections


__all__ = ["read_rig", "write_rig", "FIELDS", "UNITS_MM"]
