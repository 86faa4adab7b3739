"""OpenSim TRC marker files (text).

Layout: a ``PathFileType 4`` line; a line of keys (DataRate CameraRate NumFrames NumMarkers Units
OrigDataRate OrigDataStartFrame OrigNumFrames) and a line of their values; a names row
``Frame# Time name1 _ _ name2 ...``; an ``X1 Y1 Z1 X2 ...`` row; usually a blank line; then one row
per frame ``frame time x y z ...`` with empty cells where a marker is missing.

Real files bend this: tab, comma or blank separated cells, trailing separators, blank lines, and a
NumFrames that no longer matches the rows (pyomeca's ``markers.trc`` says 652 frames and holds 93).
The rows are the truth: a NumFrames mismatch is a warning, a NumMarkers that disagrees with the
names row is an error (columns could not be assigned to markers).
"""

from __future__ import annotations

import io
import math
import warnings
from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import Markers
from .atomic import atomic_path
from .c3d import UNITS_TO_MM

_DIGITS = "%.10g"  # 10 significant digits: below a micrometre for anything under 10 m


def _line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _split(line: str, sep: str | None) -> list[str]:
    return [cell.strip() for cell in (line.split(sep) if sep else line.split())]


def _parse_rows(text: str, sep: str | None, n_cols: int, path: Path) -> np.ndarray:
    """The data rows as a float array (rows, >= n_cols); empty cells are NaN."""
    if sep:
        # Empty cells become "nan" with a few C-speed replaces (two passes cover runs of them),
        # so numpy's parser reads the whole block at once.
        for empty, filled in ((sep + sep, sep + "nan" + sep), (sep + sep, sep + "nan" + sep),
                              (sep + "\n", sep + "nan\n"), ("\n" + sep, "\nnan" + sep)):
            if empty in text:   # a scan is cheaper than a copy of a 100 MB string
                text = text.replace(empty, filled)
        text = "nan" + text if text.startswith(sep) else text
    try:
        rows = np.loadtxt(io.StringIO(text), delimiter=sep, ndmin=2, dtype=np.float64)
    except ValueError:
        rows = None
    if rows is None or rows.shape[1] < n_cols:
        # Ragged rows (some writers drop trailing missing markers): pad row by row.
        rows = []
        for number, line in enumerate(text.splitlines(), start=1):
            cells = _split(line, sep)
            try:
                values = [float(c) if c else math.nan for c in cells]
            except ValueError as exc:
                raise SkelError(f"data row {number} is not numeric ({_line(exc)})",
                                source=path) from None
            if len(values) > n_cols and not all(math.isnan(v) for v in values[n_cols:]):
                raise SkelError(f"data row {number} has {len(values)} cells, expected "
                                f"{n_cols} (Frame#, Time and x y z per marker)", source=path)
            rows.append((values + [math.nan] * n_cols)[:n_cols])
        rows = np.array(rows, dtype=np.float64).reshape(-1, n_cols)
    extra = rows[:, n_cols:]
    if extra.size and not np.isnan(extra).all():
        raise SkelError(f"data rows have {rows.shape[1]} cells, expected {n_cols} (Frame#, Time "
                        f"and x y z per marker)", source=path)
    return rows[:, :n_cols]


