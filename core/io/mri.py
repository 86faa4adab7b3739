"""What `skel mri` writes beside the label volume, the meshes and the marker CSV: the cartilage
thickness table (``thickness.csv``), the thickness maps (``thickness_maps.npz``) and the
registration record (``registration.json``); layouts in ``docs/formats.md``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..errors import SkelError
from .atomic import atomic_path
from .npz import load_arrays, write_arrays

#: The columns of thickness.csv after ``structure``: mm, mm^3, and the count of edges found.
THICKNESS_KEYS = ("mean_mm", "sd_mm", "p5_mm", "p25_mm", "p50_mm", "p75_mm", "p95_mm",
                  "volume_mm3", "edges_found")


def write_thickness_csv(path, thickness: dict, *, overwrite: bool = False) -> None:
    """``{structure: {key: value}}`` (keys `THICKNESS_KEYS`) as thickness.csv, 4 decimals."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["structure", *THICKNESS_KEYS])
            for name, summary in thickness.items():
                writer.writerow([name] + [f"{summary[k]:.4f}" for k in THICKNESS_KEYS])


def read_thickness_csv(path) -> dict[str, dict[str, float]]:
    """thickness.csv -> ``{structure: {key: value}}``."""
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    if not rows or rows[0] != ["structure", *THICKNESS_KEYS]:
        raise SkelError(f"expected the header structure,{','.join(THICKNESS_KEYS)}", source=path)
    try:
        return {row[0]: {k: float(v) for k, v in zip(THICKNESS_KEYS, row[1:], strict=True)}
                for row in rows[1:] if row}
    except ValueError as exc:
        raise SkelError(f"not a readable thickness table ({exc})", source=path) from None


def write_thickness_maps(path, maps: dict, *, overwrite: bool = False) -> None:
    """``{cartilage: (points (N, 3) mm, thickness (N,) mm)}`` as thickness_maps.npz
    (``<name>_points``, ``<name>_mm``)."""
    write_arrays(path, {f"{name}_{part}": array for name, (points, mm) in maps.items()
                        for part, array in (("points", np.asarray(points, float)),
                                            ("mm", np.asarray(mm, float)))},
                 overwrite=overwrite)


def read_thickness_maps(path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """thickness_maps.npz -> ``{cartilage: (points (N, 3) mm, thickness (N,) mm)}``."""
    arrays = load_arrays(path)
    names = [k[:-len("_points")] for k in arrays if k.endswith("_points")]
    missing = [f"{n}_mm" for n in names if f"{n}_mm" not in arrays]
    if missing:
        raise SkelError(f"missing {missing} (found {sorted(arrays)})", source=path)
    return {n: (arrays[f"{n}_points"], arrays[f"{n}_mm"]) for n in names}


def write_registration(path, registration: dict, *, overwrite: bool = False) -> None:
    """The registration record (plain numbers, lists and dicts) as indented JSON."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w") as handle:
            json.dump(registration, handle, indent=1)


def read_registration(path) -> dict:
    """registration.json -> the record written by `write_registration`."""
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    try:
        with open(path, encoding="utf-8") as handle:
            return json.load(handle)
    except (ValueError, UnicodeDecodeError) as exc:
        raise SkelError(f"not a readable JSON file ({exc})", source=path) from None


__all__ = ["write_thickness_csv", "read_thickness_csv", "write_thickness_maps",
           "read_thickness_maps", "write_registration", "read_registration", "THICKNESS_KEYS"]
