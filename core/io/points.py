"""Point files: named points (MRI marker centres, landmarks) as CSV, the features to track
as CSV, and triangulated points as POINTS.npz.

The layouts are in ``docs/formats.md``.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from ..errors import SkelError
from .atomic import atomic_path
from .npz import load_arrays, write_arrays

#: The kinds of a tracked feature: tracked by Lucas-Kanade (2D texture), or by the flow alone.
KINDS = ("reliable", "edge")
#: Headers of a named-points CSV: Skel's own (written by `write_points_csv`) and the short one.
POINTS_HEADERS = (["name", "x_mm", "y_mm", "z_mm"], ["name", "x", "y", "z"])


def read_mri_markers_csv(path) -> dict[str, np.ndarray]:
    """Read named points (marker centres, landmarks) from a CSV ``name,x,y,z`` in mm.

    The header is ``name,x,y,z`` or ``name,x_mm,y_mm,z_mm`` (what `skel mri` writes). Blank
    lines and lines starting with ``#`` are skipped. The coordinates are in the MRI scanner
    frame (the frame of the volume's affine, RAS mm).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    dict of str to ndarray of shape (3,)
        In the order of the file.

    Raises
    ------
    SkelError
        Naming the file and the line for a missing file, a wrong header, a line without four
        fields, a number that is not a finite number, an empty or a repeated name.
    """
    path = os.fspath(path)
    try:
        handle = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise SkelError(f"cannot read the file ({exc.strerror or exc})", source=path) from None
    points: dict[str, np.ndarray] = {}
    header_seen = False
    with handle:
        for line_no, row in enumerate(csv.reader(handle), start=1):
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            cells = [cell.strip() for cell in row]
            where = f"line {line_no}"
            if not header_seen:
                if [c.lower() for c in cells] not in POINTS_HEADERS:
                    raise SkelError("expected the header 'name,x,y,z' (mm), got "
                                    f"{','.join(cells)!r}", source=path, field=where)
                header_seen = True
                continue
            if len(cells) != 4:
                raise SkelError(f"expected 4 fields (name,x,y,z), got {len(cells)}",
                                source=path, field=where)
            name = cells[0]
            if not name:
                raise SkelError("expected a marker name in the first field", source=path,
                                field=where)
            if name in points:
                raise SkelError(f"marker {name!r} is listed twice", source=path, field=where)
            try:
                xyz = np.array([float(c) for c in cells[1:]])
            except ValueError:
                raise SkelError(f"expected numbers (mm) for x, y, z of {name!r}, got "
                                f"{cells[1:]}", source=path, field=where) from None
            if not np.all(np.isfinite(xyz)):
                raise SkelError(f"expected finite coordinates for {name!r}, got {cells[1:]}",
                                source=path, field=where)
            points[name] = xyz
    if not header_seen:
        raise SkelError("expected the header 'name,x,y,z' (mm), the file is empty", source=path)
    if not points:
        raise SkelError("no markers after the header", source=path)
    return points


def write_points_csv(path, points, *, overwrite: bool = False) -> None:
    """Write named points ``{name: (3,)}`` (mm) as ``name,x_mm,y_mm,z_mm``, three decimals."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(POINTS_HEADERS[0])
            for name, xyz in points.items():
                writer.writerow([name] + [f"{v:.3f}" for v in np.asarray(xyz, float)])


def write_points(path, xyz, reprojection_px, n_cameras, *, overwrite: bool = False) -> None:
    """POINTS.npz: ``xyz`` (F, P, 3) mm in the lab, ``reprojection_px`` (F, P), ``n_cameras``
    (F, P); NaN where a point was not triangulated."""
    write_arrays(path, {"xyz": xyz, "reprojection_px": reprojection_px, "n_cameras": n_cameras},
                 overwrite=overwrite)


def read_points(path) -> dict[str, np.ndarray]:
    """The arrays of a POINTS.npz (``xyz``, ``reprojection_px``, ``n_cameras``); never
    unpickles."""
    arrays = load_arrays(path)
    missing = [k for k in ("xyz", "reprojection_px", "n_cameras") if k not in arrays]
    if missing:
        raise SkelError(f"expected a POINTS.npz; missing {missing} (found {sorted(arrays)})",
                        source=path)
    xyz = arrays["xyz"]
    if xyz.ndim != 3 or xyz.shape[-1] != 3 or arrays["reprojection_px"].shape != xyz.shape[:2]:
        raise SkelError(f"expected xyz (F, P, 3) and reprojection_px (F, P), got "
                        f"{xyz.shape} and {arrays['reprojection_px'].shape}", source=path)
    return {k: arrays[k] for k in ("xyz", "reprojection_px", "n_cameras")}


def read_features(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Positions (P, 2) pixels and kinds (P,) or None from a features CSV: a header ``x,y`` and
    optionally ``kind`` (``reliable`` or ``edge``), one row a feature in the first frame."""
    path = Path(path)
    if not path.is_file():
        raise SkelError("no such file", source=path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
            header = [h.strip() for h in (rows[0].keys() if rows else [])]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise SkelError(f"not a readable CSV file ({exc})", source=path) from None
    if not rows or not {"x", "y"} <= set(header):
        raise SkelError(f"expected a header with columns x,y and at least one row, got "
                        f"{header}", source=path)
    xy, kinds = [], []
    for i, row in enumerate(rows, start=2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        try:
            xy.append((float(row["x"]), float(row["y"])))
        except ValueError:
            raise SkelError(f"line {i}: expected numbers x,y, got {row['x']!r},{row['y']!r}",
                            source=path) from None
        if "kind" in row:
            if row["kind"] not in KINDS:
                raise SkelError(f"line {i}: expected kind 'reliable' or 'edge', got "
                                f"{row['kind']!r}", source=path, field="kind")
            kinds.append(row["kind"])
    return np.array(xy), (np.array(kinds) if "kind" in header else None)


__all__ = ["read_mri_markers_csv", "write_points_csv", "write_points", "read_points",
           "read_features", "KINDS", "POINTS_HEADERS"]