def read_trc(path: Path) -> Markers:
    """Read an OpenSim TRC file.

    Returns
    -------
    Markers
        ``names`` from the names row (an empty name becomes ``unnamed_<index>``), ``time (N,)``
        from the Time column in seconds, ``xyz (N, M, 3)`` in mm (Units m, cm, dm, in converted);
        empty cells are NaN.
    """
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")   # older Windows tools; the header check below still applies
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    head = text.split("\n", 5)
    if not head[0].strip():
        raise SkelError("empty file, expected a TRC file", source=path)
    if not head[0].startswith("PathFileType") or len(head) < 5:
        raise SkelError("not a TRC file (expected a first line 'PathFileType 4 (X/Y/Z) ...' and "
                        "four header lines)", source=path)
    sep = "\t" if "\t" in head[0] else "," if "," in head[0] else None
    keys, values = _split(head[1], sep), _split(head[2], sep)
    header = {k: v for k, v in zip(keys, values) if k}

    def number(key: str, kind=float):
        try:
            return kind(float(header[key]))
        except KeyError:
            raise SkelError(f"missing {key} in the header (keys: {keys})", source=path,
                            field=key) from None
        except (ValueError, OverflowError):
            raise SkelError(f"expected a number, got {header[key]!r}", source=path,
                            field=key) from None

    n_markers = number("NumMarkers", int)
    if n_markers < 0:
        raise SkelError(f"expected a marker count >= 0, got {n_markers}", source=path,
                        field="NumMarkers")
    unit = header.get("Units", "mm").strip().lower() or "mm"
    if unit not in UNITS_TO_MM:
        raise SkelError(f"unknown length unit {unit!r}, expected one of {sorted(UNITS_TO_MM)}",
                        source=path, field="Units")
    cells = _split(head[3], sep)
    while cells and not cells[-1]:
        cells.pop()
    slots = cells[2::3]
    if not cells or not cells[0].lower().startswith("frame") \
            or any(cells[i] for i in range(3, len(cells)) if (i - 2) % 3):
        raise SkelError("expected a names row 'Frame# Time name1 _ _ name2 ...' (each name "
                        "above its X column)", source=path, field="names row")
    n_coords = sum(1 for c in _split(head[4], sep) if c)
    if len(slots) > n_markers or n_coords not in (0, 3 * n_markers):
        raise SkelError(f"NumMarkers is {n_markers} but the names row names {len(slots)} and "
                        f"the X/Y/Z row has {n_coords} columns", source=path, field="NumMarkers")
    names = [(slots[k] if k < len(slots) else "") or f"unnamed_{k}" for k in range(n_markers)]

    body = head[5] if len(head) > 5 else ""
    # Blank separator lines sit between the header and the rows (and sometimes at the end).
    body = "\n".join(line for line in body.split("\n") if line.strip(" \t,")) + "\n"
    n_cols = 2 + 3 * n_markers
    rows = _parse_rows(body, sep, n_cols, path) if body.strip() else np.empty((0, n_cols))
    declared = header.get("NumFrames")
    try:
        short = int(float(declared)) > len(rows)
    except (TypeError, ValueError):
        short = False
    if short and not text.endswith("\n"):
        # Fewer rows than declared and the last one ends mid-line: a partial copy, whose last
        # row may hold cut numbers. Refused rather than read as a shorter trial.
        raise SkelError(f"truncated TRC file: the header declares {declared.strip()} frames, "
                        f"the file holds {len(rows)} rows and ends mid-row", source=path)
    if declared not in (None, "") and declared.strip() != str(len(rows)):
        warnings.warn(f"{path}: header NumFrames is {declared} but the file holds {len(rows)} "
                      f"rows; using the rows", stacklevel=4)
    time = rows[:, 1]
    if not np.isfinite(time).all():
        raise SkelError(f"expected a time in every row, row {int(np.argmin(np.isfinite(time)))} "
                        "has none", source=path, field="Time")
    xyz = rows[:, 2:].reshape(len(rows), n_markers, 3) * UNITS_TO_MM[unit]
    return Markers(tuple(names), time, xyz)


def write_trc(path: Path, markers: Markers, *, overwrite: bool = False) -> None:
    """Write markers as a tab-separated OpenSim TRC file in mm.

    Frames are numbered from 1; missing points are empty cells; numbers have 10 significant
    digits. DataRate is ``markers.rate`` (0 with fewer than two frames).
    """
    bad = [n for n in markers.names if any(c in n for c in "\t\n\r")]
    if bad:
        raise SkelError(f"marker names cannot hold tabs or line breaks in a TRC: {bad}",
                        source=path, field="Markers.names")
    n, m = markers.xyz.shape[:2]
    rate = markers.rate if n > 1 else 0.0
    rate_text = _DIGITS % rate
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{Path(path).name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
        "\tOrigNumFrames",
        f"{rate_text}\t{rate_text}\t{n}\t{m}\tmm\t{rate_text}\t1\t{n}",
        "\t".join(["Frame#", "Time"] + [f"{name}\t\t" for name in markers.names]),
        "\t".join(["", ""] + [f"X{k}\tY{k}\tZ{k}" for k in range(1, m + 1)]),
        "",
    ]
    table = np.column_stack([np.arange(1, n + 1), markers.time, markers.xyz.reshape(n, 3 * m)])
    row = "\t".join(["%d"] + [_DIGITS] * (1 + 3 * m))
    # NaN prints as "nan"; the header is already out of the way, so a plain replace empties it.
    data = "\n".join(row % tuple(r) for r in table.tolist()).replace("nan", "")
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write("\n".join(lines) + "\n")
            f.write(data + ("\n" if n else ""))
